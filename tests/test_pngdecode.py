"""The fast PNG path (libdeflate inflate + libspng unfiltering through ctypes) gives OpenCV's pixels, or None."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from thor2exp.data import pngdecode
from thor2exp.data.pngdecode import decode_png


def _opencv(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return img[:, :, ::-1] if img.ndim == 3 else img


def _cv_png(img: np.ndarray, level: int = 3) -> bytes:
    ok, buf = cv2.imencode(".png", img[:, :, ::-1] if img.ndim == 3 else img, [cv2.IMWRITE_PNG_COMPRESSION, level])
    assert ok
    return buf.tobytes()


def _pil_png(img: np.ndarray | Image.Image, **kw) -> bytes:
    out = io.BytesIO()
    (img if isinstance(img, Image.Image) else Image.fromarray(img)).save(out, format="PNG", **kw)
    return out.getvalue()


def _image(rng, kind: str, h: int, w: int) -> np.ndarray:
    shape = (h, w, 3) if kind == "rgb8" else (h, w)
    hi = 65536 if kind == "grey16" else 256
    img = rng.integers(0, hi, shape).astype(np.uint16 if kind == "grey16" else np.uint8)
    img[: h // 3] = img[0]                                  # flat rows next to noise: every filter type
    img[:, : w // 4] = np.arange(w // 4).reshape((1, -1) + (1,) * (img.ndim - 2)) % hi  # ramps (Sub / Paeth)
    return img


def _chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    out, pos = [], 8
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        out.append((data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]))
        pos += 12 + n
    return out


def _build(chunks: list[tuple[bytes, bytes]]) -> bytes:
    return b"\x89PNG\r\n\x1a\n" + b"".join(struct.pack(">I", len(p)) + k + p + struct.pack(">I", zlib.crc32(k + p))
                                           for k, p in chunks)


def test_backend_is_the_full_fast_path_here():
    assert pngdecode.backend() == "libdeflate+libspng"  # both are dependencies in pyproject.toml


@pytest.mark.parametrize("kind", ["rgb8", "grey8", "grey16"])
def test_equals_opencv_on_files_of_several_writers(rng, kind):
    img = _image(rng, kind, 121, 157)
    files = {f"opencv level {lv}": _cv_png(img, lv) for lv in (0, 1, 3, 9)}  # libpng's 8 KiB IDAT chunks
    files["pillow"] = _pil_png(img)
    files["pillow optimize"] = _pil_png(img, optimize=True)
    for name, data in files.items():
        got = decode_png(data)
        assert got is not None, name
        want = _opencv(data)
        assert got.dtype == want.dtype and got.shape == want.shape and got.flags.c_contiguous, name
        assert np.array_equal(got, want), name
        assert np.array_equal(got, img), name
    assert sum(k == b"IDAT" for k, _ in _chunks(files["opencv level 0"])) > 1  # several IDAT chunks covered


@settings(max_examples=40, deadline=None)
@given(kind=st.sampled_from(["rgb8", "grey8", "grey16"]), h=st.integers(1, 40), w=st.integers(1, 40),
       level=st.integers(0, 9), seed=st.integers(0, 2 ** 16))
def test_equals_opencv_on_random_images(kind, h, w, level, seed):
    img = _image(np.random.default_rng(seed), kind, h, w)
    data = _cv_png(img, level)
    got = decode_png(data)
    assert got is not None and got.dtype == img.dtype and np.array_equal(got, img)


def test_other_kinds_of_png_are_left_to_opencv(rng):
    rgb = _image(rng, "rgb8", 20, 30)
    others = {
        "rgba": _pil_png(np.dstack([rgb, rgb[:, :, 0]])),
        "palette": _pil_png(Image.fromarray(rgb).convert("P")),
        "tRNS": _pil_png(rgb, transparency=(1, 2, 3)),
        "grey + alpha": _pil_png(np.dstack([rgb[:, :, 0], rgb[:, :, 1]])),
        "1-bit": _pil_png(Image.fromarray(rgb[:, :, 0] > 128)),
        "16-bit colour": _cv_png(rgb.astype(np.uint16) * 257),
        "not a PNG": b"GIF89a" + bytes(100),
        "empty": b"",
    }
    chunks = _chunks(_cv_png(rgb))
    ihdr = bytearray(chunks[0][1])
    ihdr[12] = 1  # Adam7 interlace flag
    others["interlaced header"] = _build([(b"IHDR", bytes(ihdr))] + chunks[1:])
    for name, data in others.items():
        assert decode_png(data) is None, name


def test_corrupt_or_truncated_files_give_none(rng):
    img = _image(rng, "rgb8", 50, 70)
    data = _cv_png(img, 9)
    for cut in (20, 40, len(data) // 2, len(data) - 13, len(data) - 1):
        assert decode_png(data[:cut]) is None, cut
    bad = bytearray(data)
    bad[len(bad) // 2] ^= 0xFF  # a flipped byte inside the compressed rows: inflate or Adler-32 fails
    assert decode_png(bytes(bad)) is None
    chunks = _chunks(data)
    ihdr = bytearray(chunks[0][1])
    ihdr[4:8] = (51).to_bytes(4, "big")  # one row more than the stream holds
    assert decode_png(_build([(b"IHDR", bytes(ihdr))] + chunks[1:])) is None
    ihdr[4:8] = (49).to_bytes(4, "big")  # one row fewer
    assert decode_png(_build([(b"IHDR", bytes(ihdr))] + chunks[1:])) is None
    idat = b"".join(p for k, p in chunks if k == b"IDAT")
    raw = zlib.decompress(idat)
    filt = bytearray(raw)
    filt[0] = 9  # a row filter type that does not exist: libspng refuses the rebuilt file
    stream = zlib.compress(bytes(filt))
    assert decode_png(_build([chunks[0], (b"IDAT", stream), (b"IEND", b"")])) is None
    # IDAT chunks split by another chunk are not a valid PNG
    half = len(idat) // 2
    assert decode_png(_build([chunks[0], (b"IDAT", idat[:half]), (b"tEXt", b"a\0b"), (b"IDAT", idat[half:]),
                              (b"IEND", b"")])) is None
    # ... while ancillary chunks before or after the IDATs are ignored, as OpenCV does
    ok = _build([chunks[0], (b"tEXt", b"a\0b"), (b"IDAT", idat[:half]), (b"IDAT", idat[half:]),
                 (b"tEXt", b"c\0d"), (b"IEND", b"")])
    assert np.array_equal(decode_png(ok), img)


def test_without_libdeflate_libspng_decodes_the_file_itself(rng, monkeypatch):
    imgs = [_image(rng, k, 33, 45) for k in ("rgb8", "grey8", "grey16")]
    monkeypatch.setattr(pngdecode, "_libdeflate", lambda: None)
    assert pngdecode.backend() == "libspng"
    for img in imgs:
        data = _cv_png(img, 6)
        assert np.array_equal(decode_png(data), img)
        assert decode_png(data[: len(data) // 2]) is None
    monkeypatch.setattr(pngdecode, "_spng", lambda: None)
    assert pngdecode.backend() == "none"
    assert decode_png(_cv_png(imgs[0])) is None
