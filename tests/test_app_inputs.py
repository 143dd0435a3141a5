"""Upload decoding (ghost_viz.inputs): formats by magic bytes, caps, broken files, every pixel mode."""

from __future__ import annotations

import io
import json
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from ghost.data import Sample
from ghost_viz import inputs
from ghost_viz.inputs import UploadError


def _pil_bytes(image: Image.Image, fmt: str, **kw) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, fmt, **kw)
    return buffer.getvalue()


def _rgb8(h: int = 24, w: int = 32) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("fmt", ["PNG", "JPEG", "WEBP"])
def test_photo_formats_decode_to_unit_rgb(fmt):
    data = _pil_bytes(Image.fromarray(_rgb8()), fmt, **({"quality": 95} if fmt != "PNG" else {}))
    rgb, _, notes, _ = inputs.decode_image(data, f"x.{fmt.lower()}")
    assert rgb.shape == (24, 32, 3) and rgb.dtype == np.float32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0
    if fmt == "PNG":
        np.testing.assert_allclose(rgb, _rgb8() / 255.0, atol=1e-6)


def test_sixteen_bit_png_is_not_clipped_to_eight_bits():
    value = np.full((16, 20, 3), 40000, np.uint16)
    value[..., 0] = 65535
    ok, png = cv2.imencode(".png", value[..., ::-1])
    assert ok
    rgb = inputs.decode_image(png.tobytes(), "deep.png").rgb
    np.testing.assert_allclose(rgb[0, 0], [1.0, 40000 / 65535, 40000 / 65535], atol=1e-6)


@pytest.mark.parametrize("mode", ["L", "LA", "RGBA", "P", "1", "I;16", "CMYK"])
def test_every_pixel_mode_becomes_three_channels(mode):
    base = Image.fromarray(_rgb8())
    image = base.convert(mode) if mode != "I;16" else Image.fromarray(np.full((24, 32), 30000, np.uint16))
    fmt = "JPEG" if mode == "CMYK" else "PNG"
    rgb = inputs.decode_image(_pil_bytes(image, fmt), "m.png").rgb
    assert rgb.shape == (24, 32, 3) and rgb.dtype == np.float32
    assert np.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1
    if mode == "I;16":
        np.testing.assert_allclose(rgb, 30000 / 65535, atol=1e-6)


def test_exif_orientation_is_applied_once():
    image = Image.fromarray(_rgb8(20, 40))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    rgb = inputs.decode_image(_pil_bytes(image, "JPEG", exif=exif), "phone.jpg").rgb
    assert rgb.shape == (40, 20, 3)


def _phone_jpeg(h: int, w: int, focal_35mm: float | None, orientation: int = 1) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    if focal_35mm is not None:
        exif.get_ifd(0x8769)[0xA405] = focal_35mm  # FocalLengthIn35mmFilm, where phones write it
    return _pil_bytes(Image.fromarray(_rgb8(h, w)), "JPEG", exif=exif)


