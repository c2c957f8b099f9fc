r"""Image stacks from PNG, TIFF and ``.npy`` files, scaled to floats.

**Scaling.** Integer samples are divided by the full range of their format: 8-bit by 255,
16-bit by 65535 (whatever the camera's real bit depth; a 12-bit camera stored in 16-bit PNGs
gives values up to 4095/65535), 32-bit unsigned by $2^{32}-1$, boolean as 0/1. Floating-point
TIFF and ``.npy`` data are kept as stored (not rescaled, not clipped). Signed-integer data and
non-finite values are refused with a `DataError`.

**Channels.** A PNG's alpha channel is dropped (grey+alpha gives grey, RGBA gives RGB);
palette PNGs become RGB, and grey PNGs of 1, 2 or 4 bits are stretched to 8 bits (white is
255). TIFF and ``.npy`` channels are kept as stored, except that a single channel axis is
squeezed. A stack is ``(K, H, W)`` (grey) or ``(K, H, W, C)`` (colour).

**Decoders.** PNG and TIFF are read with `imagecodecs` (libpng) and `tifffile`, both core
dependencies. Every PNG is decoded exactly: 8- and 16-bit grey, grey+alpha, RGB and RGBA,
palettes and Adam7 interlacing. Pillow is *not* used: it reduces 16-bit RGB and RGBA PNGs
(DiLiGenT's format) to 8 bits, silently dropping the low byte of every sample. Measured with
``benchmarks/bench_load.py`` on a 2-core machine shared with other jobs: 96 frames of 612×512
16-bit RGB with libpng's adaptive (mostly Paeth) filters load in 2.8 s, 29 ms a frame (the
NumPy decoder this replaced: 26 s).
"""

from __future__ import annotations

import os
import re
import struct
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ._errors import DataError

__all__ = ["load_images", "read_image", "to_grey", "channel_albedo", "IMAGE_EXTENSIONS"]

#: File name extensions `load_images` reads (lower case).
IMAGE_EXTENSIONS = (".png", ".tif", ".tiff", ".npy")
# Files of a data folder that are not input images (DiLiGenT layout), compared in lower case.
_COMPANION_STEMS = ("mask", "normal_gt")

_REC709 = (0.2126, 0.7152, 0.0722)


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def _scale(arr: np.ndarray, path, dtype) -> np.ndarray:
    """Integer samples / full range, floats as they are (see the module docstring)."""
    if arr.dtype == np.bool_:
        return arr.astype(dtype)
    if np.issubdtype(arr.dtype, np.unsignedinteger):
        return (arr / np.iinfo(arr.dtype).max).astype(dtype)
    if np.issubdtype(arr.dtype, np.floating):
        out = arr.astype(dtype)
        if not np.all(np.isfinite(out)):
            n = int(np.size(out) - np.count_nonzero(np.isfinite(out)))
            raise DataError(
                path,
                f"contains {n} NaN or infinite sample(s)",
                "replace them by finite values (mask those pixels out instead)",
            )
        return out
    raise DataError(
        path,
        f"has sample type {arr.dtype}, which jaxps does not scale",
        "store images as uint8/uint16 (scaled by their full range) or as floats",
    )


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, "file not found", "check the path and the file name") from None
    except OSError as e:
        raise DataError(
            path, f"cannot read file ({e.strerror or e})", "check permissions"
        ) from None


def _png_is_truncated(data: bytes) -> bool:
    """Whether the chunk lengths of a PNG run past the end of ``data`` before ``IEND`` (told
    apart from other damage only to word the error; CRCs are libpng's job)."""
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        if data[pos + 4 : pos + 8] == b"IEND":
            return False
        pos += 12 + length
    return True


def decode_png(data: bytes, path=None) -> np.ndarray:
    """Decode PNG ``data`` exactly (libpng through `imagecodecs`).

    **Returns:** ``uint8`` (bit depth <= 8) or ``uint16`` samples as stored: ``(H, W)`` grey
    or ``(H, W, C)`` with ``C`` = 2 (grey+alpha), 3 (RGB) or 4 (RGBA); palettes expanded to
    RGB(A), 1/2/4-bit grey stretched to 8 bits.

    **Raises** a one-line `DataError` naming ``path`` for a file that is not a PNG, is cut
    off, or is damaged (CRC or compressed-data errors).
    """
    import imagecodecs

    if data[:8] != _PNG_SIGNATURE:
        raise DataError(path, "is not a PNG file (bad signature)", "check the file or its name")
    try:
        return imagecodecs.png_decode(data)
    except (imagecodecs.PngError, ValueError) as e:
        if _png_is_truncated(data):
            raise DataError(
                path, "PNG file is truncated", "the file was cut off; copy or export it again"
            ) from None
        raise DataError(
            path, f"PNG file is corrupt ({e})", "the file is damaged; copy or export it again"
        ) from None


