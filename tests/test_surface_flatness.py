"""scripts/surface_flatness.py on the bundled renders: the true table is flat to its float16 steps,
and what a depth model predicts for it is scored in the same units (millimetres)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "surface_flatness.py"


def _script():
    spec = importlib.util.spec_from_file_location("surface_flatness", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_plane_rms_ignores_where_the_plane_lies_and_sees_a_bowl():
    flat = _script().plane_rms
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.2, 0.2, (2000, 2))
    tilted = np.column_stack([xy, 0.6 + 0.4 * xy[:, 0] - 0.3 * xy[:, 1]])
    assert flat(tilted) < 1e-9 and flat(2.5 * tilted + 1.0) < 1e-9  # scale, shift, tilt: no cost
    bowl = tilted + np.column_stack([np.zeros((2000, 2)), (xy**2).sum(1)])
    assert 0.005 < flat(bowl) < 0.05


def test_the_true_table_of_the_bundled_renders_is_flat_and_both_predictions_are_scored():
    command = [sys.executable, str(SCRIPT), "--limit", "2", str(ROOT / "assets" / "samples")]
    table = subprocess.run(command, capture_output=True, text=True, check=True).stdout
    row = next(line for line in table.splitlines() if line.startswith("| samples |"))
    frames, true, raw, ghost = (float(v) for v in row.strip(" |").split(" | ")[1:])
    assert frames == 2
    assert true < 2.0  # millimetres: a rendered table is a plane up to the EXR's float16 steps
    assert 0 < raw < 500 and 0 < ghost < 500  # millimetres off a plane, not metres
