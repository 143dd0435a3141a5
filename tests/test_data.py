"""Readers on the real ClearGrasp sample, its synthetic frames and synth-v1; formats; the torch Dataset."""

from __future__ import annotations

import math
import os
import time

import cv2
import numpy as np
import pytest

from ghost import geometry
from ghost.data import ClearGraspReal, ClearGraspSynthetic, ImageFolder, Sample, SynthV1, open_dataset
from ghost.data.io import read_depth, read_exr, read_image, read_mask, write_depth
from ghost.data.training import TrainingDataset


@pytest.fixture(scope="module")
def real(cleargrasp_real_dir):
    return open_dataset(cleargrasp_real_dir)


@pytest.fixture(scope="module")
def real_frame(real) -> Sample:
    return real[0]


@pytest.fixture(scope="module")
def synth(synth_val_dir):
    return open_dataset(synth_val_dir)


def angle_to_depth_normals(sample: Sample, region: np.ndarray, baseline: int) -> float:
    """Median unoriented angle (degrees) between stored normals and normals of the gt depth's point cloud."""
    derived = geometry.normals_from_depth(sample.depth, sample.K, baseline=baseline)
    cos = np.abs(np.sum(derived * sample.normals, axis=-1))
    ok = region & (np.linalg.norm(derived, axis=-1) > 0)
    return float(np.median(np.degrees(np.arccos(np.clip(cos[ok], 0, 1)))))


# --- ClearGrasp real ------------------------------------------------------------------------


def test_real_layout_and_intrinsics(real, real_frame):
    assert isinstance(real, ClearGraspReal) and real.layout == "cleargrasp-real"
    assert real.names == ["000000080", "000000123"]
    s = real_frame
    assert s.name == "000000080" and s.size == (720, 1280)
    np.testing.assert_allclose(s.K, [[921, 0, 642], [0, 921, 359], [0, 0, 1]])
    assert s.rgb.dtype == np.float32 and s.rgb.shape == (720, 1280, 3) and 0 <= s.rgb.min() < s.rgb.max() <= 1
    assert s.opaque_rgb.shape == s.rgb.shape and s.background is None
    assert s.mask.dtype == np.bool_ and 0.05 < s.mask.mean() < 0.5


def test_real_depth_ranges(real_frame):
    s = real_frame
    valid = s.depth > 0
    assert s.depth.dtype == np.float32 and 0.8 < valid.mean() < 1
    assert 0.3 < s.depth[valid].min() and s.depth.max() < 1.2
    # The sensor loses depth on glass: far more holes inside the mask than in the ground truth.
    assert (s.raw_depth[s.mask] == 0).mean() > (s.depth[s.mask] == 0).mean() + 0.05


def test_real_normals_are_opencv_and_the_table_points_up(real):
    for s in real:
        s = s.resized(360, 640)  # half size keeps the test fast; nearest neighbour keeps normals unit
        norm = np.linalg.norm(s.normals, axis=-1)
        assert np.allclose(norm[norm > 0], 1, atol=1e-4)
        h, w = s.size
        table = np.zeros(s.size, bool)
        table[h // 2 :, w // 4 :] = True  # in both frames the lower right, outside the objects, is table
        table &= ~s.mask & (s.depth > 0)
        up = np.median(s.normals[table], axis=0)  # median: the sensor-derived normals are noisy
        assert up[1] < -0.6, up  # up is -y in the OpenCV frame
        assert up[2] < -0.5, up  # and it faces the camera (-z)
        # The conversion agrees with the geometry of the ground-truth depth.
        assert angle_to_depth_normals(s, table & (s.depth > 0), baseline=2) < 15


def test_missing_file_names_it(cleargrasp_real_dir, tmp_path):
    for path in cleargrasp_real_dir.iterdir():
        if "000000080" in path.name and not path.name.endswith("mask.png") or path.suffix == ".yaml":
            os.symlink(path, tmp_path / path.name)
    dataset = open_dataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="000000080-mask.png"):
        dataset[0]


# --- ClearGrasp synthetic and synth-v1 -------------------------------------------------------


