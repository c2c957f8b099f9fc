r"""``jaxps solve`` for images larger than memory: read, solve and write by row bands.

**When.** `plan_bands` estimates the peak memory of the in-memory command (measured on the
2-core CI machine, 8 grey 16-bit PNGs: 0.96 GB at 1000², 2.0 GB at 2000², i.e. ~0.6 GB
plus ~350 bytes per pixel, see `in_memory_bytes`) and goes banded when that exceeds
``--max-memory`` (default: half the memory available now), or always with
``--band-rows N``. DiLiGenT-layout folders are always read whole (their loader also reads
the ground truth; their images are 612×512).

**Stages**, each holding about a band or a few image-sized 1- to 4-byte maps:

1. *frames* (`jaxps.io.open_stack`): ``.npy`` and uncompressed TIFF are read in place;
   PNG (whose codecs decode whole frames) is decoded once per frame into float32 ``.npy``
   frames in a hidden scratch folder beside the output (not the system temp, which may be
   a RAM disk), removed at the end.
2. *levels*: the image-level statistics of the solve — the peak behind the shadow
   threshold and the ``saturation="auto"`` plateau test, the Immerkær noise estimate —
   computed over the whole image band by band, equal to the in-memory values
   (`jaxps.solver._stream`); where the intensities are divided out or the channels
   averaged (which hide a clipped sensor's plateau), the saturated observations are found
   in the frames as read and marked in the grey stack as the in-memory command marks them
   (`saturation_bands`: two more passes).
3. *solve*: the in-memory solve's chunks, gathered from cached bands
   (`StackPixels`); outputs go by bands straight into the staged ``normals.npy``,
   ``imax.npy``, ``status.npy`` and ``outlier_fraction.npy`` (`ResultBands`).
4. *albedo* (colour): shading and per-channel albedo band by band.
5. *depth*: the in-memory integrator on the whole normal map when its measured ~130 bytes
   per pixel fit the budget (then identical to the in-memory run); else, for the default
   masked Poisson, the same solve in place in float32
   (`jaxps.integrate._inplace`, ~32 bytes per pixel: equal to the CG tolerance); else
   (perspective / bilateral / fft / dct too large) depth and mesh are skipped, with a
   message.
6. *pictures* and *mesh*: ``normals.png``, ``depth.png``, ``outlier_fraction.png`` and the
   binary PLY are encoded band by band (`jaxps.io._bandwrite`); the summary's statistics
   are those of `jaxps.io.write_results` (same functions on the same values).

Everything is written into the all-or-nothing `jaxps.io.OutputDir` as before. What the
banded run prints and writes equals the in-memory run's, bit for bit (``normals.npy``,
``status.npy``, ``imax.npy``, ``albedo.npy``, ``outlier_fraction.npy``, the PNGs' pixels
(their bytes differ: libpng's row filters in memory, filter None per band), the PLY,
the summary's statistics; ``tests/test_outofcore.py``), except:

- the extra ``out of core`` lines and ``settings.bands`` in ``summary.json``;
- the depth (and so ``depth.png``, the mesh and the depth statistics) when the in-place
  masked Poisson ran: equal to the CG tolerance, not bit for bit; at 5000² its recomputed
  float32 residual stalls at ~1e-3 (the JAX solver's float32 would too);
- colour *and* a perspective camera: ``albedo.npy`` in the last float32 digit (~4e-7), as
  XLA's code for the map with per-pixel views varies with the array shape (measured;
  orthographic shading is bitwise independent of the band);
- a NaN in a float input file is reported with the count of its band.

The per-stage peak resident memory (sampled every 20 ms) is printed at the end. Measured
(``benchmarks/bench_outofcore.py``: 8 × 5000² 16-bit grey PNGs, eq. 12, a disc mask of 15.7
million pixels, 2 shared cores): 1.43 GB peak RSS (``/usr/bin/time -v``), 2 min 18 s
(3 min 20 s under load); by stage: frames 0.52, solve 0.80, depth (in place) 1.43,
pictures/mesh/summary 1.07 GB. The in-memory run would need ~8.8 GB. At 2000² (same
load): banded 0.80 GB / 22 s, in memory 1.93 GB / 25 s, identical normals, status and
I_max.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .solver._stream import AbstractPixelSource, AbstractSink

__all__ = ["plan_bands", "solve_banded", "BandPlan", "in_memory_bytes", "parse_size"]

#: Measured: the in-memory ``jaxps solve`` (K = 8, grey) holds ~0.6 GB + ~350 B/pixel.
BASE_BYTES = 600 * 2**20
#: Measured: JAX's masked Poisson (``integrate(method="auto")``): ~130 B/pixel at 2000².
JAX_INTEGRATE_BYTES_PER_PIXEL = 130
#: The in-place masked Poisson: 7 float32 + 3 bool maps and SciPy's DCT buffer.
INPLACE_INTEGRATE_BYTES_PER_PIXEL = 36


def parse_size(text: str) -> int:
    """``"2G"``, ``"512M"``, ``"1.5GB"``, ``"1000000"`` → bytes (binary units)."""
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    scale = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(t[-1:], 1)
    t = t[:-1] if t[-1:] in "KMGT" else t
    try:
        v = float(t) * scale
    except ValueError:
        raise ValueError(f"not a memory size: {text!r} (e.g. 2G, 512M)") from None
    if not v > 0:
        raise ValueError(f"memory size must be positive, got {text!r}")
    return int(v)


def available_memory() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (Linux), else psutil's, else ``None``."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        return None


def in_memory_bytes(k: int, h: int, w: int, channels: int = 1, robust: bool = False) -> int:
    """Estimated peak memory of the in-memory ``jaxps solve`` (module docs): the float32
    stack (and its grey copy for colour) plus ~320 B/pixel of solver outputs, their copies
    in the command, the masked-Poisson depth and the writers' float64 temporaries."""
    per_px = 4 * k * channels + (4 * k if channels > 1 else 0) + 320 + (k if robust else 0)
    return BASE_BYTES + per_px * h * w


