"""Benchmark of the per-pixel solve (eq. 16, unknown I_max) against named baselines.

Every case runs in a fresh Python process (so that its compile time and peak memory are its
own), and in that process all methods run on the same data, with the same Lambertian start:

- ``jaxps``: ``jaxps.solve`` (fused batched LM; default settings, multi-start on) and with
  ``multistart=False``;
- ``optimistix``: plain ``jax.jit(jax.vmap(optimistix.least_squares(LevenbergMarquardt)))``;
- ``jaxopt``: ``jax.jit(jax.vmap(jaxopt.LevenbergMarquardt(...).run))`` (``--jaxopt``);
- ``scipy``: ``scipy.optimize.least_squares`` in a Python loop over pixels (``--scipy``);
- ``lambertian``: closed-form Lambertian least squares (the floor; wrong model here).

Rigs: K = 8 is a ring at zenith 40°; every other K is a DiLiGenT-like dome
(`jaxps.lights.dome`, zenith ≤ 50°; DiLiGenT has 96 lights). The slow baselines are timed
on a random subset of pixels (``--subset``) and their rate in px/s is reported; accuracy is
measured on the pixels each method solved. Per row: the compile time (first call minus the
best warm call), the run time (best of ``--repeats`` calls, taken in turns with the other
in-process methods, round robin, so that the speed drift of a shared machine does not enter
the ratios), px/s, the ratio to plain vmapped optimistix, and the peak RSS of the process
after jaxps' own calls (before any baseline ran). Measure on an idle machine.

    python benchmarks/bench_solver.py                      # K = 8 at 256², K = 96 at 128²
    python benchmarks/bench_solver.py --cases 3:256 8:512 96:128 --noise 0
    python benchmarks/bench_solver.py --entry-points       # first-call compile of the API
    python benchmarks/bench_solver.py --other-size         # a second solve on a new size

jaxps compiles its own core with ``xla_cpu_prefer_vector_width=512`` on CPU
(``jaxps._xla.CPU_COMPILER_OPTIONS``); the baselines run with XLA's defaults, as a user
would run them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=["8:256", "96:128"],
                    help="K:SIDE pairs (SIDE² pixels)")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.01])
    ap.add_argument("--subset", type=int, default=2048, help="pixels for optimistix/jaxopt")
    ap.add_argument("--scipy-subset", type=int, default=200, help="pixels for scipy")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--jaxopt", action="store_true", help="also time jaxopt")
    ap.add_argument("--robust", action="store_true",
                    help="also time jaxps.solve(..., robust=True) (outlier-aware path)")
    ap.add_argument("--scipy", action="store_true", help="also time scipy per pixel")
    ap.add_argument("--entry-points", action="store_true",
                    help="first-call compile time of solve, theorem61, fit.calibrate, fit.joint")
    ap.add_argument("--other-size", action="store_true",
                    help="time a second solve on another image size in the same process")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ------------------------------------------------------------------------------- one process


def rig(k):
    import jaxps

    return jaxps.lights.ring(8, 40.0) if k == 8 else jaxps.lights.dome(k, 50.0)


def scene(n, seed=0):
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jaxps.geometry import unit_from_angles

    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    cos_max = np.cos(np.deg2rad(60.0))
    zen = jnp.arccos(1.0 - jax.random.uniform(k1, (n,)) * (1.0 - cos_max))
    azi = jax.random.uniform(k2, (n,)) * 2.0 * jnp.pi
    imax = jax.random.uniform(k3, (n,), minval=0.5, maxval=2.0)
    return unit_from_angles(zen, azi), imax


def timed_round_robin(fns, repeats):
    """Time several methods in turns and keep each one's best: ``{name: (output, compile_s,
    run_s)}``; compile = first call minus the best call."""
    import jax
    import numpy as np

    first, out, best = {}, {}, {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        out[name] = jax.block_until_ready(fn())
        first[name] = time.perf_counter() - t0
        best[name] = np.inf
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            best[name] = min(best[name], time.perf_counter() - t0)
    return {name: (out[name], max(first[name] - best[name], 0.0), best[name]) for name in fns}


def accuracy(normals, imax, n_true, imax_true):
    import jax.numpy as jnp
    import numpy as np
    from jaxps.geometry import angular_error_deg

    err = np.asarray(angular_error_deg(jnp.asarray(normals), n_true))
    rel = np.abs(np.asarray(imax) / np.asarray(imax_true) - 1.0)
    return float(np.median(err)), float(np.percentile(err, 99)), float(np.mean(err < 0.1)), \
        float(np.median(rel))


def normal_of(x):
    import jax
    import jax.numpy as jnp

    p, q = x[0], x[1]
    inv = jax.lax.rsqrt(1.0 + p * p + q * q)
    return jnp.stack([-p * inv, -q * inv, inv])


def residual_of(rmap, lights):
    """The residual ``x = (p, q, I_max), obs (K,) -> (K,)`` of one pixel (eq. 16)."""
    import jax

    def residual(x, obs):
        n = normal_of(x)
        return x[2] * jax.vmap(lambda light: rmap(light, n))(lights) - obs

    return residual


def optimistix_batch(rmap, lights):
    """The baseline: ``jax.jit(jax.vmap(optimistix.least_squares(LevenbergMarquardt)))``
    over pixels, ``(x0 (P, 3), obs (P, K)) -> x (P, 3)``."""
    import jax
    import optimistix as optx

    residual = residual_of(rmap, lights)
    solver = optx.LevenbergMarquardt(rtol=1e-5, atol=1e-6)

    @jax.jit
    def optx_batch(x0, obs):
        def one(x0, obs):
            return optx.least_squares(residual, solver, x0, args=obs, max_steps=100,
                                      throw=False).value

        return jax.vmap(one)(x0, obs)

    return optx_batch


def run_case(k, side, noise, args):
    import warnings

    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxps
    from jaxps import reflectance as rf

    rmap = rf.tagare_eq12()
    lights = rig(k)
    npx = side * side
    n_true, imax_true = scene(npx)
    images = jaxps.render(n_true, lights, rmap, imax=imax_true)
    if noise:
        images = images + noise * jnp.mean(images) * jax.random.normal(jax.random.key(1), images.shape)
        images = jnp.maximum(images, 0.0)
    images = np.asarray(images)  # as a user loads them
    rows = []

    def row(method, n, c, r, acc):
        rows.append(dict(method=method, pixels=int(n), compile_s=c, run_s=r, px_s=n / r,
                         median_deg=acc[0], p99_deg=acc[1], frac_below_0_1=acc[2],
                         imax_rel=acc[3]))

    # jaxps alone first: its peak memory, compile and steady time before any baseline.
    jfns = {"jaxps": lambda: jaxps.solve(images, lights, rmap),
            "jaxps (1 start)": lambda: jaxps.solve(images, lights, rmap, multistart=False)}
    if args.robust:
        jfns["jaxps robust"] = lambda: jaxps.solve(images, lights, rmap, robust=True)
    jt = timed_round_robin(jfns, 1)
    rss = peak_rss_mb()

    lam = jaxps.lambertian_ls(images, lights, shadow_threshold=1e-3 * float(images.max()))
    nz = jnp.maximum(lam.normals[:, 2], 0.2)
    x0_all = jnp.stack([-lam.normals[:, 0] / nz, -lam.normals[:, 1] / nz, jnp.maximum(lam.albedo, 1e-3)], 1)
    x0_all = jnp.where(lam.ok[:, None], x0_all, jnp.array([0.0, 0.0, 1.0]))

    residual = residual_of(rmap, lights)
    sub = np.random.default_rng(0).choice(npx, size=min(args.subset, npx), replace=False)
    im_sub = jnp.asarray(images[:, sub].T)
    x0_sub = x0_all[sub]
    optx_batch = optimistix_batch(rmap, lights)

    fns = dict(jfns)
    fns["lambertian LS"] = lambda: jaxps.lambertian_ls(images, lights)
    fns["optimistix vmap"] = lambda: optx_batch(x0_sub, im_sub)
    if args.jaxopt:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import jaxopt

        @jax.jit
        def jaxopt_batch(x0, obs):
            def one(x0, obs):
                lm = jaxopt.LevenbergMarquardt(residual_fun=lambda x: residual(x, obs), maxiter=100,
                                               tol=1e-5, solver="cholesky")
                return lm.run(x0).params

            return jax.vmap(one)(x0, obs)

        fns["jaxopt vmap (cholesky)"] = lambda: jaxopt_batch(x0_sub, im_sub)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        timings = timed_round_robin(fns, args.repeats)
    for method, (out, c, r) in timings.items():
        if method.startswith("jaxps"):
            c = jt[method][1]  # compile measured before anything else ran
            row(method, npx, c, r, accuracy(out.normals, out.imax, n_true, imax_true))
        elif method == "lambertian LS":
            row(method, npx, c, r, accuracy(out.normals, out.albedo, n_true, imax_true))
        else:
            row(method, sub.size, c, r, accuracy(jax.vmap(normal_of)(out), out[:, 2], n_true[sub], imax_true[sub]))
    if args.scipy:
        from scipy.optimize import least_squares

        res_j, jac_j = jax.jit(residual), jax.jit(jax.jacfwd(residual))
        ssub = sub[: args.scipy_subset]
        obs_np = np.asarray(images[:, ssub].T, np.float64)
        x0_np = np.asarray(x0_all[ssub], np.float64)

        def run_scipy():
            xs = [least_squares(lambda x: np.asarray(res_j(jnp.asarray(x, jnp.float32), o), np.float64), x0,
                                jac=lambda x: np.asarray(jac_j(jnp.asarray(x, jnp.float32), o), np.float64),
                                method="lm").x for o, x0 in zip(obs_np, x0_np)]
            return jnp.asarray(np.array(xs), jnp.float32)

        out, c, r = timed_round_robin({"scipy": run_scipy}, 1)["scipy"]
        row("scipy per pixel", ssub.size, c, r, accuracy(jax.vmap(normal_of)(out), out[:, 2], n_true[ssub], imax_true[ssub]))
    return dict(case=f"K={k} {side}² noise={noise:.0%}", rss_mb=rss, rows=rows)


def run_entry_points():
    """First-call compile (first minus steady call) of each public entry point, K = 8."""
    import jax
    import numpy as np

    import jaxps
    import jaxps.fit as fit
    from jaxps import reflectance as rf

    rmap = rf.tagare_eq12()
    lights = rig(8)
    s = jaxps.surfaces.sphere(48)
    images = np.asarray(jaxps.render(s.normals, lights, rmap, imax=0.8, mask=s.mask))
    rig3 = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    calls = {
        "solve": lambda: jaxps.solve(images, lights, rmap, mask=s.mask),
        "theorem61": lambda: jaxps.uniqueness.theorem61(rmap, rig3),
        "fit.calibrate": lambda: fit.calibrate(images, lights, s.normals, rf.tagare_eq12(c=2.0), mask=s.mask),
        "fit.joint": lambda: fit.joint(images, lights, rf.tagare_eq12(c=2.0), mask=s.mask, max_steps=5),
    }
    out = {}
    for name, fn in calls.items():
        t0 = time.perf_counter()
        jax.block_until_ready(jax.tree_util.tree_leaves(fn()))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(jax.tree_util.tree_leaves(fn()))
        steady = time.perf_counter() - t0
        out[name] = dict(first_s=first, steady_s=steady, compile_s=max(first - steady, 0.0))
    return out


def run_other_size(k):
    """A solve on 128² then on 100² and 64² pixels (same K and map) in one process."""
    import jax
    import numpy as np

    import jaxps
    from jaxps import reflectance as rf

    rmap, lights = rf.tagare_eq12(), rig(k)
    out = {}
    for side in (128, 100, 64):
        n_true, imax_true = scene(side * side, seed=side)
        images = np.asarray(jaxps.render(n_true, lights, rmap, imax=imax_true))
        t0 = time.perf_counter()
        jax.block_until_ready(jaxps.solve(images, lights, rmap).normals)
        out[f"{side}²"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------------------- the driver


def worker(spec, args):
    kind, *rest = spec.split(":")
    if kind == "case":
        res = run_case(int(rest[0]), int(rest[1]), float(rest[2]), args)
    elif kind == "entry":
        res = run_entry_points()
    else:
        res = run_other_size(int(rest[0]))
    print("RESULT " + json.dumps(res))


def spawn(spec, argv):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", spec, *argv]
    p = subprocess.run(cmd, capture_output=True, text=True)
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    sys.stderr.write(p.stdout + p.stderr)
    raise RuntimeError(f"worker {spec} failed")


def main():
    args = parse()
    if args.worker:
        return worker(args.worker, args)
    passthrough = [a for a in sys.argv[1:] if a not in ("--entry-points", "--other-size")]
    import jax

    print(f"jax {jax.__version__}, devices {jax.devices()}, one process per case")
    head = (f"| {'case':<20s} | {'method':<18s} | {'pixels':>6s} | {'compile s':>9s} | {'run ms':>8s} | "
            f"{'px/s':>9s} | {'vs optx':>7s} | {'peak RSS MB':>11s} | {'median °':>8s} | {'p99 °':>8s} | "
            f"{'<0.1°':>6s} |")
    results = []
    for case in args.cases:
        k, side = (int(v) for v in case.split(":"))
        for noise in args.noise:
            res = spawn(f"case:{k}:{side}:{noise}", passthrough)
            results.append(res)
            print(f"  done {res['case']}", file=sys.stderr)
    print(head)
    print("|" + "|".join("-" * len(c) for c in head.split("|")[1:-1]) + "|")
    for res in results:
        ref = {r["method"]: r["px_s"] for r in res["rows"]}.get("optimistix vmap", float("nan"))
        for r in res["rows"]:
            rss = f"{res['rss_mb']:.0f}" if r["method"].startswith("jaxps") else ""
            print(f"| {res['case']:<20s} | {r['method']:<18s} | {r['pixels']:6d} | {r['compile_s']:9.2f} | "
                  f"{1e3 * r['run_s']:8.2f} | {r['px_s']:9.3g} | {r['px_s'] / ref:6.3g}x | {rss:>11s} | "
                  f"{r['median_deg']:8.2e} | {r['p99_deg']:8.2e} | {r['frac_below_0_1']:6.4f} |")
    if args.entry_points:
        print("\nfirst-call compile of the public entry points (K = 8, 48² sphere; first − steady):")
        for name, v in spawn("entry", passthrough).items():
            print(f"  {name:<14s} compile {v['compile_s']:6.2f} s   (first {v['first_s']:.2f} s, steady {v['steady_s']:.3f} s)")
    if args.other_size:
        for k in sorted({int(c.split(':')[0]) for c in args.cases}):
            t = spawn(f"other:{k}", passthrough)
            print(f"\nK = {k}: solve wall time by image size in one process: "
                  + ", ".join(f"{s} {v:.2f} s" for s, v in t.items()))


if __name__ == "__main__":
    main()
