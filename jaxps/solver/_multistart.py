r"""The multi-start safeguard and the per-pixel ambiguity test (Theorem 6.1 seen per pixel).

Selected pixels get a second LM run from the best of a few alternative starts at least
``restart_min_angle_deg`` from the first solution (chosen by the LM loop itself: the
candidates are its forced trials, [`jaxps.solver._lm`]), on the observations of the first
run; at *thin* pixels (`THIN_SPARE`) on every usable observation and the dark ones
(`second_weights`: the attached-shadow hypothesis, under which the map predicts them dark).

**Which solution is kept: consensus at thin pixels, else cost.** The two solutions are
scored over every usable observation and the dark ones by the truncated quadratic
(MSAC-style; Torr and Zisserman, "MLESAC", *CVIU* 78, 2000)

$$S = \sum_l \min\big((e_l/\tau)^2,\ 1\big),\qquad e_l = sR_l - I_l,\quad
\tau = 3\hat\sigma,$$

two-sided on the usable observations, one-sided ($\max(e_l, 0)$) on the dark ones, with
$\hat\sigma$ the chunk's noise level (`noise_scale`). At a thin pixel the second solution
wins if its score is lower by more than half an outlier, or, within that, if its cost
(evaluated on the first run's observations) is lower; elsewhere if its cost is lower.
``restarted`` marks the pixels where it won. If both explain the data equally well (costs
within a factor 2 or both below the ``ambiguity_rtol`` floor, and at thin pixels scores
within half an outlier) but lie more than ``ambiguity_angle_deg`` apart, the pixel is
ambiguous: two (I_max, n) explain it.

Why: with noise, a wrong normal that puts the pixel's shadowed lights in the light (a lower
I_max, the normal tilted towards the camera) can fit the lit observations as well as the
right one; the cost over the used observations cannot tell them apart, the dark ones can.
In the robust passes the start's inliers may hold only the observations that agree with a
wrong solution. Measured (24² eq. 12 sphere, 8 lights at 40°, 1 % noise, 12 noise seeds,
plain and robust): ok pixels more than 10° wrong 292 of 9106 (worst 51°) → 6 of 9167
(worst 21°).

Which pixels: all of them with K ≤ 4 lights (where Theorem 6.1's twin solutions occur) or
with ``multistart="all"``; otherwise only suspicious ones — not converged, at most one
usable observation more than unknowns (the other lights shadowed: a wrong normal then fits
as exactly as the right one; measured: a 73° wrong pixel with 4 of 8 lights lit passed
every residual test), a cost ten times the image's typical cost both per observation
and relative to the pixel's brightness (the local minima of sharp lobes misfit
systematically; noise alone does not put a pixel above both; typical = a subsampled
median, `jaxps._xla.subsampled_nanmedian`), or, at thin pixels, an observation darker
than the solution's model by more than `SUSPECT_SIGMAS` σ (a dark observation the solution
lights, or a shadow-like outlier).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._xla import materialize, row_reduce, scale_pow2, subsampled_nanmedian
from ._evaluate import evaluate, model_rows
from ._lm import LMState
from ._noise import chi2_quantile_ratio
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


#: The consensus threshold: this many standard deviations of the noise.
CONSENSUS_SIGMAS = 3.0
#: A solution is suspect (gets a second start) if an observation is darker than its model by
#: more than this many standard deviations of the noise (one-sided: 3e-7 of pure-noise
#: observations, so ~3e-5 of the pixels of a 96-light rig are selected by noise alone).
SUSPECT_SIGMAS = 5.0
#: The consensus difference (in outliers) by which one solution beats another.
CONSENSUS_MARGIN = 0.5
#: The floor of the noise scale relative to the pixel's scaled brightest value (1).
CONSENSUS_FLOOR = 1e-3


class Judge(eqx.Module):
    """What the safeguard judges the solutions of a chunk by (`second_starts`, `compare`):
    the problem with every usable observation, the active pixels, and the inputs of the
    solve's noise level (`noise_scale`)."""

    base: Problem
    active: jax.Array
    expo: jax.Array
    """(N,) int32: the problem's images are the images divided by ``2^expo``."""
    noise_image: jax.Array
    """The image noise estimate, images' units (``inf``: none)."""
    noise_user: float | None = eqx.field(static=True, default=None)


