"""Fast PNG decoding of the datasets' common files, outside the GIL: 8-bit RGB, 8-bit and 16-bit grey.

Two C libraries that ship inside wheels we depend on do the work, called through :mod:`ctypes` (which releases
the GIL for each call):

* **libdeflate** (exported by the ``deflate`` package's extension module) inflates the image's zlib stream, about
  twice as fast as zlib, and verifies its Adler-32 checksum;
* **libspng** (exported by ``pyspng``'s extension module) undoes the PNG row filters. It is handed an equivalent
  PNG: the same ``IHDR``, then one ``IDAT`` holding the inflated rows as *stored* (uncompressed) deflate blocks,
  so its own inflate is a copy. The checksums of that rebuilt file are not checked (libdeflate has checked the
  data).

The inflated rows and the rebuilt file go to two scratch buffers kept per thread and reused (they grow to the
largest image decoded on that thread, ~2 x 2.8 MB for a 1280 x 720 colour image), so that a frame does not pay
for fresh pages of memory each time: the page faults and unmapping of ~16 MB of temporary buffers per UW-IS
frame cost about as much as the inflate itself. Only the returned image is a new array.

On a 1280 x 720 UW-IS-style frame (quiet 2-core machine) this takes the colour image from ~14.5 ms (libspng alone)
to ~10 ms and the 16-bit depth image from ~10 ms to ~7 ms, and because nothing holds the GIL for long, the colour
and depth images of one frame decode in parallel on two threads (``UWISReader(decode_threads=2)``).

The pixels equal OpenCV's ``imread(IMREAD_UNCHANGED)`` (colour in R, G, B order) — ``tests/test_pngdecode.py``
compares them on files written by OpenCV and Pillow with every filter. :func:`decode_png` returns None for any
other file (palette, alpha, ``tRNS``, interlaced, 1/2/4-bit, 16-bit colour), for any file it cannot decode
(truncated, corrupt, over-long), and when a library is missing; the caller then decodes the file with OpenCV, which
reports the corruption in its usual words. Without libdeflate the original file goes to libspng unchanged (as
``pyspng.load`` does it: chunk CRCs ignored, Adler-32 checked), still outside the GIL.
"""

from __future__ import annotations

import ctypes
import functools
import struct
import threading
from typing import Any

import numpy as np

