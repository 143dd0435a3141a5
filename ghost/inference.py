"""Put loaded networks in the form this CPU runs fastest: BN folded, channels-last, bf16 weights for AMX.

All three are layout and arithmetic choices made once at load time; the weights directory is
unchanged and the outputs equal the unprepared network's up to float rounding (bf16's, with ``bf16``).
Measured on the 2-core AVX-512 + AMX machine (docs/PERFORMANCE.md):
- folding each eval-mode BatchNorm into the convolution before it removes one pass over every
  feature map (the lite networks are bound by such small operations, not by FLOPs);
- channels-last lets oneDNN pick its blocked convolution kernels instead of reordering every call;
- casting the convolution and linear weights once removes autocast's per-call weight casts, which
  took a quarter of the DINOv3 ViT-S/16 forward.

:func:`compile_for_inference` is the optional last step (``GhostPipeline(..., compile=True)``):
Inductor fuses the many small elementwise operations between the convolutions and, with weight
freezing, hands oneDNN pre-packed weights. It pays off only over many images: the first call
compiles (about a minute for the full networks on two cores, less from Inductor's on-disk cache).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

# Layers whose weights autocast would cast to bf16 on every call (CPU's lower-precision op list).
# MultiheadAttention keeps its input projection as a bare parameter, not an nn.Linear: cast it too,
# or Inductor's graph meets a float32 weight beside bf16 activations.
_CAST_ONCE = (nn.Conv1d, nn.Conv2d, nn.ConvTranspose2d, nn.Linear, nn.MultiheadAttention)
# transformers' ResNet blocks apply `convolution` then `normalization` (TransDINO's encoder). Named,
# not imported: importing transformers costs seconds, and only TransDINO builds these.
_CONV_THEN_NORM = {
    ("transformers.models.resnet.modeling_resnet", "ResNetConvLayer"),
    ("transformers.models.resnet.modeling_resnet", "ResNetShortCut"),
}


def _foldable(conv: nn.Module, norm: nn.Module) -> bool:
    return (
        isinstance(conv, nn.Conv2d)
        and type(norm) is nn.BatchNorm2d
        and norm.track_running_stats
        and norm.num_features == conv.out_channels
    )


def fold_batch_norms(module: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm2d that directly follows a Conv2d into that conv, in place.

    Only where the order is certain: adjacent entries of an ``nn.Sequential``, transformers' ResNet
    conv layers, and modules that name their pairs in a ``conv_norm_pairs`` class attribute of
    (conv, norm) attribute names (EfficientNet-Lite's). The BatchNorm is replaced by ``nn.Identity``.
    ``module`` must be in eval mode.
    """
    if module.training:
        raise ValueError("fold_batch_norms needs a module in eval mode (it uses the running statistics)")
    for child in module.modules():
        if isinstance(child, nn.Sequential):
            for i in range(len(child) - 1):
                if _foldable(child[i], child[i + 1]):
                    child[i] = fuse_conv_bn_eval(child[i], child[i + 1])
                    child[i + 1] = nn.Identity()
        elif (type(child).__module__, type(child).__name__) in _CONV_THEN_NORM and _foldable(
            child.convolution, child.normalization
        ):
            child.convolution = fuse_conv_bn_eval(child.convolution, child.normalization)
            child.normalization = nn.Identity()
        for conv_name, norm_name in getattr(child, "conv_norm_pairs", ()):
            conv, norm = getattr(child, conv_name, None), getattr(child, norm_name, None)
            if conv is not None and norm is not None and _foldable(conv, norm):
                setattr(child, conv_name, fuse_conv_bn_eval(conv, norm))
                setattr(child, norm_name, nn.Identity())
    return module


def prepare_for_inference(module: nn.Module, *, bf16: bool) -> nn.Module:
    """Eval mode, frozen, BatchNorms folded, channels-last; with ``bf16`` conv/linear weights in bf16.

    With ``bf16`` the module must then run under ``torch.autocast("cpu", dtype=torch.bfloat16)``,
    which casts activations to match; normalisation layers keep float32 parameters, as autocast
    would use. Returns the same module, changed in place.
    """
    module.eval().requires_grad_(False)
    fold_batch_norms(module)
    module.to(memory_format=torch.channels_last)
    if bf16:
        for layer in module.modules():
            if isinstance(layer, _CAST_ONCE):
                layer.to(torch.bfloat16)
    return module


def compile_for_inference(module: nn.Module) -> nn.Module:
    """``torch.compile`` a prepared module for repeated inference at one input size.

    Inductor's ``freezing`` treats the weights as constants (folded, pre-packed for oneDNN), which is
    right here: a pipeline's weights never change after loading, and pre-packed weights make the
    convolutions faster than compiling alone. It is switched on around each call, where the
    compilation happens, because ``torch.compile(options={"freezing": True})`` does not apply it
    (torch 2.13) and setting
    it globally would change every other compile in the process. ``dynamic=False`` because a
    pipeline always runs its networks at one model size; a new size compiles again. Needs a C++
    compiler at run time (Inductor generates C++ for the CPU). Returns the compiled wrapper; the
    module itself is unchanged, and its attributes (``config``) stay reachable through the wrapper.

    Dynamo keeps its compiled graphs per class ``forward`` and recompiles at most 8 times, so build
    one compiled pipeline per process: later instances of the same networks fall back to eager.
    """
    from torch._inductor import config as inductor_config

    compiled = torch.compile(module, dynamic=False)
    compiled_forward = compiled.forward

    def forward_with_frozen_weights(*args, **kwargs):
        with inductor_config.patch(freezing=True):
            return compiled_forward(*args, **kwargs)

    compiled.forward = forward_with_frozen_weights
    return compiled
