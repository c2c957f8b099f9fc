"""Export of a depth map as a triangle mesh (PLY or OBJ) in the SPEC §1 frame."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["write_mesh"]

_COMMENT = "jaxps depth mesh; frame: x right (columns), y up (against rows), z towards the camera"


def _faces(index: np.ndarray) -> np.ndarray:
    """Triangles of the pixel grid, counter-clockwise seen from +z.

    ``index`` is ``(H, W)`` with the vertex number of each valid pixel and -1 elsewhere. Each
    2×2 block with corners a (r, c), d (r+1, c), e (r+1, c+1), b (r, c+1) — in that cyclic
    order, which is counter-clockwise in (x, y) because y points up — gives the triangles
    (a, d, e), (a, e, b) when all four are valid and the one triangle of the valid three
    (cyclic order kept) when one is missing.
    """
    a = index[:-1, :-1].ravel()
    d = index[1:, :-1].ravel()
    e = index[1:, 1:].ravel()
    b = index[:-1, 1:].ravel()
    quad = np.stack([a, d, e, b], axis=1)
    ok = quad >= 0
    nok = ok.sum(axis=1)
    full = quad[nok == 4]
    tri4 = np.concatenate([full[:, [0, 1, 2]], full[:, [0, 2, 3]]], axis=0)
    three = nok == 3
    tri3 = quad[three][ok[three]].reshape(-1, 3)
    return np.concatenate([tri4, tri3], axis=0).astype(np.int32)


def _write_ply(f, verts, normals, faces, binary: bool, colors=None) -> None:
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              f"comment {_COMMENT}", f"element vertex {len(verts)}"]
    header += [f"property float {n}" for n in props]
    if colors is not None:
        header += [f"property uchar {n}" for n in ("red", "green", "blue")]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices",
               "end_header"]
    f.write(("\n".join(header) + "\n").encode("ascii"))
    vdata = verts if normals is None else np.concatenate([verts, normals], axis=1)
    vdata = np.ascontiguousarray(vdata, dtype="<f4")
    if colors is not None:
        fields = [(f"v{i}", "<f4") for i in range(vdata.shape[1])] + [("rgb", "u1", (3,))]
        rec = np.empty(len(vdata), dtype=np.dtype(fields))
        for i in range(vdata.shape[1]):
            rec[f"v{i}"] = vdata[:, i]
        rec["rgb"] = colors
        if binary:
            f.write(rec.tobytes())
        else:
            for row, c in zip(vdata, colors):
                f.write((" ".join(f"{v:.7g}" for v in row) + " "
                         + " ".join(str(int(x)) for x in c) + "\n").encode("ascii"))
            np.savetxt(f, np.concatenate([np.full((len(faces), 1), 3), faces], axis=1),
                       fmt="%d")
            return
        fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
        fa = np.empty(len(faces), dtype=fdt)
        fa["n"] = 3
        fa["i"] = faces
        f.write(fa.tobytes())
        return
    if binary:
        f.write(vdata.tobytes())
        fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
        fa = np.empty(len(faces), dtype=fdt)
        fa["n"] = 3
        fa["i"] = faces
        f.write(fa.tobytes())
    else:
        np.savetxt(f, vdata, fmt="%.7g")
        np.savetxt(f, np.concatenate([np.full((len(faces), 1), 3), faces], axis=1), fmt="%d")


def _write_obj(f, verts, normals, faces) -> None:
    f.write(f"# {_COMMENT}\n".encode("ascii"))
    np.savetxt(f, verts, fmt="v %.7g %.7g %.7g")
    fi = faces + 1  # OBJ is 1-based
    if normals is not None:
        np.savetxt(f, normals, fmt="vn %.7g %.7g %.7g")
        np.savetxt(f, np.repeat(fi, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
    else:
        np.savetxt(f, fi, fmt="f %d %d %d")


def write_mesh(
    path: str | os.PathLike,
    depth,
    mask=None,
    *,
    dx: float = 1.0,
    dy: float = 1.0,
    normals=None,
    binary: bool = True,
    overwrite: bool = False,
    points=None,
    colors=None,
) -> Path:
    r"""Write a depth map as a triangle mesh; the format follows the suffix (``.ply``/``.obj``).

    One vertex per valid pixel (inside ``mask`` and with finite depth), at
    $x = (c - (W-1)/2)\,\Delta x$, $y = ((H-1)/2 - r)\,\Delta y$, $z$ = depth — the SPEC §1
    frame (x right, y up, z towards the camera), so the mesh is seen as in the image when
    viewed from $+z$. Faces only join valid pixels: two triangles per 2×2 block of valid
    pixels, one where a single corner is missing; all are counter-clockwise seen from the
    camera (outward normals towards $+z$). Opens in MeshLab, Blender, trimesh/Open3D.

    The file is written to a temporary file in the same directory and moved into place
    atomically, so a reader never sees a partial mesh.

    **Arguments:**

    - `path`: destination ending in ``.ply`` or ``.obj`` (case-insensitive).
    - `depth`: ``(H, W)`` depth map (NumPy or JAX array).
    - `mask`: optional ``(H, W)`` boolean array of valid pixels.
    - `dx`, `dy`: pixel spacing.
    - `normals`: optional ``(H, W, 3)`` per-vertex normals to store (``nx ny nz`` in PLY,
      ``vn`` in OBJ).
    - `binary`: binary little-endian PLY (default) or ASCII PLY; OBJ is always ASCII.
    - `points`: optional ``(H, W, 3)`` vertex positions replacing the grid ones, e.g. camera
      coordinates from [`jaxps.Camera.back_project`][] of a perspective depth (x, y from the
      back-projection, z along the optical axis); pixels with non-finite points are invalid.
    - `colors`: optional ``(H, W)`` or ``(H, W, 3)`` vertex colours in [0, 1] (e.g. the
      albedo, scaled to its maximum), written as PLY ``red green blue`` (PLY only).
    - `overwrite`: replace an existing file; otherwise ``FileExistsError``.

    **Returns:** the ``Path`` written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".ply", ".obj"):
        raise ValueError(f"write_mesh: unknown mesh format {path.suffix!r}; use .ply or .obj")
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2 or min(depth.shape) < 1:
        raise ValueError(f"write_mesh: depth must be a 2-D (H, W) array, got shape {depth.shape}")
    for label, v in (("dx", dx), ("dy", dy)):
        if not (np.ndim(v) == 0 and np.isfinite(v) and v > 0):
            raise ValueError(f"write_mesh: {label} must be a positive finite number, got {v!r}")
    valid = np.isfinite(depth)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth.shape:
            raise ValueError(f"write_mesh: mask shape {mask.shape} != depth shape {depth.shape}")
        valid &= mask.astype(bool)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != depth.shape + (3,):
            raise ValueError(
                f"write_mesh: normals must have shape {depth.shape + (3,)}, got {normals.shape}"
            )
        valid &= np.all(np.isfinite(normals), axis=-1)
    if not valid.any():
        raise ValueError(
            "write_mesh: no valid pixel (the mask is empty, or the depth is NaN/inf everywhere "
            "inside it): there is no mesh to write"
        )
    if path.exists() and not overwrite:
        raise FileExistsError(f"write_mesh: {path} exists; pass overwrite=True to replace it")
    if points is not None:
        points = np.asarray(points, dtype=np.float64)
        if points.shape != depth.shape + (3,):
            raise ValueError(f"write_mesh: points must have shape {depth.shape + (3,)}, got "
                             f"{points.shape}")
        valid &= np.all(np.isfinite(points), axis=-1)
    rgb = None
    if colors is not None:
        if suffix != ".ply":
            raise ValueError("write_mesh: colors are written to PLY files only")
        col = np.asarray(colors, dtype=np.float64)
        if col.shape == depth.shape:
            col = np.repeat(col[..., None], 3, axis=-1)
        if col.shape != depth.shape + (3,):
            raise ValueError(f"write_mesh: colors must have shape {depth.shape} or "
                             f"{depth.shape + (3,)}, got {col.shape}")
        rgb = np.round(255.0 * np.clip(np.nan_to_num(col), 0.0, 1.0)).astype(np.uint8)

    h, w = depth.shape
    rows, cols = np.nonzero(valid)
    if points is not None:
        verts = points[rows, cols]
    else:
        verts = np.stack(
            [(cols - (w - 1) / 2) * dx, ((h - 1) / 2 - rows) * dy, depth[rows, cols]], axis=1
        )
    vnorm = None if normals is None else normals[rows, cols]
    index = np.full((h, w), -1, dtype=np.int64)
    index[rows, cols] = np.arange(len(rows))
    faces = _faces(index)

    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            if suffix == ".ply":
                _write_ply(f, verts, vnorm, faces, binary,
                           None if rgb is None else rgb[rows, cols])
            else:
                _write_obj(f, verts, vnorm, faces)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        if overwrite:
            os.replace(tmp, path)
        else:
            # Hard-linking fails if the target appeared meanwhile: no silent overwrite.
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(
                    f"write_mesh: {path} exists; pass overwrite=True to replace it"
                ) from None
            except OSError:  # filesystem without hard links
                if path.exists():
                    raise FileExistsError(
                        f"write_mesh: {path} exists; pass overwrite=True to replace it"
                    ) from None
                os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
