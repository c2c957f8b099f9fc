r"""Outlier-aware solving (``solve(..., robust=True)``): per-observation inliers decided by
the solver.

Real stacks hold observations that no reflectance map explains: cast shadows (dark where
the map says lit), specular highlights of another shape than the map's lobe, and
interreflections. They are treated as sparse outliers of the map's model, in the manner of
the robust Lambertian methods (L1 residual minimisation, Wu et al. ACCV 2010, Ikehata et
al. CVPR 2012; iteratively trimmed least squares), but with the map's own residuals, so an
observation the map explains (a highlight of the map's lobe) stays an inlier:

1. **Robust start**: Lambertian L1 residual minimisation by IRLS (``ROBUST_START_PASSES``
   weighted least-squares rounds with weights $1/\max(|e_l|, \delta)$, as in Wu et al.
   2010), $e_l = \rho\,\max(i_l^\top n, 0) - I_l$, then the observations with
   $|e_l| > c\,\hat\sigma_p$ are dropped, $\hat\sigma_p = 1.4826\,\mathrm{median}_l
   |e_l|$ (the pixel's MAD over its usable observations, with the floor below). The L1 fit
   is not pulled by a few large outliers (plain trimmed least squares was measured to keep
   all of them on pixels with 3 of 14 observations corrupted), so highlights and cast
   shadows stand out; for a forescatter map this also drops the lobe's observations: they
   come back in 3.
2. **Solve** on the start's inliers (the usual LM passes and safeguard).
3. **Reclassify** with the map: the residuals $e_l = I_{\max} R(i_l, n) - I_l$ of *all*
   usable observations at the solution, the same MAD rule, then solve again from the
   solution; ``robust_passes`` times.

The threshold is $c$ = ``robust_threshold`` (default 3) robust standard deviations, two-sided
(dark-where-lit and bright-where-dim alike), and $\hat\sigma_p$ is never below the floor
$10^{-3} I_p^{max}$ ($I_p^{max}$ the pixel's largest usable value), so that noise-free or
low-noise data keep all their observations. (The image noise estimate of
[`jaxps.solver._noise`] is not used here: scattered outliers inflate it, as every outlier
enters nine of its 3×3 neighbourhoods.) At least
``min_lights + 1`` observations (the smallest residuals) always stay inliers. The result's
``inliers (K, *S)`` says which were kept; the goodness-of-fit test then runs on the
inliers only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._xla import order_statistic, row_reduce
from ..reflectance import Lambertian
from ._evaluate import model_rows
from ._problem import Problem

#: IRLS rounds of the robust Lambertian start.
ROBUST_START_PASSES = 8
#: The floor of the robust scale relative to the pixel's largest usable value.
RELATIVE_FLOOR = 1e-3


def residual_rows(problem: Problem, rmap, p, q, s):
    """$e = sR - I$ of every observation, ``(K, N)`` rows (no weights), for gradients
    ``p, q`` and scale ``s``, each ``(N,)`` (the map sees the problem's views)."""
    r = model_rows(rmap, problem.real_lights, p, q, problem.views)
    return r * s - problem.rows()


def classify(e, usable, threshold, floor, min_keep):
    """Inliers ``(K, N)`` bool among the ``usable (K, N)`` observations of residuals
    ``e (K, N)``: $|e| \\le c \\max(1.4826\\,\\mathrm{MAD}, \\text{floor})$ with
    ``threshold`` $c$ and ``floor (N,)``, keeping at least ``min_keep`` per pixel (the
    smallest residuals; all usable ones if fewer)."""
    a = jnp.abs(e)
    n = row_reduce(usable.astype(jnp.int32), jnp.add, 0)
    med = order_statistic(a, usable, jnp.maximum((n + 1) // 2, 1))  # the median (upper)
    sigma = jnp.maximum(1.4826 * med, floor)
    keep = order_statistic(a, usable, jnp.minimum(n, min_keep))
    cut = jnp.maximum(threshold * sigma, keep)
    return usable & (a <= cut)


def lambertian_projection(problem: Problem, r, w):
    """Albedo of the Lambertian rows ``r (K, N)`` by weighted least squares on ``w``."""
    num = row_reduce(w * r * problem.rows(), jnp.add, 0.0)
    den = row_reduce(w * r * r, jnp.add, 0.0)
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)


def robust_start(problem: Problem, threshold, floor, min_keep, start_fn):
    """Step 1 of the module docs: ``(p0, q0, inliers (K, N))``; ``start_fn(problem)`` is
    the Lambertian least-squares start (`jaxps.solver._start.lambertian_start`), which
    weighs the observations by the problem's squared weights."""
    usable = problem.rows(problem.sw) > 0
    lam = Lambertian()

    def residual(p, q, w):
        r = model_rows(lam, problem.real_lights, p, q)
        return r * lambertian_projection(problem, r, w) - problem.rows()

    def body(_, carry):
        p, q, w = carry
        e = residual(p, q, w)
        w = jnp.where(usable, 1.0 / jnp.maximum(jnp.abs(e), floor), 0.0)
        w = w / jnp.maximum(row_reduce(w, jnp.maximum, 0.0), 1e-30)  # scale-free, in [0, 1]
        p, q = start_fn(problem.with_weights(problem.blocks(_padded(jnp.sqrt(w), problem))))
        return p, q, w

    p, q = start_fn(problem)
    w0 = usable.astype(problem.dtype)
    p, q, w = jax.lax.fori_loop(0, ROBUST_START_PASSES, body, (p, q, w0))
    inl = classify(residual(p, q, w), usable, threshold, floor, min_keep)
    return p, q, inl


def _padded(rows, problem: Problem):
    """``(K, N)`` per-observation weights as ``(nb·B, N)`` rows (padding lights 0)."""
    pad = problem.sw.shape[0] * problem.sw.shape[1] - problem.n_lights
    w = rows.astype(problem.dtype)
    if pad:
        w = jnp.concatenate([w, jnp.zeros((pad, w.shape[1]), w.dtype)])
    return w


def inlier_weights(problem: Problem, base_sw, inl):
    """The problem with square-root weights ``base_sw`` kept on the inliers only."""
    return problem.with_weights(base_sw * problem.blocks(_padded(inl, problem)))


def reclassify(problem: Problem, base_sw, state, threshold, floor, min_keep):
    """Step 3 of the module docs: the inliers ``(K, N)`` of the map at ``state``'s
    solution among the observations usable under ``base_sw``."""
    usable = problem.rows(base_sw) > 0
    p, q, s = jax.lax.stop_gradient((state.p, state.q, state.s))
    e = residual_rows(problem, problem.rmap, p, q, s)
    return classify(e, usable, threshold, floor, min_keep)
