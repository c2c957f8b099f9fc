r"""A small, exact PNG codec in NumPy (bit depth 8 and 16, non-interlaced).

Why it exists: Pillow reads 16-bit RGB and RGBA PNGs (DiLiGenT's image format) into its 8-bit
``RGB``/``RGBA`` modes, silently dropping the low byte of every sample. Photometric stereo needs
the full 16 bits, so `jaxps.io` decodes 16-bit colour PNGs here (and grey PNGs too when Pillow is
not installed). The encoder writes the 16-bit colour PNGs Pillow cannot write.

Supported: colour types 0 (grey), 2 (RGB), 4 (grey + alpha), 6 (RGBA) at bit depth 8 or 16,
interlace method 0, all five row filters (None, Sub, Up, Average, Paeth; PNG spec §9).
Not supported (the caller falls back to Pillow or raises `DataError`): palette images, bit
depths 1/2/4 and Adam7 interlacing. Ancillary chunks (gamma, sBIT, text, ...) are ignored;
every chunk's CRC is checked.

Filter reversal: Sub/Average/Paeth make each byte depend on the one ``bpp`` bytes to its left,
so a row cannot be undone in one vector operation. Rows using only None/Sub/Up are undone row by
row (Sub is a cumulative sum modulo 256). Otherwise the image is decoded along anti-diagonals
``row + col = d``: a pixel needs only its left, upper and upper-left neighbours, all on the two
previous diagonals, so each diagonal is one vector step (``H + W - 1`` steps in all). The image is
stored *skewed* (pixel ``(r, c)`` at column ``r + c``) so that a diagonal is a plain slice.
"""

from __future__ import annotations

import os
import struct
import zlib
from typing import NamedTuple

import numpy as np

from ._errors import DataError

__all__ = ["PNGHeader", "png_header", "decode_png", "encode_png"]

SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: samples per pixel of each PNG colour type (3 = palette, not decoded here)
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}
_COLOUR_TYPE = {v: k for k, v in _CHANNELS.items()}


class PNGHeader(NamedTuple):
    width: int
    height: int
    bit_depth: int
    colour_type: int
    interlace: int


def _fix_resave(what: str) -> str:
    return f"re-save the image as a non-interlaced 8- or 16-bit PNG ({what})"


def _iter_chunks(data: bytes, path):
    """Yield ``(type, body)`` for each chunk, checking lengths and CRCs, up to IEND."""
    pos = len(SIGNATURE)
    n = len(data)
    while pos + 8 <= n:
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        ctype = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > n:
            raise DataError(
                path,
                f"PNG file is truncated (chunk {ctype!r} needs {length} bytes)",
                "the file was cut off; copy or export it again",
            )
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[end - 4 : end])
        if zlib.crc32(ctype + body) & 0xFFFFFFFF != crc:
            raise DataError(
                path,
                f"PNG file is corrupt (CRC mismatch in chunk {ctype!r})",
                "the file is damaged; copy or export it again",
            )
        yield ctype, body
        if ctype == b"IEND":
            return
        pos = end
    raise DataError(path, "PNG file is truncated (no IEND chunk)", "copy or export it again")


def png_header(data: bytes, path=None) -> PNGHeader:
    """Parse the signature and IHDR chunk of PNG ``data`` (raises `DataError` if not a PNG)."""
    if data[:8] != SIGNATURE:
        raise DataError(path, "is not a PNG file (bad signature)", "check the file or its name")
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise DataError(path, "PNG file is truncated or has no IHDR chunk", "export it again")
    w, h, bit, ctype, _comp, _filt, inter = struct.unpack(">IIBBBBB", data[16:29])
    if w == 0 or h == 0:
        raise DataError(path, f"PNG has an empty size {w}x{h}", "export the image again")
    return PNGHeader(w, h, bit, ctype, inter)


