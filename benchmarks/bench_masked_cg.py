"""The masked integrator's conjugate gradients: jaxps' own PCG against ``lineax.CG``.

    python benchmarks/bench_masked_cg.py [--repeat 15]

`jaxps.integrate.masked_poisson` solves its normal equations with a hand-written
preconditioned CG (``jaxps.integrate._masked._pcg``: stop at ``||b - Az||_2 <= tol ||b||_2``,
residual recomputed every 10 steps). This swaps in ``lineax.linear_solve`` with ``lineax.CG``
and the same operator, DCT preconditioner, start (``M b``) and stabilisation (as is, and with the
preconditioner scaled by 10⁶ to get past lineax's breakdown test), stopping at the
same 2-norm tolerance (``rtol=0``, ``atol = tol ||b||_2``, ``norm=jnp.linalg.norm``; lineax also
requires the last step ``||Δz||_2`` to be below that), and prints for each scene the compile
time, the median run time (the two timed alternately, ``block_until_ready``), the CG steps,
the recomputed relative residual and the largest depth difference between the two.
Scenes: the 256² sphere of ``bench_integrate.py`` and a DiLiGenT-size 612×512 object (two
overlapping spheres, a mask with a notch), float32, with and without the preconditioner.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

import jaxps.integrate as I
import jaxps.integrate._masked as M
import jaxps.surfaces as S


def lineax_pcg(matvec, b, precond, tol, max_steps, stabilise_every=10, *, scale=1.0):
    """Drop-in for ``_masked._pcg`` on ``lineax.CG`` (same start, stopping norm, result).

    ``scale`` multiplies the preconditioner (which leaves the CG iterates unchanged): lineax
    declares a breakdown, and returns NaN, when a step length ``alpha = r^T M r / d^T A d``
    exceeds ``1 / (100 eps n)`` (``n`` unknowns), a test that depends on the scale of ``M``."""
    shape = jax.ShapeDtypeStruct(b.shape, b.dtype)
    psd = lx.positive_semidefinite_tag
    op = lx.FunctionLinearOperator(matvec, shape, tags=psd)
    pre = lx.FunctionLinearOperator(lambda r: scale * precond(r), shape, tags=psd)
    bnorm = jnp.linalg.norm(b)
    safe = jnp.where(bnorm > 0, bnorm, 1.0)
    solver = lx.CG(rtol=0.0, atol=tol * safe, norm=jnp.linalg.norm, max_steps=max_steps,
                   stabilise_every=stabilise_every)
    sol = lx.linear_solve(op, b, solver, options={"preconditioner": pre, "y0": precond(b)},
                          throw=False)
    x = sol.value
    return x, (sol.stats["num_steps"], jnp.linalg.norm(b - matvec(x)) / safe)


def compiled_with(pcg, p, q, mask, precondition):
    """``masked_poisson`` compiled with ``pcg`` as its CG (swapped in while tracing)."""
    fn = jax.jit(lambda p, q, m: I.masked_poisson(p, q, m, precondition=precondition,
                                                  return_info=True))
    saved = M._pcg
    M._pcg = pcg
    M._masked.clear_cache()
    try:
        t0 = time.perf_counter()
        exe = fn.lower(p, q, mask).compile()
        return exe, time.perf_counter() - t0
    finally:
        M._pcg = saved
        M._masked.clear_cache()


def scenes():
    ball = S.sphere(256)
    yield "sphere 256²", ball.p, ball.q, ball.mask & (ball.normals[..., 2] > 0.2)
    h, w = 512, 612
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.zeros((h, w))
    mask = np.zeros((h, w), bool)
    for r0, c0, rad in ((250, 260, 190), (290, 400, 150)):  # two overlapping spheres
        d2 = (rr - r0) ** 2 + (cc - c0) ** 2
        inside = d2 < (0.97 * rad) ** 2
        z = np.where(inside, np.maximum(z, np.sqrt(np.clip(rad**2 - d2, 0, None))), z)
        mask |= inside
    mask &= ~((np.abs(cc - 330) < 12) & (rr > 330))  # a notch
    q, p = np.gradient(z)
    q = -q  # y up (SPEC §1): rows grow downwards
    f32 = np.float32
    yield "two spheres 612×512", jnp.asarray(p, f32), jnp.asarray(q, f32), jnp.asarray(mask)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()
    print(f"jax {jax.__version__}, lineax {lx.__version__ if hasattr(lx, '__version__') else '?'}"
          f", {os.cpu_count()} CPU cores; float32; median of {args.repeat} alternating runs\n")
    print("| scene | CG | compile s | run ms | steps | rel. residual | max |Δz| vs jaxps |")
    print("|---|---|---|---|---|---|---|")
    for name, p, q, mask in scenes():
        for precondition in (True, False):
            exes = {}
            variants = (("jaxps", M._pcg), ("lineax", lineax_pcg),
                        ("lineax M×1e6", functools.partial(lineax_pcg, scale=1e6)))
            for label, pcg in variants:
                exes[label] = compiled_with(pcg, p, q, mask, precondition)
            outs = {k: jax.block_until_ready(e(p, q, mask)) for k, (e, _) in exes.items()}
            times = {k: [] for k in exes}
            for _ in range(args.repeat):
                for k, (e, _) in exes.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(e(p, q, mask))
                    times[k].append(time.perf_counter() - t0)
            z0 = np.asarray(outs["jaxps"][0])
            for k, (e, c) in exes.items():
                z, info = outs[k]
                dz = float(np.max(np.abs(np.asarray(z) - z0)[np.asarray(mask)]))
                cg = f"{k} {'DCT-PCG' if precondition else 'plain'}"
                print(f"| {name} | {cg} | {c:.2f} | {1e3 * np.median(times[k]):.1f} | "
                      f"{int(info.num_steps)} | {float(info.rel_residual):.1e} | {dz:.1e} |")


if __name__ == "__main__":
    main()