class BandPlan:
    """How a banded run reads and writes: ``band_rows`` rows at a time, within ``budget``
    bytes; ``reason`` says why it is banded."""

    def __init__(self, shape: tuple[int, ...], band_rows: int, budget: int | None, reason: str):
        self.shape = shape
        self.band_rows = band_rows
        self.budget = budget
        self.reason = reason

    def fits(self, nbytes: int) -> bool:
        return self.budget is None or BASE_BYTES + nbytes <= self.budget


def _band_rows_for(shape, budget) -> int:
    """Rows per band: ~18 bytes per sample while reading (raw, float64 scaling, float32)
    plus ~40 bytes per pixel of output buffers, in at most 1/8 of the budget (≤ 256 MB)."""
    k, h, w = shape[:3]
    c = shape[3] if len(shape) == 4 else 1
    per_row = w * (18 * k * c + 40)
    room = min(256 * 2**20, (budget or 2**31) // 8)
    return int(max(8, min(h, room // per_row)))


def plan_bands(args) -> BandPlan | None:
    """`BandPlan` for ``jaxps solve`` ``args``, or ``None`` for the in-memory path (module
    docs). Reads only file headers; an unreadable header means in memory (whose loader then
    names the problem)."""
    from .io import DataError
    from .io._bands import stack_shape

    d = Path(args.data)
    if d.is_dir() and (d / "filenames.txt").exists():
        return None
    try:
        shape = stack_shape(d)
    except (DataError, OSError):
        return None
    if len(shape) < 3:
        return None
    k, h, w = shape[:3]
    c = shape[3] if len(shape) == 4 else 1
    budget = None if args.max_memory is None else parse_size(args.max_memory)
    if args.band_rows is not None:
        return BandPlan(shape, min(int(args.band_rows), h), budget,
                        f"--band-rows {args.band_rows}")
    if budget is None:
        avail = available_memory()
        budget = None if avail is None else avail // 2
        label = "half the available memory"
    else:
        label = "--max-memory"
    need = in_memory_bytes(k, h, w, c, args.robust == "on" or args.map == "auto")
    if budget is None or need <= budget:
        return None
    return BandPlan(shape, _band_rows_for(shape, budget), budget,
                    f"in memory needs ~{need / 2**30:.1f} GB, more than {label} "
                    f"({budget / 2**30:.1f} GB)")


# ---------------------------------------------------------------------------------------------
# the solver's source and sink


class StackPixels(AbstractPixelSource):
    """The grey stack of a `jaxps.io.BandedStack` as the solver's pixel source: chunks are
    gathered from a cached band of ``band_rows`` rows (re-read from the chunk's first row
    when a chunk leaves it)."""

    def __init__(self, stack, band_rows: int):
        self.stack = stack.grey()
        self.band_rows = int(band_rows)
        self._c0 = self._c1 = 0
        self._band = None

    @property
    def shape(self):
        return self.stack.shape

    @property
    def dtype(self):
        return self.stack.dtype

    def bands(self):
        for _, band in self.stack.bands(self.band_rows):
            yield band

    def take_rows(self, rows, image):
        return self.stack.frame_rows(image, rows)

    def gather(self, pixels):
        k, h, w = self.shape
        rows = pixels // w
        out = np.empty((k, pixels.size), self.dtype)
        i = 0
        while i < pixels.size:
            if not self._c0 <= rows[i] < self._c1:
                self._c0 = int(rows[i])
                self._c1 = min(h, self._c0 + self.band_rows)
                self._band = None  # free it before reading the next
                self._band = self.stack.rows(self._c0, self._c1).reshape(k, -1)
            j = int(np.searchsorted(rows, self._c1, side="left"))
            out[:, i:j] = self._band[:, pixels[i:j] - self._c0 * w]
            i = j
        return out

    def release(self) -> None:
        self._band = None
        self._c0 = self._c1 = 0


class ResultBands(AbstractSink):
    """The solve's outputs, as the command writes them (normals NaN where unsolved, I_max,
    status, outlier fraction 0 outside the mask), band by band into ``files`` (`NpyRows`
    by name); also the robust inlier counts of the summary."""

    def __init__(self, files: dict, shape: tuple[int, int], band_rows: int, mask,
                 robust: bool, frac_dtype):
        from .solver import Status

        self.files, self.shape, self.band_rows = files, shape, band_rows
        self.mask, self.robust, self.frac_dtype = mask, robust, np.dtype(frac_dtype)
        self.masked = int(Status.MASKED)
        self.n_obs = self.n_kept = 0
        self._b0 = 0
        self._new_band()

    def _new_band(self) -> None:
        h, w = self.shape
        n = max(0, min(self.band_rows, h - self._b0))
        self.normals = np.full((n * w, 3), np.nan, np.float32)
        self.imax = np.zeros(n * w, np.float32)
        self.status = np.full(n * w, self.masked, np.int8)
        self.frac = np.zeros(n * w, np.float32) if self.robust else None

    def _flush(self) -> None:
        h, w = self.shape
        n = self.imax.size // w
        if n == 0:
            return
        b0 = self._b0
        self.files["normals.npy"].write(b0, self.normals.reshape(n, w, 3))
        self.files["imax.npy"].write(b0, self.imax.reshape(n, w))
        self.files["status.npy"].write(b0, self.status.reshape(n, w))
        if self.robust:
            f = np.clip(self.frac.reshape(n, w), 0.0, 1.0)
            if self.mask is not None:
                f = np.where(self.mask[b0:b0 + n], f, 0.0).astype(np.float32)
            self.files["outlier_fraction.npy"].write(b0, f)
        self._b0 += n
        self._new_band()

    def write(self, pixels, outputs):
        w = self.shape[1]
        rows = pixels // w
        i = 0
        while i < pixels.size:
            while rows[i] >= self._b0 + self.imax.size // w:
                self._flush()
            j = int(np.searchsorted(rows, self._b0 + self.imax.size // w, side="left"))
            at = pixels[i:j] - self._b0 * w
            nrm = np.asarray(outputs["normals"][i:j], np.float32)
            solved = np.linalg.norm(nrm, axis=-1) > 0
            self.normals[at] = np.where(solved[:, None], nrm, np.float32(np.nan))
            self.imax[at] = outputs["imax"][i:j]
            st = outputs["status"][i:j]
            self.status[at] = st
            if self.robust:
                used = outputs["n_used"][i:j]
                kept = outputs["n_inliers"][i:j]
                inside = st != self.masked
                self.n_obs += int(used[inside].sum())
                self.n_kept += int(kept[inside].sum())
                # SolveResult.outlier_fraction in the default float of JAX
                ft = self.frac_dtype.type
                frac = ft(1.0) - kept.astype(ft) / np.maximum(used, 1).astype(ft)
                self.frac[at] = np.where(used > 0, frac, ft(0.0))
            i = j

    def close(self) -> None:
        while self._b0 < self.shape[0]:
            self._flush()


# ---------------------------------------------------------------------------------------------
# memory of each stage


class StageMemory:
    """Peak resident memory per stage, sampled every 20 ms from ``/proc/self/statm`` (Linux;
    elsewhere nothing is reported). ``with mem.stage("solve"): ...``."""

    def __init__(self):
        self.peaks: dict[str, int] = {}
        self._now: str | None = None
        self._stop = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
        self._ok = os.path.exists("/proc/self/statm")
        if self._ok:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()

    def _rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self._page

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            name = self._now
            if name is not None:
                self.peaks[name] = max(self.peaks.get(name, 0), self._rss())

    @contextlib.contextmanager
    def stage(self, name: str):
        self._now = name
        if self._ok:
            self.peaks[name] = max(self.peaks.get(name, 0), self._rss())
        try:
            yield
        finally:
            if self._ok:
                self.peaks[name] = max(self.peaks.get(name, 0), self._rss())
            self._now = None

    def close(self) -> str:
        self._stop.set()
        return ", ".join(f"{k} {v / 2**30:.2f}" for k, v in self.peaks.items())


# ---------------------------------------------------------------------------------------------
# the command


def _scratch_dir(out: Path) -> Path:
    parent = Path(os.path.abspath(out)).parent
    parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{Path(out).name}.frames-", dir=parent))


def _rows_of(path, band_rows, h):
    from .io._bandwrite import read_npy_rows

    for r0 in range(0, h, band_rows):
        yield r0, read_npy_rows(path, r0, r0 + band_rows)


def solve_banded(args, plan: BandPlan, *, rmap, robust: bool, t_start: float,
                 load_folder: Callable, check_camera: Callable, auto_map: Callable,
                 settings: Callable, report: Callable, progress) -> int:
    """``jaxps solve`` by bands (module docs); ``load_folder(args, open_stack=...)``,
    ``check_camera(args, camera)``, ``auto_map``, ``settings``, ``report`` and ``progress``
    are the command's own loader, camera check, ``--map auto`` step, ``summary.json``
    settings, closing lines and progress bar (passed in: this module sits below the
    command line). **Returns** the exit code."""
    mem = StageMemory()
    scratch = _scratch_dir(args.out)
    try:
        return _run(args, plan, rmap, robust, t_start, load_folder, check_camera, auto_map,
                    settings, report, progress, mem, scratch)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        line = mem.close()
        if line:
            print(f"out of core: peak resident memory by stage [GB]: {line}")


def _run(args, plan, rmap, robust, t_start, load_folder, check_camera, auto_map,
         make_settings, report, progress, mem, scratch):
    import jax

    from . import Status
    from . import solve as ps_solve
    from .io import DataError, OutputDir, channel_albedo
    from .io._bands import open_stack
    from .io._bandwrite import NpyRows

    band = plan.band_rows
    print(f"out of core: {plan.reason}; row bands of {band} rows")
    with mem.stage("frames"):
        stack, lights, mask, _gt, layout, camera, raw = load_folder(
            args, open_stack=lambda d: open_stack(d, scratch), with_saturated=True)
    perspective = camera is not None and camera.is_perspective
    check_camera(args, camera)
    colour = stack.ndim == 4
    k, h, w = stack.shape[:3]
    npx = int(mask.sum()) if mask is not None else h * w
    grey, sat_kw, n_sat = stack.grey(), {}, 0
    if raw is not None:
        with mem.stage("levels"):
            marks = saturation_bands(raw, grey, band)
        if marks is not None:
            grey, sat_kw, n_sat = marks
    print(f"jaxps solve: {args.data} ({layout}, {k} images {w}x{h}"
          f"{', colour (solved on grey)' if colour else ''}, {npx} pixels to solve"
          f"{f', perspective camera fx = {camera.fx:.1f} px' if perspective else ''}"
          f"{f', {n_sat} saturated observations dropped' if n_sat else ''})")
    source = StackPixels(grey, band)
    views = camera.view_vectors((h, w), np.float32) if perspective else None
    fit = None
    if rmap is None:
        with mem.stage("auto map"):
            rmap, fit = _auto_map_banded(source, lights, mask, args, robust, auto_map, views,
                                         sat_kw.get("saturation"))
    eq = f"normalized eq. (17), I_max = {args.imax:g}" if args.imax else "unnormalized eq. (16)"
    print(f"map: {args.map} ({type(rmap).__name__}); {eq}"
          f"{'; robust (outlier-aware)' if robust else ''}")

    frac_dtype = jax.dtypes.canonicalize_dtype(np.float64)
    with OutputDir(args.out, overwrite=args.force) as out, contextlib.ExitStack() as files:
        def npy(name, shape, dtype):
            path = files.enter_context(out.path_for(name))
            return path, files.enter_context(NpyRows(path, shape, dtype))

        paths, writers = {}, {}
        for name, shape, dtype in (("normals.npy", (h, w, 3), np.float32),
                                   ("imax.npy", (h, w), np.float32),
                                   ("status.npy", (h, w), np.int8)) + (
                (("outlier_fraction.npy", (h, w), np.float32),) if robust else ()):
            paths[name], writers[name] = npy(name, shape, dtype)
        sink = ResultBands(writers, (h, w), band, mask, robust, frac_dtype)
        from .cli import solve_options
        progress.begin(npx)
        with mem.stage("solve"):
            try:
                ps_solve(source, lights, rmap, imax=args.imax, mask=mask, progress=progress,
                         chunk_size=args.chunk_size, robust=robust,
                         camera=camera if perspective else None, sink=sink, **sat_kw,
                         **solve_options(args, robust, k))
            except ValueError as e:
                raise DataError(args.data, f"cannot solve: {e}",
                                "check the lights and the images") from None
            sink.close()
            source.release()
        for wr in writers.values():
            wr.close()

        albedo_path = None
        if colour:
            with mem.stage("albedo"):
                albedo_path, wr = npy("albedo.npy", (h, w, stack.shape[3]), np.float32)
                # float64 as channel_albedo gives it: the mesh colours are made from it
                with NpyRows(scratch / "albedo64.npy", (h, w, stack.shape[3]),
                             np.float64) as wr64:
                    _albedo_bands(stack, rmap, lights, paths["normals.npy"], views, band,
                                  (wr, wr64), channel_albedo)
                wr.close()

        depth = None
        note = None
        if args.integrate != "none":
            with mem.stage("depth"):
                depth, note = _depth(args, plan, paths["normals.npy"], mask, camera,
                                     perspective, (h, w), band)
        settings = make_settings(
            args, layout, rmap, robust, camera, perspective, lights,
            inliers=(sink.n_obs, sink.n_kept) if robust else None, fit=fit,
            extra={"bands": {"band_rows": plan.band_rows, "reason": plan.reason}})
        with mem.stage("write"):
            summary, mesh_note = _write(out, files, paths, albedo_path, depth, mask, (h, w),
                                        plan, settings, robust,
                                        {int(s): s.name for s in Status},
                                        scratch / "albedo64.npy",
                                        camera if perspective else None)
        for line in (note, mesh_note):
            if line:
                print(line)
    report(args, summary, settings, robust, depth, t_start)
    return 0


def saturation_bands(raw, grey, band_rows: int):
    """The saturated observations of ``jaxps solve``'s in-memory path, band by band:
    ``(marked, solve keywords, count)`` or ``None`` (none, or exactly those the solver's
    ``saturation="auto"`` finds in ``grey``). ``raw``: the stack as read
    (`jaxps.io.BandedStack`, colour or grey), whose plateau rule
    (`jaxps.solver._observations.raw_saturation`) flags an observation when any channel is
    clipped; ``grey``: the solver's stack (divided, averaged). ``marked``: ``grey`` with
    the flagged observations at ``saturation=`` (twice the largest unflagged value) and
    ``shadow_threshold=`` from that value, as `jaxps.solver._observations.mark_saturated`
    gives them in memory (the same numbers). Two passes over the bands: the plateau, then
    the flags (as ``+inf`` through the transforms, which keep it) and the peaks."""
    from .solver._observations import SHADOW_FRACTION, auto_saturation, image_peak
    from .solver._stream import merge_peak

    raw = raw.as_read()
    acc = (0.0, 0, 0)
    for _, b in raw.bands(band_rows):
        acc = merge_peak(acc, image_peak(b))
    level = auto_saturation(*acc, len(raw))
    if not np.isfinite(level):
        return None
    flagged = grey.map_raw(lambda a, _: np.where(a >= level, np.inf, a))
    n_sat, top = 0, 0.0  # flagged count; largest unflagged valid value
    g_acc, lo, hi = (0.0, 0, 0), np.inf, -np.inf  # for the auto rule on grey
    for (_, f), (_, g) in zip(flagged.bands(band_rows), grey.bands(band_rows)):
        m = np.isposinf(f)
        n_sat += int(np.count_nonzero(m))
        with np.errstate(invalid="ignore"):
            top = max(top, float(np.max(f, where=np.isfinite(f) & (f >= 0), initial=0.0)))
        g_acc = merge_peak(g_acc, image_peak(g))
        if m.any():
            lo, hi = min(lo, float(np.min(g[m]))), max(hi, float(np.max(g[m])))
    g_level = auto_saturation(*g_acc, len(raw))
    if n_sat == 0 or (np.isfinite(g_level) and lo == hi == g_level and g_acc[1] == n_sat):
        return None  # the solver's own rule drops exactly these (as in memory)
    sentinel = min(2.0 * top, float(np.finfo(grey.dtype).max)) if top > 0 else 1.0
    marked = flagged.map(lambda a, _: np.where(np.isposinf(a), np.asarray(sentinel, a.dtype),
                                               a))
    return marked, dict(saturation=sentinel, shadow_threshold=SHADOW_FRACTION * top), n_sat


def _auto_map_banded(source, lights, mask, args, robust, auto_map, views, saturated_at=None):
    """``--map auto`` on the subsample `jaxps.fit.auto_map` would draw, gathered from the
    bands (its rule for usable pixels evaluated band by band); observations at or above
    ``saturated_at`` (the marks of `saturation_bands`) as shadowed, as in memory."""
    from .fit._auto import sample_pixels

    def unmarked(a):
        return a if saturated_at is None else np.where(a >= saturated_at, 0.0, a).astype(a.dtype)

    k, h, w = source.shape
    inside = np.ones(h * w, bool) if mask is None else np.asarray(mask, bool).ravel().copy()
    for i, b in enumerate(source.bands()):
        r0 = i * source.band_rows
        flat = unmarked(b.reshape(k, -1))
        with np.errstate(invalid="ignore"):
            ok = np.all(np.isfinite(flat), axis=0) & np.any(flat > 0, axis=0)
        inside[r0 * w: r0 * w + ok.size] &= ok
    try:
        sel = sample_pixels(inside, 1000, 0)
    except ValueError:
        sel = np.zeros(0, np.int64)
    sub = unmarked(source.gather(sel))
    v = None if views is None else np.asarray(views).reshape(-1, 3)[sel]
    return auto_map(sub, lights, None, args.imax, sys.stdout, robust=robust, views=v)


def _albedo_bands(stack, rmap, lights, normals_path, views, band, writers, channel_albedo):
    lights32 = np.asarray(lights, np.float32)
    h = stack.shape[1]
    for r0, n in _rows_of(normals_path, band, h):
        solved = np.linalg.norm(n, axis=-1) > 0
        vw = None if views is None else views[r0:r0 + len(n)]
        shading = np.asarray(rmap.image(lights32, np.where(solved[..., None], n, 0.0), vw))
        rho = channel_albedo(stack.rows(r0, r0 + len(n)), shading, mask=solved)
        for wr in writers:
            wr.write(r0, rho)


def _depth(args, plan, normals_path, mask, camera, perspective, shape, band):
    """``(depth (H, W) float32 or None, note)``: the stage 5 of the module docs."""
    from .integrate import integrate
    from .integrate._inplace import masked_poisson_inplace
    from .integrate._integrate import _check_facing

    h, w = shape
    npx = h * w
    method = args.integrate
    if plan.fits((JAX_INTEGRATE_BYTES_PER_PIXEL + 16) * npx):
        normals = np.empty((h, w, 3), np.float32)
        for r0, n in _rows_of(normals_path, band, h):
            normals[r0:r0 + len(n)] = n
        solved = np.linalg.norm(normals, axis=-1) > 0
        if not solved.any():
            return None, None
        dom = solved if mask is None else (solved & mask)
        depth = np.asarray(integrate(np.where(dom[..., None], normals, 0.0), dom,
                                     method=method, camera=camera if perspective else None))
        return np.where(dom, depth, np.nan).astype(np.float32), None
    if method not in ("auto", "masked") or perspective or \
            not plan.fits(INPLACE_INTEGRATE_BYTES_PER_PIXEL * npx):
        need = (JAX_INTEGRATE_BYTES_PER_PIXEL + 16) * npx + BASE_BYTES
        return None, (f"depth: not integrated: --integrate {method} over {npx} pixels needs "
                      f"~{need / 2**30:.1f} GB, more than the budget; the masked Poisson of "
                      "--integrate auto (orthographic) runs out of core")
    dom_rows = {}

    def gradient_rows(r0, r1):
        from .io._bandwrite import read_npy_rows

        n = read_npy_rows(normals_path, r0, r1)
        solved = np.linalg.norm(n, axis=-1) > 0
        dom = solved if mask is None else solved & mask[r0:r1]
        n = np.where(dom[..., None], n, np.float32(0.0))
        _check_facing(n, dom)
        nz = np.maximum(n[..., 2], np.float32(1e-3))
        p, q = -n[..., 0] / nz, -n[..., 1] / nz
        dom_rows[r0] = dom
        return p, q, dom & np.isfinite(p) & np.isfinite(q)

    z, info = masked_poisson_inplace(gradient_rows, (h, w), band_rows=band)
    any_solved = False
    for r0, dom in dom_rows.items():
        z[r0:r0 + len(dom)][~dom] = np.nan
        any_solved |= bool(dom.any())
    if not any_solved:
        return None, None
    return z, (f"depth: masked Poisson in place (float32, out of core): {info['num_steps']} CG "
               f"steps, relative residual {info['rel_residual']:.1e}")


def _write(out, files, paths, albedo_path, depth, mask, shape, plan, settings, robust,
           status_names, albedo64, camera) -> tuple[dict, str | None]:
    """The files and the summary of `jaxps.io.write_results`, band by band; and a note when
    the mesh is skipped (a perspective mesh larger than the budget)."""
    from .io._bandwrite import NpyRows, write_mesh_rows, write_png_bands
    from .io._maps import encode_normal_map
    from .io._writers import _summary_of, _version, to_jsonable

    h, w = shape
    band = plan.band_rows
    mesh_note = None
    hw = (h, w)

    def m_rows(r0, n):
        return None if mask is None else mask[r0:r0 + n]

    def inside_rows(r0, n):
        return np.ones((n, w), bool) if mask is None else mask[r0:r0 + n]

    def collect(path):
        parts = []
        for r0, a in _rows_of(path, band, h):
            parts.append(a[inside_rows(r0, len(a))])
        return np.concatenate(parts)

    inside_total = h * w if mask is None else int(mask.sum())
    finite = 0
    for r0, n in _rows_of(paths["normals.npy"], band, h):
        finite += int(np.count_nonzero(np.all(np.isfinite(n), axis=-1) & inside_rows(r0, len(n))))
    stats: dict = {"pixels": h * w, "pixels_in_mask": inside_total, "normals_finite": finite}
    summary: dict = {"jaxps_version": _version(), "shape": list(hw), "settings": settings}

    # the order of write_results: normals, normals.png, imax, albedo, depth, status, outliers
    with out.path_for("normals.png") as p:
        write_png_bands(p, (encode_normal_map(n, m_rows(r0, len(n)), bit_depth=8)
                            for r0, n in _rows_of(paths["normals.npy"], band, h)), h, w)
    stats["imax"] = _summary_of(collect(paths["imax.npy"]))
    if albedo_path is not None:
        stats["albedo"] = _summary_of(collect(albedo_path))
    if depth is not None:
        dpath = files.enter_context(out.path_for("depth.npy"))
        with NpyRows(dpath, hw, np.float32) as f:
            f.write(0, depth)
        inside = np.ones(hw, bool) if mask is None else mask
        valid = np.isfinite(depth) & inside
        rng = None
        if valid.any():
            lo = float(depth[valid].min())
            hi = float(depth[valid].max())
            rng = (lo, hi)
        scale = 65535.0 / (rng[1] - rng[0]) if rng and rng[1] > rng[0] else 0.0

        def depth_png(r0, r1):
            d = depth[r0:r1].astype(np.float64)
            v = valid[r0:r1]
            if rng is None:
                return np.zeros(d.shape, np.uint16)
            img = np.where(v, np.round((np.where(v, d, rng[0]) - rng[0]) * scale), 0)
            return img.astype(np.uint16)

        with out.path_for("depth.png") as p:
            write_png_bands(p, (depth_png(r0, min(h, r0 + band)) for r0 in range(0, h, band)),
                            h, w)
        summary["depth_png_range"] = rng
        stats["depth"] = _summary_of(depth[inside])
        if np.isfinite(depth[inside]).any():
            top = None if albedo_path is None else _colour_scale(albedo64, collect)
            cols = None if top is None else _colour_rows(albedo64, top)
            if camera is None:
                with out.path_for("mesh.ply") as p:
                    write_mesh_rows(p, lambda r0, r1: (depth[r0:r1], valid[r0:r1]), hw,
                                    band_rows=band, colors=cols)
            elif plan.fits(64 * h * w):  # back-projected points: the whole-image writer
                mesh_note = _perspective_mesh(out, depth, mask, camera,
                                              None if top is None else (albedo64, top))
            else:
                mesh_note = ("mesh: not written: the perspective mesh of "
                             f"{h * w} pixels needs ~{64 * h * w / 2**30:.1f} GB more "
                             "than the budget")
    codes: dict[int, int] = {}
    for r0, s in _rows_of(paths["status.npy"], band, h):
        c, n = np.unique(s[inside_rows(r0, len(s))], return_counts=True)
        for ci, ni in zip(c.tolist(), n.tolist()):
            codes[ci] = codes.get(ci, 0) + ni
    stats["status_counts"] = {str(status_names.get(c, c)): codes[c] for c in sorted(codes)}
    if robust:
        vals = collect(paths["outlier_fraction.npy"])
        with out.path_for("outlier_fraction.png") as p:
            write_png_bands(p, (np.round(f * 255.0).astype(np.uint8)
                                for _, f in _rows_of(paths["outlier_fraction.npy"], band, h)),
                            h, w)
        stats["outliers"] = {
            "pixels_with_outliers": int(np.count_nonzero(vals > 0)),
            "mean_fraction": float(vals.mean()) if vals.size else 0.0,
            "max_fraction": float(vals.max()) if vals.size else 0.0,
        }
    summary["statistics"] = stats
    summary["files"] = sorted(out.files + ["summary.json"])
    summary = to_jsonable(summary)
    out.write_json("summary.json", summary)
    return summary, mesh_note


def _perspective_mesh(out, depth, mask, camera, colour) -> None:
    """`write_results`' perspective mesh (points from `Camera.back_project`), whole."""
    from .integrate import write_mesh

    fin = np.isfinite(depth)
    pts = np.asarray(camera.back_project(np.where(fin, depth, 1.0)), np.float64)
    pts = np.where(fin[..., None], pts, np.nan)
    colours = None if colour is None else np.load(colour[0]) / colour[1]
    with out.path_for("mesh.ply") as p:
        write_mesh(p, depth, mask, points=pts, colors=colours)
    return None


def _colour_scale(albedo_path, collect) -> float | None:
    """The scale of `write_results`' PLY vertex colours: the 99th percentile of the
    (float64) albedo over the mask; ``None``: no colours."""
    from .io._bands import npy_layout

    vals = collect(albedo_path)
    vals = vals[np.isfinite(vals)]
    top = float(np.percentile(vals, 99)) if vals.size else 0.0
    c = npy_layout(albedo_path)[1]
    return top if top > 0 and (len(c) == 2 or c[-1] == 3) else None


def _colour_rows(albedo_path, top):
    """Rows of the vertex colours, as `write_mesh` makes them from ``albedo / top``."""
    from .io._bandwrite import read_npy_rows

    def colours(r0, r1):
        a = read_npy_rows(albedo_path, r0, r1).astype(np.float64) / top
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=-1)
        return np.round(255.0 * np.clip(np.nan_to_num(a), 0.0, 1.0)).astype(np.uint8)

    return colours
