r"""The ``jaxps`` command line: ``demo``, ``solve`` and ``uniqueness``.

```sh
jaxps demo                                        # the paper's sphere, Lambertian vs eq. (12)
jaxps solve DATA/ballPNG --map tagare-eq12 --out results/ball
srun -N 4 jaxps solve DATA/ballPNG --map tagare-eq12 --out results/ball --distributed
jaxps uniqueness --map tagare-eq12 --zenith 25 --azimuths 0 120 -120 --plot J.png
```

Every subcommand's ``--help`` lists its options; exit codes (`EXIT_CODES`) are the same for
all of them. Errors in the data or the arguments print **one line**
``jaxps: error: <message>`` on stderr, with no traceback (``--debug`` shows it), and outputs
are written all-or-nothing (`jaxps.io.OutputDir`): a failed run leaves no output directory.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import time
import traceback
from pathlib import Path

__all__ = ["main", "build_parser", "EXIT_CODES"]

#: ``--model-tolerance``'s default with at least `MODEL_TOLERANCE_LIGHTS` lights: the misfit,
#: relative to a pixel's intensity, that the ok test allows for the calibration of a
#: measured folder (`jaxps.solver._noise`; the API's default is 0, and so is this one with
#: fewer lights).
MODEL_TOLERANCE = 0.01
#: The fewest lights with which ``--model-tolerance`` defaults to `MODEL_TOLERANCE`. With few
#: lights a normal can absorb a gross error of one light and leave a small residual:
#: measured with one light of the rig 60° off in azimuth, noise-free, eq. (12), the worst ok
#: pixel at tolerance 0.01 was 47.9° wrong with 8 lights, 4.5° with 12, 1.1° with 24,
#: 0.77° with 48 and 0.32° with 96 (at tolerance 0: none more than 0.1°).
MODEL_TOLERANCE_LIGHTS = 48


def default_model_tolerance(n_lights: int) -> float:
    """``--model-tolerance``'s default for a folder of ``n_lights`` lights."""
    return MODEL_TOLERANCE if n_lights >= MODEL_TOLERANCE_LIGHTS else 0.0


def solve_options(args, robust: bool, n_lights: int) -> dict:
    """The `jaxps.solve` options ``jaxps solve`` adds for a folder of ``n_lights`` lights,
    in memory or by row bands: the model tolerance (``--model-tolerance``, else
    `default_model_tolerance`, written back to ``args`` for ``summary.json``) and, for a
    robust ``--map auto``, the fits' inner options (`jaxps.fit.FIT_ROBUST_OPTIONS`: the
    fit's compiled solver serves the image too)."""
    if args.model_tolerance is None:
        args.model_tolerance = default_model_tolerance(n_lights)
    options = {"model_tolerance": args.model_tolerance}
    if robust and args.map == "auto":
        from .fit import FIT_ROBUST_OPTIONS

        options.update(FIT_ROBUST_OPTIONS)
    return options


#: Exit status of ``jaxps`` by meaning.
EXIT_OK = 0
EXIT_UNEXPECTED = 1
EXIT_USAGE = 2
EXIT_DATA = 3
EXIT_OUTPUT_EXISTS = 4
EXIT_NOT_UNIQUE = 5
EXIT_INTERRUPTED = 130

EXIT_CODES = {
    EXIT_OK: "success",
    EXIT_UNEXPECTED: "unexpected error (a bug: please report it with the --debug traceback)",
    EXIT_USAGE: "usage error: bad or missing command-line arguments",
    EXIT_DATA: "data error: a missing, corrupt or inconsistent input file",
    EXIT_OUTPUT_EXISTS: "the output exists and was not replaced (pass --force), or may not be",
    EXIT_NOT_UNIQUE: "uniqueness --strict only: the rig is not unique (Theorem 6.1)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C); nothing half-written is left",
}

_EPILOG = "exit codes:\n" + "\n".join(f"  {c:>3}  {m}" for c, m in EXIT_CODES.items())


class OutputExistsError(Exception):
    """The output path exists and may not be (over)written: exit code 4."""


class UsageError(Exception):
    """A command-line value is invalid in a way argparse cannot check: exit code 2."""


# ---------------------------------------------------------------------------------------------
# helpers shared by the subcommands


def _err(msg: str) -> None:
    print(f"jaxps: error: {' '.join(str(msg).splitlines())}", file=sys.stderr)


def check_output(path, force: bool, inputs=()) -> Path:
    """Fail early (before any long computation) if ``path`` may not be written.

    ``inputs``: the paths the command reads; an output that is one of them or contains one is
    refused, with or without ``force`` (replacing it would delete the input).

    **Raises** `OutputExistsError` for an existing non-empty directory without ``force``, one
    that jaxps did not write, a data folder, one holding files of the user's, or the input;
    `jaxps.io.DataError` for other problems.
    """
    from .io import OutputRefusedError, check_not_input, check_output_dir

    p = Path(path)
    try:
        check_not_input(p, [i for i in inputs if i is not None])
        return check_output_dir(p, overwrite=force)
    except OutputRefusedError as e:
        raise OutputExistsError(str(e)) from None


def _check_output_file(path, force: bool) -> Path:
    p = Path(path)
    if p.is_dir():
        raise OutputExistsError(f"{p}: is a directory; give a file name such as J.png")
    if p.exists() and not force:
        raise OutputExistsError(f"{p}: file exists; choose another name or pass --force")
    return p


