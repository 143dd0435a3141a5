"""``ghost eval`` end to end on synth-v1 frames, with the ``file`` model fed by depth maps written here."""

from __future__ import annotations

import argparse
import csv
import json
import re

import numpy as np
import pytest

from ghost.cli import add_eval_arguments, run_eval_command
from ghost.data import open_dataset
from ghost.data.io import write_depth
from ghost.downstream import get_depth_model
from ghost.evaluate import ABLATIONS, changed_sample, evaluate
from ghost.layers import GhostLayers


class OraclePipeline:
    """A real pipeline's interface answered with the ground truth, to check evaluate's bookkeeping.

    composite = the painted image (the ablations return the photo unchanged), mask = the gt mask,
    normal = the gt normals, alpha = 0 (so TransDecomp's reconstruction is the background B).
    """

    trained = True

    def __init__(self, samples) -> None:
        self.by_image = {s.rgb.tobytes(): s for s in samples}
        self.calls: list[tuple[str, tuple[str, ...]]] = []

    def __call__(self, rgb, *, mask=None, normals=None, skip=()) -> GhostLayers:
        s = self.by_image[rgb.tobytes()]
        self.calls.append((s.name, tuple(skip)))
        zeros = np.zeros(s.size, np.float32)
        composite = rgb if skip else s.opaque_rgb
        return GhostLayers(
            rgb=rgb, mask_prob=s.mask.astype(np.float32), mask=s.mask, alpha=zeros, foreground=zeros,
            normal=np.where(s.mask[..., None], s.normals, 0).astype(np.float32), confidence=zeros,
            textured=composite, composite=composite, input_size=s.size, model_size=s.size,
        )  # fmt: skip


@pytest.fixture(scope="module")
def frames(synth_val_dir):
    return [open_dataset(synth_val_dir)[i] for i in range(3)]


def write_maps(root, frames, *, transform=lambda d: d, ablate=False) -> None:
    """raw: the background's depth (a model that sees through glass); ghost and opaque: the truth."""
    for s in frames:
        write_depth(root / s.name / "raw.npy", transform(s.background_depth))
        write_depth(root / s.name / "ghost.npy", transform(s.depth))
        write_depth(root / s.name / "opaque.exr", transform(s.depth))
        for row in ABLATIONS if ablate else ():
            write_depth(root / s.name / f"{row}.npy", transform(s.background_depth * 1.02))


def read_csv(path):
    with path.open() as handle:
        return list(csv.DictReader(handle))


def test_metric_model_with_ablations(synth_val_dir, frames, tmp_path):
    write_maps(tmp_path / "depth", frames, ablate=True)
    pipeline = OraclePipeline(frames)
    out = tmp_path / "eval"
    summary = evaluate(synth_val_dir, get_depth_model(f"file:{tmp_path / 'depth'}"), pipeline, out,
                       ablate=True, limit=3, progress=False)  # fmt: skip
    assert list(summary) == ["raw", "tdino+gstnet", "tdino+daf+gstnet", "tdino+tdecomp+gstnet", "ghost", "opaque"]
    assert sorted(set(skip for _, skip in pipeline.calls)) == sorted({(), *ABLATIONS.values()})
    ghost, raw = summary["ghost"], summary["raw"]
    assert ghost["rmse"] == pytest.approx(0, abs=1e-6) and ghost["delta_1.01"] == 1.0
    assert raw["rmse"] > 0.005 and raw["delta_1.01"] < 0.9
    assert ghost["normal_mean"] < raw["normal_mean"]
    assert summary["opaque"]["rmse"] == pytest.approx(0, abs=1e-6)
    written = json.loads((out / "summary.json").read_text())
    assert all(written[row] == pytest.approx(values) for row, values in summary.items())

    stages = json.loads((out / "stages.json").read_text())
    assert (
        stages["transdino"]["miou"] == 1.0 and stages["transdino"]["precision"] == stages["transdino"]["recall"] == 1.0
    )
    assert stages["transdino"]["miou_without_false_blobs"] == stages["transdino"]["miou_with_missed_objects"] == 1.0
    assert stages["dafnet"]["mean"] == pytest.approx(0, abs=1e-3)
    l1 = np.mean([np.abs(s.background - s.rgb)[s.mask].mean() for s in frames])  # alpha = 0: B vs I
    assert stages["transdecomp"]["l1"] == pytest.approx(l1, rel=1e-5)

    lines = read_csv(out / "frames.csv")
    assert len(lines) == 3 * 6 and {line["frame"] for line in lines} == {"000000000", "000000001", "000000002"}
    assert [line["row"] for line in read_csv(out / "summary.csv")] == list(summary)
    table = (out / "summary.md").read_text()
    assert "| Method | RMSE ↓ | REL ↓" in table and "+ GHOST |" in table and "3 of 3 frames" in table
    assert table.count("\n|") == 2 + 6  # header, rule and one line per row


