"""ClearPose and Trans10K-v2 readers on tiny fixtures that each test writes in the published layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io
from PIL import Image

from ghost import geometry
from ghost.data import ClearPose, Trans10K, open_dataset, read_class_map
from ghost.data.trans10k import CLASSES, PALETTE

H, W = 24, 32
K = np.array([[300.0, 0.0, 15.5], [0.0, 301.0, 11.5], [0.0, 0.0, 1.0]])
# The table's normal in the OpenCV frame, facing the camera (-z) and pointing up (-y).
TABLE_NORMAL = np.array([0.2, -0.5, -1.0]) / np.linalg.norm([0.2, -0.5, -1.0])
HOLE = (22, 3)  # a background pixel without ground-truth depth


# --- ClearPose ---------------------------------------------------------------------------------


def table_depth_mm(offset_mm: int) -> np.ndarray:
    """The z-depth (mm) of a tilted table plane through (0, 0, 0.8 m + offset)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], axis=-1)
    plane = TABLE_NORMAL[2] * (0.8 + offset_mm / 1000)  # n . P for the plane's point on the optical axis
    return np.round(1000 * plane / (rays @ TABLE_NORMAL)).astype(np.uint16)


def write_clearpose_frame(scene: Path, frame: int, names: tuple[str, str] = ("intrinsic_matrix", "factor_depth")):
    """One frame as ProgressLabeller writes it; returns what the reader should give back and the metadata record."""
    rng = np.random.default_rng(frame)
    stem = scene / f"{frame:06d}"
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    labels = np.zeros((H, W), np.uint8)
    labels[4:12, 5:15] = 7  # graduated_cylinder_2, transparent
    labels[14:20, 20:30] = 63  # wine_cup_9, the last transparent id
    labels[2:6, 24:30] = 70  # an opaque YCB / HOPE distractor
    depth_true = table_depth_mm(frame % 50)
    depth_true[HOLE] = 0  # a hole the ground truth keeps
    raw = depth_true.copy()
    raw[(labels > 0) & (labels <= 63)] = 0  # the sensor loses the glass
    encoded = np.full((H, W, 3), 127, np.uint8)  # zero vectors: no normal
    # ClearPose's normals point into the surface; uint8((n + 1) * 255 / 2), as ProgressLabeller writes them.
    encoded[1:-1, 1:-1] = ((-TABLE_NORMAL + 1) * 255 / 2).astype(np.uint8)
    encoded[HOLE] = (255, 127, 127)  # normalSpeed's (x, y, 0) where the depth is 0: not a normal
    Image.fromarray(rgb).save(f"{stem}-color.png")
    Image.fromarray(raw).save(f"{stem}-depth.png")
    Image.fromarray(depth_true).save(f"{stem}-depth_true.png")
    Image.fromarray(labels).save(f"{stem}-label.png")
    Image.fromarray(encoded).save(f"{stem}-normal_true.png")
    factor = 1000
    record = {
        "cls_indexes": np.array([[7], [63], [70]], np.uint8),
        names[0]: K,
        "rotation_translation_matrix": np.eye(4)[:3],
        "center": np.zeros((3, 2)),
        names[1]: np.array([[factor]], np.uint16),
        "bbox": np.zeros((3, 4)),
        "poses": np.zeros((3, 4, 3)),
    }
    expected = {"rgb": rgb, "labels": labels, "depth": depth_true / factor, "raw_depth": raw / factor}
    return expected, record


def write_clearpose_scene(scene: Path, frames: list[int]) -> dict[int, dict]:
    scene.mkdir(parents=True)
    written = {frame: write_clearpose_frame(scene, frame) for frame in frames}
    scipy.io.savemat(scene / "metadata.mat", {f"{frame:06d}": record for frame, (_, record) in written.items()})
    return {frame: expected for frame, (expected, _) in written.items()}


@pytest.fixture()
def clearpose(tmp_path) -> tuple[Path, dict[str, dict]]:
    """A ClearPose root with three scenes (and a model folder), and what each frame holds."""
    root = tmp_path / "clearpose"
    expected = {}
    for scene, frames in (("set1/scene1", [0, 1, 500, 999, 1000]), ("set1/scene10", [500]), ("set1/scene2", [0, 250])):
        written = write_clearpose_scene(root / scene, frames)
        expected.update({f"{scene}/{frame:06d}": values for frame, values in written.items()})
    model = root / "model" / "beaker_1"
    model.mkdir(parents=True)
    (model / "beaker_1.obj").write_text("v 0 0 0\n")
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(model / "texture.png")  # not a frame
    return root, expected


