"""Stage name -> (config class, network class): how checkpoints and trainers build the four networks."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from torch import nn

from ghost.models.dafnet import DAFNet, DAFNetConfig
from ghost.models.geosemtransnet import GeoSemTransNet, GeoSemTransNetConfig
from ghost.models.transdecomp import TransDecomp, TransDecompConfig
from ghost.models.transdino import TransDINO, TransDINOConfig

NetworkName = Literal["transdino", "transdecomp", "dafnet", "geosemtransnet"]
NETWORKS: tuple[NetworkName, ...] = ("transdino", "transdecomp", "dafnet", "geosemtransnet")

# stage name -> (config class, network class); the checkpoint and the trainers build stages from this.
NETWORK_CLASSES: dict[str, tuple[type, type[nn.Module]]] = {
    "transdino": (TransDINOConfig, TransDINO),
    "transdecomp": (TransDecompConfig, TransDecomp),
    "dafnet": (DAFNetConfig, DAFNet),
    "geosemtransnet": (GeoSemTransNetConfig, GeoSemTransNet),
}


def build_network(name: str, config: Any) -> nn.Module:
    """Build stage ``name`` from its config dataclass or from that dataclass's fields as a dict."""
    config_class, network_class = NETWORK_CLASSES[name]
    if isinstance(config, dict):
        config = config_class(**config)
    return network_class(config)


def preset_config(
    name: str, size: Literal["lite", "full"], dino_dim: int, layer_dims: tuple[int, ...] | None = None
) -> Any:
    """Stage ``name``'s preset for a backbone of ``dino_dim`` (its ``patch``) and ``layer_dims``."""
    return dataclasses.replace(
        NETWORK_CLASSES[name][0].preset(size, dino_dim), **backbone_fields(name, dino_dim, layer_dims)
    )


def backbone_field_names(name: str) -> tuple[str, ...]:
    """The config fields of stage ``name`` that its backbone fixes, not the architecture's choice:
    fine-tuning onto another backbone changes them and re-initialises ``DINO_READERS``."""
    fields = {f.name for f in dataclasses.fields(NETWORK_CLASSES[name][0])}
    return tuple(key for key in ("dino_dim", "dino_layer_dims") if key in fields)


def backbone_fields(name: str, dino_dim: int, layer_dims: tuple[int, ...] | None = None) -> dict[str, Any]:
    """The values of :func:`backbone_field_names` for a backbone of ``dino_dim`` and ``layer_dims``."""
    uniform = layer_dims is None or set(layer_dims) == {dino_dim}
    values = {"dino_dim": dino_dim, "dino_layer_dims": None if uniform else tuple(layer_dims)}
    return {key: values[key] for key in backbone_field_names(name)}


# The submodules of each stage that read the backbone's features directly.
DINO_READERS = {
    "transdino": ("semantic_encoder",),
    "dafnet": ("dino_proj",),
    "geosemtransnet": ("psi",),
    "transdecomp": (),
}