__all__ = ["decode_png", "backend"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_STORED_BLOCK = 65535                      # the largest stored deflate block
_MAX_CHUNK = 2 ** 31 - 1                   # PNG chunk length limit
_SPNG_CTX_IGNORE_ADLER32 = 1
_SPNG_CRC_USE = 2                          # ignore the CRC and use the chunk
_SPNG_FMT_RGB8 = 4
_SPNG_FMT_PNG = 256                        # the file's own format, host byte order (16-bit grey as OpenCV gives it)
_IEND = struct.pack(">I", 0) + b"IEND" + struct.pack(">I", 0xAE426082)


class _Ihdr(ctypes.Structure):
    _fields_ = [("width", ctypes.c_uint32), ("height", ctypes.c_uint32), ("bit_depth", ctypes.c_uint8),
                ("color_type", ctypes.c_uint8), ("compression_method", ctypes.c_uint8),
                ("filter_method", ctypes.c_uint8), ("interlace_method", ctypes.c_uint8)]


@functools.lru_cache(maxsize=1)
def _spng() -> Any:
    """libspng's C functions from pyspng's extension module (it exports them), typed for ctypes; None if pyspng is
    absent or its module does not export them."""
    try:
        import pyspng._pyspng_c as ext  # noqa: PLC0415
        lib = ctypes.CDLL(ext.__file__)
        vp, sz = ctypes.c_void_p, ctypes.c_size_t
        for name, res, args in (("spng_ctx_new", vp, [ctypes.c_int]), ("spng_ctx_free", None, [vp]),
                                ("spng_set_crc_action", ctypes.c_int, [vp, ctypes.c_int, ctypes.c_int]),
                                ("spng_set_png_buffer", ctypes.c_int, [vp, vp, sz]),
                                ("spng_get_ihdr", ctypes.c_int, [vp, ctypes.POINTER(_Ihdr)]),
                                ("spng_decoded_image_size", ctypes.c_int, [vp, ctypes.c_int, ctypes.POINTER(sz)]),
                                ("spng_decode_image", ctypes.c_int, [vp, vp, sz, ctypes.c_int, ctypes.c_int])):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
        return lib
    except (ImportError, OSError, AttributeError):
        return None


@functools.lru_cache(maxsize=1)
def _libdeflate() -> Any:
    """libdeflate's zlib decoder from the ``deflate`` package's extension module, typed for ctypes; None if absent."""
    try:
        import deflate._deflate as ext  # noqa: PLC0415
        lib = ctypes.CDLL(ext.__file__)
        vp, sz = ctypes.c_void_p, ctypes.c_size_t
        lib.libdeflate_alloc_decompressor.restype, lib.libdeflate_alloc_decompressor.argtypes = vp, []
        lib.libdeflate_free_decompressor.restype, lib.libdeflate_free_decompressor.argtypes = None, [vp]
        lib.libdeflate_zlib_decompress.restype = ctypes.c_int
        lib.libdeflate_zlib_decompress.argtypes = [vp, vp, sz, vp, sz, vp]
        return lib
    except (ImportError, OSError, AttributeError):
        return None


class _Scratch(threading.local):
    """Per-thread reusable uint8 buffers (module docstring): ``take(name, n)`` is a view of ``n`` bytes."""

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}

    def take(self, name: str, n: int) -> np.ndarray:
        buf = self.buffers.get(name)
        if buf is None or len(buf) < n:
            buf = self.buffers[name] = np.empty(n + n // 8, np.uint8)
        return buf[:n]


_SCRATCH = _Scratch()


def backend() -> str:
    """Which path :func:`decode_png` takes here: ``"libdeflate+libspng"``, ``"libspng"`` or ``"none"``."""
    if _spng() is None:
        return "none"
    return "libdeflate+libspng" if _libdeflate() is not None else "libspng"


def _layout(data: bytes) -> tuple[int, int, int, int, list[tuple[int, int]]] | None:
    """(width, height, bit depth, channels, (offset, length) of each IDAT payload) of a supported PNG, else None.
    Walks the chunk headers only; a chunk running past the end of the data, a missing IEND or non-consecutive
    IDATs give None."""
    if len(data) < 45 or not data.startswith(_SIGNATURE) or data[8:16] != b"\x00\x00\x00\x0dIHDR":
        return None
    width, height, depth, ctype, comp, filt, interlace = struct.unpack(">IIBBBBB", data[16:29])
    channels = {0: 1, 2: 3}.get(ctype)
    if channels is None or depth not in ((8, 16) if ctype == 0 else (8,)) or comp or filt or interlace:
        return None
    if width == 0 or height == 0:
        return None
    idat: list[tuple[int, int]] = []
    pos, n_data, after_idat = 33, len(data), False
    while True:
        if pos + 12 > n_data:
            return None                    # truncated before IEND
        n = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        if pos + 12 + n > n_data:
            return None
        if kind == b"IDAT":
            if after_idat:
                return None
            idat.append((pos + 8, n))
        elif kind == b"IEND":
            break
        else:
            if kind == b"tRNS":
                return None                # OpenCV adds an alpha channel
            after_idat = after_idat or bool(idat)
        pos += 12 + n
    return (width, height, depth, channels, idat) if idat else None


def _stored_png(header: bytes, raw: np.ndarray) -> np.ndarray | None:
    """The bytes (a uint8 scratch view) of a PNG with ``header`` (signature + IHDR chunk) and ``raw`` (the filtered
    rows, uint8) in stored deflate blocks. The rows are copied by NumPy, which releases the GIL for the copy."""
    n = len(raw)
    full, last = divmod(n, _STORED_BLOCK)
    blocks = full + (last > 0)
    length = 2 + n + 5 * blocks + 4
    if length > _MAX_CHUNK:
        return None
    head = header + struct.pack(">I", length) + b"IDAT\x78\x01"
    out = _SCRATCH.take("png", len(head) + length - 2 + 4 + len(_IEND))
    out[:len(head)] = np.frombuffer(head, np.uint8)
    pos = len(head)
    if full:
        body = out[pos:pos + full * (5 + _STORED_BLOCK)].reshape(full, 5 + _STORED_BLOCK)
        body[:, :5] = np.frombuffer(struct.pack("<BHH", 0, _STORED_BLOCK, 0), np.uint8)
        body[:, 5:] = raw[:full * _STORED_BLOCK].reshape(full, _STORED_BLOCK)
        body[-1, 0] = last == 0            # BFINAL on the last block
        pos += full * (5 + _STORED_BLOCK)
    if last:
        out[pos:pos + 5] = np.frombuffer(struct.pack("<BHH", 1, last, last ^ 0xFFFF), np.uint8)
        out[pos + 5:pos + 5 + last] = raw[full * _STORED_BLOCK:]
        pos += 5 + last
    out[pos:pos + 8] = 0                   # Adler-32 and CRC: not checked (see the module docstring)
    out[pos + 8:] = np.frombuffer(_IEND, np.uint8)
    return out


def _spng_decode(lib: Any, png: bytes | np.ndarray, shape: tuple[int, ...], dtype: type, fmt: int, flags: int
                 ) -> np.ndarray | None:
    """libspng's decode of the PNG bytes ``png`` into a new (``shape``, ``dtype``) array, or None on any error."""
    ctx = lib.spng_ctx_new(flags)
    if not ctx:
        return None
    try:
        out = np.empty(shape, dtype)
        size = ctypes.c_size_t(0)
        ihdr = _Ihdr()
        buf = png.ctypes.data if isinstance(png, np.ndarray) else png
        if (lib.spng_set_crc_action(ctx, _SPNG_CRC_USE, _SPNG_CRC_USE)
                or lib.spng_set_png_buffer(ctx, buf, len(png))
                or lib.spng_get_ihdr(ctx, ctypes.byref(ihdr))
                or (ihdr.height, ihdr.width) != shape[:2]
                or lib.spng_decoded_image_size(ctx, fmt, ctypes.byref(size))
                or size.value != out.nbytes
                or lib.spng_decode_image(ctx, out.ctypes.data, out.nbytes, fmt, 0)):
            return None
        return out
    finally:
        lib.spng_ctx_free(ctx)


def _inflate(lib: Any, data: bytes, idat: list[tuple[int, int]], size: int) -> np.ndarray | None:
    """The zlib stream of the IDAT payloads inflated by libdeflate into a scratch view of exactly ``size`` bytes
    (Adler-32 checked), or None when the stream is corrupt or inflates to another size."""
    src = np.frombuffer(data, np.uint8)
    if len(idat) == 1:
        stream = src[idat[0][0]:idat[0][0] + idat[0][1]]
    else:                                  # libpng writes 8 KiB IDAT chunks: joined in a scratch buffer
        stream = _SCRATCH.take("idat", sum(n for _, n in idat))
        pos = 0
        for off, n in idat:
            stream[pos:pos + n] = src[off:off + n]
            pos += n
    raw = _SCRATCH.take("raw", size)
    dec = lib.libdeflate_alloc_decompressor()
    if not dec:
        return None
    try:  # a NULL actual-size pointer: success only when the stream fills exactly ``size`` bytes
        rc = lib.libdeflate_zlib_decompress(dec, stream.ctypes.data, len(stream), raw.ctypes.data, size, None)
    finally:
        lib.libdeflate_free_decompressor(dec)
    return raw if rc == 0 else None


def decode_png(data: bytes) -> np.ndarray | None:
    """The pixels of a PNG file's bytes as OpenCV's ``IMREAD_UNCHANGED`` gives them, but colour in R, G, B order:
    (H, W, 3) uint8 for 8-bit RGB, (H, W) uint8 / uint16 for 8-bit / 16-bit grey; None for any other or any
    undecodable file, or without libspng (module docstring)."""
    lib = _spng()
    if lib is None:
        return None
    layout = _layout(data)
    if layout is None:
        return None
    width, height, depth, channels, idat = layout
    shape: tuple[int, ...] = (height, width, 3) if channels == 3 else (height, width)
    dtype = np.uint16 if depth == 16 else np.uint8
    fmt = _SPNG_FMT_RGB8 if channels == 3 else _SPNG_FMT_PNG
    inflate = _libdeflate()
    if inflate is None:
        return _spng_decode(lib, data, shape, dtype, fmt, 0)
    raw = _inflate(inflate, data, idat, height * (1 + width * channels * depth // 8))
    if raw is None:
        return None
    png = _stored_png(bytes(data[:33]), raw)
    return None if png is None else _spng_decode(lib, png, shape, dtype, fmt, _SPNG_CTX_IGNORE_ADLER32)
