"""``ghost compare``: two real ``ghost eval`` runs (embedded GHOST-lite, mono-lite) paired frame by frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ghost.cli import main
from ghost.compare import compare, paired_difference
from ghost.downstream import get_depth_model
from ghost.evaluate import evaluate
from ghost.pipeline import GhostPipeline


def test_paired_difference_uses_only_frames_both_scored():
    a = {"f1": 1.0, "f2": 2.0, "f3": float("nan"), "f4": 5.0}
    b = {"f1": 1.5, "f2": 3.0, "f3": 9.0}
    result = paired_difference(a, b)
    assert result["n"] == 2 and result["mean_a"] == 1.5 and result["mean_b"] == 2.25
    assert result["diff"] == pytest.approx(0.75)
    assert result["se"] == pytest.approx(np.std([0.5, 1.0], ddof=1) / np.sqrt(2))


@pytest.fixture(scope="module")
def two_evals(synth_val_dir, tmp_path_factory):
    """The same three val frames, once with TransDINO's mask and once with the true mask."""
    root = tmp_path_factory.mktemp("compare")
    pipeline, model = GhostPipeline.from_pretrained(), get_depth_model("mono-lite")
    evaluate(synth_val_dir, model, pipeline, root / "predicted", limit=3, progress=False)
    evaluate(synth_val_dir, model, pipeline, root / "true-mask", limit=3, progress=False, gt_mask=True)
    return root / "predicted", root / "true-mask"


def test_stages_csv_holds_the_per_frame_scores_behind_stages_json(two_evals):
    predicted, _ = two_evals
    lines = (predicted / "stages.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["index", "frame"] and {"transdino_miou", "transdecomp_l1"} <= set(header) and len(lines) == 4
    column = header.index("transdino_miou")
    per_frame = [float(line.split(",")[column]) for line in lines[1:]]
    stages = json.loads((predicted / "stages.json").read_text())
    assert np.mean(per_frame) == pytest.approx(stages["transdino"]["miou"])


def test_compare_pairs_the_frames_of_two_evaluations(two_evals, capsys):
    predicted, true_mask = two_evals
    lines = {(line["row"], line["metric"]): line for line in compare(predicted, true_mask)}

    # The raw photo does not depend on the mask: identical predictions, a difference of exactly zero.
    assert lines[("raw", "rmse")]["n"] == 3 and lines[("raw", "rmse")]["diff"] == 0.0
    # The true mask scores 1; TransDINO's scores less, on the same three frames.
    miou = lines[("stages", "transdino_miou")]
    assert miou["n"] == 3 and miou["mean_b"] == 1.0 and 0.5 < miou["mean_a"] < 1.0
    assert miou["diff"] == pytest.approx(1.0 - miou["mean_a"])
    assert ("ghost", "normal_mean") in lines and ("opaque", "rmse") in lines

    assert main(["compare", str(predicted), str(true_mask), "--metric", "rmse"]) == 0
    table = capsys.readouterr().out
    assert "| raw | rmse | 3 |" in table and "+0.0000 ± 0.0000" in table and "transdino_miou" not in table


def test_compare_says_what_is_missing(tmp_path, two_evals, capsys):
    assert main(["compare", str(tmp_path), str(two_evals[0])]) == 2
    assert "not a `ghost eval` output folder" in capsys.readouterr().err
