r"""Result writers: atomic files in an all-or-nothing output directory.

**How a directory is written.** `OutputDir` builds the output in a hidden sibling staging
directory (``.<name>.tmp-<random>`` next to the target) and only renames it to the target when
every file has been written; on any exception the staging directory is deleted. So a crash or
an error never leaves a half-written output under the target name: the target is either absent,
the previous complete output, or the new complete output (a hard kill can at most leave a hidden
``.<name>.tmp-*`` sibling behind). Each file is itself written atomically (temporary file in the
same directory, ``fsync``, ``os.replace``).

**Overwriting.** An existing non-empty target is refused unless ``overwrite=True`` (the CLI's
``--force``). With ``overwrite=True`` the whole old directory is replaced (its files do not
linger next to the new ones) — but only when all three hold:

1. it was written by jaxps: it holds the marker file ``.jaxps-output``, a small JSON manifest
   ``{"kind": ..., "files": [...]}`` that every `OutputDir` writes last;
2. it is of the same *kind*: ``"results"`` (`write_results`, ``jaxps solve``) replaces only
   results, ``"dataset"`` (`write_diligent`) only datasets — so ``--force`` never deletes a
   data folder, even one jaxps rendered;
3. it holds nothing but the files of its manifest: a file the user added (notes, a figure, a
   sub-folder) makes the replacement fail with an error that names it, and nothing is deleted.

A marker of jaxps before manifests (plain text) counts as a results manifest listing every file
`write_results` can write. The swap renames the old directory aside, renames the new one in and
then deletes the old one. Callers that also read input (the CLI) must in addition refuse an
output that is, or contains, the input (`check_not_input`).

**Files of** `write_results` (all arrays in the SPEC §1 frame, row 0 = top of the image):

| file | content |
|---|---|
| ``normals.npy`` | ``(H, W, 3)`` float32 unit normals (NaN where the solver gave none) |
| ``normals.png`` | 8-bit RGB ``round((n + 1)/2 · 255)``, 0 outside the mask |
| ``imax.npy``, ``albedo.npy`` | ``(H, W)`` scale / ``(H, W[, C])`` per-channel albedo |
| ``depth.npy`` | ``(H, W)`` depth ``z`` (units of ``dx``, ``dy``) |
| ``depth.png`` | 16-bit grey, depth min..max over the mask → 0..65535 (range in the summary) |
| ``mesh.ply`` / ``mesh.obj`` | surface mesh by `jaxps.integrate.write_mesh` |
| ``status.npy`` | ``(H, W)`` per-pixel solver status codes |
| ``error_deg.npy`` | ``(H, W)`` float32 angular error to ``normals_gt`` (degrees), NaN: none |
| ``summary.json`` | settings and statistics (see `write_results`) |
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import secrets
import shutil
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ._errors import DataError, OutputRefusedError
from ._maps import depth_to_uint16, encode_normal_map

__all__ = [
    "MARKER",
    "OutputDir",
    "check_output_dir",
    "check_not_input",
    "atomic_write_bytes",
    "angular_error_stats",
    "write_results",
    "to_jsonable",
]

#: Name of the marker file that identifies a directory written by jaxps.
MARKER = ".jaxps-output"


#: Output kinds and what the manifest of each is called in messages.
KINDS = {"results": "jaxps results", "dataset": "jaxps dataset (input data)"}

#: Every file `write_results` can write: the manifest of a marker without one (jaxps < 0.2).
_LEGACY_RESULT_FILES = frozenset({
    "normals.npy", "normals.png", "imax.npy", "albedo.npy", "depth.npy", "depth.png",
    "mesh.ply", "mesh.obj", "status.npy", "error_deg.npy", "summary.json",
    "outlier_fraction.npy", "outlier_fraction.png",
})


def _read_marker(p: Path) -> tuple[str, frozenset[str]] | None:
    """``(kind, files)`` from the marker of directory ``p``; ``None`` if it has none.

    An unreadable or malformed marker yields kind ``"unknown"`` (never replaceable)."""
    f = p / MARKER
    if not f.is_file() or f.is_symlink():
        return None
    try:
        text = f.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return "unknown", frozenset()
    if text.startswith("written by jaxps"):  # the plain-text marker of earlier versions
        return "results", _LEGACY_RESULT_FILES
    try:
        m = json.loads(text)
        kind, files = m["kind"], m["files"]
        if not (isinstance(kind, str) and isinstance(files, list)
                and all(isinstance(x, str) for x in files)):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        return "unknown", frozenset()
    return kind, frozenset(files)


def _names(items, most: int = 5) -> str:
    items = sorted(items)
    more = f" and {len(items) - most} more" if len(items) > most else ""
    return ", ".join(items[:most]) + more


def check_output_dir(
    path: str | os.PathLike, *, overwrite: bool = False, kind: str = "results"
) -> Path:
    """Check that ``path`` may be (over)written as an output directory of ``kind``
    (``"results"`` or ``"dataset"``); call it before long computations to fail early. Rules in
    the module docstring.

    **Returns** the path. **Raises** `OutputRefusedError` (a `DataError`, with the ``--force`` hint where it helps).
    """
    if kind not in KINDS:
        raise ValueError(f"check_output_dir: kind must be one of {sorted(KINDS)}, got {kind!r}")
    p = Path(path)
    if os.path.lexists(p) and not p.is_dir():
        raise OutputRefusedError(p, "exists and is not a directory", "choose another output path")
    _check_writable(p)
    if p.is_dir() and any(p.iterdir()):
        if not overwrite:
            raise OutputRefusedError(
                p,
                "output directory exists and is not empty",
                "choose another directory, or pass --force (overwrite=True) to replace it",
            )
        marker = _read_marker(p)
        if marker is None:
            raise OutputRefusedError(
                p,
                f"is not empty and was not written by jaxps (no {MARKER} file), so it is not "
                "replaced even with --force",
                "choose another directory or empty it yourself",
            )
        old_kind, manifest = marker
        if old_kind != kind:
            what = KINDS.get(old_kind, f"folder with an unreadable {MARKER} marker")
            raise OutputRefusedError(
                p,
                f"is a {what}, so it is not replaced by {KINDS[kind]} even with --force",
                "choose another directory",
            )
        foreign = {e.name for e in p.iterdir() if e.name != MARKER} - manifest
        foreign |= {e.name for e in p.iterdir() if e.name in manifest and not e.is_file()}
        if foreign:
            raise OutputRefusedError(
                p,
                f"holds files jaxps did not write there ({_names(foreign)}), so it is not "
                "replaced even with --force",
                "move those files out, or choose another directory",
            )
    return p


def _check_writable(p: Path) -> None:
    """The directory that will hold ``p`` (its nearest existing ancestor: missing parents are
    created) must be a writable directory: the outputs are staged next to ``p`` and renamed
    in, so this is checked before any long computation."""
    parent = Path(os.path.abspath(p)).parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputRefusedError(p, f"{parent} is not a directory", "choose another output path")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputRefusedError(
            p, f"cannot write into {parent} (permission denied)",
            "choose an output directory where you can write",
        )


def check_not_input(
    out: str | os.PathLike, inputs: list[str | os.PathLike] | tuple
) -> None:
    """Refuse an output directory that is one of ``inputs`` or contains one of them (replacing
    it would delete the input). Symbolic links are resolved.

    **Raises** `OutputRefusedError` naming the input.
    """
    o = Path(out).resolve()
    for i in inputs:
        ip = Path(i).resolve()
        if ip == o or o in ip.parents:
            rel = "is" if ip == o else "contains"
            raise OutputRefusedError(
                out,
                f"the output directory {rel} the input {i}, which writing it would delete",
                "choose an output directory outside the input data",
            )


def encode_png(array) -> bytes:
    """PNG bytes of a ``uint8``/``uint16`` image (bit depth 8/16, see `OutputDir.write_png`);
    **raises** ``ValueError`` for another sample type or shape."""
    import imagecodecs

    a = np.asarray(array)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"encode_png: array must be uint8 or uint16, got {a.dtype}")
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[-1] <= 4)) or 0 in a.shape:
        raise ValueError(
            "encode_png: array must have shape (H, W) or (H, W, C) with C in 1..4, got "
            f"{np.shape(array)}"
        )
    return imagecodecs.png_encode(np.ascontiguousarray(a))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temporary file beside it, ``fsync``, ``os.replace``.

    Readers see either the old file or the complete new one; on error no temporary file stays.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{secrets.token_hex(4)}")
    try:
        with open(tmp, "xb") as f:  # honours the umask, unlike tempfile's 0600
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


class OutputDir:
    """All-or-nothing output directory (see the module docstring).

    ```python
    with OutputDir("results", overwrite=False) as out:
        out.write_npy("normals.npy", normals)
        out.write_json("summary.json", {...})
    # "results" appears only here, complete.
    ```

    **Arguments:** ``path`` the target directory (parents are created); ``overwrite`` replace
    an existing jaxps output directory of the same ``kind`` (the CLI's ``--force``);
    ``kind`` ``"results"`` (default) or ``"dataset"`` (input data such as `write_diligent`'s),
    recorded in the marker with the list of files written.

    The existence check runs on entering and again before the final rename. File names must be
    plain names (no directories) and may not start with a dot.
    """

    def __init__(
        self, path: str | os.PathLike, *, overwrite: bool = False, kind: str = "results"
    ):
        if kind not in KINDS:
            raise ValueError(f"OutputDir: kind must be one of {sorted(KINDS)}, got {kind!r}")
        self.path = Path(path)
        self.overwrite = bool(overwrite)
        self.kind = kind
        self.files: list[str] = []
        self._stage: Path | None = None

    # -- context protocol ---------------------------------------------------------------------
    def __enter__(self) -> OutputDir:
        check_output_dir(self.path, overwrite=self.overwrite, kind=self.kind)
        target = Path(os.path.abspath(self.path))
        if target.parent == target:
            raise OutputRefusedError(
                self.path, "cannot use a filesystem root as output directory", ""
            )
        target.parent.mkdir(parents=True, exist_ok=True)
        self._target = target
        self._stage = target.parent / f".{target.name}.tmp-{secrets.token_hex(4)}"
        os.mkdir(self._stage)
        self.files = []
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        stage, self._stage = self._stage, None
        if exc_type is not None:
            shutil.rmtree(stage, ignore_errors=True)
            return False
        try:
            self._commit(stage)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return False

    def _commit(self, stage: Path) -> None:
        manifest = {"kind": self.kind, "files": sorted(self.files),
                    "note": "written by jaxps; --force replaces only these files"}
        atomic_write_bytes(stage / MARKER, (json.dumps(manifest, indent=1) + "\n").encode())
        target = self._target
        if not os.path.lexists(target):
            os.replace(stage, target)
            return
        # it may have appeared (or been changed) meanwhile
        check_output_dir(self.path, overwrite=self.overwrite, kind=self.kind)
        backup = target.parent / f".{target.name}.old-{secrets.token_hex(4)}"
        os.replace(target, backup)
        try:
            os.replace(stage, target)
        except BaseException:
            os.replace(backup, target)
            raise
        shutil.rmtree(backup, ignore_errors=True)

    # -- writing ------------------------------------------------------------------------------
    def _file(self, name: str) -> Path:
        if self._stage is None:
            raise RuntimeError("OutputDir: write inside the `with OutputDir(...) as out:` block")
        if not name or name != os.path.basename(name) or name.startswith(".") or "\\" in name:
            raise ValueError(f"OutputDir: {name!r} must be a plain file name (no directories)")
        if name not in self.files:
            self.files.append(name)
        return self._stage / name

    def write_bytes(self, name: str, data: bytes) -> None:
        atomic_write_bytes(self._file(name), data)

    def write_text(self, name: str, text: str) -> None:
        self.write_bytes(name, text.encode("utf-8"))

    def write_npy(self, name: str, array) -> None:
        buf = io.BytesIO()
        np.save(buf, np.asarray(array), allow_pickle=False)
        self.write_bytes(name, buf.getvalue())

    def write_png(self, name: str, array) -> None:
        """``uint8``/``uint16`` ``(H, W[, C])`` array as an 8/16-bit PNG (``C`` = 1 grey,
        2 grey+alpha, 3 RGB, 4 RGBA; written by libpng through `imagecodecs`)."""
        self.write_bytes(name, encode_png(array))

    def write_json(self, name: str, obj) -> None:
        """Strict JSON (NaN/inf become ``null``; NumPy/JAX values become Python ones)."""
        text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False)
        self.write_text(name, text + "\n")

    @contextlib.contextmanager
    def path_for(self, name: str):
        """Yield a temporary path (same suffix) for a third-party writer; on success it is
        renamed to ``name`` atomically, on error removed."""
        final = self._file(name)
        tmp = final.with_name(f".{final.stem}.tmp-{secrets.token_hex(4)}{final.suffix}")
        try:
            yield tmp
            os.replace(tmp, final)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        if not final.exists():
            raise RuntimeError(f"OutputDir.path_for: nothing was written for {name}")


def to_jsonable(obj):
    """Recursively turn NumPy/JAX scalars and arrays, paths and tuples into JSON values;
    non-finite floats become ``None``; other objects their ``str``."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if hasattr(obj, "__array__"):  # numpy and jax arrays
        return to_jsonable(np.asarray(obj).tolist())
    return str(obj)


def _summary_of(values: np.ndarray) -> dict:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"count": 0}
    return {
        "count": int(v.size),
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def angular_error_stats(normals, normals_gt, mask=None) -> tuple[np.ndarray, dict]:
    """Angular error (degrees, `jaxps.geometry.angular_error_deg`) against ground truth.

    Evaluated at pixels inside ``mask`` (if given) whose ground truth is finite and non-zero;
    pixels there whose estimate is non-finite or zero count as ``"failed"`` and are left out of
    the statistics.

    **Arguments:** ``normals``, ``normals_gt`` ``(H, W, 3)``; ``mask`` optional ``(H, W)`` bool.

    **Returns:** ``(error, stats)``: ``error`` ``(H, W)`` float32, NaN where not evaluated;
    ``stats`` dict with ``count``, ``failed``, ``mean``, ``median``, ``p90``, ``p99``, ``rms``,
    ``max`` (Python floats; ``None`` when nothing was evaluated).
    """
    from ..geometry import angular_error_deg

    n = np.asarray(normals, dtype=np.float64)
    g = np.asarray(normals_gt, dtype=np.float64)
    if n.shape != g.shape or n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(
            f"angular_error_stats: normals {n.shape} and normals_gt {g.shape} must both be "
            "(H, W, 3)"
        )

    def ok(a):
        return np.all(np.isfinite(a), axis=-1) & (np.linalg.norm(np.nan_to_num(a), axis=-1) > 0)

    domain = ok(g)
    if mask is not None:
        domain &= np.asarray(mask, dtype=bool)
    evaluated = domain & ok(n)
    safe = np.array([0.0, 0.0, 1.0])
    err = np.asarray(
        angular_error_deg(
            np.where(evaluated[..., None], n, safe), np.where(evaluated[..., None], g, safe)
        ),
        dtype=np.float32,
    )
    err = np.where(evaluated, err, np.float32(np.nan))
    e = err[evaluated].astype(np.float64)
    stats: dict = {"count": int(e.size), "failed": int(np.count_nonzero(domain & ~evaluated))}
    keys = ("mean", "median", "p90", "p99", "rms", "max")
    if e.size == 0:
        stats.update(dict.fromkeys(keys))
    else:
        p90, p99 = np.percentile(e, [90, 99])
        stats.update(
            mean=float(e.mean()),
            median=float(np.median(e)),
            p90=float(p90),
            p99=float(p99),
            rms=float(np.sqrt(np.mean(e**2))),
            max=float(e.max()),
        )
    return err, stats


def _version() -> str | None:
    try:
        from importlib.metadata import version

        return version("jaxps")
    except Exception:
        return None


def _as2d(name, a, hw, *, channels=False):
    a = np.asarray(a)
    ok = a.shape[:2] == hw and (a.ndim == 2 or (channels and a.ndim == 3))
    if not ok:
        want = f"{hw} or {hw + ('C',)}" if channels else f"{hw}"
        raise ValueError(f"write_results: {name} must have shape {want}, got {a.shape}")
    return a


def write_results(
    out_dir: str | os.PathLike,
    normals,
    *,
    mask=None,
    imax=None,
    albedo=None,
    depth=None,
    status=None,
    status_names: Mapping[int, str] | None = None,
    normals_gt=None,
    settings: Mapping | None = None,
    dx: float = 1.0,
    dy: float = 1.0,
    mesh: str | None = "ply",
    overwrite: bool = False,
    outliers=None,
    camera=None,
) -> dict:
    """Write a solve's results into ``out_dir`` (all-or-nothing; files in the module docstring).

    **Arguments:**

    - ``out_dir``: output directory; must not exist or be empty unless ``overwrite=True``.
    - ``normals``: ``(H, W, 3)`` unit normals (SPEC frame).
    - ``mask``: ``(H, W)`` bool object mask, or ``None`` (all pixels).
    - ``imax``: ``(H, W)`` fitted scale; ``albedo``: ``(H, W)`` or ``(H, W, C)``.
    - ``depth``: ``(H, W)`` height field; also writes ``depth.png`` and, unless ``mesh`` is
      ``None``, ``mesh.<mesh>`` (``"ply"`` or ``"obj"``) via `jaxps.integrate.write_mesh`
      with pixel spacings ``dx``, ``dy``; with a perspective ``camera`` (`jaxps.Camera`) the
      depth is along the optical axis and the mesh's vertices are its back-projection, in
      camera coordinates. With ``albedo`` the PLY mesh carries it as vertex colours.
    - ``status``: ``(H, W)`` integer status codes; ``status_names`` maps codes to labels for
      the summary.
    - ``normals_gt``: ``(H, W, 3)`` ground truth; adds ``error_deg.npy`` and error statistics.
    - ``settings``: anything JSON-like describing the run (stored as given).
    - ``outliers``: ``(H, W)`` fraction of each pixel's usable observations rejected as
      outliers (``SolveResult.outlier_fraction()``); writes ``outlier_fraction.npy`` and
      ``outlier_fraction.png`` (grey, 0 → black, 1 → white) and their statistics.

    **Returns** the summary dict written to ``summary.json``::

        {"jaxps_version", "shape": [H, W], "settings": {...},
         "statistics": {"pixels", "pixels_in_mask", "normals_finite",
                        "angular_error_deg": {count, failed, mean, median, p90, p99, rms, max},
                        "status_counts": {label: count}, "imax": {...}, "albedo": {...},
                        "outliers": {pixels_with_outliers, mean_fraction, max_fraction},
                        "depth": {count, mean, median, min, max}},
         "depth_png_range": [min, max], "files": [...]}

    (keys for absent inputs are left out; statistics are over the mask).

    **Raises** `DataError` if ``out_dir`` may not be written, ``ValueError`` for bad shapes.
    """
    check_output_dir(out_dir, overwrite=overwrite)
    n = np.asarray(normals, dtype=np.float32)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"write_results: normals must be (H, W, 3), got {n.shape}")
    hw = n.shape[:2]
    m = None if mask is None else _as2d("mask", mask, hw).astype(bool)
    inside = np.ones(hw, bool) if m is None else m
    if mesh is not None and mesh not in ("ply", "obj"):
        raise ValueError(f"write_results: mesh must be 'ply', 'obj' or None, got {mesh!r}")

    stats: dict = {
        "pixels": int(np.prod(hw)),
        "pixels_in_mask": int(inside.sum()),
        "normals_finite": int(np.count_nonzero(np.all(np.isfinite(n), axis=-1) & inside)),
    }
    summary: dict = {"jaxps_version": _version(), "shape": list(hw), "settings": settings or {}}
    with OutputDir(out_dir, overwrite=overwrite) as out:
        out.write_npy("normals.npy", n)
        out.write_png("normals.png", encode_normal_map(n, m, bit_depth=8))
        for name, arr in (("imax", imax), ("albedo", albedo)):
            if arr is not None:
                a = _as2d(name, arr, hw, channels=name == "albedo").astype(np.float32)
                out.write_npy(f"{name}.npy", a)
                stats[name] = _summary_of(a[inside])
        if depth is not None:
            d = _as2d("depth", depth, hw).astype(np.float32)
            out.write_npy("depth.npy", d)
            img, rng = depth_to_uint16(d, m)
            out.write_png("depth.png", img)
            summary["depth_png_range"] = rng
            stats["depth"] = _summary_of(d[inside])
            if mesh is not None and np.isfinite(d[inside]).any():  # else no mesh to write
                try:
                    from ..integrate import write_mesh
                except ImportError as e:
                    raise ImportError(
                        f"write_results: jaxps.integrate.write_mesh is not available ({e}); "
                        "pass mesh=None to skip the mesh"
                    ) from e
                pts = None
                if camera is not None and camera.is_perspective:
                    fin = np.isfinite(d)
                    pts = np.asarray(camera.back_project(np.where(fin, d, 1.0)), np.float64)
                    pts = np.where(fin[..., None], pts, np.nan)
                cols = None
                if albedo is not None and mesh == "ply":
                    a = _as2d("albedo", albedo, hw, channels=True).astype(np.float64)
                    vals = a[inside][np.isfinite(a[inside])]
                    top = float(np.percentile(vals, 99)) if vals.size else 0.0
                    cols = a / top if top > 0 and (a.ndim == 2 or a.shape[-1] == 3) else None
                with out.path_for(f"mesh.{mesh}") as p:
                    write_mesh(p, d, m, dx=dx, dy=dy, points=pts, colors=cols)
        if status is not None:
            s = _as2d("status", status, hw)
            out.write_npy("status.npy", s)
            codes, counts = np.unique(s[inside], return_counts=True)
            names = dict(status_names or {})
            stats["status_counts"] = {
                str(names.get(int(c), int(c))): int(k) for c, k in zip(codes, counts)
            }
        if outliers is not None:
            f = np.clip(_as2d("outliers", outliers, hw).astype(np.float32), 0.0, 1.0)
            f = np.where(inside, f, 0.0).astype(np.float32)
            out.write_npy("outlier_fraction.npy", f)
            out.write_png("outlier_fraction.png", np.round(f * 255.0).astype(np.uint8))
            vals = f[inside]
            stats["outliers"] = {
                "pixels_with_outliers": int(np.count_nonzero(vals > 0)),
                "mean_fraction": float(vals.mean()) if vals.size else 0.0,
                "max_fraction": float(vals.max()) if vals.size else 0.0,
            }
        if normals_gt is not None:
            g = np.asarray(normals_gt)
            if g.shape != n.shape:
                raise ValueError(
                    f"write_results: normals_gt must have shape {n.shape}, got {g.shape}"
                )
            err, estats = angular_error_stats(n, g, m)
            out.write_npy("error_deg.npy", err)
            stats["angular_error_deg"] = estats
        summary["statistics"] = stats
        summary["files"] = sorted(out.files + ["summary.json"])
        summary = to_jsonable(summary)
        out.write_json("summary.json", summary)
    return summary
