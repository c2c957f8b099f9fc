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
   usable observations at the solution are tested by the same rule, with the robust scale
   now from the residuals of the current inliers ($\hat\sigma_p = 1.4826\,
   \mathrm{median}_{l\,\in\,\mathrm{inliers}} |e_l|$, as iteratively trimmed least squares
   does), then the pixels whose inliers changed are solved again from their solution;
   until a reclassification moves the inliers of at most ``ROBUST_SETTLED`` (3 %) of the
   pixels, at most ``robust_passes`` (default 8) times. The pass after a settled
   reclassification (or the last allowed one) keeps its inliers, so the result's inliers
   are those its solution was solved on, and the rule's at that solution except where the
   last pass moved them. A pixel whose inliers did not change keeps its
   solution; one whose inliers changed restarts from it, and converges at that first
   evaluation under the new weights when the LM loop's look-ahead test holds there (the
   next Gauss–Newton step is negligible; ``settle`` of
   `jaxps.solver._lm.levenberg_marquardt`). (Eq. 12, clean, K = 50: the start
   drops the lobe's observations of ~80 % of the pixels and this step takes them back;
   re-solving those pixels in full cost ~30 % of the robust solve.)

   Why the scale from the inliers, and why more passes: a MAD over every usable
   observation stays inflated by the outliers it should reject. Where a third of a
   pixel's observations lie in a highlight the map does not explain (a Lambertian map on
   a broad specular lobe), the cut then stays loose and the highlight keeps pulling the
   normal. Measured (Lambertian map, `benchmarks/bench_robust.py`, K = 50, 128²): the
   broad scene 0.813° → 0.542° (trimmed LS 1.967°), the graded one 1.112° → 0.879°, the
   narrow one 0.140° → 0.138°; a steep relief under 96 lights at zenith 5–50° (2 % of
   the lit observations in cast shadow, Cook–Torrance m = 0.12): 0.282° → 0.133°
   (trimmed LS 0.133°), the pixels whose normal is within 20° of the camera axis (the
   most highlight observations) 0.84° → 0.24°; there the reclassification moved the
   inliers of 6 130, 3 928, 3 161, 2 346, 1 344, 679, 328 and 209 of the 12 544 pixels in
   turn. With noise, a few pixels' observations at the threshold flip back and forth
   (1 % noise, eq. 12, K = 50: ~200 of 16 384 in every pass), hence the settled test.

   ``robust_scale_from="usable"`` keeps the MAD over every usable observation (the looser
   cut). The map fits use it (`jaxps.fit.FIT_ROBUST_OPTIONS`, with two passes), and so does
   ``jaxps solve --map auto``'s solve with the fitted map: a fit must keep in the
   observations a better map may come to explain. With the inlier scale in its inner
   solves, `auto_map` on a 96-light broad-lobe sphere fitted every family worse
   (0.17 → 0.28° Torrance–Sparrow, 0.17 → 0.23° Phong).

