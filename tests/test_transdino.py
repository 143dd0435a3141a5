"""TransDINO (paper Sec. 3.2): shapes, the properties the paper states, and the weight-loading contract."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from torch import nn

from ghost.backbones import DinoFeatures, LiteBackbone
from ghost.models.transdino import (
    ChannelAttention,
    FusionBlock,
    TransDINO,
    TransDINOConfig,
    TransFusionChannelAttn,
)

LITE_DIM = 64


def _dino(batch: int, h: int, w: int, dim: int = LITE_DIM) -> DinoFeatures:
    patch = torch.randn(batch, dim, h // 16, w // 16)
    return DinoFeatures(patch=patch, layers=(patch,) * 4)


@pytest.fixture(scope="module")
def lite() -> TransDINO:
    torch.manual_seed(0)
    return TransDINO(TransDINOConfig.preset("lite", LITE_DIM)).eval()


@pytest.mark.parametrize("size", [(64, 64), (64, 96), (128, 128), (128, 96)])
def test_output_shape_and_values(lite: TransDINO, size: tuple[int, int]) -> None:
    h, w = size
    with torch.inference_mode():
        logits = lite(torch.rand(2, 3, h, w), _dino(2, h, w))
    assert logits.shape == (2, 1, h, w)
    assert logits.dtype == torch.float32
    assert torch.isfinite(logits).all()


def test_runs_on_lite_backbone_features(lite: TransDINO) -> None:
    rgb = torch.rand(1, 3, 64, 96)
    with torch.inference_mode():
        logits = lite(rgb, LiteBackbone(LITE_DIM).eval()(rgb))
    assert logits.shape == (1, 1, 64, 96)


def test_eval_is_deterministic(lite: TransDINO) -> None:
    rgb, dino = torch.rand(1, 3, 64, 64), _dino(1, 64, 64)
    with torch.inference_mode():
        assert torch.equal(lite(rgb, dino), lite(rgb, dino))


def test_rgb_stages_have_strides_4_8_16_32(lite: TransDINO) -> None:
    with torch.inference_mode():
        features = lite.encode_rgb(torch.rand(1, 3, 128, 96))
    widths = lite.config.resnet_hidden_sizes
    assert [f.shape[1:] for f in features] == [(widths[i], 128 // s, 96 // s) for i, s in enumerate((4, 8, 16, 32))]


def test_lambda_is_a_parameter_initialised_to_zero(lite: TransDINO) -> None:
    scale = lite.fusion.scale
    assert isinstance(scale, nn.Parameter) and scale.requires_grad
    assert scale.item() == 0.0
    assert any(p is scale for p in lite.parameters())


@pytest.mark.parametrize("depthwise", [False, True])
@pytest.mark.parametrize("train", [False, True])
def test_fusion_is_identity_at_lambda_zero(depthwise: bool, train: bool) -> None:
    torch.manual_seed(0)
    block = FusionBlock(32, depthwise=depthwise).train(train)
    x = torch.randn(2, 32, 4, 6)
    assert torch.equal(block(x), x)
    with torch.no_grad():
        block.scale.fill_(0.5)
    assert not torch.allclose(block(x), x)  # the identity is lambda's doing, not a dead H


def test_fusion_formula_matches_eq3() -> None:
    torch.manual_seed(0)
    block = FusionBlock(16).eval()
    with torch.no_grad():
        block.scale.fill_(0.3)
    x = torch.randn(1, 16, 4, 4)
    with torch.no_grad():
        h = block.H(x)
        expected = x + 0.3 * h * block.channel_attn(h)
        assert torch.allclose(block(x), expected)


def test_trans_fusion_is_residual_to_rgb_stream() -> None:
    # With V's output projection zeroed F_cross = 0, so Eq. 2 leaves exactly F_rgb^4.
    torch.manual_seed(0)
    module = TransFusionChannelAttn(32, 4).eval()
    f_rgb, f_sem = torch.randn(2, 32, 3, 5), torch.randn(2, 32, 3, 5)
    assert not torch.allclose(module(f_rgb, f_sem), f_rgb)
    with torch.no_grad():
        module.attn.out_proj.weight.zero_()
        module.attn.out_proj.bias.zero_()
        assert torch.equal(module(f_rgb, f_sem), f_rgb)


def test_trans_fusion_queries_semantics() -> None:
    torch.manual_seed(0)
    module = TransFusionChannelAttn(32, 4).eval()
    f_rgb = torch.randn(1, 32, 4, 4)
    with torch.no_grad():
        a = module(f_rgb, torch.randn(1, 32, 4, 4))
        b = module(f_rgb, torch.randn(1, 32, 4, 4))
    assert not torch.allclose(a, b)


def test_channel_attention_uses_average_and_max_pooling() -> None:
    torch.manual_seed(0)
    m_c = ChannelAttention(16, reduction=4)
    constant = torch.full((1, 16, 3, 3), 0.7)  # average == max, so M_c = sigmoid(2 MLP(0.7))
    with torch.no_grad():
        weights = m_c(constant)
        assert weights.shape == (1, 16, 1, 1)
        assert torch.allclose(weights, torch.sigmoid(2 * m_c.mlp(constant[:, :, :1, :1])))
        spiky = constant.clone()
        spiky[:, :, 0, 0] += 5.0 * 9  # changes both the mean and the max
        bumped = constant + 5.0  # the same mean, a different max
        assert not torch.allclose(m_c(spiky), m_c(bumped))
        assert ((weights > 0) & (weights < 1)).all()


def test_decoder_uses_all_four_skips(lite: TransDINO) -> None:
    c_u = lite.config.resnet_hidden_sizes[-1]
    widths = lite.config.resnet_hidden_sizes
    skips = tuple(torch.randn(1, widths[i], 64 // s, 64 // s, requires_grad=True) for i, s in enumerate((4, 8, 16, 32)))
    bottleneck = torch.randn(1, 2 * c_u, 2, 2)
    lite.decoder(bottleneck, skips).square().sum().backward()
    for i, skip in enumerate(skips, start=1):
        assert skip.grad is not None and skip.grad.abs().sum() > 0, f"F_rgb^{i} does not reach the output"


def test_backward_gives_finite_gradients() -> None:
    torch.manual_seed(0)
    model = TransDINO(TransDINOConfig.preset("lite", LITE_DIM)).train()
    logits = model(torch.rand(2, 3, 64, 64), _dino(2, 64, 64))
    nn.functional.binary_cross_entropy_with_logits(logits, (torch.rand_like(logits) > 0.5).float()).backward()
    grads = {name: p.grad for name, p in model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    assert grads["fusion.scale"].abs() > 0  # lambda learns even though it starts at 0


def test_bf16_autocast(lite: TransDINO) -> None:
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        logits = lite(torch.rand(1, 3, 64, 96), _dino(1, 64, 96))
    assert logits.shape == (1, 1, 64, 96)
    assert torch.isfinite(logits.float()).all()


def test_input_checks(lite: TransDINO) -> None:
    with pytest.raises(ValueError, match="divisible by 32"):
        lite(torch.rand(1, 3, 48, 64), _dino(1, 48, 64))
    with pytest.raises(ValueError, match="64-channel"):
        lite(torch.rand(1, 3, 64, 64), _dino(1, 64, 64, dim=32))


@pytest.mark.parametrize("size", ["lite", "full"])
def test_config_round_trips_through_json(size: str) -> None:
    cfg = TransDINOConfig.preset(size, 384 if size == "full" else LITE_DIM)
    back = TransDINOConfig(**json.loads(json.dumps(dataclasses.asdict(cfg))))
    assert dataclasses.asdict(back) == json.loads(json.dumps(dataclasses.asdict(cfg)))
    if size == "lite":
        a, b = TransDINO(cfg).state_dict(), TransDINO(back).state_dict()
        assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}


def test_full_preset_is_resnet34_and_runs() -> None:
    cfg = TransDINOConfig.preset("full", 384)
    model = TransDINO(cfg).eval()
    assert model.resnet.config.depths == [3, 4, 6, 3]
    assert model.resnet.config.hidden_sizes == [64, 128, 256, 512]
    with torch.inference_mode():
        logits = model(torch.rand(1, 3, 64, 64), _dino(1, 64, 64, dim=384))
    assert logits.shape == (1, 1, 64, 64)


def test_missing_resnet_weights_say_what_to_download(tmp_path) -> None:
    cfg = dataclasses.replace(TransDINOConfig.preset("lite", LITE_DIM), resnet_weights=str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError, match="microsoft/resnet-34") as err:
        TransDINO(cfg)
    assert "--resnet-weights" in str(err.value)


def test_local_resnet_weights_are_loaded(tmp_path) -> None:
    torch.manual_seed(1)
    cfg = TransDINOConfig.preset("lite", LITE_DIM)
    source = TransDINO(cfg).resnet
    source.save_pretrained(tmp_path)
    loaded = TransDINO(dataclasses.replace(cfg, resnet_weights=str(tmp_path))).resnet
    for (name, a), b in zip(source.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    wrong = dataclasses.replace(cfg, resnet_weights=str(tmp_path), resnet_hidden_sizes=(16, 32, 64, 128))
    with pytest.raises(ValueError, match="hidden_sizes"):
        TransDINO(wrong)


def test_classification_checkpoint_layout_loads(tmp_path) -> None:
    # microsoft/resnet-34 is a ResNetForImageClassification checkpoint: weights under "resnet.", plus a classifier.
    from transformers import ResNetConfig, ResNetForImageClassification

    cfg = TransDINOConfig.preset("lite", LITE_DIM)
    torch.manual_seed(2)
    classifier = ResNetForImageClassification(
        ResNetConfig(
            embedding_size=cfg.resnet_embedding_size,
            hidden_sizes=list(cfg.resnet_hidden_sizes),
            depths=list(cfg.resnet_depths),
            layer_type=cfg.resnet_layer_type,
            num_labels=3,
        )
    )
    classifier.save_pretrained(tmp_path)
    loaded = TransDINO(dataclasses.replace(cfg, resnet_weights=str(tmp_path))).resnet
    stem = classifier.resnet.embedder.embedder.convolution.weight
    assert torch.equal(loaded.embedder.embedder.convolution.weight, stem)


def test_image_guided_refinement_starts_as_the_identity(lite: TransDINO) -> None:
    """Adding the refinement block to a trained TransDINO changes no prediction until it trains."""
    refined = TransDINO(dataclasses.replace(lite.config, image_skip_channels=8))
    missing, unexpected = refined.load_state_dict(lite.state_dict(), strict=False)
    assert not unexpected and missing and all(key.startswith("refine.") for key in missing)
    rgb, dino = torch.rand(2, 3, 64, 96), _dino(2, 64, 96)
    with torch.inference_mode():
        torch.testing.assert_close(refined.eval()(rgb, dino), lite(rgb, dino), atol=1e-5, rtol=0)


@pytest.fixture(scope="module")
def efficientnet_transdino() -> TransDINO:
    torch.manual_seed(0)
    config = dataclasses.replace(TransDINOConfig.preset("lite", LITE_DIM), rgb_encoder="efficientnet-lite0")
    return TransDINO(config)


def test_efficientnet_stream_gives_f_rgb_at_strides_4_to_32(efficientnet_transdino: TransDINO) -> None:
    net = efficientnet_transdino.eval()
    rgb = torch.rand(1, 3, 96, 128)
    with torch.inference_mode():
        f_rgb = net.encode_rgb(rgb)
        logits = net(rgb, _dino(1, 96, 128))
    assert [f.shape[1:] for f in f_rgb] == [(24, 24, 32), (40, 12, 16), (112, 6, 8), (320, 3, 4)]
    assert net.config.rgb_channels == (24, 40, 112, 320)
    assert logits.shape == (1, 1, 96, 128)


def test_efficientnet_early_layers_stay_as_pretrained(efficientnet_transdino: TransDINO) -> None:
    """Up to stride 8 (the default) the ImageNet filters get no gradient and keep their BN statistics."""
    net = efficientnet_transdino.train()
    stem_stats = net.efficientnet._bn0.running_mean.clone()
    deep_stats = net.efficientnet._blocks[15]._bn2.running_mean.clone()
    net(torch.rand(2, 3, 64, 64), _dino(2, 64, 64)).mean().backward()
    encoder = net.efficientnet
    assert encoder._conv_stem.weight.grad is None and encoder._blocks[4]._project_conv.weight.grad is None
    assert encoder._blocks[5]._project_conv.weight.grad is not None
    assert torch.equal(encoder._bn0.running_mean, stem_stats)
    assert not torch.equal(encoder._blocks[15]._bn2.running_mean, deep_stats)
    net.zero_grad()


def test_efficientnet_weights_load_from_a_converted_file(tmp_path) -> None:
    from safetensors.torch import save_file

    from ghost.backbones import EfficientNetLite

    source = EfficientNetLite("efficientnet-lite0", classifier=True)
    path = tmp_path / "lite0.safetensors"
    save_file(source.state_dict(), str(path), metadata={"variant": "efficientnet-lite0"})
    config = dataclasses.replace(
        TransDINOConfig.preset("lite", LITE_DIM), rgb_encoder="efficientnet-lite0", rgb_encoder_weights=str(path)
    )
    loaded = TransDINO(config).efficientnet
    torch.testing.assert_close(loaded._blocks[9]._depthwise_conv.weight, source._blocks[9]._depthwise_conv.weight)
    wrong = dataclasses.replace(config, rgb_encoder="efficientnet-lite1")
    with pytest.raises(ValueError, match="holds efficientnet-lite0.*asks for efficientnet-lite1"):
        TransDINO(wrong)
    with pytest.raises(ValueError, match="Unknown TransDINO rgb_encoder"):
        TransDINO(dataclasses.replace(config, rgb_encoder="vgg"))
