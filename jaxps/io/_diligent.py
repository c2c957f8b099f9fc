r"""The DiLiGenT data layout (Shi et al., CVPR 2016), read and written.

One folder per object::

    filenames.txt          K image file names, one per line, in light order
    light_directions.txt   K rows "x y z"   (SPEC §1 frame: x right, y up, z to the camera)
    light_intensities.txt  K rows "r g b"   (relative brightness of each light; optional here)
    001.png ... 096.png    the images (DiLiGenT: 16-bit RGB PNG)
    mask.png               object mask, any non-zero pixel is inside (optional)
    Normal_gt.mat          ground-truth normals, variable "Normal_gt" (H, W, 3) (optional)
    Normal_gt.png          ground-truth normals as RGB, n = 2 v / M - 1 with M = 255 or 65535
                           for 8- or 16-bit files (optional; the .mat is preferred when both exist)
    K.txt                  camera intrinsics, 3 rows of 3 numbers "fx 0 cx / 0 fy cy / 0 0 1"
                           (optional; present: a perspective `jaxps.Camera`)

**Frame.** DiLiGenT's light directions and ground-truth normals are already in the frame of
SPEC §1 (checked on its ground truth: the upper image rows have $n_y > 0$), so they are used as
stored: row 0 of every array is the top of the image and ``+y`` points up.

**Intrinsics.** ``K.txt`` is read as $K$ in the usual image convention (first row: $f_x$ and
the principal point's column $c_x$, second row: $f_y$ and its row $c_y$, pixel centres at
integer coordinates, rows counted from the top), see [`jaxps.Camera.perspective`][]. For
DiLiGenT's 612×512 images $c_x \approx 306$, $c_y \approx 255$; a file with the two swapped
(some tools count rows first) gives a camera off-centre by the difference.

**Reference.** Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., Tan, P. (2016). "A Benchmark
Dataset and Evaluation for Non-Lambertian and Uncalibrated Photometric Stereo". CVPR.
"""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np

from .. import lights as _lights_mod
from ..camera import Camera
from ..solver._observations import raw_saturation
from ._errors import DataError
from ._images import _read_png, any_over_channels, load_images, read_image, to_grey
from ._lights import check_directions, check_intensities, read_table
from ._linearize import _divide_in_place as _divide  # the loader owns its images
from ._linearize import linearize as _linearize
from ._maps import decode_normal_map, encode_normal_map
from ._writers import OutputDir

__all__ = ["Dataset", "load_diligent", "read_intrinsics", "write_diligent"]


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """A photometric-stereo data set as loaded by `load_diligent`."""

    #: ``(K, H, W)`` or ``(K, H, W, C)`` float32 images (linearised / divided as requested)
    images: np.ndarray
    #: ``(K, 3)`` float64 unit light directions (SPEC frame)
    lights: np.ndarray
    #: ``(K,)`` or ``(K, C)`` light intensities as read (ones when the file is absent)
    intensities: np.ndarray
    #: ``(H, W)`` bool object mask, or ``None``
    mask: np.ndarray | None
    #: ``(H, W, 3)`` float64 ground-truth unit normals (zero where unknown), or ``None``
    normals_gt: np.ndarray | None
    #: the K image file names, in light order
    names: list[str]
    #: the data directory
    path: str
    #: the camera: perspective from ``K.txt`` (or ``intrinsics=``), ``None`` (orthographic, as
    #: the solvers assume by default) when the folder has no intrinsics
    camera: Camera | None = None
    #: ``(K, H, W)`` (grey, also after ``grey=True``: any channel) or ``(K, H, W, C)`` bool:
    #: the saturated observations, found in the stack as read (before linearisation and the
    #: division by the intensities, after which a clipped value is a different number per
    #: light and channel): the values at the stack's maximum when they form a plateau
    #: (`jaxps.solver._observations.raw_saturation`); ``None`` when there is none. Pass it
    #: to ``jaxps.solve(..., saturation=ds.saturated)`` (a grey solve of colour images:
    #: ``saturation=ds.saturated.any(axis=-1)``).
    saturated: np.ndarray | None = None