@pytest.fixture()
def clearpose_root(clearpose) -> Path:
    return clearpose[0]


def test_clearpose_layout_and_values(clearpose):
    root, expected = clearpose
    dataset = open_dataset(root)
    assert isinstance(dataset, ClearPose) and dataset.layout == "clearpose"
    assert dataset.names == [
        "set1/scene1/000000",
        "set1/scene1/000001",
        "set1/scene1/000500",
        "set1/scene1/000999",
        "set1/scene1/001000",
        "set1/scene2/000000",
        "set1/scene2/000250",
        "set1/scene10/000500",
    ]
    for name in ("set1/scene1/000999", "set1/scene2/000250"):
        s, want = dataset.by_name(name), expected[name]
        assert s.name == name and s.size == (H, W)
        np.testing.assert_array_equal(s.rgb, want["rgb"] / np.float32(255))
        np.testing.assert_array_equal(s.K, K)
        assert s.K.dtype == np.float64 and s.depth.dtype == np.float32 and s.raw_depth.dtype == np.float32
        np.testing.assert_allclose(s.depth, want["depth"], rtol=1e-6)  # metres
        np.testing.assert_allclose(s.raw_depth, want["raw_depth"], rtol=1e-6)
        assert s.depth[HOLE] == 0 and 0.7 < s.depth[5, 5] < 0.9
        # The mask is the ClearPose objects (ids 1-63), not the opaque distractor (70).
        np.testing.assert_array_equal(s.mask, (want["labels"] >= 1) & (want["labels"] <= 63))
        assert s.mask[8, 10] and s.mask[16, 25] and not s.mask[3, 26] and s.mask.sum() == 8 * 10 + 6 * 10


def test_clearpose_normals_face_the_camera_in_the_opencv_frame(clearpose_root):
    s = open_dataset(clearpose_root / "set1" / "scene1")[0]
    assert s.name == "000000"
    valid = np.linalg.norm(s.normals, axis=-1) > 0
    # Zero vectors (127, 127, 127) and the pixel without ground-truth depth are invalid.
    assert not valid[0].any() and not valid[:, 0].any() and not valid[HOLE]
    assert valid[1:-1, 1:-1].sum() == (H - 2) * (W - 2) - 1
    angle = np.degrees(np.arccos(np.clip(s.normals[valid] @ TABLE_NORMAL, -1, 1)))
    assert angle.max() < 1.0  # 8-bit quantisation only
    # The same orientation as the project's normals of the ground-truth depth (facing the camera).
    derived = geometry.normals_from_depth(s.depth, s.K, baseline=3)
    both = valid & (np.linalg.norm(derived, axis=-1) > 0)
    assert np.median(np.sum(derived[both] * s.normals[both], axis=-1)) > 0.98


def test_clearpose_every_500th_frame(clearpose_root):
    sparse = open_dataset(clearpose_root, every=500)
    assert sparse.names == [
        "set1/scene1/000000",
        "set1/scene1/000500",
        "set1/scene1/001000",
        "set1/scene2/000000",
        "set1/scene10/000500",
    ]
    assert sparse[4].name == "set1/scene10/000500"
    assert ClearPose(clearpose_root / "set1", every=500).names[-1] == "scene10/000500"
    assert len(open_dataset(clearpose_root)) == 8  # all frames by default
    with pytest.raises(ValueError, match="every"):
        ClearPose(clearpose_root, every=0)


def test_clearpose_readme_field_names_and_depth_factor(tmp_path):
    scene = tmp_path / "scene1"
    scene.mkdir()
    expected, record = write_clearpose_frame(scene, 3, names=("camera_intrinsics", "factor_depth"))
    record["factor_depth"] = np.array([[4000]], np.uint16)
    scipy.io.savemat(scene / "metadata.mat", {"000003": record})
    s = open_dataset(scene)[0]
    np.testing.assert_array_equal(s.K, K)
    np.testing.assert_allclose(s.depth, expected["depth"] * 1000 / 4000, rtol=1e-6)