class ProgressBar:
    """A progress bar on a stream (stderr by default) for the solver's ``progress(done,
    total)`` callback, drawn by tqdm.

    On a terminal tqdm redraws one line (at most every 0.1 s, and once at the end); anywhere
    else (a CI log, a pipe, a file) it prints one plain ASCII line per update, in the same
    format, with no carriage returns. Disabled, it does nothing.
    """

    FORMAT = "{desc}: {percentage:5.1f}% |{bar}| {n_fmt}/{total_fmt} px [{elapsed}<{remaining}]" \
        "{postfix}"

    def __init__(self, label: str = "solving", *, stream=None, enabled: bool = True,
                 width: int = 30):
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.width = width  # of the bar in log lines; on a terminal tqdm fits the window
        self.start = time.perf_counter()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = None  # the tqdm bar, on a terminal

    def begin(self, total: int) -> None:
        if self.enabled:
            self._show(0, total, "compiling")

    def __call__(self, done: int, total: int) -> None:
        if self.enabled:
            self._show(done, total, "")

    def _columns(self) -> int:
        """The terminal's width; 0 where it reports none (a pseudo-terminal of size 0x0, as
        ``script`` or ``docker run -t`` may give), where tqdm would draw nothing at all (its
        bars below the screen's last row are hidden, and that is row 0)."""
        try:
            return os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, OSError, ValueError):  # no fileno, not a terminal, closed
            return 0

    def _show(self, done: int, total: int, note: str) -> None:
        from tqdm import tqdm

        if not self.tty:
            line = tqdm.format_meter(
                done, total, time.perf_counter() - self.start, prefix=self.label, ascii=True,
                bar_format=self.FORMAT.replace("{bar}", f"{{bar:{self.width}}}"),
                postfix=note or None,
            )
            self.stream.write(line + "\n")
            self.stream.flush()
            return
        if self._bar is None:
            self._bar = tqdm(total=total, desc=self.label, file=self.stream,
                             bar_format=self.FORMAT, postfix=note or None, leave=True,
                             **({} if self._columns() else {"ncols": 80, "nrows": 24}))
        self._bar.set_postfix_str(note, refresh=False)
        self._bar.update(done - self._bar.n)
        if total and done >= total:
            self._bar.close()
            self._bar = None


def _map_from_name(name: str):
    from .reflectance import by_name

    try:
        return by_name(name)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _fmt(x, spec=".3f") -> str:
    return "—" if x is None else format(x, spec)


# ---------------------------------------------------------------------------------------------
# jaxps solve


def _load_folder(args, open_stack=None, with_saturated=False):
    """Images, lights, mask and ground truth from a DiLiGenT folder or a plain image folder.

    ``open_stack(path)``: instead of `jaxps.io.load_images`, e.g. `jaxps.io.open_stack` (a
    stack read by row bands; the radiometric steps then apply band by band).
    ``with_saturated``: also return the saturated observations found in the stack as read
    (``(K, H, W[, C])`` bool or ``None``; `jaxps.io.Dataset.saturated`); with ``open_stack``,
    where dividing the intensities or averaging the channels would hide them, the stack as
    read itself (`jaxps.io.BandedStack`: `jaxps._outofcore` finds them band by band), else
    ``None``."""
    import numpy as np

    from .io import (
        DataError,
        divide_intensities,
        linearize,
        load_diligent,
        load_images,
        load_lights,
        read_image,
    )
    from .solver._observations import raw_saturation

    d = Path(args.data)
    if not d.exists():
        raise DataError(d, "no such file or directory", "give the data folder")
    if d.is_dir() and (d / "filenames.txt").exists():
        ds = load_diligent(d, linearize=args.gamma, grey=args.grey, intrinsics=args.intrinsics)
        images, lights, mask, gt = ds.images, ds.lights, ds.mask, ds.normals_gt
        camera, saturated = ds.camera, ds.saturated
        layout = "DiLiGenT"
        if args.lights is not None:
            lf = load_lights(args.lights)
            if len(lf.directions) != len(images):
                raise DataError(
                    args.lights,
                    f"has {len(lf.directions)} lights but {d}/filenames.txt lists "
                    f"{len(images)} images",
                    "give one light per image",
                )
            lights = lf.directions
    else:
        images = load_images(d) if open_stack is None else open_stack(d)
        layout = "image folder" if d.is_dir() else "image stack"
        light_path = args.lights
        if light_path is None and d.is_dir():
            for cand in ("lights.json", "lights.csv", "light_directions.txt", "lights.txt"):
                if (d / cand).exists():
                    light_path = d / cand
                    break
        if light_path is None:
            raise DataError(
                d, "no light file found (lights.json, lights.csv or light_directions.txt)",
                "pass --lights FILE",
            )
        lf = load_lights(light_path)
        lights = lf.directions
        if len(lights) != len(images):
            raise DataError(
                light_path,
                f"has {len(lights)} lights for {len(images)} images in {d}",
                "give one light per image, in the images' order",
            )
        # before dividing and averaging the channels, which hide the clipped sensor values'
        # plateau (a gamma keeps it: one clipped value stays one value)
        saturated = None
        if lf.intensities is not None or images.ndim == 4:
            # out of core: the stack as read, its plateau found band by band later
            saturated = raw_saturation(images, len(images)) if open_stack is None else images
        if args.gamma is not None:
            images = _per_pixel(images, lambda a, i: linearize(a, gamma=float(args.gamma)))
        if lf.intensities is not None:
            e = np.asarray(lf.intensities)
            images = _per_pixel(images, lambda a, i: divide_intensities(a, e[i]))
        if args.grey and images.ndim == 4:
            from .io import to_grey
            from .io._images import any_over_channels

            images = _per_pixel(images, lambda a, i: to_grey(a), grey=True)
            if isinstance(saturated, np.ndarray):
                saturated = any_over_channels(saturated)
        camera = None
        kpath = Path(args.intrinsics) if args.intrinsics else (
            d / "K.txt" if d.is_dir() else None)
        if kpath is not None and (args.intrinsics or kpath.exists()):
            from .io import read_intrinsics

            camera = read_intrinsics(kpath)
        mask = None
        mpath = Path(args.mask) if args.mask else (d / "mask.png" if d.is_dir() else None)
        if mpath is not None and (args.mask or mpath.exists()):
            m = read_image(mpath)
            mask = (m.max(axis=-1) if m.ndim == 3 else m) > 0
        gt = None
    if args.mask is not None and layout == "DiLiGenT":
        m = read_image(args.mask)
        mask = (m.max(axis=-1) if m.ndim == 3 else m) > 0
    if mask is not None and mask.shape != images.shape[1:3]:
        raise DataError(
            args.mask or d / "mask.png",
            f"mask size {mask.shape[1]}x{mask.shape[0]} differs from the images "
            f"({images.shape[2]}x{images.shape[1]})",
            "give a mask of the image size",
        )
    images = images if open_stack is not None and layout != "DiLiGenT" else np.asarray(images)
    if with_saturated:
        return images, np.asarray(lights), mask, gt, layout, camera, saturated
    return images, np.asarray(lights), mask, gt, layout, camera


