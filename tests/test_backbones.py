"""The shared backbones: DINOv3 through the real local loading path, and the lite stand-in."""

import pytest
import torch
from transformers import DINOv3ViTConfig, DINOv3ViTModel

from ghost.backbones import IMAGENET_MEAN, IMAGENET_STD, LiteBackbone, load_dinov3


@pytest.fixture(scope="module")
def tiny_dinov3_dir(tmp_path_factory):
    config = DINOv3ViTConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=4,
        num_attention_heads=2,
        num_register_tokens=4,
        image_size=64,
    )
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("dinov3")
    DINOv3ViTModel(config).save_pretrained(path)
    return path


def test_dinov3_loads_from_local_dir_and_returns_patch_grid(tiny_dinov3_dir):
    backbone = load_dinov3(tiny_dinov3_dir)
    rgb = torch.rand(2, 3, 64, 96)
    features = backbone(rgb)
    assert features.patch.shape == (2, 32, 4, 6)
    assert len(features.layers) == 4 and all(f.shape == (2, 32, 4, 6) for f in features.layers)
    assert features.layers[-1] is features.patch

    # The grid is the model's own patch tokens (CLS + 4 registers dropped) after ImageNet normalisation.
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    reference = DINOv3ViTModel.from_pretrained(tiny_dinov3_dir).eval()
    with torch.no_grad():
        tokens = reference(pixel_values=(rgb - mean) / std).last_hidden_state
    assert tokens.shape[1] == 1 + 4 + 24
    expected = tokens[:, 5:].transpose(1, 2).reshape(2, 32, 4, 6)
    torch.testing.assert_close(features.patch, expected)


def test_dinov3_is_frozen(tiny_dinov3_dir):
    backbone = load_dinov3(tiny_dinov3_dir)
    backbone.train()
    assert not backbone.model.training
    assert not any(p.requires_grad for p in backbone.parameters())


def test_dinov3_pads_to_patch_multiple(tiny_dinov3_dir):
    features = load_dinov3(tiny_dinov3_dir)(torch.rand(1, 3, 50, 70))
    assert features.patch.shape[-2:] == (4, 5)


def test_missing_dinov3_dir_says_what_to_download(tmp_path):
    with pytest.raises(FileNotFoundError, match="dinov3-vits16.*--dinov3"):
        load_dinov3(tmp_path / "nowhere")


def test_lite_backbone_matches_the_contract():
    backbone = LiteBackbone(dim=64)
    features = backbone(torch.rand(1, 3, 256, 192))
    assert features.dim == 64
    assert [f.shape for f in features.layers] == [(1, 64, 16, 12)] * 4
    sum(f.sum() for f in features.layers).backward()
    assert all(p.grad is not None for p in backbone.parameters() if p.requires_grad)