def test_relative_model_is_aligned_and_a_failed_frame_is_skipped(synth_val_dir, frames, tmp_path):
    root = tmp_path / "depth"
    write_maps(root, frames, transform=lambda d: 2 * d + 0.5)  # relative: gt = 0.5 pred - 0.25
    (root / "model.json").write_text(json.dumps({"name": "relative", "metric": False}))
    (root / "000000001" / "ghost.npy").unlink()
    summary = evaluate(synth_val_dir, get_depth_model(f"file:{root}"), OraclePipeline(frames), tmp_path / "eval",
                       limit=3, progress=False)  # fmt: skip
    assert summary["ghost"]["rmse"] == pytest.approx(0, abs=1e-5)
    lines = read_csv(tmp_path / "eval" / "frames.csv")
    failed = [line for line in lines if line["error"]]
    assert len(failed) == 1 and failed[0]["frame"] == "000000001" and "000000001/ghost" in failed[0]["error"]
    scored = [line for line in lines if not line["error"]]
    assert len(scored) == 2 * 3 and {line["frame"] for line in scored} == {"000000000", "000000002"}
    assert all(float(line["scale"]) == pytest.approx(0.5, rel=1e-4) for line in scored if line["row"] == "ghost")
    assert "2 of 3 frames" in (tmp_path / "eval" / "summary.md").read_text()


