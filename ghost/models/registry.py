"""Stage name -> (config class, network class): how checkpoints and trainers build the four networks."""

from __future__ import annotations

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


def preset_config(name: str, size: Literal["lite", "full"], dino_dim: int) -> Any:
    return NETWORK_CLASSES[name][0].preset(size, dino_dim)
