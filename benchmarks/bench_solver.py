"""Benchmark of the per-pixel solve (eq. 16, unknown I_max) against named baselines.

All methods run in this one process on the same data, with the same Lambertian start:

- ``jaxps``: ``jaxps.solve`` (fused batched LM; default settings, multi-start on) and with
  ``multistart=False``;
- ``optimistix``: plain ``jax.jit(jax.vmap(optimistix.least_squares(LevenbergMarquardt)))``;
- ``jaxopt``: ``jax.jit(jax.vmap(jaxopt.LevenbergMarquardt(...).run))``;
- ``scipy``: ``scipy.optimize.least_squares`` in a Python loop over pixels;
- ``lambertian``: closed-form Lambertian least squares (the floor; wrong model here).

The slow baselines are timed on a random subset of pixels (``--subset``) and their rate in
px/s is reported; accuracy is measured on the pixels each method solved. Compile time (first
call minus the best warm call) is reported separately from run time: the best of
``--repeats`` calls, taken in turns with the other in-process methods (round robin), so that
the speed drift of a shared machine (20-50 % over seconds here) does not enter the ratios.
The baselines start from the same Lambertian least-squares normals a user would give them;
jaxps corrects that start for the map first (``init="table"``, part of its solve).

    python benchmarks/bench_solver.py                     # K = 8, 256², noise-free and 1 %
    python benchmarks/bench_solver.py --lights 3 8 32 --sizes 64 128 256 512
    python benchmarks/bench_solver.py --vector512         # XLA_FLAGS prefer 512-bit vectors

jaxps compiles its own core with ``xla_cpu_prefer_vector_width=512`` on CPU
(``jaxps.solver._solve.CPU_COMPILER_OPTIONS``); the baselines run with XLA's defaults, as a
user would run them. ``--vector512`` sets the same preference for every method through
``XLA_FLAGS`` (a like-for-like comparison of the code rather than of the compiler options).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def parse():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lights", type=int, nargs="+", default=[8])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.01])
    ap.add_argument("--zenith", type=float, default=40.0, help="light zenith, degrees")
    ap.add_argument("--subset", type=int, default=4096, help="pixels for optimistix/jaxopt")
    ap.add_argument("--scipy-subset", type=int, default=300, help="pixels for scipy")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--vector512", action="store_true", help="set --xla_cpu_prefer_vector_width=512")
    ap.add_argument("--skip", nargs="*", default=[], help="methods to skip")
    return ap.parse_args()


ARGS = parse()
if ARGS.vector512:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_prefer_vector_width=512").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxps  # noqa: E402
from jaxps import reflectance as rf  # noqa: E402
from jaxps.geometry import angular_error_deg, unit_from_angles  # noqa: E402


def scene(n, seed=0):
    key = jax.random.key(seed)
    k1, k2, k3 = jax.random.split(key, 3)
    cos_max = np.cos(np.deg2rad(60.0))
    zen = jnp.arccos(1.0 - jax.random.uniform(k1, (n,)) * (1.0 - cos_max))
    azi = jax.random.uniform(k2, (n,)) * 2.0 * jnp.pi
    imax = jax.random.uniform(k3, (n,), minval=0.5, maxval=2.0)
    return unit_from_angles(zen, azi), imax


def normal_of(x):
    p, q = x[0], x[1]
    inv = jax.lax.rsqrt(1.0 + p * p + q * q)
    return jnp.stack([-p * inv, -q * inv, inv])


def lambertian_start(images, lights):
    lam = jaxps.lambertian_ls(images, lights, shadow_threshold=1e-3 * float(jnp.max(images)))
    n = lam.normals
    nz = jnp.maximum(n[:, 2], 0.2)
    x0 = jnp.stack([-n[:, 0] / nz, -n[:, 1] / nz, jnp.maximum(lam.albedo, 1e-3)], axis=1)
    return jnp.where(lam.ok[:, None], x0, jnp.array([0.0, 0.0, 1.0]))


def make_residual(rmap, lights):
    def residual(x, obs):
        n = normal_of(x)
        pred = x[2] * jax.vmap(lambda light: rmap(light, n))(lights)
        return pred - obs

    return residual


def timed(fn, repeats):
    return timed_round_robin({"fn": fn}, repeats)["fn"]


def timed_round_robin(fns, repeats):
    """Time several methods in turns (``repeats`` rounds, each method once per round) and
    keep each one's best: on a shared VM the speed drifts by 20-50 % over seconds, and
    sequential blocks of repeats would put the drift into the ratios. Returns
    ``{name: (output, compile_s, run_s)}``; compile = first call minus the best call."""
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
    err = np.asarray(angular_error_deg(jnp.asarray(normals), n_true))
    rel = np.abs(np.asarray(imax) / np.asarray(imax_true) - 1.0)
    return np.median(err), np.percentile(err, 99), np.median(rel)


def main():
    import optimistix as optx

    rows = []
    print(f"jax {jax.__version__}, devices {jax.devices()}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    rmap = rf.tagare_eq12()
    for k in ARGS.lights:
        lights = jaxps.lights.ring(k, ARGS.zenith)
        residual = make_residual(rmap, lights)
        for size in ARGS.sizes:
            npx = size * size
            n_true, imax_true = scene(npx)
            clean = jaxps.render(n_true, lights, rmap, imax=imax_true)
            for noise in ARGS.noise:
                if noise:
                    images = clean + noise * jnp.mean(clean) * jax.random.normal(jax.random.key(1), clean.shape)
                    images = jnp.maximum(images, 0.0)
                else:
                    images = clean
                label = f"K={k:<2d} {size}² noise={noise:.0%}"
                sub = np.random.default_rng(0).choice(npx, size=min(ARGS.subset, npx), replace=False)
                x0_all = lambertian_start(images, lights)

                def add(method, n_solved, compile_s, run_s, acc):
                    rows.append((label, method, n_solved, compile_s, run_s, n_solved / run_s, *acc))
                    print(f"  {label} {method:<22s} {n_solved / run_s:12.4g} px/s", file=sys.stderr)

                import warnings

                im_sub = images[:, sub].T
                x0_sub = x0_all[sub]
                fns = {}
                if "jaxps" not in ARGS.skip:
                    fns["jaxps"] = lambda: jaxps.solve(images, lights, rmap)
                    fns["jaxps (1 start)"] = lambda: jaxps.solve(images, lights, rmap, multistart=False)
                if "lambertian" not in ARGS.skip:
                    fns["lambertian LS"] = lambda: jaxps.lambertian_ls(images, lights)
                if "optimistix" not in ARGS.skip:
                    solver = optx.LevenbergMarquardt(rtol=1e-5, atol=1e-6)

                    @jax.jit
                    def optx_batch(x0, obs):
                        def one(x0, obs):
                            sol = optx.least_squares(residual, solver, x0, args=obs, max_steps=100, throw=False)
                            return sol.value

                        return jax.vmap(one)(x0, obs)

                    fns["optimistix vmap"] = lambda: optx_batch(x0_sub, im_sub)
                if "jaxopt" not in ARGS.skip:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        import jaxopt

                    @jax.jit
                    def jaxopt_batch(x0, obs):
                        def one(x0, obs):
                            lm = jaxopt.LevenbergMarquardt(
                                residual_fun=lambda x: residual(x, obs), maxiter=100, tol=1e-5, solver="cholesky"
                            )
                            return lm.run(x0).params

                        return jax.vmap(one)(x0, obs)

                    fns["jaxopt vmap (cholesky)"] = lambda: jaxopt_batch(x0_sub, im_sub)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    timings = timed_round_robin(fns, ARGS.repeats)
                for method, (out, c, r) in timings.items():
                    if method.startswith("jaxps"):
                        add(method, npx, c, r, accuracy(out.normals, out.imax, n_true, imax_true))
                        if method == "jaxps":
                            # Accuracy on exactly the pixels the slow baselines solve.
                            acc_sub = accuracy(out.normals[sub], out.imax[sub], n_true[sub], imax_true[sub])
                            rows.append((label, "jaxps, baseline subset", sub.size, float("nan"), float("nan"), float("nan"), *acc_sub))
                    elif method == "lambertian LS":
                        add(method, npx, c, r, accuracy(out.normals, out.albedo, n_true, imax_true))
                    else:
                        nn = jax.vmap(normal_of)(out)
                        add(method, sub.size, c, r, accuracy(nn, out[:, 2], n_true[sub], imax_true[sub]))
                if "scipy" not in ARGS.skip:
                    from scipy.optimize import least_squares

                    res_j = jax.jit(residual)
                    jac_j = jax.jit(jax.jacfwd(residual))
                    ssub = sub[: ARGS.scipy_subset]
                    obs_np = np.asarray(images[:, ssub].T, dtype=np.float64)
                    x0_np = np.asarray(x0_all[ssub], dtype=np.float64)

                    def run_scipy():
                        xs = []
                        for i in range(ssub.size):
                            o = obs_np[i]
                            sol = least_squares(
                                lambda x: np.asarray(res_j(jnp.asarray(x, jnp.float32), o), np.float64),
                                x0_np[i],
                                jac=lambda x: np.asarray(jac_j(jnp.asarray(x, jnp.float32), o), np.float64),
                                method="lm",
                            )
                            xs.append(sol.x)
                        return jnp.asarray(np.array(xs), jnp.float32)

                    out, c, r = timed(run_scipy, 1)
                    nn = jax.vmap(normal_of)(out)
                    add("scipy per pixel", ssub.size, c, r, accuracy(nn, out[:, 2], n_true[ssub], imax_true[ssub]))

    print()
    head = f"| {'case':<22s} | {'method':<22s} | {'pixels':>7s} | {'compile s':>9s} | {'run s':>8s} | {'px/s':>10s} | {'median °':>9s} | {'p99 °':>9s} | {'I_max rel':>9s} |"
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for row in rows:
        label, method, n, c, r, rate, med, p99, rel = row
        print(f"| {label:<22s} | {method:<22s} | {n:7d} | {c:9.2f} | {r:8.4f} | {rate:10.4g} | {med:9.2e} | {p99:9.2e} | {rel:9.2e} |")
    print()
    # Ratios of jaxps to each baseline, per case.
    cases = sorted({r[0] for r in rows}, key=[r[0] for r in rows].index)
    for case in cases:
        rates = {r[1]: r[5] for r in rows if r[0] == case and np.isfinite(r[5])}
        if "jaxps" not in rates:
            continue
        parts = [f"{m}: {rates['jaxps'] / v:.3g}x" for m, v in rates.items() if m != "jaxps"]
        print(f"{case}: jaxps speed ratio vs " + ", ".join(parts))


if __name__ == "__main__":
    main()
