r"""``jaxps demo``: the paper's sphere experiment (§VIII, SPEC §6) on synthetic data.

A sphere of the eq. (12) material (Torrance–Sparrow forescatter, $c = 2.578$,
$\rho_{fsc} = 1$, plus a Lambertian normal lobe $\rho_{norm} = 0.5$) under the paper's rig
(three lights at zenith 25°, azimuths 0°, ±120°), rendered with $I_{\max} = 1$, Gaussian
noise and 16-bit quantisation. Then:

1. the normalized equation (17) ($I_{\max} = 1$ known) is solved per pixel by
   Levenberg–Marquardt with the **Lambertian** map and with the **eq. (12)** map, and the
   angular errors against the true sphere are tabulated (the paper, on real images: 19.46°
   vs 1.82° rms);
2. the eq. (12) normals are integrated to depth (masked Poisson);
3. the unnormalized equation (16) is solved with eq. (12): Theorem 6.1 says $(I_{\max}, n)$
   is not unique for this rig (J of eq. (44) changes sign), and the solver's multi-start test
   flags the pixels where a second solution explains the data equally well (``AMBIGUOUS``).

Outputs (``OUT/``): everything `jaxps.io.write_results` writes for the eq. (12) solve, plus
``normals_lambertian.npy``, ``error_lambertian_deg.npy``, ``status_unnormalized.npy``,
``table.txt`` and the pictures ``normals.png`` (written by ``write_results``),
``fig_normals.png``, ``fig_errors.png``, ``fig_needles.png``, ``fig_depth.png``,
``fig_unnormalized.png``.
"""

from __future__ import annotations

import io
import sys
import time

import numpy as np

__all__ = ["run_demo", "demo_table"]

ZENITH_DEG = 25.0
AZIMUTHS_DEG = (0.0, 120.0, -120.0)


def demo_table(rows, *, header: str) -> str:
    """Format ``rows`` of ``(label, stats)`` (from `jaxps.io.angular_error_stats`)."""
    lines = [header, "",
             f"{'map used to solve':<22} {'pixels':>7} {'unsolved':>8} {'rms°':>9} "
             f"{'median°':>9} {'p90°':>9} {'max°':>9}"]
    for label, s in rows:
        def f(key):
            v = s.get(key)
            return f"{v:9.3f}" if v is not None else f"{'—':>9}"
        lines.append(f"{label:<22} {s['count']:>7d} {s['failed']:>8d} {f('rms')} "
                     f"{f('median')} {f('p90')} {f('max')}")
    return "\n".join(lines)


