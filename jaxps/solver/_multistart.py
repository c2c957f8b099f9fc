r"""The multi-start safeguard and the per-pixel ambiguity test (Theorem 6.1 seen per pixel).

Selected pixels get a second LM run from the best of a few alternative starts at least
``restart_min_angle_deg`` from the first solution (chosen by the LM loop itself: the
candidates are its forced trials, [`jaxps.solver._lm`]), on the observations of the first
run; at *thin* pixels (`_consensus.THIN_SPARE`) on every usable observation and the dark
ones (`_consensus.second_weights`: the attached-shadow hypothesis, under which the map
predicts them dark).

**Which solution is kept**: at *thin* pixels by a consensus over the observations, the dark
ones included, else by cost ([`jaxps.solver._consensus`]). ``restarted`` marks the pixels
where the second solution won. If both explain the data equally well (costs within a
factor 2 or both below the ``ambiguity_rtol`` floor, and at thin pixels consensus scores
within half an outlier) but lie more than ``ambiguity_angle_deg`` apart, the pixel is
ambiguous: two (I_max, n) explain it.

Which pixels: all of them with K ≤ 4 lights (where Theorem 6.1's twin solutions occur) or
with ``multistart="all"``; otherwise only suspicious ones — not converged, at most one
usable observation more than unknowns (the other lights shadowed: a wrong normal then fits
as exactly as the right one; measured: a 73° wrong pixel with 4 of 8 lights lit passed
every residual test), a cost ten times the image's typical cost both per observation
and relative to the pixel's brightness (the local minima of sharp lobes misfit
systematically; typical = a subsampled median, `jaxps._xla.subsampled_nanmedian`) with a
residual RMS above `MISFIT_SIGMAS` times the noise (`_consensus.noise_scale`: both cost
tests are relative to the pixel's brightness, so additive noise alone puts the dimmest
pixels above them — measured: 240 of 16 384 pixels of a 96-light dome with 1 % noise and
I_max from 0.5 to 2, none of whose second starts won, at ~35 % of the solve), or, at thin
pixels, an observation darker than the solution's model by more than
`_consensus.SUSPECT_SIGMAS` σ (a dark observation the solution lights, or a shadow-like
outlier; tested only where one can be, `_consensus.may_be_contradicted`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._xla import subsampled_nanmedian
from ._consensus import (
    CONSENSUS_MARGIN,
    Judge,
    contradicted,
    judged,
    may_be_contradicted,
    noise_from_medians,
    noise_samples,
    residual_rms,
    thin_observations,
)
from ._lm import LMState
from ._options import SolverOptions
from ._problem import Problem, normal_from_gradient


def _dot3(a, b):
    """``a · b`` of vectors given as component triples (elementwise)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


#: The zenith offsets of the alternative starts, degrees.
ZENITH_OFFSETS_DEG = (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0)
#: The azimuths of the fixed alternative starts at zenith 45°, degrees.
FIXED_AZIMUTHS_DEG = (0.0, 90.0, 180.0, 270.0)


