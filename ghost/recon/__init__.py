"""Multi-view reconstruction: the protocol (``base``), the embedded TSDF fusion, adapters, and their registry."""

from ghost.recon.base import Reconstruction, ReconstructionModel
from ghost.recon.registry import available_recon_models, get_recon_model, register_recon_model

__all__ = [
    "Reconstruction",
    "ReconstructionModel",
    "available_recon_models",
    "get_recon_model",
    "register_recon_model",
]
