r"""Per-pixel choice among several reflectance maps: [`solve_models`][jaxps.solve_models].

One fitted map rarely explains a whole real object: a painted or multi-material surface is
shiny in some places and matte in others. `solve_models` solves the images with every map of
a list and keeps, per pixel, the solution that explains the most of its observations, by the
truncated-quadratic *consensus score* (MSAC; Torr and Zisserman, "MLESAC", *CVIU* 78, 2000)

$$S = \sum_l \min\big((u_l/\tau)^2,\ 1\big),\qquad e_l = s R_l(n) - I_l,\qquad
\tau = 3\hat\sigma_{px},$$

with $u_l = |e_l|$ on the usable observations (valid, above the shadow threshold, below the
saturation level) and $u_l = \max(e_l, 0)$ on the shadowed ones (a model that lights a dark
observation pays for it), $\hat\sigma_{px} = \max(\hat\sigma, 10^{-3} I_{px})$, $I_{px}$ the
pixel's brightest usable value, and $\hat\sigma$ the image noise: the user's ``noise_std``,
else the smaller of Immerkær's estimate and the lowest, over the maps, of the median RMS
residual of their ``ok`` pixels. Each observation counts at most 1, so an observation that a
map cannot explain (a highlight under a matte map, a cast shadow under any) costs one
*outlier* whatever its size, and a map that explains it costs less.

A pixel keeps the first map's solution unless a later one scores lower by more than
``margin`` outliers (default `CHOICE_MARGIN`) and is ``ok`` (or the kept one is not):
the list is in order of preference. Measured on a three-material 96-light scene (256²;
Cook–Torrance m = 0.08 on 45 % of the sphere, m = 0.3 on 45 %, a matte band between,
16-bit, cast shadows; the renderer of ``benchmarks/bench_robust.py``): ``jaxps solve --map
auto`` mean error 0.86° with the one fitted map, 0.13° with the fitted map and its diffuse
part chosen per pixel and the map refitted where it wins (`jaxps.fit.auto_map`), against
L1-IRLS 0.67° and trimmed LS 0.58°; on single-material scenes the diffuse part wins clearly
at ≤ 0.1 % of the pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._xla import row_reduce
from ..reflectance import AbstractReflectanceMap
from . import _validate as valid
from ._consensus import CONSENSUS_FLOOR, CONSENSUS_SIGMAS
from ._dispatch import bucket_size, image_levels
from ._observations import mark_saturated, usable
from ._result import SolveResult

__all__ = ["solve_models", "consensus_scores", "score_solutions", "CHOICE_MARGIN"]

#: A later map replaces an earlier one's solution only if its consensus score is lower by more
#: than this many outliers (module docs).
CHOICE_MARGIN = 1.0
#: Pixels per compiled scoring call: images of more pixels are scored in chunks of this
#: size, smaller ones in the smallest `_SCORE_BUCKET` · 4ʲ that holds them (padded), so that
#: a few compilations serve every image size (before, each size below the chunk compiled its
#: own: ~0.2 s per map and new size).
_SCORE_CHUNK = 16384
_SCORE_BUCKET = 1024


def _score_size(n: int) -> int:
    """Pixels of the compiled scoring call for ``n`` pixels (`_SCORE_CHUNK`)."""
    return bucket_size(n, _SCORE_CHUNK, _SCORE_BUCKET)


@eqx.filter_jit
def _score_chunk(rmap, lights, images, normals, imax, sigma, threshold, level, views):
    """Consensus scores ``(n,)`` of one chunk: ``images (K, n)``, ``normals (n, 3)``,
    ``imax, sigma (n,)``, the shadow ``threshold`` and saturation ``level`` (scalars: the
    solver's usable-observation rule, `jaxps.solver._observations.usable`), ``views (3, n)``
    or ``None``."""
    valid, clean, ok = usable(images, threshold, level)
    dark = valid & (clean <= threshold)
    peak = row_reduce(jnp.where(ok, clean, 0.0), jnp.maximum, 0.0)
    # The truncation and the noise floor of the safeguard's consensus (jaxps.solver._consensus).
    tau = CONSENSUS_SIGMAS * jnp.maximum(sigma, CONSENSUS_FLOOR * peak)
    tau = jnp.where(tau > 0, tau, 1.0)
    r = rmap.shading(lights, normals.T, (), views)[0]
    e = imax[None, :] * r - clean
    u = jnp.where(ok, jnp.abs(e), jnp.where(dark, jnp.maximum(e, 0.0), 0.0))
    u = u / tau[None, :]
    return row_reduce(jnp.minimum(u * u, 1.0), jnp.add, 0.0)


def consensus_scores(images, lights, rmap, result: SolveResult, *, threshold, level, sigma,
                     views=None) -> np.ndarray:
    r"""The consensus score $S$ (module docs) of the solution ``result`` of ``rmap`` at every
    pixel, ``(N,)`` float64 (``inf`` where nothing was solved). ``images (K, N)``;
    ``threshold``, ``level``: the shadow threshold and the saturation level (``inf``: none;
    flagged observations marked above it, `jaxps.solver._observations.mark_saturated`);
    ``sigma``: the noise scale, a float or ``(N,)``; ``views``: ``(N, 3)`` unit view vectors
    or ``None``. In compiled chunks of `_score_size` pixels."""
    images = np.asarray(images)
    k, n = images.shape
    dtype = images.dtype
    normals = np.asarray(result.normals, dtype).reshape(n, 3)
    imax = np.asarray(result.imax, dtype).reshape(n)
    sigma = np.broadcast_to(np.asarray(sigma, dtype), (n,))
    lights = jnp.asarray(lights, dtype)
    threshold, level = jnp.asarray(threshold, dtype), jnp.asarray(level, dtype)
    size = _score_size(n)
    out = np.empty(n, np.float64)
    for lo in range(0, n, size):
        hi = min(lo + size, n)
        pad = size - (hi - lo)

        def part(a, axis=-1):
            a = np.asarray(a)[..., lo:hi] if axis == -1 else np.asarray(a)[lo:hi]
            if pad:  # the last chunk padded to the compiled size (padding scores dropped)
                widths = [(0, 0)] * a.ndim
                widths[axis if axis >= 0 else a.ndim + axis] = (0, pad)
                a = np.pad(a, widths, constant_values=1)
            return jnp.asarray(a)

        v = None if views is None else jnp.asarray(part(views, 0).T, dtype)
        s = _score_chunk(rmap, lights, part(images), part(normals, 0), part(imax),
                         part(sigma), threshold, level, v)
        out[lo:hi] = np.asarray(s)[: hi - lo]
    solved = np.linalg.norm(normals, axis=-1) > 0
    return np.where(solved, out, np.inf)


def _noise(noise_image, results, noise_std):
    """The noise scale $\\hat\\sigma$ of the module docs (images' units), from the image
    estimate ``noise_image`` (`jaxps.solver._dispatch.image_levels`) and the results."""
    if noise_std is not None:
        return float(noise_std)
    sigma = float(noise_image)
    for res in results:
        ok = np.asarray(res.ok).reshape(-1)
        if ok.any():
            sigma = min(sigma, float(np.median(np.asarray(res.residual).reshape(-1)[ok])))
    return sigma if np.isfinite(sigma) else 0.0


def _select(results, choice):
    """The fields of ``results`` (same shapes) taken per pixel from ``results[choice]``
    (``choice (*S)`` a NumPy array). Selected in NumPy, then put back on the device: with
    ``jnp.where`` every new image shape compiled small functions of its own (measured, two
    maps and 12 lights: six, ~0.26 s per shape)."""
    def pick(*leaves):
        out = np.asarray(leaves[0])
        for j, leaf in enumerate(leaves[1:], 1):
            leaf = np.asarray(leaf)
            c = choice == j
            if leaf.shape[: c.ndim] == c.shape:  # (*S) or (*S, 3)
                c = c.reshape(c.shape + (1,) * (leaf.ndim - c.ndim))
            else:  # inliers (K, *S)
                c = c[None]
            out = np.where(c, leaf, out)
        return jnp.asarray(out)

    return jax.tree_util.tree_map(pick, *results)


def score_solutions(images, lights, maps, results, **solve_kwargs) -> np.ndarray:
    r"""The consensus scores $S$ (module docs) ``(M, N)`` float64 of the solutions
    ``results[j]`` (`SolveResult`\ s) of ``maps[j]`` at every pixel of ``images (K, *S)``
    (flat; ``inf`` where a solve left the pixel unsolved), with the observation levels the
    solves used: pass the ``solve_kwargs`` they were solved with (``mask``,
    ``shadow_threshold``, ``saturation``, ``noise_std``, ``camera`` / ``views``). The noise
    scale is shared by all maps, so their scores compare the same observations."""
    first = results[0]
    shape = first.status.shape
    arr = np.asarray(images)
    k = arr.shape[0]
    flat = arr.reshape(k, -1)
    dtype = first.normals.dtype
    if flat.dtype != dtype:
        flat = flat.astype(dtype)
    # The levels the solves used (`jaxps.solver._dispatch.image_levels`, after the flagged
    # saturated observations are marked as `solve` marks them).
    thr, sat = solve_kwargs.get("shadow_threshold"), solve_kwargs.get("saturation", "auto")
    if sat is not None and not isinstance(sat, str) and np.ndim(sat) > 0:
        flat, thr, sat = mark_saturated(flat, np.asarray(sat, bool).reshape(flat.shape), thr,
                                        dtype)
    mask = solve_kwargs.get("mask")
    noise_std = solve_kwargs.get("noise_std")
    thr, level, noise_image = image_levels(
        flat, shape, None if mask is None else np.asarray(mask, bool).reshape(-1), thr, sat,
        noise_std, dtype)
    sigma = _noise(noise_image, results, noise_std)
    views = valid.views(solve_kwargs.get("camera"), shape, dtype, solve_kwargs.get("views"))
    views = None if views is None else np.asarray(views)  # (N, 3), as the solves saw them
    return np.stack([consensus_scores(flat, lights, m, r, threshold=thr, level=level,
                                      sigma=sigma, views=views)
                     for m, r in zip(maps, results)])


def solve_models(
    images,
    lights,
    maps: Sequence[AbstractReflectanceMap],
    *,
    margin: float = CHOICE_MARGIN,
    **solve_kwargs,
) -> SolveResult:
    r"""Solve with every map of ``maps`` and keep, per pixel, the solution that explains the
    most observations (module docs: the consensus score, the first map preferred unless a
    later one is better by more than ``margin`` outliers).

    **Arguments:** ``images (K, *S)``, ``lights (K, 3)`` as for [`jaxps.solve`][]; ``maps``
    one or more reflectance maps, in order of preference (e.g. a fitted map and its diffuse
    part, `jaxps.fit.AutoMap.alternatives`); ``margin`` in outliers (≥ 0);
    ``solve_kwargs`` passed to every [`jaxps.solve`][] call (``mask``, ``robust``,
    ``saturation``, ``shadow_threshold``, ``noise_std``, ``camera``, ``progress`` (one count
    over all the solves), ...; the images must be in memory: no pixel source, sink or
    distributed job).

    **Returns** a [`SolveResult`][jaxps.SolveResult] whose fields are, per pixel, those of
    the chosen map's solve, with ``model (*S)`` int8 the index in ``maps`` of that map.
    Cost: one solve per map (maps of one structure share their compilation: a map with
    other parameter values does not recompile) and one evaluation of each map.
    """
    maps = tuple(maps) if isinstance(maps, Sequence) else (maps,)
    if not maps or not all(isinstance(m, AbstractReflectanceMap) for m in maps):
        raise TypeError("solve_models: maps must be a non-empty sequence of jaxps reflectance "
                        "maps, e.g. (fit.rmap, *fit.alternatives)")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"solve_models: margin must be a finite number ≥ 0, got {margin!r}")
    from ._stream import AbstractPixelSource

    for key in ("sink", "distributed"):
        if solve_kwargs.get(key):
            raise ValueError(f"solve_models: {key}= is not supported (each map's solution is "
                             "scored over the whole image in memory); use jaxps.solve")
    if isinstance(images, AbstractPixelSource):
        raise ValueError("solve_models: the images must be an array in memory, not a pixel "
                         "source (each map's solution is scored over the whole image)")
    from ._solve import solve

    progress = solve_kwargs.pop("progress", None)
    results = []
    for j, m in enumerate(maps):
        kw = dict(solve_kwargs)
        if progress is not None:  # one bar over all the solves
            kw["progress"] = lambda done, total, j=j: progress(j * total + done,
                                                               len(maps) * total)
        results.append(solve(images, lights, m, **kw))
    first = results[0]
    shape = first.status.shape
    if len(maps) == 1:
        return eqx.tree_at(lambda r: r.model, first, jnp.zeros(shape, jnp.int8),
                           is_leaf=lambda x: x is None)
    scores = score_solutions(images, lights, maps, results, **solve_kwargs)
    choice = np.zeros(scores.shape[1], np.int8)
    best = scores[0].copy()
    best_ok = np.asarray(first.ok).reshape(-1).copy()
    for j in range(1, len(maps)):
        ok_j = np.asarray(results[j].ok).reshape(-1)
        better = (scores[j] + margin < best) & (ok_j | ~best_ok)
        choice = np.where(better, j, choice).astype(np.int8)
        best = np.where(better, scores[j], best)
        best_ok = np.where(better, ok_j, best_ok)
    choice = choice.reshape(shape)
    out = _select(results, choice)
    return eqx.tree_at(lambda r: r.model, out, jnp.asarray(choice),
                       is_leaf=lambda x: x is None)
