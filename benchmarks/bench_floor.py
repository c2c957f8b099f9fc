"""The floor of the per-pixel solve on this machine: what one pass over the lights costs, and
the best ratio to plain vmapped optimistix LM that any solver built from such passes can reach.

One *pass* is what every LM iteration of jaxps needs at least once: the map's value and its
two partials at every light and pixel (eq. 14 for the m-lobed family), and the ten
Gauss–Newton sums of the reduced problem (``jaxps.solver._evaluate.gauss_newton_sums``, the
solver's own code, folded over light blocks as in a solve). Here it runs over *all* pixels at
once (no 2048-pixel blocks, no LM logic, no start, no compaction), so it is a lower bound of
the cost of a pass inside a solve. A solve needs at least two: the start's evaluation (its
``JᵀJ`` and ``Jᵀe``) and that of one verified step; the table start and the Lambertian start
it is checked against make it three (jaxps today: ~3.3 at K = 8 and 96, noise-free, plus the
safeguard and the outputs). So

    best ratio = (optimistix seconds per pixel) × N / (passes × pass seconds),

printed for 2 and 3 passes, beside the ratio ``jaxps.solve`` reaches in the same process.
Rows also give the shading alone (value and partials summed to one output, no sums). All
timings are the best of ``--repeats`` calls taken in turns (round robin); one process per
case. Measure on an idle machine.

    python benchmarks/bench_floor.py                      # K = 8 at 256², K = 96 at 128²
    python benchmarks/bench_floor.py --cases 50:128 --repeats 9
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=["8:256", "96:128"], help="K:SIDE pairs")
    ap.add_argument("--subset", type=int, default=2048, help="pixels for optimistix")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def run_case(k: int, side: int, args) -> dict:
    import bench_solver as bs
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxps
    from jaxps import reflectance as rf
    from jaxps._xla import rowsum
    from jaxps.solver._evaluate import gauss_newton_sums
    from jaxps.solver._problem import Problem, normal_and_tangents

    rmap = rf.tagare_eq12()
    lights = bs.rig(k)
    npx = side * side
    n_true, imax_true = bs.scene(npx)
    images = jnp.asarray(jaxps.render(n_true, lights, rmap, imax=imax_true))
    sw = (images > 0).astype(images.dtype)
    nz = jnp.maximum(n_true[:, 2], 0.2)
    p, q = -n_true[:, 0] / nz, -n_true[:, 1] / nz
    s = jnp.asarray(imax_true, images.dtype)

    @jax.jit
    def one_pass(images, sw, p, q, s):
        problem = Problem.build(rmap, lights, images, sw)
        sums, _ = gauss_newton_sums(problem, p, q, s)
        return sums

    @jax.jit
    def shading_only(images, sw, p, q):
        problem = Problem.build(rmap, lights, images, sw)

        def block(acc, args, lb, im, w, wi):
            n, dndp, dndq = normal_and_tangents(*args)
            r, (dp, dq) = rmap.shading(lb, n, (dndp, dndq), None)
            return (acc[0] + rowsum(r + dp + dq),)  # elementwise: no library reduce

        return problem.fold(block, (p, q), (jnp.zeros_like(p),))[0]

    # The optimistix baseline of bench_solver (same residual, same solver settings).
    lam = jaxps.lambertian_ls(np.asarray(images), lights,
                              shadow_threshold=1e-3 * float(images.max()))
    lz = jnp.maximum(lam.normals[:, 2], 0.2)
    x0 = jnp.stack([-lam.normals[:, 0] / lz, -lam.normals[:, 1] / lz,
                    jnp.maximum(lam.albedo, 1e-3)], 1)
    x0 = jnp.where(lam.ok[:, None], x0, jnp.array([0.0, 0.0, 1.0]))
    sub = np.random.default_rng(0).choice(npx, size=min(args.subset, npx), replace=False)
    optx_batch = bs.optimistix_batch(rmap, lights)
    im_sub, x0_sub = images[:, sub].T, x0[sub]
    host = np.asarray(images)

    fns = {
        "pass (value, partials, 10 sums)": lambda: one_pass(images, sw, p, q, s),
        "shading only (value, partials)": lambda: shading_only(images, sw, p, q),
        "jaxps.solve": lambda: jaxps.solve(host, lights, rmap),
        "optimistix vmap": lambda: optx_batch(x0_sub, im_sub),
    }
    timed = bs.timed_round_robin(fns, args.repeats)
    t = {name: v[2] for name, v in timed.items()}
    optx_per_px = t["optimistix vmap"] / len(sub)
    res = timed["jaxps.solve"][0]
    return dict(
        k=k, side=side, pixels=npx,
        pass_ms=t["pass (value, partials, 10 sums)"] * 1e3,
        shading_ms=t["shading only (value, partials)"] * 1e3,
        pass_ns=t["pass (value, partials, 10 sums)"] / (k * npx) * 1e9,
        shading_ns=t["shading only (value, partials)"] / (k * npx) * 1e9,
        solve_ms=t["jaxps.solve"] * 1e3,
        solve_ratio=optx_per_px * npx / t["jaxps.solve"],
        solve_passes=t["jaxps.solve"] / t["pass (value, partials, 10 sums)"],
        iterations=float(np.mean(np.asarray(res.iterations))),
        best_2=optx_per_px * npx / (2 * t["pass (value, partials, 10 sums)"]),
        best_3=optx_per_px * npx / (3 * t["pass (value, partials, 10 sums)"]),
        optx_ms_per_2048=optx_per_px * 2048 * 1e3,
    )


def main(argv=None) -> None:
    args = parse(argv)
    if args.worker:
        k, side = (int(v) for v in args.worker.split(":"))
        print(json.dumps(run_case(k, side, args)))
        return
    import jax

    print(f"jax {jax.__version__}, one process per case")
    rows = []
    for case in args.cases:
        cmd = [sys.executable, __file__, "--worker", case, "--subset", str(args.subset),
               "--repeats", str(args.repeats)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(f"  done K={case}", flush=True)
    print("| K, pixels | pass ms (ns per light·px) | shading only ms (ns) "
          "| optimistix ms / 2048 px | best ratio, 2 passes | 3 passes "
          "| jaxps.solve ms (= passes) | jaxps vs optimistix | LM iterations |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['k']}, {r['pixels']} | {r['pass_ms']:.1f} ({r['pass_ns']:.2f}) "
              f"| {r['shading_ms']:.1f} ({r['shading_ns']:.2f}) | {r['optx_ms_per_2048']:.0f} "
              f"| {r['best_2']:.0f}× | {r['best_3']:.0f}× | {r['solve_ms']:.1f} "
              f"({r['solve_passes']:.1f}) | {r['solve_ratio']:.1f}× | {r['iterations']:.2f} |")


if __name__ == "__main__":
    main()