def alternative_starts(p, q):
    r"""Alternative starting gradients around the solutions ``p, q (N,)``: ``(cp, cq)``, each
    ``(11, N)``, one candidate per row.

    Rows 0–5: same azimuth with the zenith moved by ``ZENITH_OFFSETS_DEG`` (±10°, ±20°, ±30°,
    clipped to [0°, 75°]); rows 6–10: five fixed directions (zenith 45° at azimuths 0°, 90°,
    180°, 270°, and the camera axis). Written without inverse trigonometric functions:
    $|g| = \tan\theta$ and
    $\tan(\theta + \delta) = (\tan\theta + \tan\delta)/(1 - \tan\theta\tan\delta)$
    (XLA:CPU's vectorised ``atan`` crashed when compiled with 512-bit vectors). The rows are
    computed as ``(6, N)`` and ``(5, N)`` arrays, not one array per candidate (37 of the
    chunk's 350 kernels went with that, K = 8: ~0.4 s of the first call's compile).
    """
    dtype = p.dtype
    t = jnp.sqrt(p * p + q * q)  # tan(zenith)
    pos = t > 0
    inv_t = jnp.where(pos, 1.0 / jnp.where(pos, t, 1.0), 0.0)
    # Unit vector along g (the normal's azimuth + 180°); azimuth 0 at the camera axis.
    up, uq = jnp.where(pos, p * inv_t, -1.0), q * inv_t
    t_max = np.tan(np.deg2rad(75.0))
    off = np.asarray(ZENITH_OFFSETS_DEG)
    td = jnp.asarray(np.tan(np.deg2rad(off)), dtype)[:, None]
    # θ + δ clipped to [0°, 75°]: below 0 where tan θ < -tan δ (δ < 0), above 75° where
    # θ > 75° - δ (never for δ ≤ -15°, as θ < 90°).
    low = jnp.asarray(np.where(off < 0, -np.tan(np.deg2rad(off)), -np.inf), dtype)[:, None]
    high = jnp.asarray(np.where(75.0 - off < 90.0, np.tan(np.deg2rad(np.minimum(75.0 - off, 89.0))),
                                np.inf), dtype)[:, None]
    tt = t[None, :]
    tn = (tt + td) / jnp.maximum(1.0 - tt * td, 1e-30)
    tn = jnp.where(tt <= low, 0.0, tn)
    tn = jnp.where(tt >= high, t_max, tn)
    tn = jnp.clip(tn, 0.0, t_max)
    tf = np.tan(np.deg2rad(45.0))
    az = np.deg2rad(np.asarray(FIXED_AZIMUTHS_DEG))
    fixed_p = np.concatenate([-tf * np.cos(az), [0.0]])[:, None]
    fixed_q = np.concatenate([-tf * np.sin(az), [0.0]])[:, None]
    ones = jnp.ones((1, p.shape[0]), dtype)
    cp = jnp.concatenate([tn * up[None, :], jnp.asarray(fixed_p, dtype) * ones])
    cq = jnp.concatenate([tn * uq[None, :], jnp.asarray(fixed_q, dtype) * ones])
    return cp, cq


#: A pixel's cost is high (suspicious) only with a residual RMS above this many standard
#: deviations of the noise (module docs).
MISFIT_SIGMAS = 3.0


#: Candidates of a second start beyond the first (which is the LM state's own point).
N_TRIALS = 10


#: Smallest angle of a second start from the first solution for pixels with at most one
#: observation more than unknowns (their twins lie tens of degrees away; measured: with the
#: default 8° the cheapest candidate led back to the first solution, 30° from the true one).
FEW_MIN_ANGLE_DEG = 20.0


def few_observations(n_obs, normalized: bool):
    """Pixels with at most one usable observation more than unknowns, ``(N,)`` bool."""
    return n_obs <= (3.5 if normalized else 4.5)


def alternative_trials(first: LMState, min_angle_deg: float, few=None):
    """The second start's candidates for the solutions of ``first`` (`alternative_starts`),
    those within ``min_angle_deg`` (`FEW_MIN_ANGLE_DEG` where ``few (N,)``) of the solution
    set to NaN (never taken): the first candidate ``(p, q)``, each ``(N,)``, and the others
    ``(tp, tq)``, each ``(N_TRIALS, N)``, for the forced trials of the LM loop."""
    n1 = normal_from_gradient(first.p, first.q)
    min_cos = np.cos(np.deg2rad(min_angle_deg))
    if few is not None:
        min_cos = jnp.where(few, np.cos(np.deg2rad(FEW_MIN_ANGLE_DEG)), min_cos)
    cp, cq = alternative_starts(first.p, first.q)  # (11, N)
    far = _dot3(normal_from_gradient(cp, cq), tuple(c[None, :] for c in n1)) < min_cos
    cp, cq = jnp.where(far, cp, jnp.nan), jnp.where(far, cq, jnp.nan)
    return cp[0], cq[0], cp[1:], cq[1:]


def whole_chunk(problem: Problem, opts: SolverOptions) -> bool:
    """Whether every active pixel gets a second start (``multistart="all"``, or K ≤ 4)."""
    return opts.multistart == "all" or problem.n_lights <= 4


def _cost_scale(problem: Problem, opts: SolverOptions):
    """``(nobs, scale, floor)``, each ``(N,)``: the usable observations, the pixel's mean
    squared usable value and the cost floor of ``ambiguity_rtol`` (costs below it are
    ties)."""
    nobs = problem.n_obs
    scale = problem.brightness / jnp.maximum(nobs, 1.0)
    return nobs, scale, 0.5 * nobs * (opts.ambiguity_rtol**2) * scale