Cost (K = 50, 16 384 pixels, eq. 12; ``benchmarks/bench_solver.py --robust``): ~3.3–4.2×
the plain solve — the start (nine least-squares rounds, each one fold over the light
blocks, and the classification's order statistics: ~25 ms), the solve on the start's
inliers (the lobe's observations missing, it takes ~60 % more iterations than the plain
solve from the table start) and each reclassification (~15 ms). The passes after the
first skip the safeguard's selection (no second starts there). Against the MAD over every
usable observation and two passes (``benchmarks/ab_solver.py --case 50:128 --kwargs
"robust=True"``, paired): 0.96–1.01× noise-free (one reclassification moves no pixel),
1.11–1.14× with 1 % noise (one pass more).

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

from .._xla import any_true, materialize, order_statistic, row_reduce
from ..reflectance import Lambertian
from ._evaluate import model_rows
from ._problem import Problem
from ._start import adjugate_solution, normal_equation_sums, visible_gradient

#: IRLS rounds of the robust Lambertian start.
ROBUST_START_PASSES = 8
#: The reclassification passes stop once one moves the inliers of at most this fraction of
#: the active pixels (module docs).
ROBUST_SETTLED = 0.03
#: The floor of the robust scale relative to the pixel's largest usable value.
RELATIVE_FLOOR = 1e-3


def residual_rows(problem: Problem, rmap, p, q, s):
    """$e = sR - I$ of every observation, ``(K, N)`` rows (no weights), for gradients
    ``p, q`` and scale ``s``, each ``(N,)`` (the map sees the problem's views)."""
    r = model_rows(rmap, problem.real_lights, p, q, problem.views)
    return r * s - problem.rows()


def classify(e, usable, threshold, floor, min_keep, scale_from=None):
    """Inliers ``(K, N)`` bool among the ``usable (K, N)`` observations of residuals
    ``e (K, N)``: $|e| \\le c \\max(1.4826\\,\\mathrm{MAD}, \\text{floor})$ with
    ``threshold`` $c$ and ``floor (N,)``, the MAD over ``scale_from (K, N)`` (the current
    inliers; ``None``: the usable observations), keeping at least ``min_keep`` per pixel (the
    smallest residuals; all usable ones if fewer)."""
    a = jnp.abs(e)
    n = row_reduce(usable.astype(jnp.int32), jnp.add, 0)
    scale_from = usable if scale_from is None else scale_from & usable
    n_s = row_reduce(scale_from.astype(jnp.int32), jnp.add, 0)
    med = order_statistic(a, scale_from, jnp.maximum((n_s + 1) // 2, 1))  # median (upper)
    cut = threshold * jnp.maximum(1.4826 * med, floor)
    inl = usable & (a <= cut)
    # The smallest residuals kept only where the cut leaves too few: a second order
    # statistic (~5 ms of a K = 50, 16 384-pixel chunk) only when some pixel needs it.
    rank = jnp.minimum(n, min_keep)
    short = row_reduce(inl.astype(jnp.int32), jnp.add, 0) < rank
    keep = jax.lax.cond(any_true(short), lambda: order_statistic(a, usable, rank),
                        lambda: jnp.zeros_like(cut))
    return inl | (usable & (a <= keep))


def robust_start(problem: Problem, threshold, floor, min_keep):
    r"""Step 1 of the module docs: ``(p0, q0, inliers (K, N))``. The albedo-scaled normal
    $b = \rho n$ of the Lambertian model $\max(i_l^\top b, 0)$ is fitted by
    ``ROBUST_START_PASSES`` rounds of weighted least squares $b = (\sum_l w_l i_l
    i_l^\top)^{-1} \sum_l w_l I_l i_l$, the first with the problem's weights ($w_l =
    \sqrt{w}_l^2$), then $w_l = \sqrt{w}_l^2 / \max(|e_l|, \delta)$ with the residuals of the
    previous round (Wu et al. 2010's IRLS for the L1 fit); each round is one fold over the
    light blocks that forms the residuals, the weights and the normal equations together."""
    zero = jnp.zeros(problem.n_pixels, problem.dtype)

    def round_(j, b):
        def block(acc, args, lights, images, sw, wi):
            b0, b1, b2, irls = args
            col = [lights[:, i : i + 1] for i in range(3)]
            e = jnp.maximum(col[0] * b0 + col[1] * b1 + col[2] * b2, 0.0) - images
            w = sw * sw
            # stored once: each of the sums' loops below would recompute it
            w = materialize(jnp.where(irls, w / jnp.maximum(jnp.abs(e), floor), w))
            return tuple(a + v for a, v in zip(acc, normal_equation_sums(lights, w,
                                                                         w * images)))

        irls = j > 0  # round 0: the problem's weights
        x, det, good = adjugate_solution(*problem.fold(block, (*b, irls), (zero,) * 9))
        inv = jnp.where(good, 1.0 / jnp.where(good, det, 1.0), 0.0)
        return tuple(jnp.where(good, v * inv, old) for v, old in zip(x, b))

    b = jax.lax.fori_loop(0, ROBUST_START_PASSES + 1, round_, (zero, zero, zero))
    p, q = _gradient(b)
    shading = model_rows(Lambertian(), problem.real_lights, p, q)
    rho = jnp.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    usable = problem.rows(problem.sw) > 0
    inl = classify(shading * rho - problem.rows(), usable, threshold, floor, min_keep)
    return p, q, inl


def _gradient(b):
    """The gradients ``(p, q)`` of the normal along ``b`` (`visible_gradient`; the camera
    axis where ``b`` is 0)."""
    unset = (b[0] == 0) & (b[1] == 0) & (b[2] == 0)
    return tuple(jnp.where(unset, 0.0, g) for g in visible_gradient(*b))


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


def reclassify(problem: Problem, base_sw, state, threshold, floor, min_keep, inliers):
    """Step 3 of the module docs: the inliers ``(K, N)`` of the map at ``state``'s
    solution among the observations usable under ``base_sw``, the robust scale from the
    residuals of the current ``inliers (K, N)`` (``None``: of every usable observation)."""
    usable = problem.rows(base_sw) > 0
    p, q, s = jax.lax.stop_gradient((state.p, state.q, state.s))
    e = residual_rows(problem, problem.rmap, p, q, s)
    return classify(e, usable, threshold, floor, min_keep, scale_from=inliers)