def _auto_finds(images, saturated) -> bool:
    """Whether ``saturation="auto"`` drops exactly the observations ``saturated`` of
    ``images`` (bool, their shape)."""
    import numpy as np

    from .solver._observations import raw_saturation

    found = raw_saturation(images, len(images))
    return found is not None and np.array_equal(found, saturated)


def _per_pixel(images, fn, *, grey=False):
    """``fn(images, indices of the images)`` on a loaded stack, or band by band on a
    `jaxps.io.BandedStack` (out of core; ``grey``: ``fn`` drops the channel axis)."""
    import numpy as np

    from .io import BandedStack

    if isinstance(images, BandedStack):
        return images.map(fn, grey=grey)
    return fn(images, np.arange(len(images)))


def _check_integrate_camera(args, camera) -> None:
    if camera is not None and camera.is_perspective and \
            args.integrate in ("fft", "dct", "masked"):
        raise UsageError(f"--integrate {args.integrate} is orthographic but the data has a "
                         "perspective camera (K.txt / --intrinsics): use auto or bilateral")


def _auto_map(images_grey, lights, mask, imax, out_stream, robust=True, views=None,
              saturation=None, with_alternatives=False):
    """``--map auto``: `jaxps.fit.auto_map` (robust joint fits of three-lobed maps with a
    Torrance–Sparrow, Trowbridge–Reitz and Phong lobe on a subsample, chosen by consensus):
    ``(rmap, fit)``, with ``with_alternatives`` also the maps to choose per pixel besides it
    (``AutoMap.alternatives``; without, the material check is not run)."""
    try:
        from .fit import auto_map
    except ImportError as e:
        raise UsageError(
            f"--map auto needs jaxps.fit.auto_map, which is not available here ({e}); "
            "choose a named map"
        ) from None
    try:
        res = auto_map(images_grey, lights, mask=mask, imax=imax, robust=robust, views=views,
                       saturation=saturation, materials=with_alternatives)
    except ValueError as e:
        from .io import DataError

        raise DataError(None, f"--map auto: {e}", "check the mask and the images") from None
    _print_auto_map(res, "--map auto", "", robust, out_stream,
                    "the map was refitted on the rest, and each pixel is solved with the map "
                    "or its diffuse part, whichever explains more of its observations")
    if with_alternatives:
        return res.rmap, res.fit, res.alternatives
    return res.rmap, res.fit


def _print_auto_map(am, what: str, where: str, robust: bool, out_stream, solved: str) -> None:
    """The log of an `AutoMap`: the choice with the families' consensus scores (best first),
    the BIC table, the chosen fit's report and, for a mixed surface, ``solved`` (how its
    pixels are solved); ``where``: what the subsample was drawn from."""
    scores = ", ".join(f"{n} {v:.0f}" for n, v in sorted(am.consensus.items(),
                                                         key=lambda kv: kv[1]))
    print(f"{what}: {'robust ' if robust else ''}joint fits on {am.pixels.size} pixels"
          f"{where} ({am.seconds:.1f} s); chosen by consensus: {am.name} (unexplained "
          f"observations: {scores})", file=out_stream)
    print(str(am.comparison), file=out_stream)
    print(str(am.fit.report), file=out_stream)
    if am.alternatives:
        print(f"materials: the map's diffuse part explains {100 * am.diffuse_fraction:.1f} % "
              "of the subsample clearly better (a surface matte or differently shiny in "
              f"places): {solved} (jaxps.solve_models)", file=out_stream)


def _auto_map_channels(images, lights, mask, imax, out_stream, robust=True, views=None,
                       saturation=None, with_alternatives=False):
    """``--map auto --per-channel``: `jaxps.fit.auto_map_channels` (the grey fit's family
    and material check, then every channel refitted from the grey map):
    ``(maps, grey fit, channel fits, alternatives per channel)``."""
    from .fit import auto_map_channels

    try:
        cm = auto_map_channels(images, lights, mask=mask, imax=imax, robust=robust,
                               views=views, saturation=saturation,
                               materials=with_alternatives)
    except ValueError as e:
        from .io import DataError

        raise DataError(None, f"--map auto: {e}", "check the mask and the images") from None
    am = cm.grey
    _print_auto_map(am, "--map auto --per-channel", " of the grey images", robust, out_stream,
                    "every channel's pixels are solved with its map or that map's diffuse "
                    "part, whichever explains more")
    print(f"every channel refitted from the grey map ({cm.seconds - am.seconds:.1f} s):",
          file=out_stream)
    for c, f in enumerate(cm.fits):
        print(f"channel {c}: {f.report}", file=out_stream)
    return list(cm.rmaps), am.fit, cm.fits, cm.alternatives


def _map_text(rmap) -> str:
    """The map with its parameter values, for ``summary.json`` (equinox's ``repr`` prints
    only the arrays' shapes: ``roughness=f32[]``)."""
    import equinox as eqx

    return eqx.tree_pformat(rmap, short_arrays=False)


def _colour_note(colour: bool, per_channel: bool) -> str:
    if not colour:
        return ""
    return ", colour (one map per channel)" if per_channel else ", colour (solved on grey)"


class _ChannelsAsOne:
    """The fields of a `SolveResult` the command line writes, from a per-channel solve
    (`jaxps.colour.solve_channels`): the combined normals and status, the grey I_max, and
    the observation counts summed over the channels."""

    def __init__(self, cs, weights_grey):
        import numpy as np

        self.normals, self.status, self.channels = cs.normals, cs.status, cs.channels
        self.imax = np.tensordot(cs.imax, weights_grey, axes=([-1], [0]))
        self.n_used = sum(np.asarray(r.n_used) for r in cs.channels)
        self.n_inliers = sum(np.asarray(r.n_used if r.n_inliers is None else r.n_inliers)
                             for r in cs.channels)

    def outlier_fraction(self):
        import numpy as np

        return np.where(self.n_used > 0, 1.0 - self.n_inliers / np.maximum(self.n_used, 1),
                        0.0)


