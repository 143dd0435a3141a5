"""Depth models by name: ``get_depth_model("file:DIR")``, ``get_depth_model("mono-lite")``.

A spec is ``NAME`` or ``NAME:ARG``; the factory registered under NAME is called as
``factory(ARG, **options)`` (or ``factory(**options)`` without an argument). Factories may be given
as "module:attribute" strings, imported only when asked for, so that listing the models never
imports torch or a foundation model's package.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from ghost.downstream.base import DepthModel

Factory = Callable[..., DepthModel]

# Built-in models; other modules add theirs with register_depth_model (or a line here).
_REGISTRY: dict[str, Factory | str] = {
    "file": "ghost.downstream.file:FileDepthModel",
    "mono-lite": "ghost.downstream.mono:MonoLiteDepth",
    "moge2": "ghost.downstream.moge2:MoGe2Depth",
    "da3": "ghost.downstream.da3:DA3Depth",
    "depth-pro": "ghost.downstream.depth_pro:DepthProDepth",
    "metric3d-v2": "ghost.downstream.metric3d:Metric3DDepth",
    "vggt": "ghost.downstream.vggt:VGGTDepth",
}


def register_depth_model(name: str, factory: Factory | str, *, overwrite: bool = False) -> None:
    """Register a factory (a callable, or a lazy "module:attribute" string) under ``name``."""
    if ":" in name or not name:
        raise ValueError(f"invalid depth model name {name!r}: it must be non-empty and contain no ':'")
    if name in _REGISTRY and not overwrite and _REGISTRY[name] != factory:
        raise ValueError(f"a depth model named {name!r} is already registered")
    _REGISTRY[name] = factory


def available_depth_models() -> list[str]:
    return sorted(_REGISTRY)


def get_depth_model(spec: str, **options: object) -> DepthModel:
    """Build the depth model named by ``spec`` ("NAME" or "NAME:ARG"), passing ``options`` on."""
    name, _, arg = spec.partition(":")
    if name not in _REGISTRY:
        raise ValueError(f"unknown depth model {name!r}; available: {', '.join(available_depth_models())}")
    factory = _REGISTRY[name]
    if isinstance(factory, str):
        module, _, attribute = factory.partition(":")
        factory = getattr(importlib.import_module(module), attribute)
    return factory(arg, **options) if arg else factory(**options)