def _read_names(path: Path) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise DataError(
            path,
            "file not found",
            "list the K image files, one per line, in the order of light_directions.txt",
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read file ({e})", "check the file") from None
    names = [ln.strip() for ln in lines if ln.strip()]
    if not names:
        raise DataError(path, "lists no image files", "list the K image files, one per line")
    return names


def _read_mask(path: Path, hw) -> np.ndarray:
    m = read_image(path, dtype=np.float32)
    if m.ndim == 3:
        m = m.max(axis=-1)
    if m.shape != hw:
        raise DataError(
            path,
            f"mask size {m.shape[1]}x{m.shape[0]} differs from the images ({hw[1]}x{hw[0]})",
            "give a mask of the image size",
        )
    return m > 0


def _read_normals(directory: Path, hw) -> np.ndarray | None:
    mat = directory / "Normal_gt.mat"
    png = directory / "Normal_gt.png"
    if mat.exists():
        try:
            from scipy.io import loadmat
        except ImportError:
            raise DataError(
                mat,
                "reading .mat files needs scipy",
                "pip install scipy (or jaxps[io]), or remove the file to use Normal_gt.png",
            ) from None
        try:
            d = loadmat(mat)
        except Exception as e:  # scipy raises ValueError, MatReadError, OSError, ...
            raise DataError(mat, f"cannot read .mat file ({e})", "check the file") from None
        if "Normal_gt" not in d:
            found = sorted(k for k in d if not k.startswith("__"))
            raise DataError(
                mat, f"has no variable 'Normal_gt' (found {found})", "store it as Normal_gt"
            )
        n = np.asarray(d["Normal_gt"], dtype=np.float64)
        where = mat
    elif png.exists():
        v = _read_png(png)  # exact integers: M follows from the type (255 or 65535)
        if v.ndim != 3:
            raise DataError(png, "normal map is not an RGB image", "store n as RGB")
        n = decode_normal_map(v)
        where = png
    else:
        return None
    if n.shape != tuple(hw) + (3,):
        raise DataError(
            where,
            f"normal map has shape {n.shape}, expected {tuple(hw) + (3,)} for the images",
            "give (H, W, 3) normals of the image size",
        )
    if not np.all(np.isfinite(n)):
        raise DataError(where, "normal map contains NaN or inf", "use 0 for unknown normals")
    return n


def read_intrinsics(path: str | os.PathLike) -> Camera:
    """Read a 3×3 intrinsics file (``K.txt``: three rows of three whitespace-separated numbers,
    ``#`` comments allowed) into a perspective [`jaxps.Camera`][].

    **Raises** `DataError` naming the file when it is missing or unreadable, holds text that is
    not a number, is not 3×3, or is not a valid intrinsics matrix (NaN, non-positive focal
    length, skew, last row not ``0 0 1``).
    """
    path = Path(path)
    fix = "give 3 rows 'fx 0 cx', '0 fy cy', '0 0 1' (pixels)"
    try:
        k = read_table(path)  # DataError for missing / unreadable / non-numeric / ragged
    except DataError as e:
        raise DataError(path, e.problem, fix) from None
    if k.shape != (3, 3):
        raise DataError(path, f"intrinsics have shape {k.shape[0]}x{k.shape[1]}, not 3x3", fix)
    try:
        return Camera.perspective(k)
    except ValueError as e:
        problem = " ".join(str(e).replace("Camera.perspective: ", "").splitlines())
        raise DataError(path, f"invalid intrinsics: {problem}", fix) from None


def load_diligent(
    directory: str | os.PathLike,
    *,
    intrinsics: str | os.PathLike | None = None,
    linearize=None,
    divide_intensities: bool = True,
    grey: bool = False,
    dtype=np.float32,
) -> Dataset:
    """Load a DiLiGenT-layout folder (see the module docstring).

    **Arguments:**

    - ``directory``: the object folder.
    - ``intrinsics``: a 3×3 intrinsics file to use (`read_intrinsics`); default: the folder's
      ``K.txt`` when it has one, else no camera (``Dataset.camera`` is ``None``: orthographic).
    - ``linearize``: ``None`` (the data are linear, as DiLiGenT's), a number (gamma,
      $E = v^\\gamma$) or an inverse response curve (array or file) — see `linearize`.
    - ``divide_intensities``: divide each image by its light's intensity (per channel for
      colour images), after linearisation.
    - ``grey``: convert colour images to grey (`to_grey`, channel mean) after dividing; solve
      normals on grey images and get per-channel albedo with `channel_albedo`.
    - ``dtype``: float type of the images.

    **Returns** a `Dataset`; images scaled by their format's full range (16-bit / 65535).

    **Raises** `DataError` naming the file for a missing folder or file, a count in
    ``filenames.txt`` that does not match the light rows, images of different sizes, a mask or
    normal map of the wrong size, unreadable or corrupt files, invalid light rows and a
    malformed intrinsics file.
    """
    d = Path(directory)
    if not d.is_dir():
        raise DataError(
            d,
            "no such directory" if not d.exists() else "is not a directory",
            "give the folder holding filenames.txt, light_directions.txt and the images",
        )
    names = _read_names(d / "filenames.txt")
    ld = d / "light_directions.txt"
    if not ld.exists():
        raise DataError(ld, "file not found", "give K rows 'x y z', one per image")
    lights = check_directions(read_table(ld), ld)
    if len(lights) != len(names):
        raise DataError(
            ld,
            f"has {len(lights)} light rows but filenames.txt lists {len(names)} images",
            "give one light direction per image, in the same order",
        )
    li = d / "light_intensities.txt"
    if li.exists():
        inten = check_intensities(read_table(li), len(names), li)
    else:
        inten = np.ones(len(names))
    images = load_images([d / n for n in names], dtype=dtype)
    hw = images.shape[1:3]
    if inten.ndim == 2 and images.ndim == 4 and inten.shape[1] != images.shape[-1]:
        raise DataError(
            li,
            f"has {inten.shape[1]} intensity columns for {images.shape[-1]}-channel images",
            "give one intensity per light, or one per light and channel",
        )
    saturated = raw_saturation(images, len(names))
    if linearize is not None:
        if np.ndim(linearize) == 0 and not isinstance(linearize, (str, os.PathLike)):
            images = _linearize(images, gamma=float(linearize))
        else:
            images = _linearize(images, response=linearize)
    if divide_intensities:
        images = _divide(images, inten)
    if grey and images.ndim == 4:
        images = to_grey(images)
        if saturated is not None:
            saturated = any_over_channels(saturated)
    mpath = d / "mask.png"
    mask = _read_mask(mpath, hw) if mpath.exists() else None
    normals = _read_normals(d, hw)
    if intrinsics is not None:
        camera = read_intrinsics(intrinsics)
    elif (d / "K.txt").exists():
        camera = read_intrinsics(d / "K.txt")
    else:
        camera = None
    return Dataset(
        images=np.asarray(images, dtype=dtype),
        lights=lights,
        intensities=inten,
        mask=mask,
        normals_gt=normals,
        names=names,
        path=str(d),
        camera=camera,
        saturated=saturated,
    )


def _quantise(images, bit_depth: int, what: str) -> np.ndarray:
    a = np.asarray(images, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"write_diligent: {what} contain NaN or inf")
    if a.min(initial=0.0) < 0 or a.max(initial=0.0) > 1:
        raise ValueError(
            f"write_diligent: {what} must lie in [0, 1] (got {a.min():.4g}..{a.max():.4g}); "
            "scale them first, e.g. divide by their maximum"
        )
    m = 2**bit_depth - 1
    return np.round(a * m).astype(np.uint8 if bit_depth == 8 else np.uint16)


def write_diligent(
    directory: str | os.PathLike,
    images,
    lights,
    *,
    intensities=None,
    mask=None,
    normals_gt=None,
    bit_depth: int = 16,
    normals_mat: bool = False,
    camera: Camera | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a DiLiGenT-layout folder (e.g. a rendered synthetic object), all-or-nothing.

    **Arguments:**

    - ``directory``: target folder (written as by `OutputDir` of kind ``"dataset"``: refused if
      it exists and is not empty, unless ``overwrite=True`` and it is a dataset this function
      wrote, holding only its own files; a results folder is never replaced).
    - ``images``: ``(K, H, W)`` grey or ``(K, H, W, 3)`` RGB, values in ``[0, 1]``; stored as
      ``001.png``... with ``round(v · (2^bit_depth − 1))``.
    - ``lights``: ``(K, 3)`` directions (normalised on writing), SPEC frame.
    - ``intensities``: ``None`` (all 1), ``(K,)`` or ``(K, 3)``; always written as "r g b".
    - ``mask``: ``(H, W)`` bool → ``mask.png`` (8-bit, 0/255).
    - ``normals_gt``: ``(H, W, 3)`` → ``Normal_gt.png`` at ``bit_depth`` (zero vectors or
      pixels outside ``mask`` → 0, "unknown"); with ``normals_mat=True`` also ``Normal_gt.mat``
      (needs scipy).
    - ``bit_depth``: 8 or 16 for the images and the normal map.
    - ``camera``: a perspective [`jaxps.Camera`][] → ``K.txt`` (full precision); ``None`` or an
      orthographic camera: no file.

    **Returns** the folder path.
    """
    if bit_depth not in (8, 16):
        raise ValueError(f"write_diligent: bit_depth must be 8 or 16, got {bit_depth}")
    imgs = np.asarray(images)
    if not (imgs.ndim == 3 or (imgs.ndim == 4 and imgs.shape[-1] == 3)):
        raise ValueError(
            f"write_diligent: images must be (K, H, W) or (K, H, W, 3), got {imgs.shape}"
        )
    k, h, w = imgs.shape[:3]
    _lights_mod.validate(lights, normalize=True)  # finite, non-zero, upper hemisphere
    dirs = np.asarray(lights, dtype=np.float64).reshape(-1, 3)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    if len(dirs) != k:
        raise ValueError(f"write_diligent: {len(dirs)} lights for {k} images")
    if intensities is None:
        inten = np.ones((k, 3))
    else:
        inten = np.asarray(intensities, dtype=np.float64)
        if inten.ndim == 1:
            inten = np.repeat(inten[:, None], 3, axis=1)
        if inten.shape != (k, 3) or not np.all(np.isfinite(inten) & (inten > 0)):
            raise ValueError(
                f"write_diligent: intensities must be (K,) or (K, 3) positive, got {inten.shape}"
            )
    q = _quantise(imgs, bit_depth, "images")
    m = None
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != (h, w):
            raise ValueError(f"write_diligent: mask must be {(h, w)}, got {m.shape}")
    n = None
    if normals_gt is not None:
        n = np.asarray(normals_gt, dtype=np.float64)
        if n.shape != (h, w, 3):
            raise ValueError(f"write_diligent: normals_gt must be {(h, w, 3)}, got {n.shape}")
    if camera is not None and not isinstance(camera, Camera):
        raise TypeError(f"write_diligent: camera must be a jaxps.Camera or None, got {camera!r}")
    k_text = None
    if camera is not None and camera.is_perspective:
        kmat = np.array(
            [[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]],
            dtype=np.float64,
        )
        k_text = "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in kmat)
    width = max(3, len(str(k)))
    names = [f"{i + 1:0{width}d}.png" for i in range(k)]
    with OutputDir(directory, overwrite=overwrite, kind="dataset") as out:
        for name, img in zip(names, q):
            out.write_png(name, img)
        out.write_text("filenames.txt", "".join(f"{s}\n" for s in names))
        out.write_text(
            "light_directions.txt", "".join(f"{x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in dirs)
        )
        out.write_text(
            "light_intensities.txt", "".join(f"{r:.9g} {g:.9g} {b:.9g}\n" for r, g, b in inten)
        )
        if k_text is not None:
            out.write_text("K.txt", k_text)
        if m is not None:
            out.write_png("mask.png", (m * 255).astype(np.uint8))
        if n is not None:
            out.write_png("Normal_gt.png", encode_normal_map(n, m, bit_depth=bit_depth))
            if normals_mat:
                from scipy.io import savemat

                buf = io.BytesIO()
                nm = n if m is None else np.where(m[..., None], n, 0.0)
                savemat(buf, {"Normal_gt": nm})
                out.write_bytes("Normal_gt.mat", buf.getvalue())
    return Path(directory)