def _solve_per_channel(images, lights, maps, bar, kw, alternatives=None):
    """``--per-channel``: every channel with its own map (and ``alternatives``, per
    channel, to choose among per pixel), normals combined (`jaxps.colour.solve_channels`);
    the progress bar counts the channels' pixels."""
    import numpy as np

    from .colour import solve_channels

    c = images.shape[-1]
    done = [0]

    def progress(n, total):
        bar(done[0] * total + n, c * total)
        if n >= total:
            done[0] += 1

    cs = solve_channels(images, lights, maps, progress=progress, alternatives=alternatives,
                        **kw)
    return _ChannelsAsOne(cs, np.full(c, 1.0 / c)), cs.imax


def _solve_settings(args, layout, rmap, robust, camera, perspective, lights, *, inliers=None,
                   fit=None, per_channel_maps=None, extra=None) -> dict:
    """The ``settings`` of ``summary.json`` of ``jaxps solve`` (in memory and by bands):
    ``inliers`` ``(usable, kept)`` observation counts of a robust solve, ``fit`` the
    ``--map auto`` fit, ``extra`` more entries (the bands) before those two."""
    import numpy as np

    settings = {
        "command": "solve",
        "data": str(args.data),
        "layout": layout,
        "map": args.map,
        "map_repr": _map_text(rmap),
        "equation": "normalized (17)" if args.imax else "unnormalized (16)",
        "imax": args.imax,
        "gamma": args.gamma,
        "integrate": args.integrate,
        "robust": robust,
        "model_tolerance": args.model_tolerance,
        "per_channel_maps": per_channel_maps,
        "camera": None if camera is None else {"K": np.asarray(camera.K).tolist(),
                                               "perspective": bool(perspective)},
        "lights": np.asarray(lights).tolist(),
    }
    settings.update(extra or {})
    if inliers is not None:
        n_obs, n_kept = inliers
        settings["inliers"] = {
            "observations_usable": n_obs,
            "observations_inliers": n_kept,
            "inlier_fraction": n_kept / n_obs if n_obs else None,
        }
    if fit is not None:
        settings["auto_fit"] = {"report": str(fit.report), "imax": fit.imax
                                if np.ndim(fit.imax) == 0 else None}
    return settings


def _report_solve(args, summary, settings, robust, depth, t_start, *, gt=None, normals=None,
                 mask=None) -> None:
    """The closing lines of ``jaxps solve`` (in memory and by bands): status counts,
    inliers, the error against ``gt`` (with ``normals``), the depth, what was written."""
    import numpy as np

    from .io import angular_error_stats

    stats = summary["statistics"]
    counts = ", ".join(f"{n} {c}" for n, c in stats.get("status_counts", {}).items())
    print(f"status: {counts}")
    if robust and settings["inliers"]["inlier_fraction"] is not None:
        print(f"inliers: {100 * settings['inliers']['inlier_fraction']:.2f} % of "
              f"{settings['inliers']['observations_usable']} usable observations "
              "(outlier_fraction.png)")
    if settings.get("materials"):
        frac = settings["materials"]["pixel_fraction"]
        print(f"materials: {100 * frac[0]:.1f} % of the solved pixels with the fitted map, "
              f"{100 * sum(frac[1:]):.1f} % with its diffuse part")
    if gt is not None:
        _, es = angular_error_stats(normals, gt, mask)
        print(f"angular error vs ground truth [deg] over {es['count']} pixels "
              f"({es['failed']} unsolved): mean {_fmt(es['mean'])}, median "
              f"{_fmt(es['median'])}, p90 {_fmt(es['p90'])}, rms {_fmt(es['rms'])}, "
              f"max {_fmt(es['max'])}")
    if depth is not None:
        print(f"depth: integrated ({args.integrate}) over {int(np.isfinite(depth).sum())} "
              "pixels")
    print(f"wrote {args.out}/ ({', '.join(summary['files'])}) in "
          f"{time.perf_counter() - t_start:.1f} s")


