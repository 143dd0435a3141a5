"""Weights directories: bit-exact round trip, and clear refusals of anything tampered with."""

import json

import pytest
import torch
from safetensors.torch import load_file

from ghost.checkpoint import CheckpointError, init_weights, load_stages, save_stages
from ghost.models.registry import NETWORKS


@pytest.fixture(scope="module")
def lite_dir(tmp_path_factory):
    return init_weights(tmp_path_factory.mktemp("w") / "lite", size="lite", seed=3)


def test_manifest_describes_untrained_lite_weights(lite_dir):
    manifest = json.loads((lite_dir / "manifest.json").read_text())
    assert manifest["format_version"] == 1
    assert manifest["size"] == "lite"
    assert manifest["backbone"]["kind"] == "lite"
    assert manifest["provenance"]["trained"] is False
    assert set(manifest["stages"]) == set(NETWORKS)
    assert sorted(p.name for p in lite_dir.glob("*.safetensors")) == sorted(
        ["backbone.safetensors"] + [f"{n}.safetensors" for n in NETWORKS]
    )


def test_round_trip_is_bit_exact(lite_dir, tmp_path):
    backbone, networks, manifest = load_stages(lite_dir)
    copy = save_stages(
        tmp_path / "copy",
        size="lite",
        backbone_spec=manifest.backbone,
        backbone=backbone,
        networks=networks,
        provenance=manifest.provenance,
    )
    for name in ["backbone", *NETWORKS]:
        a = load_file(str(lite_dir / f"{name}.safetensors"))
        b = load_file(str(copy / f"{name}.safetensors"))
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a)
    _, reloaded, _ = load_stages(copy)
    for name in NETWORKS:
        for (ka, va), (kb, vb) in zip(networks[name].state_dict().items(), reloaded[name].state_dict().items()):
            assert ka == kb and torch.equal(va, vb)


def test_tampered_weights_file_is_rejected_by_name(lite_dir, tmp_path):
    import shutil

    broken = shutil.copytree(lite_dir, tmp_path / "broken")
    path = broken / "dafnet.safetensors"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF  # flip bits inside the last tensor
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"dafnet\.safetensors.*SHA-256"):
        load_stages(broken)


def test_truncated_file_without_hash_is_rejected_by_name(lite_dir, tmp_path):
    import shutil

    broken = shutil.copytree(lite_dir, tmp_path / "truncated")
    manifest = json.loads((broken / "manifest.json").read_text())
    del manifest["sha256"]
    (broken / "manifest.json").write_text(json.dumps(manifest))
    path = broken / "transdecomp.safetensors"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=r"transdecomp\.safetensors.*not a readable safetensors"):
        load_stages(broken)


def test_shape_mismatch_names_file_and_tensor(lite_dir, tmp_path):
    import shutil

    broken = shutil.copytree(lite_dir, tmp_path / "shapes")
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["stages"]["geosemtransnet"]["config"]["dino_dim"] = 96
    (broken / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match=r"geosemtransnet\.safetensors: tensor '.*' has shape"):
        load_stages(broken)


def test_wrong_format_version_and_missing_pieces(lite_dir, tmp_path):
    import shutil

    with pytest.raises(CheckpointError, match="does not exist.*--weights"):
        load_stages(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="manifest.json is missing"):
        load_stages(tmp_path / "empty")

    future = shutil.copytree(lite_dir, tmp_path / "future")
    manifest = json.loads((future / "manifest.json").read_text())
    manifest["format_version"] = 99
    (future / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="format_version 99"):
        load_stages(future)

    missing = shutil.copytree(lite_dir, tmp_path / "missing")
    (missing / "transdino.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"missing weights file .*transdino\.safetensors"):
        load_stages(missing)


def test_full_size_weights_build_with_a_random_dinov3(tmp_path):
    root = init_weights(tmp_path / "full", size="full")
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["backbone"] == {"kind": "dinov3", "path": "dinov3"}
    assert manifest["provenance"]["random_dinov3"] is True
    backbone, networks, _ = load_stages(root)
    assert backbone.dim == 384
    assert networks["transdino"].config.dino_dim == 384


def test_pretrained_resnet_path_is_not_needed_to_reload(tmp_path):
    """A TransDINO built from local ResNet weights reloads on a machine that lacks that folder."""
    import dataclasses
    import shutil

    from ghost.models.transdino import TransDINO, TransDINOConfig, build_resnet

    base = TransDINOConfig.preset("lite", 64)
    resnet_dir = tmp_path / "resnet"
    build_resnet(base).save_pretrained(resnet_dir)
    backbone, networks, manifest = load_stages(init_weights(tmp_path / "w", size="lite"))
    networks["transdino"] = TransDINO(dataclasses.replace(base, resnet_weights=str(resnet_dir)))
    saved = save_stages(
        tmp_path / "trained",
        size="lite",
        backbone_spec=manifest.backbone,
        backbone=backbone,
        networks=networks,
        provenance=manifest.provenance,
    )
    shutil.rmtree(resnet_dir)
    assert json.loads((saved / "manifest.json").read_text())["stages"]["transdino"]["config"]["resnet_weights"] is None
    _, reloaded, _ = load_stages(saved)
    for key, value in networks["transdino"].state_dict().items():
        assert torch.equal(value, reloaded["transdino"].state_dict()[key]), key


def test_manifest_record_round_trips_and_reads_older_manifests_with_a_warning(lite_dir):
    """`Manifest.from_json(m).to_json() == m` for the shipped manifest; a manifest with an entry this
    GHOST does not know still loads, with a warning that names the entry."""
    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR, Manifest

    shipped = json.loads((DEFAULT_WEIGHTS_DIR / "manifest.json").read_text())
    record = Manifest.from_json(shipped)
    assert record.to_json() == shipped
    assert record.model_size == (192, 256) and record.mask_size == (288, 384) and not record.mirror_mask
    assert record.mask_threshold == 0.4 and record.grey_texture and record.trained

    untrained = json.loads((lite_dir / "manifest.json").read_text())
    assert Manifest.from_json(untrained).to_json() == untrained  # no optional entries written
    with pytest.warns(UserWarning, match="unknown entries \\['legacy_note'\\]"):
        assert Manifest.from_json({**untrained, "legacy_note": "v0"}).size == "lite"