def test_clearpose_broken_frames_name_the_problem(clearpose_root):
    scene = clearpose_root / "set1" / "scene2"
    write_clearpose_frame(scene, 7)  # files on disk, but no entry in metadata.mat
    dataset = open_dataset(scene)
    with pytest.raises(ValueError, match=r"metadata\.mat has no metadata struct for frame '000007'"):
        dataset.by_name("000007")
    (scene / "000250-normal_true.png").unlink()
    with pytest.raises(FileNotFoundError, match="000250-normal_true.png"):
        dataset.by_name("000250")
    record = scipy.io.loadmat(scene / "metadata.mat")["000000"][0, 0]
    scipy.io.savemat(scene / "metadata.mat", {"000000": {"factor_depth": record["factor_depth"]}})
    with pytest.raises(ValueError, match="no intrinsic_matrix or camera_intrinsics"):
        open_dataset(scene).by_name("000000")
    with pytest.raises(ValueError, match="ClearPose"):
        open_dataset(clearpose_root / "model", every=500)


# --- Trans10K-v2 -------------------------------------------------------------------------------


def class_map(seed: int) -> np.ndarray:
    """A class map with background and every class 1-11 present."""
    classes = np.zeros((H, W), np.uint8)
    for c in range(1, 12):
        classes[(c - 1) * 2 : (c - 1) * 2 + 2, seed % 5 : seed % 5 + 3 * c] = c
    return classes


def write_trans10k_split(split: Path, names: list[str], mode: str = "P") -> dict[str, np.ndarray]:
    """Images and 12-class masks as the dataset ships them: 8-bit index PNGs with the official palette."""
    (split / "images").mkdir(parents=True)
    (split / "masks_12").mkdir()
    written = {}
    for i, name in enumerate(names):
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[:, : W // 2] = (200, 30, 90)  # flat colours survive JPEG almost exactly
        rgb[:, W // 2 :] = (20, 160, 240)
        Image.fromarray(rgb).save(split / "images" / f"{name}.jpg", quality=100)
        classes = class_map(i)
        mask = split / "masks_12" / f"{name}_mask.png"
        if mode == "P":
            image = Image.fromarray(classes, mode="L").convert("P")
            image.putpalette([v for colour in PALETTE for v in colour])
            image.save(mask)
        elif mode == "L":
            Image.fromarray(classes, mode="L").save(mask)
        else:
            Image.fromarray(np.array(PALETTE, np.uint8)[classes]).save(mask)  # colour-coded RGB
        written[name] = classes
    return written


def test_trans10k_layout_masks_and_classes(tmp_path):
    root = tmp_path / "Trans10K_cls12"
    written = {
        "train": write_trans10k_split(root / "train", ["1", "12", "3"]),
        "validation": write_trans10k_split(root / "validation", ["5"], mode="L"),
        "test": write_trans10k_split(root / "test", ["9"], mode="RGB"),
    }
    dataset = open_dataset(root)
    assert dataset.layout == "collection"
    assert dataset.names == ["test/9", "train/1", "train/12", "train/3", "validation/5"]
    train = open_dataset(root / "train")
    assert isinstance(train, Trans10K) and train.layout == "trans10k-v2"
    assert train.classes == CLASSES and len(CLASSES) == 12 and CLASSES[0] == "Background"
    for split, frames in written.items():
        part = dataset.parts[split]
        for name, classes in frames.items():
            s = dataset.by_name(f"{split}/{name}")
            assert s.size == (H, W) and s.depth is None and s.K is None and s.normals is None
            np.testing.assert_allclose(s.rgb[0, 0], np.array([200, 30, 90]) / 255, atol=3 / 255)
            np.testing.assert_allclose(s.rgb[0, -1], np.array([20, 160, 240]) / 255, atol=3 / 255)
            np.testing.assert_array_equal(part.class_map(name), classes)
            # The paper's binary mask: any class but background.
            np.testing.assert_array_equal(s.mask, classes != 0)
            assert s.mask.dtype == np.bool_ and 0 < s.mask.mean() < 1


def test_trans10k_bad_masks_name_the_file(tmp_path):
    split = tmp_path / "test"
    write_trans10k_split(split, ["1", "2", "3"])
    Image.fromarray(np.full((H, W), 12, np.uint8), mode="L").save(split / "masks_12" / "1_mask.png")
    with pytest.raises(ValueError, match=r"1_mask\.png has values \[12\] outside the 12 classes"):
        open_dataset(split)[0]
    Image.fromarray(np.full((H, W, 3), (1, 2, 3), np.uint8)).save(split / "masks_12" / "2_mask.png")
    with pytest.raises(ValueError, match=r"2_mask\.png has colours \[\[1, 2, 3\]\]"):
        read_class_map(split / "masks_12" / "2_mask.png")
    (split / "masks_12" / "3_mask.png").unlink()
    with pytest.raises(FileNotFoundError, match="3_mask.png"):
        open_dataset(split).by_name("3")
