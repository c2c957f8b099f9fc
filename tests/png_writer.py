"""A small PNG writer in NumPy for the tests: an encoder independent of libpng (which both
reads and writes PNGs in `jaxps.io`), so that "reads back exactly" compares two codecs.

Writes grey, grey+alpha, RGB and RGBA at bit depth 8 or 16, with any of the five row
filters (PNG spec §9, cycled over the rows) and optionally Adam7 interlacing (§8).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

_COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}
# Adam7 passes: (first row, first column, row step, column step).
_ADAM7 = [(0, 0, 8, 8), (0, 4, 8, 8), (4, 0, 8, 4), (0, 2, 4, 4), (2, 0, 4, 2), (0, 1, 2, 2),
          (1, 0, 2, 1)]


def _paeth(a, b, c):
    pa, pb, pc = np.abs(b - c), np.abs(a - c), np.abs(a + b - 2 * c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _filtered_rows(x: np.ndarray, filters) -> bytes:
    """``x (H, W, bpp)`` bytes as int16 -> the filtered scanlines, each led by its type."""
    h = x.shape[0]
    ft = np.resize(np.asarray(filters, np.int16).ravel(), h)[:, None, None]
    a = np.zeros_like(x)
    a[:, 1:] = x[:, :-1]
    b = np.zeros_like(x)
    b[1:] = x[:-1]
    c = np.zeros_like(x)
    c[1:, 1:] = x[:-1, :-1]
    pred = np.select([ft == 1, ft == 2, ft == 3, ft == 4], [a, b, (a + b) >> 1, _paeth(a, b, c)])
    f = ((x - pred) & 255).astype(np.uint8).reshape(h, -1)
    return np.concatenate([ft[:, 0].astype(np.uint8), f], axis=1).tobytes()


def write_png(array, *, filters=0, interlace: bool = False) -> bytes:
    """PNG bytes of a ``uint8``/``uint16`` ``(H, W)`` or ``(H, W, C)`` array, ``C`` in 1..4."""
    a = np.asarray(array)
    bit = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}[a.dtype]
    if a.ndim == 2:
        a = a[..., None]
    h, w, ch = a.shape
    x = np.ascontiguousarray(a.astype(">u2") if bit == 16 else a).view(np.uint8)
    x = x.reshape(h, w, ch * bit // 8).astype(np.int16)
    if interlace:
        passes = [x[r0::dr, c0::dc] for r0, c0, dr, dc in _ADAM7]
        raw = b"".join(_filtered_rows(p, filters) for p in passes if p.size)
    else:
        raw = _filtered_rows(x, filters)

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", w, h, bit, _COLOUR_TYPE[ch], 0, 0, int(interlace))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))
