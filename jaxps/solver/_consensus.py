r"""The consensus of the multi-start safeguard ([`jaxps.solver._multistart`]): which of two
solutions of a pixel explains more of its observations, the dark ones included.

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
plain and robust): ok pixels more than 10° wrong 292 of 9106 (worst 51°) → 8 of 9167
(worst 21°).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._xla import materialize, row_reduce, scale_pow2, subsampled_nanmedian
from ._evaluate import model_rows
from ._lm import LMState
from ._noise import chi2_quantile_ratio
from ._problem import Problem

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


def residual_rms(problem: Problem, first: LMState):
    r"""The residual RMS $\sqrt{2C/\nu}$ of the solutions ``first`` and the degrees of freedom
    $\nu$ (usable observations less unknowns), each ``(N,)``, in the problem's units."""
    d = 2 if problem.normalized else 3
    nu = problem.n_obs - d
    return jnp.sqrt(2.0 * first.cost / jnp.maximum(nu, 1.0)), nu


def noise_samples(rms, nu, first: LMState, judge: Judge):
    """``(values, where)``, each ``(2, N)``: the rows whose subsampled medians
    `noise_from_medians` takes (the residual RMS in the images' units, and ν; ``rms, nu``
    from `residual_rms`), so that a caller can take them in one sort with medians of its
    own."""
    tested = judge.active & first.done & (nu >= 1)
    return (jnp.stack([scale_pow2(rms, judge.expo), nu.astype(rms.dtype)]),
            jnp.stack([tested, tested]))


def noise_from_medians(rms_med, nu_med, first: LMState, judge: Judge):
    """`noise_scale` from the medians of `noise_samples`' rows (unused with the user's
    ``noise_std``)."""
    if judge.noise_user is not None:
        sigma = jnp.asarray(judge.noise_user, first.p.dtype)
    else:
        # The median of sqrt(chi2_nu / nu) is below 1 (0.67 at nu = 1): divided out.
        fit = rms_med / jnp.sqrt(jnp.maximum(chi2_quantile_ratio(jnp.maximum(nu_med, 1.0),
                                                                 0.0), 0.1))
        sigma = jnp.minimum(jnp.where(jnp.isnan(fit), jnp.inf, fit), judge.noise_image)
    sigma = jnp.where(jnp.isfinite(sigma), sigma, 0.0)
    # Stored once (fused into its consumers, the quantile behind it was recomputed per
    # observation: K = 8, 65 536 px, +45 ms).
    return materialize(jnp.maximum(scale_pow2(jnp.full_like(first.p, sigma), -judge.expo),
                                   CONSENSUS_FLOOR))


def noise_scale(problem: Problem, first: LMState, judge: Judge):
    r"""The noise standard deviation of every pixel in the problem's units, ``(N,)``: the
    user's ``noise_std``, else the smaller of the image estimate and the median over the
    chunk (subsampled) of the first solutions' residual RMS $\sqrt{2C/\nu}$ (divided by
    the median of $\sqrt{\chi^2_\nu/\nu}$ at the median $\nu$), never below
    `CONSENSUS_FLOOR`. (A scale for the consensus, not the χ² test's estimate of
    [`jaxps.solver._noise`], whose exact quantile traced ~200 more equations.) The solver
    computes it once per solve, inside the safeguard's selection
    ([`second_starts`][jaxps.solver._multistart.second_starts], from `noise_samples` and
    `noise_from_medians`, its own medians in the same sort); this composes the two."""
    rms_med = nu_med = None
    if judge.noise_user is None:
        rms_med, nu_med = subsampled_nanmedian(
            *noise_samples(*residual_rms(problem, first), first, judge))
    return noise_from_medians(rms_med, nu_med, first, judge)


def consensus(base: Problem, p, q, s, sigma, s_shadow=None):
    r"""``(score, contradicted)``, each ``(N,)``, of the solutions ``(p, q, s)`` with noise
    ``sigma (N,)``: the truncated-quadratic score $\sum_l \min((e_l/\tau)^2, 1)$ with
    $\tau$ = `CONSENSUS_SIGMAS` σ and $e_l = s R_l - I_l$ over the usable observations
    (two-sided) and the dark ones (`dark_rows`; one-sided: $\max(e_l, 0)$, where the
    model lights them), and how many of those are darker than the model by more than
    `SUSPECT_SIGMAS` σ (one reduction over the lights for both). With ``s_shadow (N,)``
    also ``shadowed (N,)`` bool: whether the model at that scale puts an unused, dark
    observation clearly in the light (`shadow_contradiction`), from the same evaluation of
    the map."""
    usable, dark = dark_rows(base)
    model = model_rows(base.rmap, base.real_lights, p, q, base.views)
    e = model * s - base.rows()
    u = jnp.where(usable, jnp.abs(e), jnp.where(dark, jnp.maximum(e, 0.0), 0.0))
    u = u / (CONSENSUS_SIGMAS * sigma[None, :])
    counted = usable | dark
    n = p.shape[0]
    parts = [jnp.minimum(u * u, 1.0),
             (counted & (e > 0) & (u > SUSPECT_SIGMAS / CONSENSUS_SIGMAS)).astype(e.dtype)]
    if s_shadow is not None:
        r = model * s_shadow
        parts.append(shadow_contradiction(usable, r, base.rows()).astype(e.dtype))
    both = row_reduce(jnp.concatenate(parts, axis=1), jnp.add, 0.0)
    if s_shadow is None:
        return both[:n], both[n:]
    return both[:n], both[n:2 * n], both[2 * n:] > 0.5


