"""Reconstruction models by name: ``get_recon_model("tsdf")``, ``get_recon_model("tsdf:moge2")``, ``"vggt"``.

A spec is ``NAME`` or ``NAME:ARG``, as for depth models (``ghost.downstream.registry``): the factory
registered under NAME is called as ``factory(ARG, **options)``, or ``factory(**options)`` without an
argument. Factories given as "module:attribute" strings are imported only when asked for.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from ghost.recon.base import ReconstructionModel

Factory = Callable[..., ReconstructionModel]

# "tsdf[:DEPTH]" fuses a metric depth model's views (default mono-lite: the embedded default).
_REGISTRY: dict[str, Factory | str] = {
    "tsdf": "ghost.recon.fusion:DepthFusion",
    "vggt": "ghost.recon.vggt:VGGTReconstruction",
    "da3": "ghost.recon.da3:DA3Reconstruction",
    "pi3": "ghost.recon.pi3:Pi3Reconstruction",
    "mapanything": "ghost.recon.mapanything:MapAnythingReconstruction",
}


def register_recon_model(name: str, factory: Factory | str, *, overwrite: bool = False) -> None:
    """Register a factory (a callable, or a lazy "module:attribute" string) under ``name``."""
    if ":" in name or not name:
        raise ValueError(f"invalid reconstruction model name {name!r}: it must be non-empty and contain no ':'")
    if name in _REGISTRY and not overwrite and _REGISTRY[name] != factory:
        raise ValueError(f"a reconstruction model named {name!r} is already registered")
    _REGISTRY[name] = factory


def available_recon_models() -> list[str]:
    return sorted(_REGISTRY)


def get_recon_model(spec: str, **options: object) -> ReconstructionModel:
    """Build the reconstruction model named by ``spec`` ("NAME" or "NAME:ARG"), passing ``options`` on."""
    name, _, arg = spec.partition(":")
    if name not in _REGISTRY:
        raise ValueError(f"unknown reconstruction model {name!r}; available: {', '.join(available_recon_models())}")
    factory = _REGISTRY[name]
    if isinstance(factory, str):
        module, _, attribute = factory.partition(":")
        factory = getattr(importlib.import_module(module), attribute)
    return factory(arg, **options) if arg else factory(**options)