def noise_scale(problem: Problem, first: LMState, judge: Judge):
    r"""The noise standard deviation of every pixel in the problem's units, ``(N,)``: the
    user's ``noise_std``, else the smaller of the image estimate and the median over the
    chunk (subsampled) of the first solutions' residual RMS $\sqrt{2C/\nu}$ (divided by
    the median of $\sqrt{\chi^2_\nu/\nu}$ at the median $\nu$), never below
    `CONSENSUS_FLOOR`. (A scale for the consensus, not the χ² test's estimate of
    [`jaxps.solver._noise`], whose exact quantile traced ~200 more equations.)"""
    if judge.noise_user is not None:
        sigma = jnp.asarray(judge.noise_user, first.p.dtype)
    else:
        d = 2 if problem.normalized else 3
        nu = problem.n_obs - d
        rms = jnp.sqrt(2.0 * first.cost / jnp.maximum(nu, 1.0))
        tested = judge.active & first.done & (nu >= 1)
        # The median of sqrt(chi2_nu / nu) is below 1 (0.67 at nu = 1): divided out.
        rms_med, nu_med = subsampled_nanmedian(
            jnp.stack([scale_pow2(rms, judge.expo), nu.astype(rms.dtype)]), tested)
        fit = rms_med / jnp.sqrt(jnp.maximum(chi2_quantile_ratio(jnp.maximum(nu_med, 1.0),
                                                                 0.0), 0.1))
        sigma = jnp.minimum(jnp.where(jnp.isnan(fit), jnp.inf, fit), judge.noise_image)
    sigma = jnp.where(jnp.isfinite(sigma), sigma, 0.0)
    # Stored once (fused into its consumers, the quantile behind it was recomputed per
    # observation: K = 8, 65 536 px, +45 ms).
    return materialize(jnp.maximum(scale_pow2(jnp.full_like(first.p, sigma), -judge.expo),
                                   CONSENSUS_FLOOR))


def consensus(base: Problem, p, q, s, sigma):
    r"""``(score, contradicted)``, each ``(N,)``, of the solutions ``(p, q, s)`` with noise
    ``sigma (N,)``: the truncated-quadratic score $\sum_l \min((e_l/\tau)^2, 1)$ with
    $\tau$ = `CONSENSUS_SIGMAS` σ and $e_l = s R_l - I_l$ over the usable observations
    (two-sided) and the dark ones (`dark_rows`; one-sided: $\max(e_l, 0)$, where the
    model lights them), and how many of those are darker than the model by more than
    `SUSPECT_SIGMAS` σ (one reduction over the lights for both)."""
    usable, dark = dark_rows(base)
    e = model_rows(base.rmap, base.real_lights, p, q, base.views) * s - base.rows()
    u = jnp.where(usable, jnp.abs(e), jnp.where(dark, jnp.maximum(e, 0.0), 0.0))
    u = u / (CONSENSUS_SIGMAS * sigma[None, :])
    counted = usable | dark
    n = p.shape[0]
    both = row_reduce(jnp.concatenate(
        [jnp.minimum(u * u, 1.0),
         (counted & (e > 0) & (u > SUSPECT_SIGMAS / CONSENSUS_SIGMAS)).astype(e.dtype)],
        axis=1),
        jnp.add, 0.0)
    return both[:n], both[n:]


def dark_rows(problem: Problem):
    """``(usable, dark)``, each ``(K, N)`` bool: the used observations, and the unused ones
    darker than half the pixel's scaled peak (the problem's images are divided by a power
    of two that puts the brightest used value in [0.5, 1)): below the shadow threshold. A
    saturated value is above every used one, so never dark; a pixel whose used values are
    all below twice the threshold may have dark observations this misses (they are then
    left out, as before)."""
    usable = problem.rows(problem.sw) > 0
    return usable, ~usable & (problem.rows() < 0.5)


#: Pixels with at most this many usable observations more than unknowns are *thin*: a wrong
#: normal that lights their dark observations can fit the lit ones within the noise (the
#: measured cases had 2-5 spare). Only they get the consensus (module docs); with more
#: observations the lit ones pin the normal down, and the consensus was measured to lose
#: there (the 50-light stress scene of ``benchmarks/bench_robust.py``: robust Lambertian
#: mean 0.149° -> 0.172°, its warm solve 2x slower).
THIN_SPARE = 6


def thin_observations(n_obs, normalized: bool):
    """The thin pixels (`THIN_SPARE`) among those with ``n_obs (N,)`` usable observations."""
    return n_obs <= (2 if normalized else 3) + THIN_SPARE + 0.5


def second_weights(first: Problem, base: Problem) -> Problem:
    """The problem of a block's second starts: ``first`` (the block of the first run) with,
    at its thin pixels (`thin_observations` of ``base``), every usable observation of
    ``base`` and the dark ones (`dark_rows`) at weight 1: the attached-shadow hypothesis,
    under which the map predicts them dark. (The same images; ``base`` is ``first`` with
    every usable observation, the robust passes' first run has fewer.)"""
    usable, dark = dark_rows(base)
    thin = thin_observations(base.n_obs, base.normalized)
    rows = jnp.where(thin[None, :] & (usable | dark), 1.0, first.rows(first.sw))
    rows = rows.astype(first.dtype)
    pad = first.sw.shape[0] * first.sw.shape[1] - first.n_lights
    if pad:
        rows = jnp.concatenate([rows, jnp.zeros((pad, rows.shape[1]), rows.dtype)])
    return first.with_weights(first.blocks(rows))