def test_cleargrasp_synthetic(cleargrasp_synthetic_dir):
    dataset = open_dataset(cleargrasp_synthetic_dir)
    assert type(dataset) is ClearGraspSynthetic and len(dataset) == 3
    s = dataset[0]
    assert s.size == (1080, 1920) and s.opaque_rgb is None
    fov_x = 1.2112585306167603
    assert s.K[0, 0] == pytest.approx(960 / math.tan(fov_x / 2))
    assert (s.K[0, 2], s.K[1, 2]) == (959.5, 539.5)
    assert 0.02 < s.mask.mean() < 0.3 and (s.depth > 0).all()
    small = s.resized(270, 480)  # normals from depth at full size are slow and float16-noisy
    assert angle_to_depth_normals(small, np.ones(small.size, bool), baseline=2) < 10


def test_collection_of_subfolders(shared_data):
    dataset = open_dataset(shared_data / "cleargrasp-sample")
    assert dataset.layout == "collection" and len(dataset) == 5
    assert dataset.names[0] == "real-val/d435/000000080"
    assert dataset[0].name == "real-val/d435/000000080"


def test_synth_v1_is_lazy_and_complete(synth_val_dir, synth):
    start = time.perf_counter()
    dataset = open_dataset(synth_val_dir)
    assert time.perf_counter() - start < 0.5  # lists names, reads no pixels
    assert type(dataset) is SynthV1 and len(dataset) == 120
    subset = dataset[:3]
    assert type(subset) is SynthV1 and subset.names == ["000000000", "000000001", "000000002"]
    s = synth[0]
    assert set(s.fields()) == {"rgb", "mask", "depth", "normals", "K", "opaque_rgb", "background", "background_depth"}
    assert s.size == (192, 256) and s.K[0, 2] == 127.5
    # The glass is in front of what a see-through model would report.
    assert (s.background_depth[s.mask] - s.depth[s.mask]).mean() > 0.005
    assert np.allclose(s.background[~s.mask].mean(), s.rgb[~s.mask].mean(), atol=0.05)
    assert angle_to_depth_normals(s, s.depth > 0, baseline=3) < 10


# --- transforms keep geometry -----------------------------------------------------------------


def test_resized_rescales_K(real_frame):
    small = real_frame.resized(360, 640)
    assert small.size == (360, 640) and small.mask.dtype == np.bool_
    np.testing.assert_allclose(small.K, [[460.5, 0, 320.75], [0, 460.5, 179.25], [0, 0, 1]])
    # A 3-D point lands on the same (scaled) pixel before and after.
    point = np.array([0.05, -0.02, 0.6])
    (u, v), _ = geometry.project(point, real_frame.K)
    (u2, v2), _ = geometry.project(point, small.K)
    assert (u2, v2) == pytest.approx(((u + 0.5) / 2 - 0.5, (v + 0.5) / 2 - 0.5))
    assert real_frame.resized(720, 1280) is real_frame


def test_flipped_and_cropped(synth):
    s = synth[0]
    f = s.flipped()
    np.testing.assert_array_equal(f.rgb, s.rgb[:, ::-1])
    np.testing.assert_array_equal(f.normals[..., 0], -s.normals[:, ::-1, 0])
    assert f.K[0, 2] == 255 - s.K[0, 2] and f.flipped().K[0, 2] == s.K[0, 2]
    assert angle_to_depth_normals(f, f.depth > 0, baseline=3) < 10
    c = s.cropped(10, 20, 100, 120)
    assert c.size == (100, 120) and c.K[0, 2] == s.K[0, 2] - 20 and c.K[1, 2] == s.K[1, 2] - 10
    with pytest.raises(ValueError, match="outside"):
        s.cropped(100, 0, 100, 10)


def test_sample_rejects_mixed_sizes():
    with pytest.raises(ValueError, match="mixes image sizes"):
        Sample(name="x", rgb=np.zeros((4, 5, 3), np.float32), depth=np.zeros((4, 6), np.float32))


def test_training_dataset_keeps_geometry(synth):
    data = TrainingDataset(synth[:2], size=(128, 160), flip_p=1.0, seed=3)
    item = data[0]
    assert item["rgb"].shape == (3, 128, 160) and item["mask"].shape == (1, 128, 160)
    assert item["depth"].shape == (1, 128, 160) and item["K"].shape == (3, 3) and item["name"] == "000000000"
    assert 0 <= float(item["rgb"].min()) and float(item["rgb"].max()) <= 1
    # After crop, resize and flip, the normals still match the depth's point cloud under the new K.
    depth, K = item["depth"][0].numpy(), item["K"].numpy().astype(np.float64)
    normals = item["normals"].numpy().transpose(1, 2, 0)
    s = Sample(name="aug", depth=depth, normals=normals, K=K)
    assert angle_to_depth_normals(s, depth > 0, baseline=3) < 10
    plain = TrainingDataset(synth[:1], size=(96, 128), augment=False)[0]
    np.testing.assert_allclose(plain["K"].numpy(), geometry.scale_intrinsics(synth[0].K, 0.5, 0.5), rtol=1e-6)
    assert data[0]["rgb"].equal(item["rgb"])  # the same epoch and index give the same augmentation