def _cmd_solve(args, job: bool = False) -> int:
    import numpy as np

    from . import Status
    from . import solve as ps_solve
    from ._heap import release_freed_memory
    from .integrate import integrate
    from .io import DataError, channel_albedo, to_grey, write_results
    from .io._images import any_over_channels

    t_start = time.perf_counter()
    if args.imax is not None and not (np.isfinite(args.imax) and args.imax > 0):
        raise UsageError(f"--imax must be a positive number, got {args.imax}")
    if args.gamma is not None and not (np.isfinite(args.gamma) and args.gamma > 0):
        raise UsageError(f"--gamma must be a positive number, got {args.gamma}")
    if args.chunk_size < 1:
        raise UsageError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    if args.model_tolerance is not None and not (
            np.isfinite(args.model_tolerance) and 0 <= args.model_tolerance < 1):
        raise UsageError(f"--model-tolerance must be in [0, 1), got {args.model_tolerance}")
    rmap = None if args.map == "auto" else _map_from_name(args.map)
    robust = args.robust == "on" or (args.robust == "auto" and args.map == "auto")
    if args.band_rows is not None and args.band_rows < 1:
        raise UsageError(f"--band-rows must be >= 1, got {args.band_rows}")
    from ._outofcore import parse_size, plan_bands, solve_banded

    if args.max_memory is not None:
        try:
            parse_size(args.max_memory)
        except ValueError as e:
            raise UsageError(f"--max-memory: {e}") from None
    with _job_step(job):  # in a job: a failure here on any process ends them all
        # before the long part; never into (or above) what this run reads
        if not job or _is_main():  # in a job, process 0 writes
            check_output(args.out, args.force, inputs=(args.data, args.lights, args.mask))
        plan = plan_bands(args)
        if plan is not None and (job or args.per_channel):
            raise UsageError(
                "these images would be solved out of core (row bands: they do not fit "
                f"--max-memory), which does not combine with "
                f"{'a distributed job' if job else '--per-channel'}; raise --max-memory or "
                "drop the option")
        if plan is None:
            images, lights, mask, gt, layout, camera, saturated = _load_folder(
                args, with_saturated=True)
    if plan is not None:  # images larger than memory: read, solved and written by row bands
        return solve_banded(args, plan, rmap=rmap, robust=robust, t_start=t_start,
                            load_folder=_load_folder, check_camera=_check_integrate_camera,
                            auto_map=_auto_map, settings=_solve_settings,
                            report=_report_solve, progress=ProgressBar("solving",
                                                                     enabled=not args.quiet))
    perspective = camera is not None and camera.is_perspective
    _check_integrate_camera(args, camera)
    colour = images.ndim == 4
    grey = to_grey(images) if colour else images
    k, h, w = grey.shape
    npx = int(mask.sum()) if mask is not None else h * w
    # Saturated observations (any channel clipped, found before the intensities were divided
    # out) are dropped by the grey solve and the map fit.
    sat_grey = None if saturated is None else (
        any_over_channels(saturated) if saturated.ndim == 4 else saturated)
    # --per-channel: each channel its own slice (solve_channels)
    sat_colour = saturated if args.per_channel and sat_grey is not None \
        and saturated.ndim == 4 else None
    del saturated
    if sat_grey is not None and _auto_finds(grey, sat_grey):
        sat_grey = None  # the solver's own plateau rule finds them (as out of core)
    n_sat = 0 if sat_grey is None else int(sat_grey.sum())
    print(f"jaxps solve: {args.data} ({layout}, {k} images {w}x{h}"
          f"{_colour_note(colour, args.per_channel)}, {npx} pixels to solve"
          f"{f', perspective camera fx = {camera.fx:.1f} px' if perspective else ''}"
          f"{f', {n_sat} saturated observations dropped' if n_sat else ''})")
    per_channel = bool(args.per_channel) and colour
    if args.per_channel and not colour:
        print("--per-channel: the images have one channel; solved as usual")
    fit = None
    views_img = camera.view_vectors((h, w), np.float32) if perspective else None
    channel_maps = channel_alts = channel_fits = None
    if per_channel:
        if rmap is not None:
            channel_maps = [rmap] * images.shape[-1]
        else:  # the grey fit's family, every channel refitted from its map
            channel_maps, fit, channel_fits, channel_alts = _auto_map_channels(
                images, lights, mask, args.imax, sys.stdout, robust=robust, views=views_img,
                saturation=sat_colour, with_alternatives=not job)
        rmap = channel_maps[0]
    alternatives = ()
    if rmap is None:  # --map auto on grey; the saturated observations dropped by the fit too
        # (the per-pixel choice among maps needs the whole image: not in a distributed job)
        rmap, fit, alternatives = _auto_map(
            grey, lights, mask, args.imax, sys.stdout, robust=robust, views=views_img,
            saturation=sat_grey if n_sat else None, with_alternatives=not job)
    if args.map == "auto":
        release_freed_memory()  # the fits' compilations (jaxps._heap)
    eq = f"normalized eq. (17), I_max = {args.imax:g}" if args.imax else "unnormalized eq. (16)"
    print(f"map: {args.map} ({type(rmap).__name__}); {eq}"
          f"{'; robust (outlier-aware)' if robust else ''}"
          f"{'; one map per channel' if per_channel else ''}")

    bar = ProgressBar("solving", enabled=not args.quiet)
    bar.begin(npx * (images.shape[-1] if per_channel else 1))
    channel_albedo_pc = None
    try:
        kw = dict(imax=args.imax, mask=mask, chunk_size=args.chunk_size, robust=robust,
                  camera=camera if perspective else None, distributed=job,
                  **solve_options(args, robust, k))
        if per_channel:
            if sat_colour is not None:
                kw["saturation"] = sat_colour
            res, channel_albedo_pc = _solve_per_channel(images, lights, channel_maps, bar, kw,
                                                        channel_alts)
        else:
            sat_kw = {}
            if n_sat:  # marked in the grey stack itself (the command's own copy)
                from .solver._observations import mark_saturated

                grey, thr, level = mark_saturated(grey, sat_grey.reshape(k, -1), None,
                                                  grey.dtype, in_place=True)
                grey = grey.reshape(k, h, w)
                sat_kw = dict(saturation=level, shadow_threshold=thr)
            if alternatives:
                from .solver import solve_models

                res = solve_models(grey, lights, (rmap, *alternatives), progress=bar,
                                   **sat_kw, **kw)
            else:
                res = ps_solve(grey, lights, rmap, progress=bar, **sat_kw, **kw)
    except ValueError as e:  # lights/images the solver cannot use (coplanar, K < 3, ...)
        raise DataError(args.data, f"cannot solve: {e}", "check the lights and the images") \
            from None
    # What the compilations freed goes back to the system before the outputs are made
    # (jaxps._heap: the peak of a cold 96-light colour folder ~1.6 -> ~1.4 GB).
    release_freed_memory()
    if job and not _is_main():
        return EXIT_OK  # process 0 integrates and writes the whole result
    status = np.asarray(res.status)
    normals = np.asarray(res.normals, dtype=np.float32)
    solved = np.linalg.norm(normals, axis=-1) > 0
    normals = np.where(solved[..., None], normals, np.float32(np.nan))
    imax = np.asarray(res.imax)

    depth = None
    if args.integrate != "none" and solved.any():
        dom = solved if mask is None else (solved & mask)
        method = {"fft": "fft", "dct": "dct", "masked": "masked", "auto": "auto",
                  "bilateral": "bilateral"}[args.integrate]
        depth = np.asarray(integrate(np.where(dom[..., None], normals, 0.0), dom, method=method,
                                     camera=camera if perspective else None))
        depth = np.where(dom, depth, np.nan).astype(np.float32)

    albedo = None
    if channel_albedo_pc is not None:
        albedo = np.where(solved[..., None], channel_albedo_pc, 0.0).astype(np.float32)
    elif colour:
        views = camera.view_vectors((h, w), np.float32) if perspective else None
        n_solved = np.where(solved[..., None], normals, 0.0)
        shading = np.asarray(rmap.image(np.asarray(lights, np.float32), n_solved, views))
        for j, alt in enumerate(alternatives, 1):  # each pixel with the map it was solved with
            shading = np.where(np.asarray(res.model)[None] == j, np.asarray(alt.image(
                np.asarray(lights, np.float32), n_solved, views)), shading)
        albedo = channel_albedo(images, shading, mask=solved)

    inliers = outliers = None
    if robust:
        used = np.asarray(res.n_used)
        kept = np.asarray(res.n_inliers)
        inside = status != int(Status.MASKED)
        inliers = (int(used[inside].sum()), int(kept[inside].sum()))
        outliers = np.asarray(res.outlier_fraction())
    extra = None

    def fractions(model, n_maps):
        model = np.asarray(model)[solved]
        return [float(np.mean(model == j)) if model.size else 0.0 for j in range(n_maps)]

    if alternatives:
        extra = {"materials": {
            "maps": ["fitted map", *["diffuse part"] * len(alternatives)],
            "alternatives_repr": [_map_text(a) for a in alternatives],
            "pixel_fraction": fractions(res.model, 1 + len(alternatives)),
        }}
    if channel_fits is not None:  # --map auto --per-channel
        extra = {"per_channel_fits": [str(f.report) for f in channel_fits]}
        if any(channel_alts):
            per = [fractions(r.model, 2) for r in res.channels]
            extra["materials"] = {
                "maps": ["fitted map", "diffuse part"],
                "alternatives_repr": [_map_text(a[0]) for a in channel_alts],
                "pixel_fraction": [float(np.mean(f)) for f in zip(*per)],
                "pixel_fraction_per_channel": per,
            }
    settings = _solve_settings(
        args, layout, rmap, robust, camera, perspective, lights, inliers=inliers, fit=fit,
        per_channel_maps=[_map_text(m) for m in channel_maps] if per_channel else None,
        extra=extra)
    status_names = {int(s): s.name for s in Status}
    summary = write_results(
        args.out, normals, mask=mask, imax=imax, albedo=albedo, depth=depth, status=status,
        status_names=status_names, normals_gt=gt, settings=settings, overwrite=args.force,
        mesh=None if depth is None else "ply", outliers=outliers,
        camera=camera if perspective else None,
    )
    _report_solve(args, summary, settings, robust, depth, t_start, gt=gt, normals=normals,
                 mask=mask)
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# jaxps solve as one process of a jax.distributed job (jaxps.distributed)


