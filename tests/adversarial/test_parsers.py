"""Class 1: parsers bound their work by the bytes they were given (never by a size the file declares).

Every case is a file an attacker can make in a few lines; each must end in an ``UploadError`` within a
second, however its sizes, counts and nesting are chosen.
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from ghost_viz import inputs
from ghost_viz.inputs import UploadError

from .conftest import wall_clock

EXR_MAGIC = b"\x76\x2f\x31\x01" + b"\x02\x00\x00\x00"


def _attribute(name: bytes, kind: bytes, value: bytes, size: int | None = None) -> bytes:
    return name + b"\x00" + kind + b"\x00" + struct.pack("<i", len(value) if size is None else size) + value


EXR_CASES = {
    "negative attribute size": EXR_MAGIC + _attribute(b"channels", b"chlist", b"", size=-8) + b"\x00" * 8,
    "size past the end": EXR_MAGIC + _attribute(b"comments", b"string", b"x" * 10, size=2**31 - 1),
    "name without its zero": EXR_MAGIC + b"A" * 5_000_000,
    "a million empty attributes": EXR_MAGIC + _attribute(b"a", b"b", b"") * 1_000_000,
    "no dataWindow": EXR_MAGIC + _attribute(b"comments", b"string", b"hello") + b"\x00",
    "channel list cut short": EXR_MAGIC + _attribute(b"channels", b"chlist", b"R\x00\x01\x00") + b"\x00",
    "empty file after the magic": EXR_MAGIC,
}


@pytest.mark.parametrize("case", EXR_CASES)
def test_hostile_exr_headers_end_in_a_message(case):
    with wall_clock(2), pytest.raises(UploadError, match="EXR"):
        inputs.decode_image(EXR_CASES[case], "x.exr")


def test_the_exr_walk_reads_a_real_header(tmp_path):
    from ghost.data.io import write_depth

    data = write_depth(tmp_path / "d.exr", np.ones((20, 30), np.float32)).read_bytes()
    assert inputs.exr_header(data, "d.exr")[:3] == (30, 20, 1)


def _chunk(kind: bytes, body: bytes) -> bytes:
    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_CASES = {
    "IHDR cut short": PNG_SIGNATURE + b"\x00\x00\x00\x0dIHDR\x00\x00",
    "first chunk not IHDR": PNG_SIGNATURE + _chunk(b"tEXt", b"a" * 20) + _chunk(b"IEND", b""),
    "4 billion pixels wide": PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">II", 2**32 - 1, 1) + bytes([8, 2, 0, 0, 0])),
    "unknown colour type": PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">II", 64, 64) + bytes([8, 5, 0, 0, 0])),
    "IDAT that is not zlib": PNG_SIGNATURE
    + _chunk(b"IHDR", struct.pack(">II", 64, 64) + bytes([8, 2, 0, 0, 0]))
    + _chunk(b"IDAT", b"\xff" * 1000)
    + _chunk(b"IEND", b""),
}


@pytest.mark.parametrize("case", PNG_CASES)
def test_hostile_png_headers_end_in_a_message(case):
    with wall_clock(2), pytest.raises(UploadError):
        inputs.decode_image(PNG_CASES[case], "x.png")


def _npy(header: dict, body: bytes = b"", version: tuple[int, int] = (1, 0)) -> bytes:
    text = repr(header).encode("latin1")
    text += b" " * ((-(len(text) + 11)) % 64) + b"\n"
    size = struct.pack("<H", len(text)) if version == (1, 0) else struct.pack("<I", len(text))
    return b"\x93NUMPY" + bytes(version) + size + text + body


NPY_CASES = {
    "declares 80 GB in 100 bytes": _npy(
        {"descr": "<f8", "fortran_order": False, "shape": (100_000, 100_000)}, b"\x00" * 100
    ),
    "declares more rows than it holds": _npy(
        {"descr": "<f4", "fortran_order": False, "shape": (2000, 2000)}, b"\x00" * 4000
    ),
    "object array": _npy({"descr": "|O", "fortran_order": False, "shape": (2,)}, b"\x00" * 16),
    "header length past the end": b"\x93NUMPY\x02\x00" + struct.pack("<I", 2**31) + b"{",
    "not a header": b"\x93NUMPY\x01\x00\x10\x00" + b"not python at all",
}


@pytest.mark.parametrize("case", NPY_CASES)
def test_hostile_npy_headers_end_in_a_message(case):
    with wall_clock(2), pytest.raises(UploadError):
        inputs.decode_depth(NPY_CASES[case], "d.npy")


INTRINSICS_CASES = {
    "JSON nested 30000 deep": ("[" * 30_000 + "]" * 30_000).encode(),
    "JSON nested 20 deep in K": json.dumps({"K": [[[[[[[[[[[1]]]]]]]]]]]}).encode(),
    "YAML billion laughs": b"a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
    b"c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
    b"K: [*d, *d, *d, *d, *d, *d, *d, *d, *d]\n",
    "YAML nested 5000 deep": ("K: " + "[" * 5000 + "]" * 5000).encode(),
    "YAML with a Python tag": b"K: !!python/object/apply:os.system ['true']\n",
    "xres 0": json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "xres": 0, "yres": 480}).encode(),
    "xres 1e400": b'{"fx": 500, "fy": 500, "cx": 320, "cy": 240, "xres": 1e400, "yres": 480}',
    "xres a string": json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "xres": "wide", "yres": 480}).encode(),
    "fx not a number": json.dumps({"fx": [1, 2], "fy": 500, "cx": 320, "cy": 240}).encode(),
    "K[2][2] = 0": json.dumps({"K": [[500, 0, 320], [0, 500, 240], [0, 0, 0]]}).encode(),
    "K with a projective row": json.dumps({"K": [[500, 0, 320], [0, 500, 240], [0.1, 0, 1]]}).encode(),
    "K of 8 numbers": b"1 2 3 4 5 6 7 8",
    "NaN focal length": b"nan 500 320 240",
}


@pytest.mark.parametrize("case", INTRINSICS_CASES)
def test_hostile_intrinsics_end_in_a_one_line_message(case):
    with wall_clock(2), pytest.raises(UploadError) as caught:
        K, size = inputs.parse_intrinsics(INTRINSICS_CASES[case], "k.json")
        inputs.validate_intrinsics(K, size or (480, 640), "k.json")
    assert "\n" not in str(caught.value) and len(str(caught.value)) < 300


@pytest.mark.parametrize("fx, fy, why", [
    (-500, 500, "positive"), (500, -500, "positive"), (1e-300, 1e-300, "field of view"), (1e9, 1e9, "field of view"),
    (0.0, 500, "positive"),
])  # fmt: skip
def test_intrinsics_are_checked_on_the_photo_they_are_scaled_to(fx, fy, why):
    from ghost.geometry import intrinsics_matrix

    with pytest.raises(UploadError, match=why):
        inputs.validate_intrinsics(intrinsics_matrix(fx, fy, 320, 240), (480, 640), "k.json")
    K = inputs.validate_intrinsics(intrinsics_matrix(500, 500, 320, 240), (480, 640), "k.json")
    assert K[2, 2] == 1
