"""Downstream depth models behind one protocol (``base.DepthModel``), found by name in a registry."""

from ghost.downstream.base import DepthModel, DepthPrediction
from ghost.downstream.registry import available_depth_models, get_depth_model, register_depth_model

__all__ = ["DepthModel", "DepthPrediction", "available_depth_models", "get_depth_model", "register_depth_model"]
