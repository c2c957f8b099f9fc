r"""Image stacks larger than memory, read in row bands: `open_stack` and `BandedStack`.

`load_images` returns the whole ``(K, H, W[, C])`` float32 stack (a 5000² stack of 8 grey
images: 0.8 GB, plus the decoder's temporaries). `open_stack` takes the same sources and
rules (the module docs of `jaxps.io._images`) but keeps the samples on disk, one
**frame** per image:

- ``.npy`` files and stacks, and uncompressed contiguous TIFF files and stacks, are read in
  place: a frame is a byte range of the file (what ``np.load(mmap_mode="r")`` and
  ``tifffile.memmap`` would map); nothing is copied;
- any other file (PNG: its codecs decode whole frames; compressed or tiled TIFF) is decoded
  **once**, by the same per-file reader `load_images` uses, into a float32 ``.npy`` frame in
  a scratch directory (`open_stack`'s ``scratch``), one frame in memory at a time.

`BandedStack.rows` then reads rows ``r0:r1`` of every frame and applies the scaling of
`load_images` (8-bit / 255, 16-bit / 65535, floats as stored) and the band transforms
added with `BandedStack.map` (`linearize`, `divide_intensities`, `to_grey`: per-pixel
operations, so a band gives the rows of the whole-stack result exactly).

**Why reads and not memory maps.** Pages of a mapped file that were touched count in the
process's resident memory (RSS) for as long as the mapping lives; reading a 0.8 GB stack
through ``np.memmap`` leaves 0.8 GB resident. Rows are read with ``readinto`` into fresh
arrays, so only the band in use is resident.

Differences from `load_images`: a NaN in a float file is reported with the count of its
band, not of the whole file.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

from ._errors import DataError
from ._images import (
    MixedFormatWarning,
    _check_exists,
    _describe,
    _kind,
    _list_dir,
    _read_npy,
    _read_one,
    _scale,
    to_grey,
)

__all__ = ["BandedStack", "open_stack", "stack_shape", "npy_layout"]

#: PNG colour type -> channels after `load_images`' rules (alpha dropped, palette -> RGB).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 1, 6: 3}


@dataclasses.dataclass(frozen=True)
class _Frame:
    """One image on disk: rows of ``shape[1:]`` samples of ``dtype`` from byte ``offset``
    of ``path`` (C order); ``origin`` is the user's file (messages, the scaling rule)."""

    path: Path
    offset: int
    dtype: np.dtype
    shape: tuple[int, ...]  # (H, W) or (H, W, C)
    origin: Path
    kind: np.dtype  # the sample type the user's file stores (mixed-format warning)

    def read(self, r0: int, r1: int) -> np.ndarray:
        row = int(np.prod(self.shape[1:])) * self.dtype.itemsize
        out = np.empty((r1 - r0,) + self.shape[1:], self.dtype)
        with open(self.path, "rb") as f:
            f.seek(self.offset + r0 * row)
            if f.readinto(memoryview(out).cast("B")) != out.nbytes:
                raise DataError(self.origin, "is shorter than its header says",
                                "the file is truncated; write it again")
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class BandedStack:
    """A ``(K, H, W)`` or ``(K, H, W, C)`` float image stack on disk, read by row bands
    (module docs). Made by `open_stack`."""

    frames: tuple[_Frame, ...]
    dtype: np.dtype = np.dtype(np.float32)
    transforms: tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], ...] = ()
    channels: int | None = None  # after the transforms (None: as stored)

    @property
    def shape(self) -> tuple[int, ...]:
        s = self.frames[0].shape
        c = s[2] if len(s) == 3 else None
        c = c if self.channels is None else (self.channels or None)
        return (len(self.frames),) + s[:2] + (() if c is None else (c,))

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return len(self.frames)

    def map(self, fn: Callable[[np.ndarray, np.ndarray], np.ndarray], *,
            grey: bool = False) -> BandedStack:
        """The stack with ``fn(band, images)`` applied to every band ``(k, rows, W[, C])``
        after the earlier transforms, ``images (k,)`` the indices of the band's images (all
        of them, or one); ``fn`` must act on each pixel alone (``grey=True``: it drops the
        channel axis). E.g. ``stack.map(lambda a, i: divide_intensities(a, e[i]))``."""
        return dataclasses.replace(self, transforms=self.transforms + (fn,),
                                   channels=0 if grey else self.channels)

    def map_raw(self, fn: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> BandedStack:
        """As `map`, but ``fn`` acts on the bands as read, before the earlier transforms
        (e.g. marking clipped sensor values before the intensities are divided out)."""
        return dataclasses.replace(self, transforms=(fn,) + self.transforms)

    def as_read(self) -> BandedStack:
        """The stack without its transforms: the values as read (`load_images`' scaling)."""
        return dataclasses.replace(self, transforms=(), channels=None)

    def grey(self) -> BandedStack:
        """`to_grey` of a colour stack (itself for a grey one)."""
        return self.map(lambda a, _: to_grey(a), grey=True) if self.ndim == 4 else self

    def rows(self, r0: int, r1: int, images=None) -> np.ndarray:
        """``(K, r1 - r0, W[, C])``: rows ``r0:r1`` of the stack as `load_images` and the
        transforms would give them (``images``: only these image indices)."""
        images = np.arange(len(self.frames)) if images is None else np.asarray(images)
        out = None
        for j, k in enumerate(images):
            fr = self.frames[k]
            a = _scale(fr.read(r0, r1), fr.origin, self.dtype)
            if out is None:
                out = np.empty((images.size,) + a.shape, a.dtype)
            out[j] = a
        for fn in self.transforms:
            out = fn(out, images)
        return out

    def bands(self, band_rows: int) -> Iterator[tuple[int, np.ndarray]]:
        """``(r0, rows(r0, r0 + band_rows))`` from the top to the bottom."""
        h = self.shape[1]
        for r0 in range(0, h, band_rows):
            yield r0, self.rows(r0, min(h, r0 + band_rows))

    def frame_rows(self, k: int, rows: np.ndarray) -> np.ndarray:
        """``(len(rows), W[, C])``: the given rows (ascending, repeats allowed) of image
        ``k``; contiguous runs are read together."""
        rows = np.asarray(rows)
        parts, start = [], 0
        for stop in list(np.flatnonzero(np.diff(rows) > 1) + 1) + [rows.size]:
            run = rows[start:stop]
            band = self.rows(int(run[0]), int(run[-1]) + 1, images=[k])[0]
            parts.append(band[run - run[0]])
            start = stop
        return np.concatenate(parts, axis=0)


def npy_layout(path: str | os.PathLike) -> tuple[int, tuple[int, ...], np.dtype, bool]:
    """``(offset, shape, dtype, fortran)`` of an ``.npy`` file, from its header only."""
    m = _read_npy(Path(path), mmap_mode="r")
    out = (int(m.offset), tuple(m.shape), m.dtype, bool(m.flags.f_contiguous and m.ndim > 1
                                                        and not m.flags.c_contiguous))
    m._mmap.close()  # noqa: SLF001 - numpy keeps the map open otherwise
    return out


def _tiff_layout(path: Path):
    """``(offset, shape, dtype, axes)`` of a TIFF file's first series when its samples are
    stored uncompressed and contiguous with any sample axis last (else ``None``), and the
    series' shape with its sample axis last."""
    try:
        import tifffile
    except ImportError:
        raise DataError(
            path, "reading TIFF files needs tifffile",
            "pip install tifffile (a jaxps dependency: reinstall jaxps)"
        ) from None
    try:
        with tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            axes, shape = series.axes, tuple(series.shape)
            offset = series.dataoffset
            dtype = np.dtype(series.dtype).newbyteorder(tif.byteorder)
    except FileNotFoundError:
        raise DataError(path, "file not found", "check the path and the file name") from None
    except Exception as e:  # tifffile raises many types; the reader names the problem
        raise DataError(
            path,
            f"cannot read TIFF ({type(e).__name__}: {e})",
            "check the file, or export it again as an uncompressed or LZW TIFF",
        ) from None
    last = ("S" not in axes) or axes.index("S") == len(axes) - 1
    if "S" in axes:
        i = axes.index("S")
        shape = shape[:i] + shape[i + 1:] + (shape[i],)
    return (offset if last and offset is not None else None), shape, dtype, axes


def _png_shape(path: Path) -> tuple[int, ...]:
    with open(path, "rb") as f:
        head = f.read(33)
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise DataError(path, "is not a PNG file (bad signature)", "check the file or its name")
    w, h, _bit, ctype = struct.unpack(">IIBB", head[16:26])
    c = _PNG_CHANNELS.get(ctype, 1)
    return (h, w) if c == 1 else (h, w, c)


def _image_shape(path: Path) -> tuple[int, ...]:
    """``(H, W[, C])`` of a one-image file after `load_images`' rules, from its header."""
    kind = _kind(path)
    if kind == "png":
        return _png_shape(path)
    if kind == "npy":
        shape = npy_layout(path)[1]
    else:
        shape = _tiff_layout(path)[1]
    return shape[:2] if len(shape) == 3 and shape[-1] == 1 else shape


def _files(source) -> list[Path] | Path:
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        if not p.exists():
            raise DataError(p, "no such file or directory", "check the path")
        return _list_dir(p) if p.is_dir() else p
    files = [Path(f) for f in source]
    if not files:
        raise DataError(None, "load_images got an empty list of files", "pass K >= 1 files")
    return files


def stack_shape(source: str | os.PathLike | Iterable) -> tuple[int, ...]:
    """The shape ``(K, H, W[, C])`` `load_images` would return for ``source``, from the
    files' headers (nothing decoded). **Raises** `DataError` as `load_images` does."""
    files = _files(source)
    if isinstance(files, Path):
        _check_exists(files)
        kind = _kind(files)
        if kind == "png":
            return (1,) + _png_shape(files)
        shape = npy_layout(files)[1] if kind == "npy" else _tiff_layout(files)[1]
        if kind == "npy":
            shape = (1,) + shape if len(shape) == 2 else shape
            return shape[:3] if len(shape) == 4 and shape[-1] == 1 else shape
        return _tiff_stack_shape(files, shape)
    return (len(files),) + _image_shape(files[0])


def _tiff_stack_shape(path, shape):
    axes = _tiff_layout(path)[3]
    has_s = "S" in axes
    if has_s and shape[-1] == 1:
        shape, has_s = shape[:-1], False
    n_img = len(shape) - (3 if has_s else 2)
    return (int(np.prod(shape[:n_img])),) + tuple(shape[n_img:])


def _frame_of_file(path: Path, scratch: Path, index: int, dtype) -> _Frame:
    """A frame for a one-image file: in place when it allows (``.npy``; uncompressed TIFF),
    else decoded once into ``scratch``."""
    _check_exists(path)
    kind = _kind(path)
    if kind == "npy":
        offset, shape, dt, fortran = npy_layout(path)
        ok = len(shape) == 2 or (len(shape) == 3 and shape[-1] <= 4)
        if ok and not fortran:
            return _Frame(path, offset, dt, shape, path, dt)
    elif kind == "tiff":
        offset, shape, dt, _axes = _tiff_layout(path)
        if offset is not None and len(shape) in (2, 3):
            return _Frame(path, offset, dt, shape, path, dt)
    arr, stored = _read_one(path, dtype)  # the reader of load_images: checks and scaling
    return _save_frame(arr, scratch / f"frame-{index:05d}.npy", path, stored)


def _save_frame(arr: np.ndarray, dest: Path, origin: Path, stored) -> _Frame:
    np.save(dest, np.ascontiguousarray(arr), allow_pickle=False)
    offset, shape, dt, _ = npy_layout(dest)
    return _Frame(dest, offset, dt, shape, origin, np.dtype(stored))


def _frames_of_stack(path: Path, scratch: Path, dtype) -> list[_Frame]:
    """The frames of a one-file stack (``.npy`` ``(K, H, W[, C])``, multi-page TIFF)."""
    _check_exists(path)
    kind = _kind(path)
    if kind == "png":
        return [_frame_of_file(path, scratch, 0, dtype)]
    if kind == "npy":
        offset, shape, dt, fortran = npy_layout(path)
        if len(shape) == 2:
            shape = (1,) + shape
        if len(shape) not in (3, 4):
            raise DataError(
                path,
                f"has shape {shape}, expected a stack (K, H, W) or (K, H, W, C)",
                "save the stack with numpy.save as (K, H, W) or (K, H, W, C)",
            )
        if not fortran:
            one = shape[1:]
            step = int(np.prod(one)) * dt.itemsize
            return [_Frame(path, offset + k * step, dt, one, path, dt) for k in range(shape[0])]
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
        return [_save_frame(np.asarray(arr[k]), scratch / f"frame-{k:05d}.npy", path, dt)
                for k in range(shape[0])]
    offset, shape, dt, axes = _tiff_layout(path)
    k_shape = _tiff_stack_shape(path, shape)
    one = k_shape[1:]
    if offset is not None:
        step = int(np.prod(one)) * dt.itemsize
        return [_Frame(path, offset + k * step, dt, one, path, dt) for k in range(k_shape[0])]
    import tifffile

    frames = []
    with tifffile.TiffFile(path) as tif:  # compressed or tiled: one page in memory at a time
        pages = tif.series[0].pages
        for k, page in enumerate(pages if len(pages) == k_shape[0] else ()):
            a = page.asarray()
            if page.axes.startswith("S"):
                a = np.moveaxis(a, 0, -1)
            if a.shape not in (one, one + (1,)):
                break
            frames.append(_save_frame(_scale(a, path, dtype), scratch / f"frame-{k:05d}.npy",
                                      path, dt))
    if len(frames) != k_shape[0]:  # not one image per page: the whole-file reader
        from ._images import _read_stack

        stack = _read_stack(path, dtype)
        frames = [_save_frame(stack[k], scratch / f"frame-{k:05d}.npy", path, dt)
                  for k in range(stack.shape[0])]
    return frames


def open_stack(
    source: str | os.PathLike | Iterable[str | os.PathLike],
    scratch: str | os.PathLike,
    *,
    dtype=np.float32,
    progress: Callable[[int, int], None] | None = None,
) -> BandedStack:
    """`load_images` without loading: the same ``source`` (a folder, a list of files, one
    stack file) and rules, as a `BandedStack` read by row bands (module docs).

    **Arguments:** ``scratch`` an existing directory for the frames that must be decoded
    (PNG, compressed TIFF; float32, 4 bytes per sample; the caller removes it);
    ``progress(done, total)`` after each file.

    **Raises** `DataError` as `load_images` does (images of different sizes, unsupported
    sample types, ...) and emits its `MixedFormatWarning`.
    """
    scratch = Path(scratch)
    files = _files(source)
    if isinstance(files, Path):
        frames = _frames_of_stack(files, scratch, dtype)
        if progress is not None:
            progress(1, 1)
    else:
        frames, other = [], None
        for k, f in enumerate(files):
            fr = _frame_of_file(f, scratch, k, dtype)
            first = frames[0] if frames else fr
            if fr.shape != first.shape:
                what = "channels" if fr.shape[:2] == first.shape[:2] else "size"
                raise DataError(
                    f,
                    f"image {what} {_describe(fr.shape)} differs from {files[0].name} "
                    f"({_describe(first.shape)})",
                    "all images of a stack must have the same size and channels",
                )
            if fr.kind != first.kind and other is None:
                other = (f, fr.kind)
            frames.append(fr)
            if progress is not None:
                progress(k + 1, len(files))
        if other is not None:
            warnings.warn(
                f"load_images: the stack mixes sample formats: {files[0].name} is "
                f"{frames[0].kind} but {other[0].name} is {other[1]}; each file is scaled by "
                "its own format's full range (8-bit by 255, 16-bit by 65535), so the images "
                "are comparable only if they were exposed to fill their own range. Re-export "
                "the stack in one format.",
                MixedFormatWarning, stacklevel=2,
            )
    frames = [dataclasses.replace(f, shape=f.shape[:2]) if len(f.shape) == 3 and f.shape[-1] == 1
              else f for f in frames]
    return BandedStack(tuple(frames), np.dtype(dtype))