def _npy_bytes(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def run_demo(out, *, size: int = 64, noise: float = 0.005, force: bool = False,
             pictures: bool = True, quiet: bool = False, stream=None) -> dict:
    """Run the demo and write ``out`` (see the module docstring).

    **Returns** a dict with the error statistics (``"lambertian"``, ``"tagare-eq12"``),
    the ambiguous-pixel count (``"ambiguous"``), the table text and the wall time.
    """
    import jax

    from . import Status, render, solve
    from . import lights as lights_mod
    from .integrate import integrate
    from .io import angular_error_stats, atomic_write_bytes, write_results
    from .reflectance import Lambertian, tagare_eq12
    from .surfaces import sphere

    stream = sys.stdout if stream is None else stream
    t0 = time.perf_counter()

    def say(msg):
        if not quiet:
            print(msg, file=sys.stderr, flush=True)

    surf = sphere(size)
    gt = np.asarray(surf.normals, dtype=np.float64)
    mask = np.asarray(surf.mask)
    lights = lights_mod.from_angles(ZENITH_DEG, list(AZIMUTHS_DEG))
    rmap = tagare_eq12()
    say(f"demo: rendering a {size}x{size} sphere of the eq. (12) material under 3 lights "
        f"(zenith {ZENITH_DEG:g}°, azimuths 0/120/-120°), noise {100 * noise:g}% + 16 bit")
    images = render(surf.normals, lights, rmap, 1.0, mask=mask, noise_std=noise,
                    key=jax.random.key(0), saturation=2.0, bit_depth=16)
    images = np.asarray(images)

    # 1. Normalized equation (17), I_max = 1 known: unique for this rig (Theorems 5.2), so a
    #    single LM run per pixel (no multi-start) is enough.
    results, stats = {}, {}
    for label, m in (("lambertian", Lambertian()), ("tagare-eq12", rmap)):
        t = time.perf_counter()
        r = solve(images, lights, m, imax=1.0, mask=mask, multistart=False)
        n = np.asarray(r.normals)
        err, s = angular_error_stats(n, gt, mask)
        results[label] = (r, n, err)
        stats[label] = s
        say(f"demo: solved eq. (17) with the {label} map ({time.perf_counter() - t:.1f} s)")

    # 2. Depth from the eq. (12) normals (masked Poisson over the solved pixels).
    t = time.perf_counter()
    r12, n12, err12 = results["tagare-eq12"]
    solved = mask & (np.linalg.norm(n12, axis=-1) > 0)
    depth = np.asarray(integrate(np.where(solved[..., None], n12, 0.0), solved))
    depth = np.where(solved, depth, np.nan)
    say(f"demo: integrated the eq. (12) normals to depth ({time.perf_counter() - t:.1f} s)")

    # 3. Unnormalized equation (16) with eq. (12): Theorem 6.1's ambiguity, per pixel.
    t = time.perf_counter()
    ru = solve(images, lights, rmap, mask=mask)
    st_u = np.asarray(ru.status)
    n_amb = int(np.sum(st_u == int(Status.AMBIGUOUS)))
    n_solved_u = int(np.sum(mask & (st_u != int(Status.TOO_FEW_LIGHTS))))
    _, s_u = angular_error_stats(
        np.where((st_u == int(Status.CONVERGED))[..., None], np.asarray(ru.normals), 0.0), gt,
        mask)
    say(f"demo: solved eq. (16) with eq. (12) ({time.perf_counter() - t:.1f} s)")

    header = (
        f"jaxps demo: the paper's sphere (SPEC §6), {size}x{size} px, eq. (12) material, "
        f"3 lights at zenith {ZENITH_DEG:g}° / azimuths 0, 120, -120°, noise {100 * noise:g}%,"
        f" 16 bit\nnormalized equation (17), I_max = 1, solved per pixel by Levenberg-Marquardt;"
        f" angular error to the true sphere"
    )
    table = demo_table([(k, v) for k, v in stats.items()], header=header)
    table += (
        "\n(paper §VIII, real sphere: 19.46° rms with the Lambertian map, 1.82° with eq. (12))"
        "\n\nunnormalized equation (16) with eq. (12): "
        f"{n_amb} of {n_solved_u} solvable pixels AMBIGUOUS"
        " — Theorem 6.1: J of eq. (44) changes sign for this rig, so (I_max, n) is not unique"
        f"\n  (the {int(np.sum(st_u == int(Status.CONVERGED)))} CONVERGED pixels: median error "
        f"{s_u['median'] if s_u['median'] is not None else float('nan'):.3f}°)"
        "\n'unsolved': pixels in shadow under a light (fewer than 3 usable observations)"
    )

    # Pictures first, in memory: if matplotlib fails, nothing has been written yet.
    figs: dict[str, bytes] = {}
    if pictures:
        import matplotlib

        if "matplotlib.pyplot" not in sys.modules:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from . import plotting as pl

        t = time.perf_counter()
        n_l, err_l = results["lambertian"][1], results["lambertian"][2]
        fig, axs = plt.subplots(1, 3, figsize=(11, 3.8))
        pl.normal_map(gt, mask, ax=axs[0], title="true normals")
        pl.normal_map(n_l, mask, ax=axs[1], title="Lambertian map")
        pl.normal_map(n12, mask, ax=axs[2], title="eq. (12) map")
        figs["fig_normals.png"] = pl.figure_png(fig)
        fig, axs = plt.subplots(1, 2, figsize=(10, 4.2))
        vmax = float(np.nanpercentile(err_l, 99)) if np.isfinite(err_l).any() else 1.0
        pl.error_map(err_l, mask, ax=axs[0], vmax=vmax, title="error, Lambertian map")
        pl.error_map(err12, mask, ax=axs[1], title="error, eq. (12) map")
        figs["fig_errors.png"] = pl.figure_png(fig)
        fig, axs = plt.subplots(1, 2, figsize=(10, 5))
        pl.needle_diagram(n_l, mask, ax=axs[0], title="needles, Lambertian map")
        pl.needle_diagram(n12, mask, ax=axs[1], title="needles, eq. (12) map")
        figs["fig_needles.png"] = pl.figure_png(fig)
        figs["fig_depth.png"] = pl.figure_png(
            pl.depth_relief(depth, solved, title="depth from the eq. (12) normals"))
        fig, axs = plt.subplots(1, 2, figsize=(10, 4.2))
        amb = np.where(mask, (st_u == int(Status.AMBIGUOUS)).astype(float), np.nan)
        axs[0].imshow(amb, cmap="Reds", vmin=0, vmax=1.2, interpolation="nearest")
        axs[0].set_title(f"eq. (16): {n_amb} AMBIGUOUS pixels (red)")
        axs[0].set_xticks([])
        axs[0].set_yticks([])
        pl.intensity_profile(rmap, lights, ax=axs[1], title="eq. (12) along light 0's plane")
        figs["fig_unnormalized.png"] = pl.figure_png(fig)
        say(f"demo: drew the pictures ({time.perf_counter() - t:.1f} s)")

    settings = {
        "command": "demo",
        "size": size,
        "noise": noise,
        "map": "tagare-eq12",
        "equation": "normalized (17), I_max = 1",
        "lights_zenith_deg": ZENITH_DEG,
        "lights_azimuth_deg": list(AZIMUTHS_DEG),
        "errors_deg": stats,
        "unnormalized_ambiguous_pixels": n_amb,
    }
    status_names = {int(s): s.name for s in Status}
    summary = write_results(
        out, n12.astype(np.float32), mask=mask, imax=np.asarray(r12.imax), depth=depth,
        status=np.asarray(r12.status), status_names=status_names, normals_gt=gt,
        settings=settings, overwrite=force,
    )
    extra = {
        "normals_lambertian.npy": _npy_bytes(results["lambertian"][1].astype(np.float32)),
        "error_lambertian_deg.npy": _npy_bytes(results["lambertian"][2]),
        "status_unnormalized.npy": _npy_bytes(st_u),
        "table.txt": (table + "\n").encode("utf-8"),
        **figs,
    }
    for name, data in extra.items():
        atomic_write_bytes(f"{out}/{name}", data)
    wall = time.perf_counter() - t0
    print(table, file=stream)
    files = sorted(set(summary["files"]) | set(extra))
    print(f"\nwrote {out}/ ({len(files)} files: {', '.join(files)}) in {wall:.1f} s",
          file=stream)
    return {**stats, "ambiguous": n_amb, "table": table, "wall_s": wall, "files": files}
