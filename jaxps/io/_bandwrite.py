r"""Writing result maps larger than memory, row band by row band.

- `NpyRows`: an ``.npy`` file written (and read back) by rows at their place in the file,
  with plain ``pwrite``/``readinto`` — the file holds what ``np.save`` of the whole array
  would, but only the band being written is in memory. (A memory map would do the same with
  fewer lines, but every page it writes stays resident until the map is closed: writing a
  300 MB normal map through ``np.lib.format.open_memmap`` leaves 300 MB in the RSS.)
- `PngRows`: a PNG encoded as its rows arrive (one zlib stream in one IDAT chunk, filter
  None; libpng, behind `jaxps.io._writers.encode_png`, takes the whole image at once): the
  same pixels as `encode_png`, not the same bytes (libpng chooses its row filters).
- `write_mesh_rows`: the mesh of `jaxps.integrate.write_mesh` (binary PLY, same bytes)
  from depth and mask bands, without the whole vertex and face arrays (25 million
  vertices: 2 GB of them).
- `summarise`: the statistics `write_results` computes (``_summary_of``) from values
  collected band by band.

Every writer writes into a path the caller gets from `OutputDir.path_for`, so the outputs
stay all-or-nothing.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable, Iterator

import numpy as np

__all__ = ["NpyRows", "PngRows", "write_mesh_rows", "read_npy_rows"]


class NpyRows:
    """An ``.npy`` file of ``shape`` and ``dtype`` written by row ranges (module docs).

    ```python
    with NpyRows(path, (H, W, 3), np.float32) as f:
        f.write(r0, band)          # rows r0 : r0 + len(band), any order
    ```
    Rows never written read as zeros (the file is created at full size, sparse)."""

    def __init__(self, path: str | os.PathLike, shape: tuple[int, ...], dtype):
        self.path = os.fspath(path)
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                  "shape": self.shape}
        self._f = open(self.path, "xb")  # noqa: SIM115 - closed by close()/__exit__
        np.lib.format.write_array_header_1_0(self._f, header) if _fits_v1(header) else \
            np.lib.format.write_array_header_2_0(self._f, header)
        self.offset = self._f.tell()
        self.row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self._f.truncate(self.offset + self.row_bytes * self.shape[0])

    def write(self, r0: int, rows) -> None:
        a = np.ascontiguousarray(rows, dtype=self.dtype)
        if a.shape[1:] != self.shape[1:] or not 0 <= r0 <= self.shape[0] - a.shape[0]:
            raise ValueError(f"NpyRows: rows {a.shape} at {r0} do not fit {self.shape}")
        os.pwrite(self._f.fileno(), memoryview(a).cast("B"), self.offset + r0 * self.row_bytes)

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()

    def __enter__(self) -> NpyRows:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fits_v1(header) -> bool:
    import io

    buf = io.BytesIO()
    try:
        np.lib.format.write_array_header_1_0(buf, header)
    except ValueError:
        return False
    return True


def read_npy_rows(path: str | os.PathLike, r0: int, r1: int) -> np.ndarray:
    """Rows ``r0:r1`` of a C-order ``.npy`` file, read into a fresh array (no memory map)."""
    from ._bands import npy_layout

    offset, shape, dtype, fortran = npy_layout(path)
    if fortran:
        raise ValueError(f"read_npy_rows: {path} is in Fortran order")
    r1 = min(r1, shape[0])
    out = np.empty((r1 - r0,) + shape[1:], dtype)
    row = out[0].nbytes if r1 > r0 else 0
    with open(path, "rb") as f:
        f.seek(offset + r0 * row)
        f.readinto(memoryview(out).cast("B"))
    return out


def npy_bands(path, band_rows: int) -> Iterator[tuple[int, np.ndarray]]:
    """``(r0, rows)`` of an ``.npy`` file, ``band_rows`` at a time, top to bottom."""
    from ._bands import npy_layout

    h = npy_layout(path)[1][0]
    for r0 in range(0, h, band_rows):
        yield r0, read_npy_rows(path, r0, r0 + band_rows)


class PngRows:
    """A PNG file encoded from row bands (module docs): ``uint8``/``uint16`` rows of
    ``(W[, C])`` samples, ``C`` in 1..4, top to bottom. The compressed rows go into one IDAT
    chunk (its length patched at the end); decodes to the pixels `encode_png` would write."""

    _TYPES = {1: 0, 2: 4, 3: 2, 4: 6}
    _MAX_CHUNK = 2**31 - 1  # PNG's chunk length limit

    def __init__(self, path: str | os.PathLike, height: int, width: int, channels: int,
                 dtype, *, compression: int = 6):
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.uint8, np.uint16) or channels not in self._TYPES:
            raise ValueError(f"PngRows: uint8/uint16 with 1-4 channels, got {dtype}, {channels}")
        self.height, self.width, self.channels = height, width, channels
        self._rows = 0
        self._f = open(path, "xb")  # noqa: SIM115 - closed by close()
        self._z = zlib.compressobj(compression)
        bit = 8 * self.dtype.itemsize
        self._f.write(b"\x89PNG\r\n\x1a\n")
        self._chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bit,
                                         self._TYPES[channels], 0, 0, 0))
        self._idat_at = None

    def _chunk(self, ctype: bytes, body: bytes) -> None:
        crc = zlib.crc32(ctype + body) & 0xFFFFFFFF
        self._f.write(struct.pack(">I", len(body)) + ctype + body + struct.pack(">I", crc))

    def _idat(self, data: bytes) -> None:
        """Append compressed bytes to the open IDAT chunk (opening or, at PNG's length
        limit, starting another one)."""
        while data:
            if self._idat_at is None:
                self._idat_at = self._f.tell()
                self._idat_len, self._crc = 0, zlib.crc32(b"IDAT")
                self._f.write(b"\0\0\0\0IDAT")
            part = data[: self._MAX_CHUNK - self._idat_len]
            self._f.write(part)
            self._crc = zlib.crc32(part, self._crc)
            self._idat_len += len(part)
            data = data[len(part):]
            if self._idat_len == self._MAX_CHUNK:
                self._end_idat()

    def _end_idat(self) -> None:
        if self._idat_at is None:
            return
        self._f.write(struct.pack(">I", self._crc & 0xFFFFFFFF))
        end = self._f.tell()
        self._f.seek(self._idat_at)
        self._f.write(struct.pack(">I", self._idat_len))
        self._f.seek(end)
        self._idat_at = None

    def write(self, rows: np.ndarray) -> None:
        a = np.asarray(rows)
        a = a.reshape(a.shape[0], self.width, self.channels)
        if a.dtype != self.dtype:
            raise ValueError(f"PngRows: rows of {a.dtype}, the file is {self.dtype}")
        be = a.astype(">u2") if self.dtype == np.uint16 else a
        raw = np.zeros((a.shape[0], 1 + a.shape[1] * a.shape[2] * self.dtype.itemsize),
                       np.uint8)  # filter byte 0 (None) per row
        raw[:, 1:] = np.ascontiguousarray(be).view(np.uint8).reshape(a.shape[0], -1)
        self._idat(self._z.compress(raw.tobytes()))
        self._rows += a.shape[0]

    def close(self) -> None:
        if self._f.closed:
            return
        if self._rows != self.height:
            self._f.close()
            raise ValueError(f"PngRows: {self._rows} rows written of {self.height}")
        self._idat(self._z.flush())
        self._end_idat()
        self._chunk(b"IEND", b"")
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()

    def abort(self) -> None:
        self._f.close()


def write_png_bands(path, bands: Iterator[np.ndarray], height: int, width: int) -> None:
    """A PNG from consecutive ``(rows, W[, C])`` integer bands (`PngRows`)."""
    png = None
    try:
        for b in bands:
            if png is None:
                png = PngRows(path, height, width, 1 if b.ndim == 2 else b.shape[-1], b.dtype)
            png.write(b)
        png.close()
    except BaseException:
        if png is not None:
            png.abort()
        raise


# ---------------------------------------------------------------------------------------------
# the mesh of write_mesh, band by band

_COMMENT = "jaxps depth mesh; frame: x right (columns), y up (against rows), z towards the camera"


def write_mesh_rows(path, valid_rows: Callable[[int, int], tuple[np.ndarray, np.ndarray]],
                    shape: tuple[int, int], *, dx: float = 1.0, dy: float = 1.0,
                    band_rows: int = 256, colors: Callable | None = None) -> None:
    """Binary PLY of `jaxps.integrate.write_mesh` (``normals=None``, ``points=None``),
    from bands: ``valid_rows(r0, r1)`` returns ``(depth, valid)`` rows ``r0:r1``
    (float64-convertible depth, bool validity = inside the mask and finite); ``colors(r0,
    r1)`` optional ``(rows, W, 3)`` uint8 vertex colours. The same bytes as `write_mesh`,
    whose face order is: the first triangle of every full 2×2 block, then the second of
    every full block, then the triangle of every block with one corner missing (row-major
    blocks each time) — so the faces are streamed in three passes over the bands."""
    h, w = shape
    bands = [(r0, min(h, r0 + band_rows)) for r0 in range(0, h, band_rows)]
    # pass 0: vertex numbers (the count before each band) and the face counts
    starts, n_vert = [], 0
    n4 = n3 = 0
    for r0, r1 in bands:
        starts.append(n_vert)
        n_vert += int(np.count_nonzero(valid_rows(r0, r1)[1]))
    for quad in _quad_bands(valid_rows, bands, starts, w):
        ok = quad >= 0
        nok = ok.sum(axis=1)
        n4 += int(np.count_nonzero(nok == 4))
        n3 += int(np.count_nonzero(nok == 3))
    props = ["x", "y", "z"]
    header = ["ply", "format binary_little_endian 1.0", f"comment {_COMMENT}",
              f"element vertex {n_vert}"] + [f"property float {n}" for n in props]
    if colors is not None:
        header += [f"property uchar {n}" for n in ("red", "green", "blue")]
    header += [f"element face {2 * n4 + n3}", "property list uchar int vertex_indices",
               "end_header"]
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    with open(path, "xb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        for r0, r1 in bands:
            d, v = valid_rows(r0, r1)
            rows, cols = np.nonzero(v)
            rows = rows + r0
            verts = np.stack([(cols - (w - 1) / 2) * dx, ((h - 1) / 2 - rows) * dy,
                              np.asarray(d, np.float64)[rows - r0, cols]], axis=1)
            vdata = np.ascontiguousarray(verts, dtype="<f4")
            if colors is None:
                f.write(vdata.tobytes())
            else:
                fields = [(f"v{i}", "<f4") for i in range(3)] + [("rgb", "u1", (3,))]
                rec = np.empty(len(vdata), dtype=np.dtype(fields))
                for i in range(3):
                    rec[f"v{i}"] = vdata[:, i]
                rec["rgb"] = colors(r0, r1)[rows - r0, cols]
                f.write(rec.tobytes())
        for part in ("first", "second", "three"):
            for quad in _quad_bands(valid_rows, bands, starts, w):
                ok = quad >= 0
                nok = ok.sum(axis=1)
                if part == "three":
                    tri = quad[nok == 3][ok[nok == 3]].reshape(-1, 3)
                else:
                    full = quad[nok == 4]
                    tri = full[:, [0, 1, 2]] if part == "first" else full[:, [0, 2, 3]]
                fa = np.empty(len(tri), dtype=fdt)
                fa["n"] = 3
                fa["i"] = tri
                f.write(fa.tobytes())
        f.flush()
        os.fsync(f.fileno())


def _quad_bands(valid_rows, bands, starts, w) -> Iterator[np.ndarray]:
    """The ``(blocks, 4)`` corner vertex numbers (a, d, e, b; -1 invalid) of the 2×2 blocks
    whose top row lies in each band, band by band (`jaxps.integrate._mesh._faces`)."""
    h = bands[-1][1]
    for (r0, r1), start in zip(bands, starts):
        top = min(r1, h - 1)  # blocks with top row r0..top-1
        if top <= r0:
            continue
        v = valid_rows(r0, top + 1)[1]  # one row more: the blocks' bottom rows
        index = np.full(v.shape, -1, np.int64)
        index[v] = start + np.arange(np.count_nonzero(v))
        a = index[:-1, :-1].ravel()
        d = index[1:, :-1].ravel()
        e = index[1:, 1:].ravel()
        b = index[:-1, 1:].ravel()
        yield np.stack([a, d, e, b], axis=1)