def second_starts(problem: Problem, active, opts: SolverOptions, judge: Judge):
    """``select(main) -> sel`` for [`solve_phases`][jaxps.solver._cascade.solve_phases]: the
    pixels of the first solutions ``main`` that get a second start (module docs)."""

    def select(first: LMState):
        if whole_chunk(problem, opts):
            return active
        nobs, sq = problem.n_obs, problem.brightness
        scale = sq / jnp.maximum(nobs, 1.0)
        floor = 0.5 * nobs * (opts.ambiguity_rtol**2) * scale
        per_obs = first.cost / jnp.maximum(nobs, 1.0)
        rel = first.cost / jnp.maximum(scale, 1e-30)
        high = ((per_obs > 10.0 * subsampled_nanmedian(per_obs, active))
                & (rel > 10.0 * subsampled_nanmedian(rel, active)) & (first.cost > floor))
        # At most one observation more than unknowns: a wrong normal can fit as well as
        # the right one (as with K <= 4 lights), so the pixel is tested like those.
        few = few_observations(nobs, problem.normalized)
        # An observation darker than the solution's model beyond the noise: a dark one it
        # lights, or a shadow-like outlier (module docs).
        _, contra = consensus(judge.base, first.p, first.q, first.s,
                              noise_scale(problem, first, judge))
        thin = thin_observations(judge.base.n_obs, problem.normalized)
        return active & (~first.done | high | few | (thin & (contra > 0.5)))

    return select


def _judged(problem: Problem, first: LMState, alt: LMState, sel, judge: Judge):
    """For the pixels where ``sel``, in compacted blocks (the work is proportional to their
    number; the same work over the whole chunk under a ``lax.cond`` cost ~25 % of a K = 8,
    65 536-pixel solve even when no pixel was selected and the branch was skipped):
    ``alt`` evaluated on ``problem`` (its scale, cost and sums there) and the
    consensus scores ``(s1, s2)`` of the two solutions, each ``(N,)`` (``inf`` cost and
    zero scores elsewhere)."""
    from ._cascade import block_size, for_blocks

    sigma = noise_scale(problem, first, judge)
    zero = jnp.zeros_like(first.cost)
    init = (alt.s, jnp.full_like(first.cost, jnp.inf), dict(alt.sums), zero, zero)

    def fn(carry, idx, valid, gi):
        s_a, c_a, sums_a, s1, s2 = carry
        s, cost, sums = evaluate(problem.take(gi, valid), alt.p[gi], alt.q[gi], alt.s[gi])
        # Both solutions' consensus in one evaluation of the map (2S pixels).
        two = jnp.concatenate([gi, gi])
        score, _ = consensus(judge.base.take(two, jnp.concatenate([valid, valid])),
                             jnp.concatenate([first.p[gi], alt.p[gi]]),
                             jnp.concatenate([first.q[gi], alt.q[gi]]),
                             jnp.concatenate([first.s[gi], alt.s[gi]]), sigma[two])
        size = gi.shape[0]

        def put(x, v):
            return x.at[idx].set(v, mode="drop")

        return (put(s_a, s), put(c_a, cost), {k: put(sums_a[k], sums[k]) for k in sums_a},
                put(s1, score[:size]), put(s2, score[size:]))

    return for_blocks(sel, block_size(problem.n_pixels), init, fn)


def compare(problem: Problem, first: LMState, alt: LMState, sel, opts: SolverOptions,
            judge: Judge):
    """Keep the better of the two solutions of every selected pixel: ``(state, ambiguous,
    restarted)`` (module docs). ``problem`` is that of the first solutions (the second
    ones, solved on `second_weights` of it, are evaluated on it here, so that their costs and
    sums are comparable and belong to the solution kept)."""
    s_a, c_a, sums_a, s1, s2 = _judged(problem, first, alt, sel, judge)
    c_a = jnp.where(jnp.isfinite(alt.cost), c_a, jnp.inf)
    alt = eqx.tree_at(lambda st: (st.s, st.cost, st.sums), alt, (s_a, c_a, sums_a))
    nobs, sq = problem.n_obs, problem.brightness
    scale = sq / jnp.maximum(nobs, 1.0)
    floor = 0.5 * nobs * (opts.ambiguity_rtol**2) * scale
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
    return first.where(better, alt), ambiguous, better & apart
