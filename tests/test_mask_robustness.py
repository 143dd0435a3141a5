"""The robustness scripts on the bundled frames with the embedded models: mask_robustness.py scores
every change of ghost.photo_changes from the pipeline's own mask, depth_scale.py --changes gives the
scale under each."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "mask_robustness.py"


def test_the_table_scores_every_change_and_starts_from_the_pipelines_own_mask():
    from ghost import metrics, photo_changes
    from ghost.data import open_dataset
    from ghost.pipeline import GhostPipeline

    samples = ROOT / "assets" / "samples"
    table = subprocess.run([sys.executable, str(SCRIPT), str(samples)], capture_output=True, text=True, check=True)
    rows = {
        line.split(" | ")[1]: [float(v) for v in line.strip(" |").split(" | ")[2:]]
        for line in table.stdout.splitlines()
        if line.startswith("| samples |")
    }
    assert list(rows) == ["as-is", *photo_changes.CHANGES, "mean of the changes", "lowest over the changes"]

    pipeline, dataset = GhostPipeline.from_pretrained(), open_dataset(samples)
    own = np.mean([metrics.miou(pipeline(s.rgb).mask, s.mask) for s in (dataset[i] for i in range(len(dataset)))])
    assert rows["as-is"][0] == round(own, 3)
    changed = np.array([rows[name] for name in photo_changes.CHANGES])
    np.testing.assert_allclose(rows["mean of the changes"], changed.mean(axis=0), atol=2e-3)
    assert (changed[:, 0] != rows["as-is"][0]).any()  # the changes reach the mask


def test_depth_scale_reports_the_scale_under_each_change():
    script = ROOT / "scripts" / "depth_scale.py"
    command = [sys.executable, str(script), "--changes", "--limit", "1", str(ROOT / "assets" / "samples")]
    table = subprocess.run(command, capture_output=True, text=True, check=True).stdout
    from ghost import photo_changes

    photos = [line.split(" | ")[1] for line in table.splitlines() if line.startswith("| ") and "samples" in line]
    assert photos == ["as-is", *photo_changes.CHANGES]