def second_starts(problem: Problem, active, opts: SolverOptions, judge: Judge):
    """``select(main) -> (sel, sigma)`` for
    [`solve_phases`][jaxps.solver._cascade.solve_phases]: the pixels of the first solutions
    ``main`` that get a second start (module docs), and the noise scale ``sigma (N,)``
    (`_consensus.noise_scale`) that `compare` judges them with."""

    def select(first: LMState):
        nobs, scale, floor = _cost_scale(problem, opts)
        per_obs = first.cost / jnp.maximum(nobs, 1.0)
        rel = first.cost / jnp.maximum(scale, 1e-30)
        # The four medians (noise scale, typical costs) in one sort.
        rms, nu = residual_rms(problem, first)
        vals, where = noise_samples(rms, nu, first, judge)
        meds = subsampled_nanmedian(jnp.concatenate([vals, jnp.stack([per_obs, rel])]),
                                    jnp.concatenate([where, jnp.stack([active, active])]))
        sigma = noise_from_medians(meds[0], meds[1], first, judge)
        if whole_chunk(problem, opts):
            return active, sigma
        high = ((per_obs > 10.0 * meds[2]) & (rel > 10.0 * meds[3]) & (first.cost > floor)
                & (rms > MISFIT_SIGMAS * sigma))
        # At most one observation more than unknowns: a wrong normal can fit as well as
        # the right one (as with K <= 4 lights), so the pixel is tested like those.
        few = few_observations(nobs, problem.normalized)
        # An observation darker than the solution's model beyond the noise: a dark one it
        # lights, or a shadow-like outlier (module docs).
        thin = active & thin_observations(judge.base.n_obs, problem.normalized)
        thin = thin & may_be_contradicted(problem, first, judge, sigma)
        return active & (~first.done | high | few
                         | contradicted(problem, first, thin, judge, sigma)), sigma

    return select


def compare(problem: Problem, first: LMState, alt: LMState, sel, opts: SolverOptions,
            judge: Judge, sigma, s_second, shadows: bool = True):
    """Keep the better of the two solutions of every selected pixel: ``(state, ambiguous,
    restarted, shadowed)`` (module docs; ``shadowed``: the kept solution lights a shadowed
    observation, `_consensus.shadow_contradiction`, at the selected pixels; ``None``
    without ``shadows``). ``problem`` is that of the first solutions; the second ones
    (solved on `second_weights` of it) come evaluated on it (phase 4 of
    [`solve_phases`][jaxps.solver._cascade.solve_phases]), so that their costs and sums are
    comparable and belong to the solution kept; ``sigma (N,)`` the noise scale of the
    selection (`second_starts`), ``s_second (N,)`` the second solutions' scale as solved
    (the consensus scores them with it)."""
    s1, s2, h1, h2 = judged(problem, first, alt, s_second, sel, judge, sigma, shadows)
    nobs, scale, floor = _cost_scale(problem, opts)
    eps_rel = 1e-10 if problem.dtype == jnp.float64 else 1e-5
    # Costs closer than float resolution are ties: keep the first solution then.
    tie = 0.5 * nobs * eps_rel**2 * scale
    cheaper = alt.cost < first.cost * (1.0 - 1e-3) - tie

    # The consensus decides where it separates the two (by more than half an outlier);
    # else the cost.
    # (At thin pixels only: the others keep the cost rule.)
    thin = thin_observations(judge.base.n_obs, problem.normalized)
    tied = (jnp.abs(s2 - s1) <= CONSENSUS_MARGIN) | ~thin
    by_consensus = thin & (s2 < s1 - CONSENSUS_MARGIN)
    better = sel & jnp.isfinite(alt.cost) & (by_consensus | (tied & cheaper))
    c_best = jnp.minimum(first.cost, alt.cost)
    c_other = jnp.maximum(first.cost, alt.cost)
    both_fit = (c_other <= jnp.maximum(2.0 * c_best, floor)) & tied
    cos_apart = _dot3(normal_from_gradient(alt.p, alt.q), normal_from_gradient(first.p, first.q))
    apart = cos_apart < np.cos(np.deg2rad(opts.ambiguity_angle_deg))
    ambiguous = sel & both_fit & apart & first.done & alt.done
    shadowed = sel & jnp.where(better, h2, h1) if shadows else None
    return first.where(better, alt), ambiguous, better & apart, shadowed
