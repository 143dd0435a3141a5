"""`ghost init-weights` and `ghost run` end to end, in a subprocess, as a user calls them."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from ghost.pipeline import GhostPipeline


def ghost(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "ghost.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300
    )


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    out = tmp_path_factory.mktemp("w") / "lite"
    result = ghost("init-weights", "--size", "lite", "--out", out)
    assert result.returncode == 0, result.stderr
    return out


EXPECTED = {
    "rgb.png",
    "mask.png",
    "alpha.png",
    "foreground.png",
    "normal.png",
    "confidence.png",
    "textured.png",
    "composite.png",
    "probability.png",
    "layers.npz",
    "figure.png",
}
EXPECTED_ARRAYS = {"mask_prob", "mask", "alpha", "foreground", "normal", "confidence", "textured", "composite"}


def test_run_writes_every_layer(weights, cleargrasp_real_dir, tmp_path):
    image = cleargrasp_real_dir / "000000080-transparent-rgb-img.jpg"
    result = ghost("run", image, "--weights", weights, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "untrained" in result.stderr
    folder = tmp_path / "out" / image.stem
    assert {p.name for p in folder.iterdir()} == EXPECTED
    layers = np.load(folder / "layers.npz")
    assert set(layers.files) == EXPECTED_ARRAYS
    threshold = GhostPipeline.from_pretrained(weights).mask_threshold  # the manifest's, as `ghost run` reads it
    np.testing.assert_array_equal(layers["mask"], layers["mask_prob"] > threshold)  # the mask is its probability cut
    assert layers["composite"].shape == (720, 1280, 3)
    assert layers["normal"].shape == (720, 1280, 3)
    assert cv2.imread(str(folder / "alpha.png")).shape == (720, 1280, 3)
    figure = cv2.imread(str(folder / "figure.png"))
    assert figure.shape[1] > 7 * figure.shape[0] / 2  # a strip of eight captioned panels


def test_run_reports_bad_images_and_keeps_going(weights, tmp_path):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.full((48, 64, 3), 128, np.uint8))
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    result = ghost("run", corrupt, tmp_path / "missing.jpg", good, "--weights", weights, "--out", tmp_path / "out")
    assert result.returncode == 1
    errors = [line for line in result.stderr.splitlines() if line.startswith("ghost: error")]
    assert len(errors) == 2
    assert "corrupt.png" in errors[0] and "missing.jpg" in errors[1]
    assert (tmp_path / "out" / "good" / "figure.png").is_file()


def test_figure_stacks_one_strip_per_image(weights, tmp_path):
    wide, tall = tmp_path / "wide.png", tmp_path / "tall.png"
    cv2.imwrite(str(wide), np.full((48, 96, 3), 90, np.uint8))
    cv2.imwrite(str(tall), np.full((96, 48, 3), 160, np.uint8))
    result = ghost("run", wide, tall, "--weights", weights, "--out", tmp_path / "out", "--figure", tmp_path / "fig.png")
    assert result.returncode == 0, result.stderr
    figure = cv2.imread(str(tmp_path / "fig.png"))
    strips = [cv2.imread(str(tmp_path / "out" / name / "figure.png")) for name in ("wide", "tall")]
    # Each row is that image's strip with its file name underneath, rows 8 px apart.
    assert figure.shape[0] == sum(s.shape[0] + 24 for s in strips) + 8
    assert figure.shape[1] == max(s.shape[1] for s in strips)
    np.testing.assert_array_equal(figure[: strips[0].shape[0], : strips[0].shape[1]], strips[0])


def test_run_with_a_given_mask_writes_no_probability(weights, tmp_path):
    image = tmp_path / "image.png"
    cv2.imwrite(str(image), np.full((48, 64, 3), 128, np.uint8))
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.pad(np.full((16, 32), 255, np.uint8), 16))
    result = ghost("run", image, "--mask", mask, "--weights", weights, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    folder = tmp_path / "out" / "image"
    assert {p.name for p in folder.iterdir()} == EXPECTED - {"probability.png"}


def test_wrong_size_mask_and_missing_weights(weights, tmp_path):
    image = tmp_path / "image.png"
    cv2.imwrite(str(image), np.zeros((48, 64, 3), np.uint8))
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.zeros((40, 40), np.uint8))
    result = ghost("run", image, "--mask", mask, "--weights", weights, "--out", tmp_path / "out")
    assert result.returncode == 1
    assert "must be the same size" in result.stderr

    result = ghost("run", image, "--weights", tmp_path / "nope", "--out", tmp_path / "out")
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "does not exist" in result.stderr


def _run_readme_example(output: str, tmp_path, monkeypatch):
    """The README's Python block that writes ``output``, run as a user would paste it from the repository
    root, writing into ``tmp_path`` instead; the file it wrote, loaded by trimesh."""
    import re
    from pathlib import Path

    import trimesh

    root = Path(__file__).resolve().parents[1]
    blocks = re.findall(r"```python\n(.*?)```", (root / "README.md").read_text(), flags=re.S)
    (code,) = [block for block in blocks if f'"{output}"' in block]
    monkeypatch.chdir(root)
    exec(compile(code.replace(f'"{output}"', repr(str(tmp_path / output))), "README.md", "exec"), {})
    return trimesh.load(tmp_path / output)


def test_the_readme_python_example_runs_and_writes_the_glass_cloud(tmp_path, monkeypatch):
    """The README's Python example: the glass's point cloud of a bundled frame."""
    cloud = _run_readme_example("glass.ply", tmp_path, monkeypatch)
    assert len(cloud.vertices) > 1000 and np.isfinite(cloud.vertices).all()


def test_the_readme_multi_view_example_runs_and_writes_the_fused_surface(tmp_path, monkeypatch):
    """The README's multi-view example: GHOST on every view of the bundled sequence, then TSDF fusion."""
    surface = _run_readme_example("ghost.ply", tmp_path, monkeypatch)
    assert len(surface.faces) > 10_000 and np.isfinite(surface.vertices).all()
