r"""The solve of one chunk of pixels, stage by stage (pure JAX, traced once per chunk shape).

1. **start** ([`jaxps.solver._start`]): Lambertian least squares, corrected for the map;
2. **first pass and cascade** ([`jaxps.solver._cascade`]): the batched LM over the chunk,
   then the compacted passes of the stragglers;
3. **safeguard** ([`jaxps.solver._multistart`]): second starts and the ambiguity test;
4. **robust reweighting** (``loss`` other than ``"l2"``): IRLS passes;
5. **implicit differentiation** ([`jaxps.solver._implicit`]) when gradients are wanted;
6. **uncertainty and status** ([`jaxps.solver._uncertainty`]).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._cascade import run_pass, solve_phases
from ._evaluate import model_rows
from ._implicit import implicit_solution
from ._lm import LMState
from ._multistart import compare, second_starts, whole_chunk
from ._options import SolverOptions
from ._problem import Problem, normal_from_gradient
from ._start import starting_gradients
from ._status import Status
from ._uncertainty import uncertainty

#: Number of times the core has been traced (compiled); lets tests check that chunks and
#: image sizes reuse one compilation.
TRACE_COUNT = 0


def _irls(problem: Problem, state, opts: SolverOptions, n_iter):
    """Robust loss by iteratively reweighted least squares: the M-estimator's weights are
    recomputed from the residuals, then LM is rerun from the solution (the weights of the
    last pass are the problem's)."""
    base = problem.sw > 0
    scale_px = None
    if opts.robust_scale is None:  # 5 % of the pixel's brightest usable value, (N,)
        scale_px = 0.05 * jnp.max(problem.rows(jnp.where(base, problem.images, 0.0)), axis=0)
        scale_px = scale_px + 1e-12
    for _ in range(opts.irls_passes):
        r = problem.blocks(model_rows(problem.rmap, problem.lights.reshape(-1, 3), state.p,
                                      state.q))
        e = r * state.s - problem.images  # (nb, B, N); per-pixel arrays broadcast on N
        u = jnp.abs(e) / (opts.robust_scale if scale_px is None else scale_px)
        if opts.loss == "huber":
            w = jnp.where(u <= 1.0, 1.0, 1.0 / jnp.maximum(u, 1.0))
        else:  # cauchy
            w = 1.0 / (1.0 + u * u)
        problem = problem.with_weights(jnp.where(base, jnp.sqrt(w), 0.0).astype(problem.dtype))
        state = run_pass(problem, LMState.start(problem, state.p, state.q, state.s), opts, n_iter)
    return problem, state


def solve_core(problem: Problem, active, n_used, n_iter, refine_steps, opts: SolverOptions,
               table=None):
    """Solve the ``N`` pixels of ``problem`` (``active (N,)`` those to solve, ``n_used (N,)``
    their usable observations; ``n_iter``, ``refine_steps`` traced int32; ``table`` the
    start's inverse-Lambertian table when built outside, else None). Returns a dict of
    ``(N,)`` outputs, zero where not active: ``normals (N, 3)``, ``imax``, ``status``,
    ``residual``, ``iterations``, ``normal_std_deg``, ``imax_std``, ``identifiability``,
    ``restarted``."""
    global TRACE_COUNT
    TRACE_COUNT += 1
    p0, q0, pt, qt = starting_gradients(problem, opts.init, table=table)
    start = LMState.start(problem, p0, q0)  # fresh: evaluated by the LM loop
    start_trials = None if pt is None else (pt[None], qt[None])  # the table start
    second = second_starts(problem, active, opts) if opts.multistart else None
    state, alt, sel2 = solve_phases(problem, start, active, opts, n_iter, refine_steps,
                                    start_trials, second, whole_chunk(problem, opts))
    npx = problem.n_pixels
    ambiguous = restarted = jnp.zeros(npx, bool)
    if opts.multistart:
        state, ambiguous, restarted = compare(problem, state, alt, sel2, opts)
    if opts.loss != "l2":
        problem, state = _irls(problem, state, opts, n_iter)
    p, q, s = state.p, state.q, state.s
    if opts.differentiable:
        # Differentiable re-attachment of the solution (implicit function theorem); the
        # forward value is unchanged.
        x = jnp.stack([p, q, s] if problem.imax is None else [p, q], axis=1)
        theta = (problem.rmap, problem.real_lights, problem.rows().T, problem.imax)
        x = implicit_solution(theta, jax.lax.stop_gradient(x), problem.rows(problem.sw).T)
        p, q = x[:, 0], x[:, 1]
        s = x[:, 2] if problem.imax is None else problem.imax
    normal_std, imax_std, ident = uncertainty(problem, state, n_used, opts.noise_std)
    ambiguous = ambiguous | (ident < opts.identifiability_tol)
    nx, ny, nz = normal_from_gradient(p, q)
    finite = jnp.isfinite(nx) & jnp.isfinite(ny) & jnp.isfinite(nz) & jnp.isfinite(s)
    status = jnp.where(state.done, int(Status.CONVERGED), int(Status.MAX_STEPS))
    status = jnp.where(ambiguous, int(Status.AMBIGUOUS), status)
    status = jnp.where(finite, status, int(Status.NONFINITE))
    residual = jnp.sqrt(2.0 * jax.lax.stop_gradient(state.cost) / jnp.maximum(n_used, 1))

    def on(v):
        return jnp.where(active, v, jnp.zeros((), v.dtype))

    return dict(
        normals=jnp.stack([on(nx), on(ny), on(nz)], axis=-1), imax=on(s), status=status,
        residual=on(residual), iterations=on(state.iters), normal_std_deg=on(normal_std),
        imax_std=on(imax_std), identifiability=on(ident), restarted=restarted & active,
    )
