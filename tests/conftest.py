"""Shared fixtures: where the shared data lives (override with GHOST_SHARED_DATA), skipping when absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

def _find_shared_data() -> Path:
    """GHOST_SHARED_DATA, else the workplace's shared/data beside this checkout, else /work/shared/data."""
    if "GHOST_SHARED_DATA" in os.environ:
        return Path(os.environ["GHOST_SHARED_DATA"])
    candidates = [Path(__file__).resolve().parents[2] / "shared" / "data", Path("/work/shared/data")]
    return next((c for c in candidates if c.is_dir()), candidates[0])


SHARED_DATA = _find_shared_data()
# CI sets this: there a missing dataset is a failure, not a silently skipped test.
REQUIRE_SHARED_DATA = os.environ.get("GHOST_REQUIRE_SHARED_DATA") == "1"


def _shared(relative: str) -> Path:
    path = SHARED_DATA / relative
    if not path.exists():
        message = f"shared data not found: {path} (set GHOST_SHARED_DATA)"
        if REQUIRE_SHARED_DATA:
            pytest.fail(message)
        pytest.skip(message)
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


@pytest.fixture(scope="session")
def shared_renderer() -> Path:
    """The workplace's Mitsuba renderer, shared/tools/render_scenes.py (beside shared/data)."""
    return _shared("../tools/render_scenes.py")


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tiny convolutions on one thread: they gain nothing from a second one, and on a
    shared 2-core machine the threads' spin-waiting makes them many times slower. Restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
