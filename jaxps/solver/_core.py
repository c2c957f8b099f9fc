r"""The solve of one chunk of pixels, stage by stage (pure JAX, traced once per chunk shape).

1. **start** ([`jaxps.solver._start`]): Lambertian least squares, corrected for the map;
2. **first pass and cascade** ([`jaxps.solver._cascade`]): the batched LM over the chunk,
   then the compacted passes of the stragglers;
3. **safeguard** ([`jaxps.solver._multistart`]): second starts and the ambiguity test;
4. **outliers** (``robust=True``, [`jaxps.solver._robust`]): a trimmed robust start and
   reclassification passes; **robust reweighting** (``loss`` other than ``"l2"``): IRLS;
5. **implicit differentiation** ([`jaxps.solver._implicit`]) when gradients are wanted;
6. **uncertainty and status** ([`jaxps.solver._uncertainty`]), with the goodness-of-fit
   test ([`jaxps.solver._noise`]) that makes a converged pixel ``POOR_FIT``.

The problem is solved in units of a per-pixel intensity scale (its largest usable value),
so any finite scale of the images gives the same normals (the equations are homogeneous in
I_max); I_max, the residual and their uncertainties are returned in the images' units.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._xla import any_true, count_true, row_reduce, scale_pow2
from ._cascade import run_pass, solve_phases
from ._consensus import Judge, shadow_contradiction
from ._evaluate import model_rows
from ._implicit import implicit_solution
from ._lm import LMState
from ._multistart import compare, second_starts, whole_chunk
from ._noise import poor_fit
from ._options import SolverOptions
from ._problem import Problem, normal_from_gradient
from ._robust import RELATIVE_FLOOR, ROBUST_SETTLED, inlier_weights, reclassify, robust_start
from ._start import starting_gradients
from ._status import Status
from ._uncertainty import uncertainty

#: Number of times the core has been traced (compiled); lets tests check that chunks and
#: image sizes reuse one compilation.
TRACE_COUNT = 0


def _irls(problem: Problem, state, opts: SolverOptions, n_iter, robust_scale):
    """Robust loss by iteratively reweighted least squares: the M-estimator's weights are
    recomputed from the residuals, then LM is rerun from the solution (the weights of the
    last pass are the problem's). ``robust_scale``: ``(N,)`` in the problem's units, or
    None (5 % of the pixel's brightest usable value)."""
    base = problem.sw > 0
    scale_px = robust_scale
    if scale_px is None:
        scale_px = 0.05 * row_reduce(problem.rows(jnp.where(base, problem.images, 0.0)),
                                     jnp.maximum, 0.0)
        scale_px = scale_px + 1e-12
    for _ in range(opts.irls_passes):
        r = problem.blocks(model_rows(problem.rmap, problem.lights.reshape(-1, 3), state.p,
                                      state.q, problem.views))  # views: camera (issue 15)
        e = r * state.s - problem.images  # (nb, B, N); per-pixel arrays broadcast on N
        u = jnp.abs(e) / scale_px
        if opts.loss == "huber":
            w = jnp.where(u <= 1.0, 1.0, 1.0 / jnp.maximum(u, 1.0))
        else:  # cauchy
            w = 1.0 / (1.0 + u * u)
        problem = problem.with_weights(jnp.where(base, jnp.sqrt(w), 0.0).astype(problem.dtype))
        state = run_pass(problem, LMState.start(problem, state.p, state.q, state.s), opts, n_iter)
    return problem, state


def _robust_passes(base: Problem, inl0, start, active, opts, n_iter, refine_steps,
                   start_trials, second, whole, floor, min_keep, judge):
    """Steps 2 and 3 of [`jaxps.solver._robust`] in one loop whose body (the passes, the
    safeguard) is traced once: pass 0 from the robust start on its inliers ``inl0`` with the
    start's trials and the second starts, then up to ``robust_passes`` passes, each on the
    inliers reclassified at the previous solution (no trials, no second start), until a
    reclassification changes no pixel's inliers. Returns
    ``(problem, state, ambiguous, restarted, inliers (K, N))``."""
    npx = base.n_pixels
    nan = None if start_trials is None else tuple(
        jnp.full_like(t, jnp.nan) for t in start_trials)

    def body(carry):
        j, packed, inl, changed, amb, rst, last = carry
        first = j == 0
        prob = inlier_weights(base, base.sw, inl)
        prev = LMState.unpack(packed)
        # A reclassification pass solves again only the pixels whose inliers changed (or
        # that had not converged): the others keep their solution, cost and sums, which
        # belong to the same weights. The re-solved ones restart from their solution, and
        # one whose next Gauss-Newton step from there is negligible under the new weights
        # (the LM loop's own look-ahead test) converges at that first evaluation
        # (``settle``; eq. 12, clean, K = 50: the lobe's observations come back here for
        # ~80 % of the pixels, whose full re-solve cost ~30 % of the robust solve).
        redo = first | changed | ~prev.done
        st0 = LMState.start(prob, prev.p, prev.q, jnp.where(first, start.s, prev.s))
        st0 = prev.where(redo, st0)
        trials = None if nan is None else tuple(
            jnp.where(first, t, n) for t, n in zip(start_trials, nan))

        def sec(main):  # second starts in pass 0 only (the selection is skipped after it)
            return jax.lax.cond(first, lambda: second(main),
                                lambda: (jnp.zeros(npx, bool), jnp.zeros(npx, main.p.dtype)))

        sec = None if second is None else sec
        # The second starts are solved on every usable observation (the start's inliers
        # may hold only those of the first solution), and compared by consensus.
        state, alt, sel2, sigma, s_second = solve_phases(
            prob, st0, active & redo, opts, n_iter, refine_steps, trials, sec, whole,
            settle=~first, second_problem=base)
        if opts.multistart:
            # (The shadow test of the final solutions is made after the last pass.)
            state, a, r, _ = compare(prob, state, alt, sel2, opts, judge, sigma, s_second,
                                     shadows=False)
            amb, rst = jnp.where(first, a, amb), jnp.where(first, r, rst)
        # The last pass keeps its inliers (no reclassification: two order statistics and
        # a pass over the lights, ~10 % of a K = 50 robust solve).
        last = last | (j == opts.robust_passes)
        new_inl = jax.lax.cond(
            last, lambda: inl,
            lambda: reclassify(base, base.sw, state, opts.robust_threshold, floor, min_keep,
                               inl if opts.robust_scale_from == "inliers" else None))
        changed = row_reduce(new_inl != inl, jnp.logical_or, False) & active
        # Settled: the reclassification moved the inliers of at most `ROBUST_SETTLED` of the
        # pixels (with noise, a few pixels' observations at the threshold flip back and
        # forth): one more pass solves those on their new inliers, and is the last.
        last = count_true(changed) <= ROBUST_SETTLED * n_active
        return j + 1, state.pack(), new_inl, changed, amb, rst, last

    def more(carry):
        # Another pass while one is left and the last reclassification changed some
        # pixel's inliers (after one that changed none, a pass would solve again only the
        # pixels that have not converged, on the same observations).
        j, changed = carry[0], carry[3]
        return (j <= opts.robust_passes) & ((j == 0) | any_true(changed))

    n_active = count_true(active)
    none = jnp.zeros(npx, bool)
    _, packed, inl, _, amb, rst, _ = jax.lax.while_loop(
        more, body, (jnp.zeros((), jnp.int32), start.pack(), inl0, ~none, none, none,
                     jnp.zeros((), bool)))
    return inlier_weights(base, base.sw, inl), LMState.unpack(packed), amb, rst, inl


def _contradicts_shadows(problem: Problem, solution, tested):
    """Per pixel where ``tested``: an unused observation (dark: below a tenth of the model)
    where the model at ``solution = (p, q, s)`` predicts at least a quarter of the pixel's
    brightest used value (1 in the scaled problem; `_consensus.shadow_contradiction`). The
    map is rendered only when some pixel is tested (one pass over the lights: ~2.6 ms of a
    65 536-pixel chunk at K = 8). Used where the safeguard did not test the final solutions
    already (robust passes, IRLS, ``multistart=False``): in a plain solve `compare` returns
    the test of the solution it kept (its consensus renders both), and this pass, ~4 % of
    the chunk's compiled code (K = 8), is not traced."""
    def test():
        p, q, s = solution
        r = model_rows(problem.rmap, problem.real_lights, p, q, problem.views) * s
        dark = shadow_contradiction(problem.rows(problem.sw) > 0, r, problem.rows())
        return tested & row_reduce(dark, jnp.logical_or, False)

    return jax.lax.cond(any_true(tested), test, lambda: jnp.zeros_like(tested))


def solve_core(problem: Problem, active, n_used, n_iter, refine_steps, opts: SolverOptions,
               table=None, expo=None, noise_img=None, min_lights=3, model_tol=None):
    """Solve the ``N`` pixels of ``problem`` (``active (N,)`` those to solve, ``n_used (N,)``
    their usable observations; ``n_iter``, ``refine_steps`` traced int32; ``table`` the
    start's inverse-Lambertian table when built outside, else None; ``expo (N,)`` int32: the
    problem's images were divided by ``2^expo`` (None: 0); ``noise_img`` the image
    noise estimate in the images' units (None: none); ``model_tol`` the goodness-of-fit
    test's model tolerance, a traced scalar (None: 0; `jaxps.solver._noise`)). Returns a
    dict of ``(N,)`` outputs, zero where not active: ``normals (N, 3)``, ``imax``,
    ``status``, ``residual``, ``iterations``, ``normal_std_deg``, ``imax_std``,
    ``identifiability``, ``restarted``, ``n_inliers``, and with ``robust``
    ``inliers (N, K)``."""
    global TRACE_COUNT
    TRACE_COUNT += 1
    npx = problem.n_pixels
    dtype = problem.dtype
    expo = jnp.zeros(npx, jnp.int32) if expo is None else expo

    def unscaled(x):  # problem units -> the images' units
        return scale_pow2(x, expo)

    def scaled(x):  # the images' units -> problem units
        return scale_pow2(jnp.asarray(x, dtype), -expo)

    noise_img = jnp.asarray(jnp.inf if noise_img is None else noise_img, dtype)
    floor = jnp.full((npx,), RELATIVE_FLOOR, dtype)  # of the robust scale (problem units)
    min_keep = min_lights + 1
    base_problem = problem
    inl0 = None
    shadowed = None  # the final solutions' shadow test, where the safeguard made it
    if opts.robust:
        p_r, q_r, inl0 = robust_start(problem, opts.robust_threshold, floor, min_keep)
        problem = inlier_weights(problem, problem.sw, inl0)
    p0, q0, pt, qt = starting_gradients(problem, opts.init, table=table)
    if opts.robust:
        p0, q0 = p_r, q_r
    start = LMState.start(problem, p0, q0)  # fresh: evaluated by the LM loop
    start_trials = None if pt is None else (pt[None], qt[None])  # the table start
    judge = Judge(base_problem, active, expo, noise_img, opts.noise_std)
    second = second_starts(problem, active, opts, judge) if opts.multistart else None
    whole = whole_chunk(problem, opts)
    if opts.robust:
        problem, state, ambiguous, restarted, inl = _robust_passes(
            base_problem, inl0, start, active, opts, n_iter, refine_steps, start_trials,
            second, whole, floor, min_keep, judge)
    else:
        state, alt, sel2, sigma, s_second = solve_phases(
            problem, start, active, opts, n_iter, refine_steps, start_trials, second, whole)
        ambiguous = restarted = jnp.zeros(npx, bool)
        if opts.multistart:
            state, ambiguous, restarted, shadowed = compare(problem, state, alt, sel2, opts,
                                                            judge, sigma, s_second)
        inl = None
    if opts.loss != "l2":
        rs = None if opts.robust_scale is None else scaled(opts.robust_scale)
        problem, state = _irls(problem, state, opts, n_iter, rs)
    p, q, s = state.p, state.q, state.s
    if opts.differentiable:
        # Differentiable re-attachment of the solution (implicit function theorem); the
        # forward value is unchanged.
        x = jnp.stack([p, q, s] if problem.imax is None else [p, q], axis=1)
        theta = (problem.rmap, problem.real_lights, problem.rows().T, problem.imax,
                 None if problem.views is None else problem.views.T)  # camera (issue 15)
        x = implicit_solution(theta, jax.lax.stop_gradient(x), problem.rows(problem.sw).T)
        p, q = x[:, 0], x[:, 1]
        s = x[:, 2] if problem.imax is None else problem.imax
    n_in = n_used if inl is None else jnp.sum(inl & active[None, :], axis=0, dtype=jnp.int32)
    noise_px = None if opts.noise_std is None else scaled(opts.noise_std)
    normal_std, imax_std, ident = uncertainty(problem, state, n_in, noise_px)
    ambiguous = ambiguous | (ident < opts.identifiability_tol)
    nx, ny, nz = normal_from_gradient(p, q)
    finite = jnp.isfinite(nx) & jnp.isfinite(ny) & jnp.isfinite(nz) & jnp.isfinite(s)
    converged = state.done & active & finite & ~ambiguous
    d = 2 if problem.normalized else 3
    # Pixels with at most one observation more than unknowns fit (nearly) any normal, so the
    # residual test says nothing there; their shadowed observations still do: a solution
    # that puts a dropped, dark observation clearly in the light is not the pixel's normal
    # (measured: 51° wrong pixels with 3 of 8 lights lit, the other 5 predicted at 30-70 %
    # of the brightest).
    unverified = (n_in - d) <= 1
    if shadowed is not None and opts.loss == "l2":
        # The safeguard compared both solutions of these pixels (they get a second start:
        # `_multistart.few_observations`) and tested the kept one already.
        contradicts = shadowed & unverified & active
    else:
        contradicts = _contradicts_shadows(base_problem, jax.lax.stop_gradient((p, q, s)),
                                           unverified & active)
    poor, _ = poor_fit(jax.lax.stop_gradient(state.cost), n_in - d, problem.n_obs,
                       problem.brightness, expo, converged, noise_img, opts.noise_std, dtype,
                       0.0 if model_tol is None else jnp.asarray(model_tol, dtype))
    status = jnp.where(state.done, int(Status.CONVERGED), int(Status.MAX_STEPS))
    status = jnp.where(poor | (contradicts & state.done), int(Status.POOR_FIT), status)
    # Exactly as many observations as unknowns (eq. 16: three lit lights of a rig of more):
    # every normal the data allow fits them exactly, and Theorem 6.1's twins of such a
    # triple lie tens of degrees away where the second start does not reliably reach them
    # (measured: 15 pixels 28-35° wrong of 4000, K = 6). Their normal is not determined by
    # the data, so they are not ok. (A rig of three lights is the theorem's own case, left
    # to the safeguard and `jaxps.uniqueness.theorem61`.)
    if not problem.normalized and problem.n_lights > 3:
        ambiguous = ambiguous | (active & (n_in == 3))
    status = jnp.where(ambiguous, int(Status.AMBIGUOUS), status)
    status = jnp.where(finite, status, int(Status.NONFINITE))
    residual = unscaled(jnp.sqrt(2.0 * jax.lax.stop_gradient(state.cost)
                                 / jnp.maximum(n_in, 1)))

    def on(v):
        return jnp.where(active, v, jnp.zeros((), v.dtype))

    out = dict(
        normals=jnp.stack([on(nx), on(ny), on(nz)], axis=-1), imax=on(unscaled(s)),
        status=status, residual=on(residual), iterations=on(state.iters),
        normal_std_deg=on(normal_std), imax_std=on(unscaled(imax_std)),
        identifiability=on(ident), restarted=restarted & active, n_inliers=on(n_in),
    )
    if inl is not None:
        out["inliers"] = (inl & active[None, :]).T
    return out
