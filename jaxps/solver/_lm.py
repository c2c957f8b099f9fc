r"""jaxps' own batched Levenberg–Marquardt: branch-free iterations for all pixels at once.

Why not a vmapped ``while_loop``? Under ``vmap`` a while loop runs every pixel until the
slowest one converges, and the tiny per-pixel linear algebra of library solvers lowers to
batched LAPACK calls (PERFORMANCE-NOTES). Here every iteration is the same straight-line
code for every pixel, carrying one [`LMState`][]:

1. $J^\top J$ and $J^\top e$ of the reduced problem at the current point, from the
   Gauss–Newton sums the state carries ([`jaxps.solver._evaluate`]);
2. the damped 2×2 system $(J^\top J + \lambda\,\bar d\, I)\,\delta = -J^\top e$ solved in
   closed form ($\bar d$ = mean diagonal of $J^\top J$, Marquardt's scaling made isotropic);
3. the step limited to ``max_rotation`` radians of normal rotation, using
   $\lVert\partial n/\partial g\rVert \le 1/\sqrt{1+\lVert g\rVert^2}$ — plain Gauss–Newton
   diverges near the specular ring;
4. the projected I_max, the cost *and the Gauss–Newton sums* at the trial point, in one
   pass over the lights: an accepted trial is the next point with its sums already known,
   a rejected one keeps the current sums, so every iteration is a single pass (an
   iteration took two before: the derivatives at the point, the cost at the trial);
5. accept/reject with ``where``: accepted steps shrink $\lambda$ (×0.3), rejected ones grow
   it (×5).

A pixel is *converged* once an accepted step moves the normal by less than ``xtol`` radians
or (near Gauss–Newton) by less than ``stol`` of its own standard deviation, or its cost is
below the float floor, or its relative cost decrease is below ``ftol``, or (looking ahead) the
next Gauss–Newton step from the accepted point is that small; converged pixels are frozen,
and after the loop those converged in it take their last Gauss–Newton step when it is below
``xtol`` (`polish`). The loop runs ``n_iter`` iterations, or stops as soon as at most
``stop_at`` pixels are unconverged (the cascade hands those on to compacted passes).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._xla import any_true, materialize
from ._evaluate import SUM_KEYS, evaluate, reduced_normal_equations, scale_slope
from ._problem import Problem


class LMState(eqx.Module):
    """The state the LM loop carries, per pixel (each field ``(N,)``)."""

    p: Float[Array, " N"]
    """Gradient $p = \\partial z/\\partial x$ of the current point."""
    q: Float[Array, " N"]
    """Gradient $q$."""
    s: Float[Array, " N"]
    """I_max at the point (its variable projection, or the given imax)."""
    cost: Float[Array, " N"]
    """$C = \\frac12\\lVert e\\rVert^2$ at the point."""
    lam: Float[Array, " N"]
    """Damping $\\lambda$."""
    done: Bool[Array, " N"]
    """Converged (frozen)."""
    iters: Int[Array, " N"]
    """Iterations taken."""
    sums: dict
    """The Gauss–Newton sums at the point (`jaxps.solver._evaluate.SUM_KEYS`)."""

    @staticmethod
    def start(problem: Problem, p0, q0, s0=None, cost0=None, sums=None,
              lam0: float = 1e-3) -> LMState:
        """The state at the start ``p0, q0 (N,)``. With ``sums`` (and ``s0``, ``cost0``) the
        point's known values are taken. Else the point is *fresh*: its cost is marked
        unknown (infinite) and the LM loop's first iteration evaluates the point itself (so no
        separate pass is traced), with ``s0`` (default 0) as the reference scale."""
        n = p0.shape[0]
        dtype = p0.dtype
        if sums is None:
            if s0 is None:
                s0 = problem.imax if problem.normalized else jnp.zeros((n,), dtype)
            cost0 = jnp.full((n,), jnp.inf, dtype)
            sums = dict.fromkeys(SUM_KEYS, jnp.zeros((n,), dtype))
        return LMState(p0, q0, s0, cost0, jnp.full((n,), lam0, dtype), jnp.zeros((n,), bool),
                       jnp.zeros((n,), jnp.int32), sums)

    @staticmethod
    def empty(n: int, dtype) -> LMState:
        """A state of ``n`` pixels with no solution (infinite cost)."""
        zero = jnp.zeros((n,), dtype)
        return LMState(zero, zero, zero, jnp.full((n,), jnp.inf, dtype), zero,
                       jnp.zeros((n,), bool), jnp.zeros((n,), jnp.int32),
                       dict.fromkeys(SUM_KEYS, zero))

    def pack(self) -> Float[Array, "F N"]:
        """The state as one ``(F, N)`` array (``F = 7 + 10`` fields, flags and counts as
        floats: exact), so that a block's gather or scatter is one operation instead of
        seventeen (with the main and second-start states stacked in one array as well, the
        8-block first pass over 65 536 pixels went from 83 to 71 ms, K = 8)."""
        fields = [self.p, self.q, self.s, self.cost, self.lam, self.done, self.iters]
        fields += [self.sums[k] for k in SUM_KEYS]
        return jnp.stack([f.astype(self.p.dtype) for f in fields])

    @staticmethod
    def unpack(x: Float[Array, "F N"]) -> LMState:
        """The inverse of `pack`."""
        return LMState(x[0], x[1], x[2], x[3], x[4], x[5] > 0.5, x[6].astype(jnp.int32),
                       {k: x[7 + i] for i, k in enumerate(SUM_KEYS)})

    def where(self, take, other: LMState) -> LMState:
        """Elementwise: ``other`` where ``take``, else this state."""
        return jax.tree_util.tree_map(lambda a, b: jnp.where(take, b, a), self, other)


def gauss_newton(a, b, c, g0, g1):
    """The undamped step $A^{-1} g$ of $A = [[a, b], [b, c]]$ (the smallest normal float
    for a singular determinant), and the determinant."""
    det = a * c - b * b
    safe = jnp.where(det > 0, det, jnp.finfo(det.dtype).tiny)
    return (c * g0 - b * g1) / safe, (a * g1 - b * g0) / safe, det


def levenberg_marquardt(
    problem: Problem,
    state: LMState,
    *,
    n_iter,
    max_rotation: float = 0.2,
    xtol: float = 1e-6,
    stol: float = 5e-2,
    ftol: float | None = None,
    stop_at=None,
    trials=None,
    n_trials=0,
    settle=None,
) -> LMState:
    r"""Run up to ``n_iter`` LM iterations (may be traced) on all pixels from ``state``.

    With ``stop_at`` (an int, may be traced) the loop ends as soon as at most that many
    pixels are unconverged (0: when all have converged). ``xtol`` (radians) and ``stol``
    (standard deviations of the normal) bound a negligible step.

    **Forced trials** (the choice of a start among candidates, in the loop's own single
    evaluation): with ``trials = (tp, tq)``, ``(M, N)`` candidate gradients, and
    ``n_trials ≤ M`` (may be traced), iterations ``1 … n_trials`` of the pixels whose state
    is fresh take candidate ``it − 1`` as their trial point instead of an LM step; it is
    kept where its cost is lower (NaN candidates never are). Iteration 0 evaluates a fresh
    state's own point: the loop starts from the cheapest of that point and the candidates.
    Neither these evaluations nor that of a fresh start count as iterations or against
    ``n_iter``. With ``settle`` (a bool scalar, may be traced) true, a fresh start whose
    next Gauss–Newton step is negligible at its own evaluation (the look-ahead test of the
    module docs) converges there (a restart from a solution whose weights changed: the
    robust reclassification). Returns the final state.
    """
    dtype = problem.dtype
    tiny = jnp.finfo(dtype).tiny
    if ftol is None:
        ftol = 1e-10 if dtype == jnp.float64 else 1e-5
    n_obs, scale = problem.n_obs, problem.brightness
    n_par = 2 if problem.normalized else 3
    dof = n_obs - n_par
    # The statistical test needs a residual that estimates the noise: with fewer than 4
    # degrees of freedom (e.g. 3 lights) it would stop pixels that are still far from
    # their minimum, so it is off there (sigma2_factor = 0).
    sigma2_factor = jnp.where(dof >= 4, 2.0 / jnp.maximum(dof, 1.0), 0.0)
    floor = jnp.asarray(jnp.finfo(dtype).eps, dtype) ** 2 * (scale + tiny)
    round_off = 8.0 * jnp.finfo(dtype).eps
    if trials is None:
        n_trials = 0
    starting = ~jnp.isfinite(state.cost)  # fresh starts

    def variance(cost, a, c, det):
        """$\\sigma^2\\,\\mathrm{tr}(A^{-1})$ with $\\sigma^2 = 2C/(n - P)$: the variance of
        the gradient $g$ (0 for a singular $A$)."""
        return sigma2_factor * cost * (a + c) / jnp.where(det > 0, det, jnp.inf)

    def propose(st: LMState, a, b, c, g0, g1):
        """The damped, rotation-limited trial point, the step's normal rotation and the
        bound on |dn/dg|."""
        damp = st.lam * 0.5 * (a + c) + tiny
        a_d, c_d = a + damp, c + damp
        det = a_d * c_d - b * b
        det = jnp.where(det > 0, det, tiny)
        d0 = -(c_d * g0 - b * g1) / det
        d1 = -(a_d * g1 - b * g0) / det
        metric = jax.lax.rsqrt(1.0 + st.p * st.p + st.q * st.q)  # bound on |dn/dg|
        rot = jnp.sqrt(d0 * d0 + d1 * d1) * metric
        shrink = jnp.minimum(1.0, max_rotation / jnp.maximum(rot, tiny))
        p_t, q_t = materialize((st.p + d0 * shrink, st.q + d1 * shrink))
        # The undamped Gauss-Newton step's rotation: the distance left to the minimum
        # (the damped step is short whenever lam is large, near the minimum or not).
        e0, e1, _ = gauss_newton(a, b, c, g0, g1)
        gn_rot = jnp.sqrt(e0 * e0 + e1 * e1) * metric
        return p_t, q_t, rot * shrink, metric, gn_rot

    def body(it, st: LMState) -> LMState:
        choosing = starting & (it <= n_trials)  # the start is still being chosen
        # At the float floor: nothing to improve (not while a start is chosen: the cost of a
        # candidate evaluated with another candidate's scale is only a ranking).
        done = st.done | ((st.cost <= floor) & ~choosing)
        fresh = ~jnp.isfinite(st.cost) & ~done  # a start not evaluated yet: its own trial
        a, b, c, g0, g1 = materialize(
            reduced_normal_equations(st.sums, st.s, problem.normalized))
        p_t, q_t, step, metric, gn_rot = propose(st, a, b, c, g0, g1)
        forced = jnp.zeros_like(done)
        if trials is not None:  # a candidate start as the trial (iterations 1 … n_trials)
            j = jnp.clip(it - 1, 0, trials[0].shape[0] - 1)
            forced = ((it >= 1) & (it <= n_trials)) & ~done & starting
            p_t = jnp.where(forced, trials[0][j], p_t)
            q_t = jnp.where(forced, trials[1][j], q_t)
            fresh = fresh & ~forced
        p_t = jnp.where(fresh, st.p, p_t)
        q_t = jnp.where(fresh, st.q, q_t)
        # A fresh start has no scale to refer its residuals to, and a candidate's may be
        # far from the current point's: the pass finds one
        # (`jaxps.solver._evaluate.reference_scale`); an LM step takes the current point's.
        s_t, cost_t, sums_t = materialize(evaluate(problem, p_t, q_t, st.s, fresh | forced))
        # Accepted: a lower cost, or one equal to it within float rounding (near the
        # minimum the cost cannot resolve the last Gauss-Newton steps; without this they are
        # rejected and the pixel stops wherever the rounding first hides the decrease).
        accept = jnp.isfinite(cost_t) & (cost_t <= st.cost + round_off * st.cost) & ~done
        accept = accept & ((cost_t < st.cost) | (step <= 1e3 * xtol)) & ~fresh & ~forced
        won = forced & jnp.isfinite(cost_t) & (cost_t < st.cost)  # a better candidate start
        taken = accept | won | (fresh & jnp.isfinite(cost_t))
        own = None if settle is None else fresh & jnp.isfinite(cost_t)  # its own point
        fresh = fresh | forced  # neither counts as an iteration
        small = step <= xtol
        # Statistically negligible: an accepted Gauss-Newton-like step (lam < 1) below stol
        # standard deviations of the normal's direction (sigma^2 (J^T J)^-1 with
        # sigma^2 = 2C/(n - P)): noisy pixels stop once they move far less than their own
        # uncertainty (noise-free ones, with sigma ~ 0, fall back to xtol).
        var_g = variance(st.cost, a, c, a * c - b * b)
        negligible = small | ((step <= stol * metric * jnp.sqrt(var_g)) & (st.lam < 1.0))
        # Converged: an accepted negligible step, a cost at the float floor, or (near
        # Gauss-Newton) a relative cost decrease below ftol; or a rejected step already
        # below xtol (the cost is at its float resolution).
        # The relative decrease is tiny far from a minimum with a large residual too: the
        # Gauss-Newton step must also be small (within 1000 xtol).
        tiny_gain = ((st.cost - cost_t) <= ftol * st.cost) & (gn_rot <= 1e3 * xtol)
        newly = accept & (negligible | (cost_t <= floor) | (tiny_gain & (st.lam < 1.0)))
        newly = (newly | (~accept & small & ~done)) & ~fresh
        # Converged at the trial already: an accepted Gauss-Newton-like step (lam < 1) after
        # which the next Gauss-Newton step (from the trial's sums, known) is negligible:
        # statistically, by the rule above (noisy pixels save the pass that would only
        # confirm it), or below ``xtol`` radians (noise-free ones; that step is then taken
        # after the loop, `polish`).
        a_t, b_t, c_t, h0, h1 = reduced_normal_equations(sums_t, s_t, problem.normalized)
        f0, f1, det_t = gauss_newton(a_t, b_t, c_t, h0, h1)
        next_sq = f0 * f0 + f1 * f1
        metric_t = 1.0 / (1.0 + p_t * p_t + q_t * q_t)  # squared bound on |dn/dg| at the trial
        next_small = (det_t > 0) & (
            (next_sq <= (stol * stol) * variance(cost_t, a_t, c_t, det_t))
            | (next_sq * metric_t <= xtol * xtol))
        newly = newly | (accept & next_small & (st.lam < 1.0) & ~fresh)
        if settle is not None:
            newly = newly | (own & next_small & settle)
        lam = jnp.where(accept, jnp.maximum(st.lam * 0.3, 1e-9), jnp.minimum(st.lam * 5.0, 1e9))
        return LMState(
            p=jnp.where(taken, p_t, st.p),
            q=jnp.where(taken, q_t, st.q),
            s=jnp.where(taken, s_t, st.s),
            cost=jnp.where(taken, cost_t, st.cost),
            lam=jnp.where(done | fresh, st.lam, lam),
            done=done | newly,
            iters=jnp.where(done | fresh, st.iters, st.iters + 1).astype(jnp.int32),
            sums={k: jnp.where(taken, sums_t[k], st.sums[k]) for k in SUM_KEYS},
        )

    # A fresh start's evaluation and the forced trials are extra iterations, not counted
    # against n_iter (and never cut short by stop_at).
    n_extra = any_true(starting).astype(jnp.int32) * (n_trials + 1)
    n_iter = n_iter + n_extra
    if stop_at is None:
        out = jax.lax.fori_loop(0, n_iter, body, state)
    else:
        # Stop early once at most ``stop_at`` pixels are still iterating (the caller hands
        # those to a compacted pass), so the batch does not run to its slowest pixel.
        def cond(c):
            it, st = c
            return (it < n_iter) & ((jnp.sum(~st.done) > stop_at) | (it < n_extra))

        _, out = jax.lax.while_loop(cond, lambda c: (c[0] + 1, body(c[0], c[1])), (0, state))
    out = eqx.tree_at(lambda st: st.done, out, out.done | (out.cost <= floor))
    return polish(problem, out, out.done & ~state.done, xtol)


def polish(problem: Problem, st: LMState, newly, xtol) -> LMState:
    r"""The last Gauss–Newton step $f = A^{-1}h$ from the sums at the final point, taken
    where the pixels converged in this call (``newly (N,)``) and it rotates the normal by
    less than ``xtol`` radians: unverified, with the scale moved along
    ($\delta s = -c^\top\delta g$) and the cost that of the Gauss–Newton model,
    $C - h^\top f/2$. The accuracy of one more iteration without its pass: with the
    look-ahead stop above, noise-free mean iterations went 2.2 -> 1.3 at K = 8 and 96 and the
    median error 4.7e-6° -> 4.0e-6° (without the step the early stop left 2.7e-4°). Once
    per call, not per iteration (per iteration it cost ~8 % of a 1 %-noise solve, K = 8)."""
    a, b, c, h0, h1 = reduced_normal_equations(st.sums, st.s, problem.normalized)
    f0, f1, det = gauss_newton(a, b, c, h0, h1)
    metric2 = 1.0 / (1.0 + st.p * st.p + st.q * st.q)
    take = newly & (det > 0) & jnp.isfinite(st.cost) & (
        (f0 * f0 + f1 * f1) * metric2 <= xtol * xtol)
    s = st.s
    if not problem.normalized:
        s = jnp.where(take, s + scale_slope(st.sums, s, f0, f1), s)
    cost = jnp.where(take, jnp.maximum(st.cost - 0.5 * (h0 * f0 + h1 * f1), 0.0), st.cost)
    return LMState(jnp.where(take, st.p - f0, st.p), jnp.where(take, st.q - f1, st.q), s, cost,
                   st.lam, st.done, st.iters, st.sums)