# --- formats and errors -----------------------------------------------------------------------


def test_image_formats_are_normalised(tmp_path):
    rgb8 = np.zeros((4, 5, 3), np.uint8)
    rgb8[..., 2] = 255  # red in RGB = channel 2 in OpenCV's BGR
    cv2.imwrite(str(tmp_path / "a.png"), rgb8)
    grey16 = np.full((4, 5), 65535, np.uint16)
    cv2.imwrite(str(tmp_path / "b.png"), grey16)
    rgba = np.concatenate([rgb8, np.zeros((4, 5, 1), np.uint8)], axis=2)
    cv2.imwrite(str(tmp_path / "c.png"), rgba)
    a, b, c = (read_image(tmp_path / f"{n}.png") for n in "abc")
    assert a.dtype == np.float32 and a.shape == (4, 5, 3)
    np.testing.assert_array_equal(a[0, 0], [1, 0, 0])
    np.testing.assert_array_equal(b, np.ones((4, 5, 3)))
    np.testing.assert_array_equal(c, a)  # alpha dropped
    folder = open_dataset(tmp_path)
    assert isinstance(folder, ImageFolder) and folder.names == ["a", "b", "c"] and folder[1].depth is None
    assert open_dataset(tmp_path / "b.png").names == ["b"]


def test_a_folder_photo_with_an_exif_focal_length_gets_its_camera(tmp_path):
    """phone.jpg says 26 mm in 35 mm equivalent: its frame has the K that implies; a PNG without EXIF
    and a JPEG with a broken EXIF block have none, and still read."""
    from PIL import Image

    pixels = Image.fromarray(np.full((30, 40, 3), 128, np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 26
    pixels.save(tmp_path / "phone.jpg", exif=exif)
    pixels.save(tmp_path / "plain.png")
    pixels.save(tmp_path / "broken.jpg", exif=b"Exif\x00\x00MM\x00*garbage")
    folder = open_dataset(tmp_path)
    frames = {name: folder[i] for i, name in enumerate(folder.names)}
    K = frames["phone"].K
    assert K[0, 0] == K[1, 1] == pytest.approx(26 / np.hypot(36, 24) * 50)  # the diagonal is 50 px
    assert (K[0, 2], K[1, 2]) == (19.5, 14.5)
    assert frames["plain"].K is None and frames["broken"].K is None
    assert frames["broken"].rgb.shape == (30, 40, 3)


def test_exr_and_depth_formats(real_frame, cleargrasp_real_dir, tmp_path):
    exr = read_exr(cleargrasp_real_dir / "000000080-opaque-depth-img.exr")
    assert exr.shape == (720, 1280, 3) and exr.dtype == np.float32
    np.testing.assert_array_equal(exr[..., 0], exr[..., 2])  # depth repeated in R, G, B
    np.testing.assert_array_equal(real_frame.depth, np.nan_to_num(exr[..., 0]))  # holes are NaN in the file
    depth = np.array([[0.5, 1.25], [np.inf, 0.0]], np.float32)
    for suffix in (".npy", ".exr", ".png"):
        back = read_depth(write_depth(tmp_path / f"d{suffix}", depth))
        np.testing.assert_allclose(back, [[0.5, 1.25], [0, 0]], atol=5e-4)
    mask = read_mask(cleargrasp_real_dir / "000000080-mask.png")
    np.testing.assert_array_equal(mask, real_frame.mask)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_image(tmp_path / "nope.png")
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    for reader in (read_image, read_mask):
        with pytest.raises(ValueError, match="broken.png"):
            reader(broken)
    bad_exr = tmp_path / "bad.exr"
    bad_exr.write_bytes(b"\x76\x2f\x31\x01 truncated")
    with pytest.raises(ValueError, match="bad.exr"):
        read_exr(bad_exr)
    text = tmp_path / "d.txt"
    text.write_text("1")
    with pytest.raises(ValueError, match="d.txt"):
        read_depth(text)
    with pytest.raises(FileNotFoundError, match="missing"):
        open_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no frames"):
        open_dataset(tmp_path / "empty")
