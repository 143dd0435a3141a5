"""Shared fixtures: where the shared data lives (override with GHOST_SHARED_DATA), skipping when absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

SHARED_DATA = Path(os.environ.get("GHOST_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def _shared(relative: str) -> Path:
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"shared data not found: {path} (set GHOST_SHARED_DATA)")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return _shared("")


@pytest.fixture(scope="session")
def cleargrasp_real_dir() -> Path:
    return _shared("cleargrasp-sample/real-val/d435")


@pytest.fixture(scope="session")
def cleargrasp_synthetic_dir() -> Path:
    return _shared("cleargrasp-sample/synthetic-val/square-plastic-bottle-val")


@pytest.fixture(scope="session")
def synth_val_dir() -> Path:
    return _shared("synth-v1/val")


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tiny convolutions on one thread: they gain nothing from a second one, and on a
    shared 2-core machine the threads' spin-waiting makes them many times slower. Restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