def test_the_exif_focal_length_gives_the_photo_its_intrinsics():
    """26 mm in 35 mm equivalent (a phone's main camera) on a 4:3 photo: the diagonal field of view of
    a 36x24 frame, kept through the working-size shrink and a quarter turn; none without the tag."""
    diagonal_fov = 2 * np.arctan(np.hypot(36, 24) / 2 / 26)
    for orientation, (h, w) in ((1, (300, 400)), (6, (400, 300))):
        photo = inputs.decode_image(_phone_jpeg(300, 400, 26, orientation), "phone.jpg", max_side=200)
        assert photo.rgb.shape[:2] == (h // 2, w // 2)
        K = photo.K
        assert K[0, 0] == K[1, 1] and (K[0, 2], K[1, 2]) == ((w // 2 - 1) / 2, (h // 2 - 1) / 2)
        assert 2 * np.arctan(np.hypot(w // 2, h // 2) / 2 / K[0, 0]) == pytest.approx(diagonal_fov)
        assert any("intrinsics from EXIF: 26 mm" in note for note in photo.notes)
    assert inputs.decode_image(_phone_jpeg(30, 40, None), "plain.jpg").K is None
    odd = inputs.decode_image(_phone_jpeg(30, 40, 60000), "odd.jpg")  # 60 m: under 1 degree across
    assert odd.K is None and any("not used" in note for note in odd.notes)


def test_exr_photo_is_tone_mapped(tmp_path):
    from ghost.data.io import write_depth

    path = write_depth(tmp_path / "grey.exr", np.full((18, 24), 0.5, np.float32))
    rgb, _, notes, _ = inputs.decode_image(path.read_bytes(), "grey.exr")
    assert rgb.shape == (18, 24, 3)
    np.testing.assert_allclose(rgb, 1.055 * 0.5 ** (1 / 2.4) - 0.055, atol=1e-3)  # sRGB of linear 0.5
    assert any("sRGB" in n for n in notes)
    assert inputs.exr_header(path.read_bytes(), "grey.exr")[:2] == (24, 18)


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "empty"),
        (b"PK\x03\x04" + b"\x00" * 100, "unknown format"),  # a zip named .png
        (b"GIF89a" + b"\x00" * 100, "unknown format"),
        (b"II*\x00" + b"\x00" * 100, "unknown format"),  # TIFF is refused
        (b"\x93NUMPY" + b"\x00" * 100, "NPY"),  # an array is not a photo
    ],
)
def test_unsupported_files_are_refused_by_magic_bytes(data, message):
    with pytest.raises(UploadError, match=message):
        inputs.decode_image(data, "photo.png")


@pytest.mark.parametrize("cut", [1, 0.5])
def test_truncated_jpeg_is_an_error_and_the_next_upload_works(cut):
    data = _pil_bytes(Image.fromarray(_rgb8(64, 64)), "JPEG")
    broken = data[:-1] if cut == 1 else data[: len(data) // 2]
    with pytest.raises(UploadError, match="not a readable JPEG"):
        inputs.decode_image(broken, "cut.jpg")
    rgb = inputs.decode_image(data, "whole.jpg").rgb
    assert rgb.shape == (64, 64, 3)


def _png_declaring(width: int, height: int) -> bytes:
    """A tiny PNG whose header claims width x height (a decompression bomb's shape)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")

    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + chunk(b"IEND", b"")
    )


def test_decompression_bomb_is_refused_from_its_header():
    import time

    start = time.perf_counter()
    with pytest.raises(UploadError, match="MP"):
        inputs.decode_image(_png_declaring(50_000, 50_000), "bomb.png")
    assert time.perf_counter() - start < 1.0


def test_oversized_upload_is_refused_before_decoding():
    with pytest.raises(UploadError, match="limit"):
        inputs.check_size(b"\x00" * 10, "big.png", limit=5)


def test_mask_decodes_to_bool():
    mask = np.zeros((8, 10), np.uint8)
    mask[2:5, 3:7] = 255
    m = inputs.decode_mask(_pil_bytes(Image.fromarray(mask), "PNG"), "mask.png")
    assert m.dtype == np.bool_ and m.sum() == 12


def test_depth_uploads_in_three_formats(tmp_path):
    depth = np.linspace(0.2, 2.0, 48, dtype=np.float32).reshape(6, 8)
    depth[0, 0] = np.nan
    buffer = io.BytesIO()
    np.save(buffer, depth)
    from_npy = inputs.decode_depth(buffer.getvalue(), "d.npy")
    assert from_npy[0, 0] == 0 and np.isclose(from_npy[-1, -1], 2.0)
    ok, png = cv2.imencode(".png", np.round(np.nan_to_num(depth) * 1000).astype(np.uint16))
    np.testing.assert_allclose(inputs.decode_depth(png.tobytes(), "d.png"), np.nan_to_num(depth), atol=1e-3)
    from ghost.data.io import write_depth

    exr = write_depth(tmp_path / "d.exr", np.nan_to_num(depth)).read_bytes()
    np.testing.assert_allclose(inputs.decode_depth(exr, "d.exr"), np.nan_to_num(depth), atol=1e-6)
    with pytest.raises(UploadError, match="16-bit"):
        inputs.decode_depth(_pil_bytes(Image.fromarray(_rgb8()), "PNG"), "colour.png")


def test_pickled_npy_is_refused():
    buffer = io.BytesIO()
    np.save(buffer, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(UploadError, match="npy"):
        inputs.decode_depth(buffer.getvalue(), "evil.npy")


@pytest.mark.parametrize(
    "text, size",
    [
        (json.dumps({"fx": 500, "fy": 510, "cx": 320, "cy": 240}), None),
        ("fx: 500\nfy: 510\ncx: 320\ncy: 240\nxres: 640\nyres: 480\n", (480, 640)),
        ("500 510 320 240", None),
        ("[[500, 0, 320], [0, 510, 240], [0, 0, 1]]", None),
        (json.dumps({"K": [[500, 0, 320], [0, 510, 240], [0, 0, 1]]}), None),
    ],
)
def test_intrinsics_files(text, size):
    K, got_size = inputs.parse_intrinsics(text.encode(), "k.txt")
    np.testing.assert_allclose(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    assert got_size == size


@pytest.mark.parametrize("text", ["1 2 3", "fx: -1\nfy: 1\ncx: 0\ncy: 0", "hello"])
def test_bad_intrinsics_are_refused(text):
    with pytest.raises(UploadError):
        K, _ = inputs.parse_intrinsics(text.encode(), "k.txt")
        inputs.validate_intrinsics(K, (480, 640), "k.txt")


def test_large_photo_is_shrunk_with_its_intrinsics():
    from ghost.geometry import intrinsics_matrix

    sample = Sample(
        name="big", rgb=np.zeros((1080, 1920, 3), np.float32), K=intrinsics_matrix(1000, 1000, 959.5, 539.5)
    )
    small, notes = inputs.fit_for_models(sample, max_side=1280)
    assert small.size == (720, 1280) and notes
    np.testing.assert_allclose(small.K[0, 0], 1000 * 1280 / 1920)
    same, none = inputs.fit_for_models(small, max_side=1280)
    assert same is small and not none


def test_extra_layers_must_show_the_same_view():
    mask = np.zeros((1080, 1920), bool)
    out = inputs.match_size(mask, (720, 1280), "mask", (1080, 1920))
    assert out.shape == (720, 1280) and out.dtype == np.bool_
    with pytest.raises(UploadError, match="same view"):
        inputs.match_size(np.zeros((100, 100), bool), (720, 1280), "mask", (1080, 1920))


def _exr(path, channels: dict[str, np.ndarray]) -> bytes:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as exr:
        exr.write(str(path))
    return path.read_bytes()


def test_a_many_channel_exr_photo_is_shrunk_and_keeps_its_colour(tmp_path):
    h, w = 1400, 2100  # shrunk to 853x1280
    planes = {name: np.full((h, w), value, np.float16) for name, value in zip("RGBA", (0.2, 0.5, 0.8, 1.0))}
    planes.update({f"extra.{i}": np.zeros((h, w), np.float16) for i in range(3)})  # 7 channels in all
    photo = inputs.decode_image(_exr(tmp_path / "many.exr", planes), "many.exr")
    assert photo.rgb.shape == (853, 1280, 3) and photo.original_size == (h, w)
    srgb = [1.055 * v ** (1 / 2.4) - 0.055 for v in (0.2, 0.5, 0.8)]
    np.testing.assert_allclose(photo.rgb[400, 600], srgb, atol=2e-3)
    assert any("shrunk" in note for note in photo.notes)