def test_frames_without_ground_truth_fail_cleanly(tmp_path):
    import cv2

    (tmp_path / "photos").mkdir()
    cv2.imwrite(str(tmp_path / "photos" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "depth").mkdir()
    summary = evaluate(tmp_path / "photos", get_depth_model(f"file:{tmp_path / 'depth'}"), None, tmp_path / "eval",
                       progress=False)  # fmt: skip
    assert summary == {}
    assert "ground truth" in read_csv(tmp_path / "eval" / "frames.csv")[0]["error"]
    assert not (tmp_path / "eval" / "stages.json").exists()


def test_arguments():
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    args = parser.parse_args(["--data", "d", "--depth", "file:x", "--out", "o", "--ablate", "--limit", "2"])
    assert (args.depth, args.ablate, args.limit, args.weights, args.depth_weights, args.align) == (
        "file:x", True, 2, None, None, "scale_shift"
    )  # fmt: skip


def test_command_with_a_real_untrained_pipeline(synth_val_dir, frames, tmp_path, capsys):
    """The real GhostPipeline with random lite weights, through the command entry the CLI calls."""
    from ghost.checkpoint import init_weights

    weights = init_weights(tmp_path / "weights", size="lite")
    write_maps(tmp_path / "depth", frames[:1])
    args = argparse.Namespace(
        data=synth_val_dir, depth=f"file:{tmp_path / 'depth'}", weights=weights, ablate=False,
        out=tmp_path / "eval", limit=1, depth_weights=None, align="scale_shift",
    )  # fmt: skip
    assert run_eval_command(args) == 0
    assert "untrained" in capsys.readouterr().out
    assert set(json.loads((tmp_path / "eval" / "summary.json").read_text())) == {"raw", "ghost", "opaque"}
    assert set(json.loads((tmp_path / "eval" / "stages.json").read_text())) == {"transdino", "dafnet", "transdecomp"}


def test_depth_derived_reference_normals_remove_the_floor(synth_val_dir, frames, tmp_path):
    """With gt_normals="depth", the true depth scores ~0 degrees; against the stored normals it cannot."""
    write_maps(tmp_path / "depth", frames)
    model = get_depth_model(f"file:{tmp_path / 'depth'}")
    stored = evaluate(synth_val_dir, model, None, tmp_path / "stored", limit=3, progress=False)
    derived = evaluate(synth_val_dir, model, None, tmp_path / "derived", limit=3, progress=False, gt_normals="depth")
    assert derived["opaque"]["normal_mean"] == pytest.approx(0, abs=1e-3)
    assert stored["opaque"]["normal_mean"] > 5
    assert derived["raw"]["normal_mean"] > 5  # the see-through depth still misses the glass surface
    assert "reference normals: depth" in (tmp_path / "derived" / "summary.md").read_text()
    with pytest.raises(ValueError, match="gt_normals"):
        evaluate(synth_val_dir, model, None, tmp_path / "bad", limit=1, progress=False, gt_normals="magic")


def test_ground_truth_mask_replaces_transdino(synth_val_dir, frames, tmp_path):
    """--gt-mask: the real pipeline gets each frame's true mask, so its segmentation scores exactly 1."""
    from ghost.checkpoint import init_weights

    write_maps(tmp_path / "depth", frames[:2], ablate=True)
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    args = parser.parse_args([
        "--data", str(synth_val_dir), "--depth", f"file:{tmp_path / 'depth'}", "--limit", "2", "--ablate",
        "--weights", str(init_weights(tmp_path / "weights", size="lite")), "--gt-mask", "--out", str(tmp_path / "eval"),
    ])  # fmt: skip
    assert run_eval_command(args) == 0
    stages = json.loads((tmp_path / "eval" / "stages.json").read_text())
    assert stages["transdino"]["miou"] == 1.0
    assert "ground-truth mask" in (tmp_path / "eval" / "summary.md").read_text()


def test_blurred_inputs_reach_the_pipeline(synth_val_dir, frames, tmp_path):
    """--blur 1.5: the embedded GHOST-lite sees every photo blurred, so its masks change, and the
    table says so; the opaque row (not a photo GHOST sees) is scored unchanged."""
    write_maps(tmp_path / "depth", frames[:2])
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    outputs = {}
    for blur in ("0", "1.5"):
        args = parser.parse_args(["--data", str(synth_val_dir), "--depth", f"file:{tmp_path / 'depth'}", "--limit", "2",
                                  "--blur", blur, "--out", str(tmp_path / f"eval-{blur}")])  # fmt: skip
        assert run_eval_command(args) == 0
        outputs[blur] = tmp_path / f"eval-{blur}"
    sharp, blurred = (json.loads((outputs[b] / "stages.json").read_text())["transdino"] for b in ("0", "1.5"))
    assert sharp["miou"] != blurred["miou"]
    assert "blurred by a Gaussian of sigma 1.5 px" in (outputs["1.5"] / "summary.md").read_text()
    assert "Gaussian of sigma" not in (outputs["0"] / "summary.md").read_text()
    opaque = [json.loads((outputs[b] / "summary.json").read_text())["opaque"] for b in ("0", "1.5")]
    assert opaque[0] == opaque[1]


def test_shards_merged_equal_one_run(synth_val_dir, frames, tmp_path):
    """Three shards of four frames, merged, give the files one run writes: the same lines, the same summary."""
    frames = [open_dataset(synth_val_dir)[i] for i in range(4)]
    write_maps(tmp_path / "depth", frames)
    model = get_depth_model(f"file:{tmp_path / 'depth'}")
    options = dict(limit=4, progress=False)
    whole = evaluate(synth_val_dir, model, OraclePipeline(frames), tmp_path / "whole", **options)
    shards = [tmp_path / f"shard{i}" for i in range(3)]
    for i, out in enumerate(shards):
        evaluate(synth_val_dir, model, OraclePipeline(frames), out, shard=(i, 3), **options)
    assert [len(read_csv(out / "frames.csv")) for out in shards] == [2 * 3, 3, 3]  # frames 0 and 3; 1; 2
    assert "(shard 1/3 of 4)" in (shards[1] / "summary.md").read_text()

    from ghost.evaluate import merge

    merged = merge(shards[::-1], tmp_path / "merged")  # any order
    assert merged == whole
    for name in ("frames.csv", "stages.csv", "summary.json", "stages.json", "summary.md"):
        assert (tmp_path / "merged" / name).read_text() == (tmp_path / "whole" / name).read_text(), name
    with pytest.raises(ValueError, match="shards 0..2 once each"):
        merge(shards[:2], tmp_path / "partial")
    evaluate(synth_val_dir, model, None, tmp_path / "other", shard=(2, 3), **options)  # no GHOST: another run
    with pytest.raises(ValueError, match="scored another run"):
        merge([*shards[:2], tmp_path / "other"], tmp_path / "mixed")


def test_a_killed_run_resumed_equals_one_run(synth_val_dir, tmp_path):
    """`ghost eval` killed (SIGKILL) after some frames, then `--resume`d: the same files as an unbroken run."""
    import os
    import signal
    import subprocess
    import sys
    import time

    frames = [open_dataset(synth_val_dir)[i] for i in range(6)]
    write_maps(tmp_path / "depth", frames)
    command = [sys.executable, "-m", "ghost.cli", "eval", "--data", str(synth_val_dir), "--limit", "6",
               "--depth", f"file:{tmp_path / 'depth'}"]  # fmt: skip
    assert subprocess.run([*command, "--out", str(tmp_path / "whole")], capture_output=True).returncode == 0

    out = tmp_path / "killed"
    run = subprocess.Popen([*command, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and (not (out / "frames.csv").is_file() or len(read_csv(out / "frames.csv")) < 6):
        time.sleep(0.05)  # two frames of three rows each are on disk
    os.kill(run.pid, signal.SIGKILL)
    run.wait()
    scored = len(read_csv(out / "frames.csv"))
    assert 6 <= scored < 18 and not (out / "summary.json").exists(), "the kill came too late to test a resume"

    again = subprocess.run([*command, "--out", str(out), "--resume"], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    totals = re.findall(r"\| *\d+/(\d+) \[", again.stderr)  # the progress bar counts the frames left
    assert totals and int(totals[-1]) == 6 - scored // 3, again.stderr[-500:]
    for name in ("frames.csv", "stages.csv", "summary.json", "stages.json"):
        assert (out / name).read_text() == (tmp_path / "whole" / name).read_text(), name
    # Resuming into a folder of another run is refused, not mixed.
    fewer = [*command, "--limit", "5", "--out", str(out), "--resume"]  # the last --limit counts
    other = subprocess.run(fewer, capture_output=True, text=True)
    assert other.returncode == 2 and "holds another run" in other.stderr


def test_a_camera_change_reaches_every_photo_and_a_resize_takes_the_truth_along(synth_val_dir, tmp_path):
    """--change exposure-x0.6: the embedded GHOST-lite and mono-lite see darker photos, the painted
    twin's too, and the table says so; --change half-size scores at half the size, K halved with it."""
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    summaries = {}
    for change in (None, "exposure-x0.6", "half-size"):
        out = tmp_path / f"eval-{change}"
        options = [] if change is None else ["--change", change]
        args = parser.parse_args(["--data", str(synth_val_dir), "--depth", "mono-lite", "--limit", "2", *options,
                                  "--out", str(out)])  # fmt: skip
        assert run_eval_command(args) == 0
        summaries[change] = json.loads((out / "summary.json").read_text())
        if change is not None:
            assert f"changed by `{change}` first" in (out / "summary.md").read_text()
    for row in ("raw", "ghost", "opaque"):
        assert summaries["exposure-x0.6"][row]["rmse"] != summaries[None][row]["rmse"], row
    assert summaries["half-size"]["raw"]["rmse"] != summaries[None]["raw"]["rmse"]
    sample = open_dataset(synth_val_dir)[0]
    half = changed_sample(sample, "half-size")
    h, w = sample.size
    assert half.size == (h // 2, w // 2) and half.depth.shape == half.mask.shape == (h // 2, w // 2)
    np.testing.assert_allclose(half.K[:2, :2], sample.K[:2, :2] / 2)
    assert half.opaque_rgb.shape == half.rgb.shape
    with pytest.raises(SystemExit):
        parser.parse_args(["--data", str(synth_val_dir), "--change", "sepia"])