def _read_png(path: Path) -> np.ndarray:
    arr = decode_png(_read_bytes(path), path)
    if arr.ndim == 3 and arr.shape[-1] in (2, 4):  # drop alpha
        arr = arr[..., :-1]
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    return arr


def _read_tiff(path: Path) -> tuple[np.ndarray, bool]:
    """Returns the array with any sample axis last, and whether it has one."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            arr = series.asarray()
            axes = series.axes
    except FileNotFoundError:
        raise DataError(path, "file not found", "check the path and the file name") from None
    except Exception as e:  # tifffile raises many types (TiffFileError, ValueError, ...)
        raise DataError(
            path,
            f"cannot read TIFF ({type(e).__name__}: {e})",
            "check the file, or export it again as an uncompressed or LZW TIFF",
        ) from None
    has_s = "S" in axes
    if has_s:
        arr = np.moveaxis(arr, axes.index("S"), -1)
    return arr, has_s


def _read_npy(path: Path, mmap_mode=None) -> np.ndarray:
    """The array of an ``.npy`` file (``mmap_mode="r"``: a read-only memory map of it), or a
    `DataError` naming what is wrong with the file."""
    try:
        arr = np.load(path, mmap_mode=mmap_mode, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(path, "file not found", "check the path and the file name") from None
    except (OSError, ValueError, EOFError) as e:
        raise DataError(
            path, f"cannot read .npy file ({e})", "save it with numpy.save (no pickled objects)"
        ) from None
    if not isinstance(arr, np.ndarray):
        raise DataError(path, "holds an .npz archive, not one array", "save one array per .npy")
    return arr


def _kind(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in IMAGE_EXTENSIONS:
        raise DataError(
            path,
            f"unsupported image file type {ext or '(no extension)'!r}",
            "use PNG, TIFF or .npy files",
        )
    return {".png": "png", ".tif": "tiff", ".tiff": "tiff", ".npy": "npy"}[ext]


def _check_exists(path: Path):
    if not path.exists():
        raise DataError(path, "file not found", "check the path and the file name")
    if path.is_dir():
        raise DataError(path, "is a directory, expected an image file", "pass a file")


def read_image(path: str | os.PathLike, *, dtype=np.float32) -> np.ndarray:
    """Read one image file as floats (scaling as in the module docstring).

    **Arguments:**

    - ``path``: a ``.png``, ``.tif``/``.tiff`` or ``.npy`` file holding one image.
    - ``dtype``: floating output type.

    **Returns:** ``(H, W)`` (grey) or ``(H, W, C)`` array.

    **Raises** `DataError` if the file is missing, unreadable, or holds more than one image.
    """
    return _read_one(path, dtype)[0]


def _read_one(path, dtype) -> tuple[np.ndarray, np.dtype]:
    """`read_image`, and the sample type the file stored (before scaling)."""
    path = Path(path)
    _check_exists(path)
    kind = _kind(path)
    if kind == "png":
        arr = _read_png(path)
    elif kind == "tiff":
        arr, has_s = _read_tiff(path)
        if arr.ndim != (3 if has_s else 2):
            raise DataError(
                path,
                f"holds an image stack of shape {arr.shape}, expected one image",
                "pass the stack file alone to load_images, or one file per image",
            )
    else:
        arr = _read_npy(path)
        if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[-1] <= 4)):
            raise DataError(
                path,
                f"has shape {arr.shape}, expected one image (H, W) or (H, W, C) with C <= 4",
                "pass a stack file alone to load_images, or one file per image",
            )
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    return _scale(arr, path, dtype), arr.dtype


def _read_stack(path: Path, dtype) -> np.ndarray:
    """One file holding a whole stack (multi-page TIFF, 3-D/4-D .npy) or a single image."""
    _check_exists(path)
    kind = _kind(path)
    if kind == "png":
        return read_image(path, dtype=dtype)[None]
    if kind == "tiff":
        arr, has_s = _read_tiff(path)
        if has_s and arr.shape[-1] == 1:
            arr, has_s = arr[..., 0], False
        n_img = arr.ndim - (3 if has_s else 2)
        if n_img < 0:
            raise DataError(path, f"has shape {arr.shape}, not an image", "check the file")
        arr = arr.reshape((-1,) + arr.shape[n_img:])  # all leading axes (pages, ...) -> K
    else:
        arr = _read_npy(path)
        if arr.ndim == 2:
            arr = arr[None]
        elif arr.ndim == 4 and arr.shape[-1] == 1:
            arr = arr[..., 0]
        elif arr.ndim not in (3, 4):
            raise DataError(
                path,
                f"has shape {arr.shape}, expected a stack (K, H, W) or (K, H, W, C)",
                "save the stack with numpy.save as (K, H, W) or (K, H, W, C)",
            )
    return _scale(arr, path, dtype)


def _list_dir(directory: Path) -> list[Path]:
    files = [
        p
        for p in directory.iterdir()
        if p.is_file()
        and p.suffix.lower() in IMAGE_EXTENSIONS
        and not p.name.startswith(".")
        and p.stem.lower() not in _COMPANION_STEMS
    ]
    if not files:
        raise DataError(
            directory,
            "holds no image files (.png, .tif, .tiff, .npy)",
            "check the directory, or pass the list of image files",
        )
    return sorted(files, key=_natural_key)


def load_images(
    source: str | os.PathLike | Iterable[str | os.PathLike], *, dtype=np.float32
) -> np.ndarray:
    """Load an image stack, scaled to floats (see the module docstring for the rules).

    **Arguments:**

    - ``source``: one of
        - a **directory**: every ``.png``/``.tif``/``.tiff``/``.npy`` file in it, in natural
          name order (``2.png`` before ``10.png``), except hidden files and the DiLiGenT
          companions ``mask.*`` and ``Normal_gt.*``. Use `load_diligent` when the order is
          given by a ``filenames.txt``;
        - a **list of files**, one image each, in the order of the lights;
        - a **single file** holding a whole stack: a multi-page TIFF, or an ``.npy`` of shape
          ``(K, H, W)`` or ``(K, H, W, C)`` (a 2-D ``.npy`` or a PNG gives ``K = 1``).
    - ``dtype``: floating output type (default ``float32``).

    **Returns:** array ``(K, H, W)`` (grey) or ``(K, H, W, C)`` (colour). 8-bit data are divided
    by 255, 16-bit by 65535; float data are kept as stored.

    **Raises** `DataError` naming the file for a missing, unreadable or corrupt file, images of
    different sizes or channel counts, unsupported sample types and non-finite values.
    """
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        if not p.exists():
            raise DataError(p, "no such file or directory", "check the path")
        if not p.is_dir():
            return _read_stack(p, dtype)
        files = _list_dir(p)
    else:
        files = [Path(f) for f in source]
        if not files:
            raise DataError(None, "load_images got an empty list of files", "pass K >= 1 files")
    first, kind0 = _read_one(files[0], dtype)
    out = np.empty((len(files),) + first.shape, dtype=first.dtype)
    out[0] = first
    other = None
    for k, f, (img, kind) in _read_in_threads(files, dtype):
        if kind != kind0 and other is None:
            other = (f, kind)
        if img.shape != first.shape:
            what = "channels" if img.shape[:2] == first.shape[:2] else "size"
            raise DataError(
                f,
                f"image {what} {_describe(img.shape)} differs from {files[0].name} "
                f"({_describe(first.shape)})",
                "all images of a stack must have the same size and channels",
            )
        out[k] = img
    if other is not None:
        warnings.warn(
            f"load_images: the stack mixes sample formats: {files[0].name} is {kind0} but "
            f"{other[0].name} is {other[1]}; each file is scaled by its own format's full "
            "range (8-bit by 255, 16-bit by 65535), so the images are comparable only if "
            "they were exposed to fill their own range. Re-export the stack in one format.",
            MixedFormatWarning, stacklevel=2,
        )
    return out


#: Threads decoding the files of a stack (libpng and tifffile release the GIL: 96 16-bit RGB
#: 612×512 PNGs on 2 cores: 1.9 s in one thread, 1.07 s in four).
LOAD_THREADS = 4


def _read_in_threads(files, dtype):
    """``(k, file, _read_one(file))`` for the files after the first, in order, decoded by up
    to `LOAD_THREADS` threads with at most two frames per thread in flight (memory stays a
    few frames, whatever the stack's length); the first error raises, naming its file."""
    import collections
    from concurrent.futures import ThreadPoolExecutor

    rest = list(enumerate(files[1:], start=1))
    workers = max(1, min(LOAD_THREADS, os.cpu_count() or 1, len(rest)))
    if workers == 1 or len(rest) < 2:
        for k, f in rest:
            yield k, f, _read_one(f, dtype)
        return
    with ThreadPoolExecutor(workers) as pool:
        pending = collections.deque()
        todo = iter(rest)
        for k, f in todo:
            pending.append((k, f, pool.submit(_read_one, f, dtype)))
            if len(pending) >= 2 * workers:
                k0, f0, fut = pending.popleft()
                yield k0, f0, fut.result()
        while pending:
            k0, f0, fut = pending.popleft()
            yield k0, f0, fut.result()


class MixedFormatWarning(UserWarning):
    """A stack whose files store different sample formats (e.g. 8- and 16-bit PNGs)."""


def _describe(shape) -> str:
    h, w = shape[:2]
    c = shape[2] if len(shape) > 2 else 1
    return f"{w}x{h} ({c} channel{'s' if c > 1 else ''})"


def to_grey(images, *, weights="mean") -> np.ndarray:
    r"""Combine the colour channels (last axis) into one grey value per pixel.

    Any fixed linear combination $g = \sum_c w_c I_c$ keeps the image model $I = I_{\max}
    R(i, n, r)$ with the same normal (only the albedo becomes the combined one), provided the
    images are **linear** (see `linearize`) and already divided by the light intensities.

    **Arguments:**

    - ``images``: array ``(..., C)``, colour last, e.g. ``(K, H, W, C)`` or ``(H, W, C)``.
    - ``weights``: ``"mean"`` (default, equal weights $1/C$), ``"rec709"`` (luminance weights
      0.2126, 0.7152, 0.0722 of linear RGB, needs ``C = 3``) or a sequence of ``C`` weights.

    **Returns:** array ``images.shape[:-1]`` of the input's float type.
    """
    a = np.asarray(images)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    c = a.shape[-1] if a.ndim else 0
    if isinstance(weights, str):
        if weights == "mean":
            w = np.full(c, 1.0 / max(c, 1))
        elif weights == "rec709":
            if c != 3:
                raise ValueError(f"to_grey: weights='rec709' needs 3 channels, got {c}")
            w = np.asarray(_REC709)
        else:
            raise ValueError(
                f"to_grey: weights must be 'mean', 'rec709' or numbers, got {weights!r}"
            )
    else:
        w = np.asarray(weights, dtype=float).ravel()
        if w.shape != (c,):
            raise ValueError(f"to_grey: {w.size} weights for {c} channels")
    return (a @ w.astype(a.dtype)).astype(a.dtype)


def any_over_channels(flags) -> np.ndarray:
    """``flags (..., C)`` bool → ``(...)``: set where any channel is (e.g. the saturated
    observations of a colour stack, for its grey). The same as ``flags.any(axis=-1)``, by
    ORing the channel slices: NumPy's reduction over a short last axis is ~10× slower
    (measured: 0.63 vs 0.05 s for a 96 × 512 × 612 × 3 stack)."""
    flags = np.asarray(flags, bool)
    out = flags[..., 0].copy()
    for j in range(1, flags.shape[-1]):
        out |= flags[..., j]
    return out


def channel_albedo(images, shading, *, mask=None) -> np.ndarray:
    r"""Per-channel albedo for one normal per pixel (lecture: "per-channel albedo, one normal").

    Recipe for colour data: solve for the normals on grey images (`to_grey`), evaluate the
    fitted map's shading $s_l = R(i_l, n, r)$ at each pixel (Lambertian:
    $s_l = \max(0, i_l^\top n)$), then each channel's albedo is the least-squares scale
    $\rho_c = \sum_l I_{lc} s_l / \sum_l s_l^2$.

    **Arguments:**

    - ``images``: ``(K, H, W, C)`` linear images (divided by the light intensities).
    - ``shading``: ``(K, H, W)`` shading of the fitted normals under the ``K`` lights.
    - ``mask``: optional ``(H, W)`` bool; albedo is 0 outside.

    **Returns:** ``(H, W, C)`` albedo (0 where no light shades the pixel).
    """
    i = np.asarray(images)
    s = np.asarray(shading)
    if i.ndim != 4 or s.shape != i.shape[:3]:
        raise ValueError(
            f"channel_albedo: need images (K, H, W, C) and shading (K, H, W), got {i.shape} "
            f"and {s.shape}"
        )
    k, h, w, c = i.shape
    inside = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    idx = np.flatnonzero(inside)
    flat_i, flat_s = i.reshape(k, h * w, c), s.reshape(k, h * w)
    # Only the pixels inside the mask, by blocks of lights (sums within a block in the
    # images' type, across blocks in float64): no float64 copy of the whole stack (a
    # 96-image 612×512 colour stack: 0.7 GB). Measured on that stack: 0.19 s (light by
    # light with 2-D indices: 0.54 s).
    num = np.zeros((idx.size, c))
    den = np.zeros(idx.size)
    for lo in range(0, k, _ALBEDO_BLOCK):
        sl = np.take(flat_s[lo:lo + _ALBEDO_BLOCK], idx, axis=1)
        il = np.take(flat_i[lo:lo + _ALBEDO_BLOCK], idx, axis=1)
        num += np.einsum("kn,knc->nc", sl, il)
        den += np.einsum("kn,kn->n", sl, sl)
    rho = np.zeros((h * w, c))
    pos = den > 0
    rho[idx[pos]] = num[pos] / den[pos, None]
    return rho.reshape(h, w, c)


#: Lights per block of `channel_albedo`'s sums.
_ALBEDO_BLOCK = 8