class JobError(Exception):
    """Another process of the job failed: this one exits with that process's exit code."""

    def __init__(self, msg: str, code: int):
        super().__init__(msg)
        self.code = code


def _is_main() -> bool:
    from .distributed import is_main

    return is_main()


def _cmd_solve_job(args) -> int:
    """``jaxps solve``, joining a job first when asked (``--distributed``, ``--coordinator``,
    ``--num-processes``, ``--process-id``); processes other than 0 print nothing on stdout."""
    job = args.distributed or any(v is not None for v in (
        args.coordinator, args.num_processes, args.process_id))
    if not job:
        return _cmd_solve(args)
    from .distributed import initialize

    try:
        index, count = initialize(args.coordinator, args.num_processes, args.process_id)
    except Exception as e:  # noqa: BLE001 - any failure to join is the arguments' or the network's
        raise UsageError(f"cannot join the distributed job: {e} (outside SLURM / Open MPI "
                         "give --coordinator HOST:PORT --num-processes N --process-id I)") \
            from None
    if index == 0:
        print(f"jaxps solve: process 0 of a job of {count}")
        return _cmd_solve(args, job=True)
    args.quiet = True
    with contextlib.redirect_stdout(io.StringIO()):
        return _cmd_solve(args, job=True)


@contextlib.contextmanager
def _job_step(job: bool):
    """In a job, every process learns at the end of the block whether all the others got
    through it (one all-gather of exit codes), so that a failure on one (a missing file on
    its node, an output process 0 may not write) ends every process with its exit code
    instead of leaving the others waiting for it. Outside a job: nothing."""
    if not job:
        yield
        return
    from .distributed import first_failure

    try:
        yield
    except Exception as e:
        first_failure(_exit_code(e)[0])
        raise
    failed = first_failure(EXIT_OK)
    if failed is not None:
        raise JobError(f"process {failed[0]} of the job failed (its message is in its "
                       "output); nothing was solved", failed[1])


# ---------------------------------------------------------------------------------------------
# jaxps uniqueness


def _cmd_uniqueness(args) -> int:
    import numpy as np

    from . import lights as lights_mod
    from . import uniqueness as u

    rmap = _map_from_name(args.map)
    zen = np.asarray(args.zenith, dtype=float)
    azi = np.asarray(args.azimuths, dtype=float)
    if zen.size not in (1, azi.size):
        raise UsageError(
            f"--zenith takes one value or one per light ({azi.size}), got {zen.size}"
        )
    if azi.size < 3:
        raise UsageError(f"--azimuths needs at least 3 lights, got {azi.size}")
    if args.resolution < 8:
        raise UsageError(f"--resolution must be >= 8, got {args.resolution}")
    try:
        rig = lights_mod.from_angles(zen if zen.size > 1 else zen.item(), azi)
    except ValueError as e:
        raise UsageError(str(e)) from None
    plot = _check_output_file(args.plot, args.force) if args.plot else None

    t0 = time.perf_counter()
    print(f"jaxps uniqueness: map {args.map}, {len(rig)} lights at zenith "
          f"{', '.join(f'{z:g}' for z in np.atleast_1d(zen))}°, azimuths "
          f"{', '.join(f'{a:g}' for a in azi)}°")
    try:
        rep = u.theorem61(rmap, rig, resolution=args.resolution, search=False if args.no_search
                          else None)
    except ValueError as e:
        raise UsageError(str(e)) from None
    print()
    print(rep)
    print()
    print(rep.normalized)
    print()
    print(u.completeness(rig))
    if plot is not None:
        import matplotlib

        from .io import atomic_write_bytes

        if "matplotlib.pyplot" not in sys.modules:
            matplotlib.use("Agg")
        from .plotting import figure_png, jacobian_disc

        fmt = plot.suffix.lower().lstrip(".") or "png"
        if fmt not in ("png", "pdf", "svg"):
            raise UsageError(f"--plot: unsupported picture type {plot.suffix!r}; use .png, "
                             ".pdf or .svg")
        fig = jacobian_disc(report=rep)
        if fmt == "png":
            data = figure_png(fig)
        else:
            import io

            import matplotlib.pyplot as plt

            buf = io.BytesIO()
            fig.savefig(buf, format=fmt, bbox_inches="tight")
            plt.close(fig)
            data = buf.getvalue()
        if plot.parent and not plot.parent.exists():
            plot.parent.mkdir(parents=True)
        atomic_write_bytes(plot, data)
        print(f"\nwrote {plot} (J of eq. (44) over the disc of visible normals)")
    print(f"({time.perf_counter() - t0:.1f} s)")
    if args.strict and not rep.unique:
        return EXIT_NOT_UNIQUE
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# jaxps demo


