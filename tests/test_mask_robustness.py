"""scripts/mask_robustness.py with the embedded weights on the bundled frames: every change is a
real change of the photo, and the table's "as is" row is the pipeline's own mask."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "mask_robustness.py"


def _module():
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        import mask_robustness
    finally:
        sys.path.remove(str(SCRIPT.parent))
    return mask_robustness


def test_each_change_alters_the_photo_the_same_way_each_time():
    changes = _module().CHANGES
    image = np.random.default_rng(1).uniform(0.2, 0.8, (48, 64, 3)).astype(np.float32)
    for name, change in changes.items():
        out = change(image.copy())
        assert out.ndim == 3 and out.shape[2] == 3, name
        assert np.array_equal(out, change(image.copy())), name  # comparable across weights
        same_size = out.shape == image.shape
        assert not same_size or np.abs(out - image).mean() > 1e-3, name


def test_the_table_scores_every_change_and_starts_from_the_pipelines_own_mask():
    from ghost import metrics
    from ghost.data import open_dataset
    from ghost.pipeline import GhostPipeline

    samples = ROOT / "assets" / "samples"
    table = subprocess.run([sys.executable, str(SCRIPT), str(samples)], capture_output=True, text=True, check=True)
    rows = {
        line.split(" | ")[1]: [float(v) for v in line.strip(" |").split(" | ")[2:]]
        for line in table.stdout.splitlines()
        if line.startswith("| samples |")
    }
    assert list(rows) == ["as is", *_module().CHANGES, "mean of the changes", "lowest over the changes"]

    pipeline, dataset = GhostPipeline.from_pretrained(), open_dataset(samples)
    own = np.mean([metrics.miou(pipeline(s.rgb).mask, s.mask) for s in (dataset[i] for i in range(len(dataset)))])
    assert rows["as is"][0] == round(own, 3)
    changed = np.array([rows[name] for name in _module().CHANGES])
    np.testing.assert_allclose(rows["mean of the changes"], changed.mean(axis=0), atol=2e-3)
    assert (changed[:, 0] != rows["as is"][0]).any()  # the changes reach the mask