def shadow_contradiction(usable, r, images):
    """``(K, N)`` bool: the unused observations (not ``usable``) that are dark (below a
    tenth of the model ``r``) where the model predicts at least a quarter of the pixel's
    brightest used value (1 in the scaled problem): a solution that lights a shadowed
    observation (`jaxps.solver._core`: pixels with at most one observation more than
    unknowns, which the residual cannot test)."""
    return ~usable & (r > 0.25) & (images < 0.1 * r)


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


def may_be_contradicted(problem: Problem, first: LMState, judge: Judge, sigma):
    r"""``(N,)`` bool: the pixels whose solution in ``first`` *can* have an observation darker
    than its model by more than `SUSPECT_SIGMAS` σ (`consensus`): an observation the first
    run used at weight 1 has $|e_l| \le \sqrt{2C}$, so only a cost $2C \ge (5\sigma)^2$ or
    an observation the consensus counts that the first run did not use at weight 1 (a dark
    one, or an outlier of a robust pass) can be. An exact pre-filter of `contradicted`
    (K = 8 ring, normals to 60°: the ~70 % of the pixels that see every light skip the
    map's evaluation)."""
    usable, dark = dark_rows(judge.base)
    unbounded = (usable | dark) & (problem.rows(problem.sw) < 1.0)
    return row_reduce(unbounded, jnp.logical_or, False) | (
        2.0 * first.cost * (1.0 + 1e-3) >= (SUSPECT_SIGMAS * sigma) ** 2)


def contradicted(problem: Problem, first: LMState, where, judge: Judge, sigma):
    """``(N,)`` bool: the pixels where ``where`` whose solution in ``first`` has an
    observation darker than its model by more than `SUSPECT_SIGMAS` σ (`consensus`; σ the
    ``(N,)`` ``sigma``, `noise_scale`), in compacted blocks (no work where no pixel
    is tested: a K = 96 dome has no thin pixel, and the pass over the whole chunk cost
    ~20 % of its solve)."""
    from ._cascade import block_size, for_blocks

    def fn(out, idx, valid, gi):
        _, contra = consensus(judge.base.take(gi, valid), first.p[gi], first.q[gi],
                              first.s[gi], sigma[gi])
        return out.at[idx].set(contra, mode="drop")

    # Counts scattered as floats (the solver's other scatters are of floats too).
    counts = for_blocks(where, block_size(problem.n_pixels), jnp.zeros_like(sigma), fn)
    return counts > 0.5


def judged(problem: Problem, first: LMState, alt: LMState, alt_s, sel, judge: Judge, sigma,
           shadows: bool = True):
    """The consensus scores ``(s1, s2)``, each ``(N,)``, of the two solutions of the pixels
    where ``sel`` (zero elsewhere; the second one at the scale ``alt_s (N,)``), with the
    noise scale ``sigma (N,)`` (`noise_scale`), and with ``shadows`` whether each, at its
    own scale, lights a shadowed observation (``(h1, h2)``, `shadow_contradiction`;
    ``False`` elsewhere; ``None`` without ``shadows``), in
    compacted blocks (the work is proportional to their number; the same work over the whole
    chunk under a ``lax.cond`` cost ~25 % of a K = 8, 65 536-pixel solve even when no pixel
    was selected and the branch was skipped)."""
    from ._cascade import block_size, for_blocks

    zero = jnp.zeros_like(first.cost)

    def fn(carry, idx, valid, gi):
        # Both solutions' consensus in one evaluation of the map (2S pixels).
        two = jnp.concatenate([gi, gi])
        out = consensus(
            judge.base.take(two, jnp.concatenate([valid, valid])),
            jnp.concatenate([first.p[gi], alt.p[gi]]), jnp.concatenate([first.q[gi], alt.q[gi]]),
            jnp.concatenate([first.s[gi], alt_s[gi]]), sigma[two],
            s_shadow=jnp.concatenate([first.s[gi], alt.s[gi]]) if shadows else None)
        size = gi.shape[0]
        parts = (out[0][:size], out[0][size:])
        if shadows:
            parts += (out[2][:size], out[2][size:])
        # The flags are scattered as floats (the solver's other scatters are of floats too).
        return tuple(c.at[idx].set(v.astype(c.dtype), mode="drop")
                     for c, v in zip(carry, parts))

    out = for_blocks(sel, block_size(problem.n_pixels), (zero,) * (4 if shadows else 2), fn)
    if not shadows:
        return out[0], out[1], None, None
    return out[0], out[1], out[2] > 0.5, out[3] > 0.5