def _paeth(a, b, c):
    pa = np.abs(b - c)
    pb = np.abs(a - c)
    pc = np.abs(a + b - 2 * c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _predict(t, a, b, c):
    """Filter predictor per row type ``t`` (broadcast) from left ``a``, up ``b``, up-left ``c``."""
    return np.select(
        [t == 1, t == 2, t == 3, t == 4], [a, b, (a + b) >> 1, _paeth(a, b, c)], default=0
    )


def _unfilter(ft: np.ndarray, filt: np.ndarray) -> np.ndarray:
    """Undo the row filters. ``ft``: (H,) filter types; ``filt``: (H, W, bpp) uint8."""
    h, w, bpp = filt.shape
    if np.all(ft <= 2):
        out = np.empty_like(filt)
        prev = np.zeros((w, bpp), np.uint8)
        for r in range(h):
            row = filt[r]
            if ft[r] == 1:
                row = np.cumsum(row, axis=0, dtype=np.uint8)  # wraps modulo 256
            elif ft[r] == 2:
                row = row + prev  # uint8 array arithmetic wraps modulo 256
            out[r] = row
            prev = out[r]
        return out
    # Anti-diagonal wavefront on a skewed, zero-padded layout: T[i, i + j] = P[i, j], where P is
    # the image padded with one zero row on top and one zero column on the left (the PNG rule:
    # bytes left of the row start and above the first row are 0). Pixel (r, c) sits at
    # T[r + 1, r + c + 2]; its left/up/up-left neighbours at T[r+1, D-1], T[r, D-1], T[r, D-2].
    rr, cc = np.mgrid[0:h, 0:w]
    raw = np.zeros((h + 1, h + w + 2, bpp), np.int16)
    raw[rr + 1, rr + cc + 2] = filt
    tt = np.zeros((h + 1, h + w + 2, bpp), np.int16)
    ftp = np.zeros((h + 1, 1), np.int16)
    ftp[1:, 0] = ft
    for d in range(h + w - 1):
        col = d + 2
        i0 = max(0, d - w + 1) + 1
        i1 = min(h - 1, d) + 2
        a = tt[i0:i1, col - 1]
        b = tt[i0 - 1 : i1 - 1, col - 1]
        c = tt[i0 - 1 : i1 - 1, col - 2]
        tt[i0:i1, col] = (raw[i0:i1, col] + _predict(ftp[i0:i1], a, b, c)) & 255
    return tt[rr + 1, rr + cc + 2].astype(np.uint8)


def decode_png(data: bytes, path=None) -> np.ndarray:
    """Decode PNG ``data`` exactly.

    **Returns:** ``uint8`` or ``uint16`` array of shape ``(H, W)`` (grey) or ``(H, W, C)``
    (``C`` = 2 grey+alpha, 3 RGB, 4 RGBA); samples as stored, alpha included.

    **Raises** `DataError` (naming ``path``) for anything malformed or unsupported.
    """
    hdr = png_header(data, path)
    if hdr.colour_type not in _CHANNELS or hdr.bit_depth not in (8, 16):
        raise DataError(
            path,
            f"PNG colour type {hdr.colour_type} at bit depth {hdr.bit_depth} is not supported "
            "by the built-in decoder",
            "install Pillow or " + _fix_resave("grey, RGB or RGBA"),
        )
    if hdr.interlace != 0:
        raise DataError(
            path,
            f"interlaced (Adam7) {hdr.bit_depth}-bit PNG is not supported",
            _fix_resave("interlacing off"),
        )
    idat = [body for ctype, body in _iter_chunks(data, path) if ctype == b"IDAT"]
    if not idat:
        raise DataError(path, "PNG has no image data (no IDAT chunk)", "export it again")
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as e:
        raise DataError(path, f"PNG image data is corrupt ({e})", "export it again") from None
    ch = _CHANNELS[hdr.colour_type]
    bpp = ch * hdr.bit_depth // 8
    h, w = hdr.height, hdr.width
    stride = 1 + w * bpp
    if len(raw) < h * stride:
        raise DataError(
            path,
            f"PNG image data is too short ({len(raw)} bytes for {w}x{h}x{ch} at "
            f"{hdr.bit_depth} bit, need {h * stride})",
            "the file is damaged; export it again",
        )
    rows = np.frombuffer(raw, np.uint8, count=h * stride).reshape(h, stride)
    ft = rows[:, 0]
    if np.any(ft > 4):
        bad = int(np.argmax(ft > 4))
        raise DataError(
            path, f"PNG row {bad} has invalid filter type {int(ft[bad])}", "export it again"
        )
    pix = _unfilter(ft, rows[:, 1:].reshape(h, w, bpp))
    if hdr.bit_depth == 16:
        out = np.ascontiguousarray(pix).reshape(h, w * bpp).view(">u2").astype(np.uint16)
    else:
        out = pix
    out = out.reshape(h, w, ch)
    return out[..., 0] if ch == 1 else out


def encode_png(array, *, filter_type=0, compression: int = 6) -> bytes:
    """Encode a ``uint8``/``uint16`` image as PNG bytes (8/16 bit, non-interlaced).

    **Arguments:**

    - ``array``: ``(H, W)`` grey or ``(H, W, C)`` with ``C`` = 1, 2 (grey+alpha), 3 (RGB),
      4 (RGBA); ``uint8`` gives bit depth 8, ``uint16`` bit depth 16.
    - ``filter_type``: PNG row filter 0–4 (None, Sub, Up, Average, Paeth), or a sequence of them
      cycled over the rows (to exercise decoders).
    - ``compression``: zlib level 0–9.

    **Returns:** the file content as ``bytes``.
    """
    a = np.asarray(array)
    if a.dtype == np.uint8:
        bit = 8
    elif a.dtype == np.uint16:
        bit = 16
    else:
        raise ValueError(f"encode_png: array must be uint8 or uint16, got {a.dtype}")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in _COLOUR_TYPE or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(
            f"encode_png: array must have shape (H, W) or (H, W, C) with C in 1..4, got "
            f"{np.shape(array)}"
        )
    h, w, ch = a.shape
    ft = np.resize(np.asarray(filter_type, dtype=np.int16).ravel(), h)
    if np.any((ft < 0) | (ft > 4)):
        raise ValueError(f"encode_png: filter types must be 0..4, got {filter_type!r}")
    be = a.astype(">u2") if bit == 16 else a
    x = np.ascontiguousarray(be).view(np.uint8).reshape(h, w, ch * bit // 8).astype(np.int16)
    left = np.zeros_like(x)
    left[:, 1:] = x[:, :-1]
    up = np.zeros_like(x)
    up[1:] = x[:-1]
    upleft = np.zeros_like(x)
    upleft[1:, 1:] = x[:-1, :-1]
    filt = ((x - _predict(ft[:, None, None], left, up, upleft)) & 255).astype(np.uint8)
    rows = np.concatenate([ft.astype(np.uint8)[:, None], filt.reshape(h, -1)], axis=1)

    def chunk(ctype: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(ctype + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + ctype + body + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", w, h, bit, _COLOUR_TYPE[ch], 0, 0, 0)
    return (
        SIGNATURE
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), compression))
        + chunk(b"IEND", b"")
    )


def read_png_file(path: str | os.PathLike) -> tuple[bytes, PNGHeader]:
    """Read a file's bytes and PNG header (raises `DataError` if missing/unreadable/not PNG)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise DataError(path, "file not found", "check the path and the file name") from None
    except OSError as e:
        raise DataError(
            path, f"cannot read file ({e.strerror or e})", "check permissions"
        ) from None
    return data, png_header(data, path)
