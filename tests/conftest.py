"""Shared fixtures: where the shared data lives (override with GHOST_SHARED_DATA), skipping when absent."""

from __future__ import annotations

import os
import subprocess
import sys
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
    """The workplace's Mitsuba renderer, shared/tools/render_scenes.py (beside shared/data), with a
    Dr.Jit LLVM back end that works or none at all (:func:`_make_mitsuba_llvm_safe`)."""
    renderer = _shared("../tools/render_scenes.py")
    _make_mitsuba_llvm_safe()
    return renderer


MITSUBA_LLVM = Path("/usr/lib/x86_64-linux-gnu/libLLVM-19.so")  # Debian's libllvm19 (scripts/test.sh installs it)
_LLVM_PROBE = "import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); mi.render(mi.load_dict(mi.cornell_box()), spp=1)"


def _make_mitsuba_llvm_safe() -> None:
    """Dr.Jit loads the first libLLVM it finds, and Debian 12's LLVM 15 (which Mesa pulls in) aborts
    the whole process inside its JIT, past any ``except``: the renderer's fallback to the scalar back
    end never runs. So point Dr.Jit at LLVM 19 where it is installed; otherwise try the JIT in a child
    process and, if that dies, hide LLVM so that the renderer falls back (slower, same images).
    Set in ``os.environ``, so the renderer's child processes inherit it."""
    if "DRJIT_LIBLLVM_PATH" in os.environ:
        return
    if MITSUBA_LLVM.exists():
        os.environ["DRJIT_LIBLLVM_PATH"] = str(MITSUBA_LLVM)
        return
    probe = subprocess.run([sys.executable, "-c", _LLVM_PROBE], capture_output=True, timeout=600)
    if probe.returncode != 0:
        os.environ["DRJIT_LIBLLVM_PATH"] = "/nonexistent/libLLVM.so"


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tiny convolutions on one thread: they gain nothing from a second one, and on a
    shared 2-core machine the threads' spin-waiting makes them many times slower. Restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