def _cmd_demo(args) -> int:
    from ._demo import run_demo

    if args.size < 16 or args.size > 512:
        raise UsageError(f"--size must be between 16 and 512, got {args.size}")
    if not (0 <= args.noise < 0.5):
        raise UsageError(f"--noise must lie in [0, 0.5), got {args.noise}")
    check_output(args.out, args.force)
    run_demo(args.out, size=args.size, noise=args.noise, force=args.force,
             pictures=not args.no_pictures, quiet=args.quiet)
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# the parser


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxps`` argument parser (subcommands ``demo``, ``solve``, ``uniqueness``)."""
    from .reflectance import MAP_NAMES

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the full traceback on errors")
    common.add_argument(
        "--cache-dir", default=argparse.SUPPRESS, metavar="DIR",
        help="JAX's persistent compilation cache (default: $JAXPS_CACHE_DIR, else "
             "~/.cache/jaxps/jax): later runs load the compiled solver instead of compiling "
             "it again",
    )
    common.add_argument(
        "--no-cache", action="store_true", default=argparse.SUPPRESS,
        help="do not use the persistent compilation cache (also: JAXPS_NO_COMPILATION_CACHE=1)",
    )

    p = argparse.ArgumentParser(
        prog="jaxps",
        description=(
            "Differentiable photometric stereo for non-Lambertian (m-lobed) surfaces "
            "(Tagare & deFigueiredo, IEEE TPAMI 13(2), 1991). Frame: x right, y up, z to the "
            "camera; normals.npy is (H, W, 3) with row 0 at the top of the image."
        ),
        epilog=_EPILOG, formatter_class=_Formatter, parents=[common],
    )
    from . import __version__

    p.add_argument("--version", action="version", version=f"jaxps {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    d = sub.add_parser(
        "demo", parents=[common], formatter_class=_Formatter, epilog=_EPILOG,
        help="the paper's sphere: Lambertian vs eq. (12), depth, pictures",
        description=(
            "Render the paper's experiment (SPEC §6): a sphere of the eq. (12) material "
            "(Torrance-Sparrow forescatter c = 2.578 plus a Lambertian lobe) under three lights "
            "at zenith 25°, azimuths 0/120/-120°, with noise and 16-bit quantisation. Solve the "
            "normalized equation (17) (I_max = 1) with the Lambertian map and with eq. (12), "
            "print a table of angular errors, integrate the eq. (12) normals to depth, solve "
            "the unnormalized equation (16) to count the pixels Theorem 6.1 makes ambiguous, "
            "and write the results and pictures into OUT."
        ),
    )
    d.add_argument("--out", default="jaxps-demo", help="output directory")
    d.add_argument("--size", type=int, default=64, help="image size N (N x N pixels)")
    d.add_argument("--noise", type=float, default=0.005,
                   help="Gaussian noise, as a fraction of I_max")
    d.add_argument("--force", action="store_true",
                   help="replace OUT if it is an earlier jaxps output")
    d.add_argument("--no-pictures", action="store_true", help="skip the matplotlib pictures")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress messages")
    d.set_defaults(func=_cmd_demo)

    s = sub.add_parser(
        "solve", parents=[common], formatter_class=_Formatter, epilog=_EPILOG,
        help="solve a data folder for normals, I_max and depth",
        description=(
            "The whole pipeline on a data folder: load, solve every pixel (eq. 16, or eq. 17 "
            "with --imax), integrate to depth, write OUT (normals.npy (H, W, 3), normals.png, "
            "imax.npy, albedo.npy for colour, depth.npy/.png, mesh.ply, status.npy, "
            "error_deg.npy when ground truth exists, summary.json).\n\n"
            "DATA is a DiLiGenT-layout folder (filenames.txt, light_directions.txt, "
            "[light_intensities.txt, mask.png, Normal_gt.mat/.png], the images), or a folder "
            "of images (.png/.tif/.npy, natural order) with a light file (--lights, or "
            "lights.json / lights.csv / light_directions.txt in the folder) and an optional "
            "mask.png, or one image-stack file (.npy/.tif) with --lights.\n\n"
            "--map auto fits a three-lobed map (Torrance-Sparrow forescatter, normal lobe, "
            "backscatter) to the data with the joint fit of jaxps.fit, prints the fit report "
            "and solves with the fitted map."
        ),
    )
    s.add_argument("data", metavar="DATA", help="data folder (or image stack file)")
    s.add_argument("--map", required=True, choices=list(MAP_NAMES) + ["auto"],
                   help="reflectance map")
    s.add_argument("--out", required=True, help="output directory (must not exist, or --force)")
    s.add_argument("--imax", type=float, default=None,
                   help="known I_max: solve the normalized equation (17); default: "
                        "unnormalized (16), I_max per pixel")
    s.add_argument("--gamma", type=float, default=None,
                   help="linearise the images, E = v**gamma (default: data are linear)")
    s.add_argument("--lights", default=None,
                   help="light file (.json, .csv, .txt) for a plain image folder")
    s.add_argument("--mask", default=None, help="mask image (non-zero = object)")
    s.add_argument("--intrinsics", default=None, metavar="FILE",
                   help="3x3 camera intrinsics (K.txt layout: fx 0 cx / 0 fy cy / 0 0 1); "
                        "default: the folder's K.txt when it has one, else orthographic")
    s.add_argument("--integrate", default="auto",
                   choices=["auto", "fft", "dct", "masked", "bilateral", "none"],
                   help="normal integration (auto: masked Poisson over the solved pixels, or "
                        "perspective log-depth Poisson with a perspective camera; bilateral: "
                        "discontinuity-preserving BiNI)")
    s.add_argument("--grey", action="store_true",
                   help="convert colour images to grey (no per-channel albedo)")
    s.add_argument("--per-channel", action="store_true",
                   help="colour: one reflectance map per channel (with --map auto: the grey "
                        "fit's map refitted to each channel), each channel solved with its "
                        "map and the normals combined by precision "
                        "(jaxps.colour.solve_channels); the albedo is each channel's I_max. "
                        "Default: solve the channel mean with one map")
    s.add_argument("--robust", choices=["auto", "on", "off"], default="auto",
                   help="outlier-aware solving (cast shadows, highlights the map does not "
                        "explain): auto = on with --map auto, off with a named map")
    s.add_argument("--model-tolerance", type=float, default=None, metavar="TAU",
                   help="relative misfit per observation that the ok test allows on top of "
                        "the noise, for the calibration's own error (jaxps.solver._noise; "
                        f"default {MODEL_TOLERANCE:g} with {MODEL_TOLERANCE_LIGHTS} lights or "
                        "more, else 0: noise alone must explain the residual)")
    s.add_argument("--chunk-size", type=int, default=16384,
                   help="pixels per compiled solver call (progress granularity)")
    s.add_argument("--max-memory", default=None, metavar="SIZE",
                   help="memory budget (e.g. 2G): images whose in-memory solve would need more "
                        "are read, solved and written by row bands (default: half the "
                        "available memory)")
    s.add_argument("--band-rows", type=int, default=None, metavar="N",
                   help="always solve out of core, N image rows per band")
    s.add_argument("--force", action="store_true",
                   help="replace OUT if it is an earlier jaxps output")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    j = s.add_argument_group(
        "distributed", "run as one process of a jax.distributed job solving the image "
        "together (every process reads DATA; process 0 writes OUT; see jaxps.distributed)")
    j.add_argument("--distributed", action="store_true",
                   help="join a job whose size and ranks come from the scheduler (SLURM, "
                        "Open MPI); implied by the options below")
    j.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="process 0's address and a free port; if not given: "
                        "$JAX_COORDINATOR_ADDRESS, or the scheduler's")
    j.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="processes in the job")
    j.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process, 0 .. N-1")
    s.set_defaults(func=_cmd_solve_job)

    u = sub.add_parser(
        "uniqueness", parents=[common], formatter_class=_Formatter, epilog=_EPILOG,
        help="Theorem 6.1 / completeness report for a rig, and the J picture",
        description=(
            "Is (I_max, n) globally unique for this map and rig? Prints the Theorem 6.1 report "
            "(sign of J of eq. (44) over the lit region A, min/max of J, a witness pair when "
            "not unique), the normalized-equation checks (Lemmas 5.1-5.3, Theorems 5.1-5.3, "
            "bound (30)) and the completeness report (Theorem 7.1); with --plot, draws J over "
            "the (theta, phi) disc (the paper's Fig. 16). Angles in degrees; azimuth from +x "
            "counter-clockwise, zenith from the view direction."
        ),
    )
    u.add_argument("--map", required=True, choices=list(MAP_NAMES), help="reflectance map")
    u.add_argument("--zenith", type=float, nargs="+", required=True, metavar="DEG",
                   help="light zenith: one value for all lights, or one per light")
    u.add_argument("--azimuths", type=float, nargs="+", required=True, metavar="DEG",
                   help="light azimuths (K >= 3)")
    u.add_argument("--resolution", type=int, default=60,
                   help="zenith samples of the (theta, phi) grid (azimuth: 4x)")
    u.add_argument("--plot", default=None, metavar="FILE",
                   help="write the J picture (.png, .pdf or .svg)")
    u.add_argument("--no-search", action="store_true",
                   help="skip the global witness search (faster; no witness pair)")
    u.add_argument("--strict", action="store_true",
                   help=f"exit with {EXIT_NOT_UNIQUE} when (I_max, n) is not unique")
    u.add_argument("--force", action="store_true", help="overwrite the --plot file")
    u.set_defaults(func=_cmd_uniqueness)
    return p


def _enable_cache(path) -> None:
    """The persistent compilation cache, on by default for the command line (a cache that
    cannot be created only costs the compile time: warned, never fatal)."""
    from .solver import enable_compilation_cache

    try:
        enable_compilation_cache(path)
    except OSError as e:
        print(f"jaxps: warning: compilation cache not used ({e})", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run ``jaxps`` with ``argv`` (default ``sys.argv[1:]``); **returns** the exit code
    (`EXIT_CODES`)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version (0) or a usage error (2)
        return int(e.code) if isinstance(e.code, int) else EXIT_USAGE
    debug = getattr(args, "debug", False)
    if not getattr(args, "no_cache", False):
        _enable_cache(getattr(args, "cache_dir", None))

    try:
        return int(args.func(args))
    except BaseException as e:  # noqa: B036 - mapped to exit codes below, never swallowed
        if isinstance(e, SystemExit):
            raise
        if debug:
            traceback.print_exception(e)
        if not isinstance(e, Exception | KeyboardInterrupt):
            raise
        code, msg = _exit_code(e)
        _err(msg)
    return code


def _exit_code(e: BaseException) -> tuple[int, str]:
    """The exit code (`EXIT_CODES`) and the one-line message for an exception."""
    from .io import DataError, OutputRefusedError

    if isinstance(e, OutputExistsError | OutputRefusedError):
        return EXIT_OUTPUT_EXISTS, str(e)
    if isinstance(e, DataError):
        return EXIT_DATA, str(e)
    if isinstance(e, UsageError):
        return EXIT_USAGE, str(e)
    if isinstance(e, JobError):
        return e.code, str(e)
    if isinstance(e, KeyboardInterrupt):
        return EXIT_INTERRUPTED, "interrupted"
    return EXIT_UNEXPECTED, (f"unexpected {type(e).__name__}: {e} (run with --debug for the "
                             "traceback)")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
