r"""``jaxps solve --map auto``: a reflectance map chosen and fitted from the images alone.

Procedure (one function, [`auto_map`][jaxps.fit.auto_map], used by the command line and the
benchmarks):

1. a random subsample of ``n_pixels`` pixels of the mask (fixed seed: reproducible);
2. for every family of ``families`` (default: three-lobed maps with a Torrance–Sparrow,
   a Trowbridge–Reitz and a Phong forescatter lobe, `jaxps.reflectance.by_name`), a
   [`joint`][jaxps.fit.joint] fit of its parameters with the normals unknown, **robust**
   by default: the inner solves are outlier-aware (``solve(..., robust=True)``) and the
   outer loss runs over their inliers, so cast shadows and highlights the map cannot
   explain do not bend the lobe;
3. model selection by **consensus**: the family whose robust solution of the subsample
   explains the most of its observations wins, by the truncated-quadratic (MSAC) score of
   [`jaxps.solve_models`][] summed over the pixels of the fit (`AutoMap.consensus`; an
   unsolved pixel counts all its observations), ties going to the lower BIC of
   [`compare_models`][jaxps.fit.compare_models]' table. The BIC,
   $M\ln(\mathrm{RSS}/M) + k\ln M$, is not used to choose: a robust fit's $M$ counts
   that family's own inliers, so the families' BICs compare different observations. Measured
   on a surface of graded roughness (``benchmarks/bench_robust.py --scene graded``: six
   bands of Cook–Torrance m = 0.05–0.35, K = 50, 128²): float rounding of the fits alone put
   Trowbridge–Reitz (0.53° mean error) or Torrance–Sparrow (0.33°) first by BIC, while the
   consensus ranked Torrance–Sparrow and Phong (0.33°) ahead of Trowbridge–Reitz both times;
   on the single-material and three-material stress scenes both choose the same family;
4. **materials** (``materials=True``): the subsample is solved with the chosen map and with
   its diffuse part (`MLobedMap.diffuse_part`: the forescatter lobe off) and each pixel
   scored by [`jaxps.solve_models`][]' consensus. One fitted map rarely explains a whole
   real object: where the surface is matte, or shiny with a lobe the map does not have,
   the diffuse part with outlier rejection explains the pixel better. If it does so clearly
   (by more than `jaxps.solver._choose.CHOICE_MARGIN` outliers) at `MIXED_FRACTION` of the
   subsample or more, steps 2–3 run again on the other pixels (if at least
   `MIN_REFIT_PIXELS` and a tenth of the subsample are left), and the result names the
   diffuse part in ``alternatives``: solve with ``jaxps.solve_models(images, lights,
   (am.rmap, *am.alternatives))`` (what ``jaxps solve --map auto`` does). Measured on a
   three-material scene (module docs of `jaxps.solver._choose`): 0.86° → 0.13° mean error;
   on the single-material stress scenes the diffuse part wins clearly at ≤ 0.1 % of the
   pixels, and nothing changes.

**The constant b** of eq. (14) (`AUTO_HOLD`) is held at 0, not fitted. It is weakly
identified, and it absorbs the errors of a calibration: when the light intensities are
known only to about 2 % (per-light gains 1 + 0.02·N(0, 1), `benchmarks/bench_robust.py
--intensity-error 0.02`), the fit of the broad scene (K = 50) put b at 0.007 and so lifted
every predicted intensity near the terminator. Every normal was off: mean error 0.78°,
median 0.80°, 0.89° at zenith 45–90° where no highlight falls, against 0.146° with exact
intensities; with b = 0 in the same fitted map 0.39°. Held at 0 (with directions 0.4° off
as well): 0.757° → 0.390° (median 0.773° → 0.329°); on the exactly calibrated scenes
unchanged within 0.003° (narrow 0.139 → 0.137°, broad 0.146 → 0.145°, relief 0.087 →
0.090°). A surface with a real backscatter term can still have it fitted: ``hold=()``.

The three forescatter families are fitted as one map type whose lobe's profile is chosen by
a traced field ([`jaxps.fit._family`]), so their inner solves, start tables and outer
Jacobians compile once instead of three times (cold, K = 96: see that module); the results
carry each family's own map and parameter names.

The fit runs on the subsample only, so its cost does not grow with the image. Measured
(`benchmarks/bench_robust.py` scenes, 128², warm process): 500 pixels fit the three families
in 6-9 s at K = 50 and 96 with the same final normals as 1000 pixels (12-16 s): mean
errors 0.115° / 0.116° (broad, K = 96), 0.101° / 0.100° (narrow, K = 96), 0.143° / 0.156°
(narrow, K = 50).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from jaxtyping import ArrayLike

from ._family import as_family_fit, shared_family_map
from ._joint import fit_chunk_size, inner_solve_kwargs
from ._select import ModelComparison, compare_models

__all__ = ["auto_map", "AutoMap", "auto_map_channels", "ChannelMaps", "AUTO_FAMILIES",
           "AUTO_FTOL", "AUTO_HOLD", "sample_pixels"]

#: The families tried by default (names of `jaxps.reflectance.by_name`).
AUTO_FAMILIES = ("torrance-sparrow", "trowbridge-reitz", "phong")

#: The parameters `auto_map` holds at their start values (``joint(hold=...)``; pass
#: ``hold=()`` to fit them): the constant $b$ of eq. (14), 0 (module docs, *The constant b*).
AUTO_HOLD = ("rmap.b",)

#: Relative loss decrease at which each family's outer fit stops (``joint(ftol=...)``): the
#: robust inner solves make the outer loss rough at ~1e-3 of its value (they stop at their
#: own tolerance and reclassify outliers), so a tighter stop only adds rejected steps.
#: Measured (stress scenes of ``benchmarks/bench_robust.py``, 128², K = 50 and 96, warm):
#: 1e-7 -> 1e-3 cut the evaluations of the three fits from ~125 to ~65 with the same
#: normals (mean error 0.115° vs 0.116°, broad scene, K = 96).
AUTO_FTOL = 1e-3

#: The fraction of the subsample at which the diffuse part of the fitted map must explain the
#: pixels clearly better for ``auto_map`` to refit on the others (module docs, step 4).
#: Measured: 35 % on a two-material scene, at most 0.1 % on single-material ones.
MIXED_FRACTION = 0.05
#: The refit of step 4 needs this many pixels of the subsample (and a tenth of it) left.
MIN_REFIT_PIXELS = 50


@dataclasses.dataclass(frozen=True)
class AutoMap:
    """Result of [`auto_map`][jaxps.fit.auto_map]: the chosen ``rmap`` and ``name``, the
    ``comparison`` of all families (its ``fits`` hold each family's `FitResult`), the
    subsample's flat pixel indices ``pixels`` and the wall time ``seconds``."""

    rmap: object
    name: str
    comparison: ModelComparison
    pixels: np.ndarray
    seconds: float
    alternatives: tuple = ()
    """Maps to choose per pixel besides ``rmap`` (module docs, step 4): ``(diffuse part,)``
    when the surface looked mixed, else empty."""
    diffuse_fraction: float = 0.0
    """The fraction of the subsample that the first fit's diffuse part explained clearly
    better (step 4; 0 without the check)."""
    fit_mask: np.ndarray | None = None
    """``(len(pixels),)`` bool: the pixels of the subsample the final fit used (step 4's
    refit leaves out those the diffuse part explains), or ``None``: all of them."""
    consensus: dict = dataclasses.field(default_factory=dict)
    """``{family: score}``: the consensus score of each family's final solution summed over
    the pixels of the fit (step 3, in outliers: lower is better; the chosen one is the
    lowest)."""

    @property
    def fit(self):
        """The chosen family's [`FitResult`][jaxps.fit.FitResult]."""
        return self.comparison.fits[self.name]


def sample_pixels(inside, n_pixels: int = 500, seed: int = 0) -> np.ndarray:
    """The subsample of step 1: ``n_pixels`` flat indices drawn without replacement from the
    pixels where ``inside (N,)`` (those of the mask with finite, lit observations), sorted.
    (Out-of-core solves draw it from a mask computed band by band: the same pixels.)"""
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        raise ValueError("auto_map: no pixel of the mask has finite, lit observations")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(idx, size=min(idx.size, int(n_pixels)), replace=False))


def auto_map(
    images: ArrayLike,
    lights: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    imax: float | None = None,
    families: tuple[str, ...] | list[str] = AUTO_FAMILIES,
    n_pixels: int = 500,
    robust: bool = True,
    seed: int = 0,
    views: ArrayLike | None = None,
    saturation: ArrayLike | None = None,
    materials: bool = True,
    **fit_kwargs,
) -> AutoMap:
    """Choose and fit a reflectance map from ``images (K, H, W)`` (or ``(K, N)``) under
    ``lights (K, 3)`` (module docs).

    **Arguments:** ``mask`` the object's pixels (default all); ``imax`` a known scalar
    $I_{\\max}$ (eq. 17) or ``None``; ``families`` map names (`jaxps.reflectance.MAP_NAMES`);
    ``n_pixels`` the subsample size; ``robust`` outlier-aware inner solves; ``seed`` of the
    subsample; ``views`` the per-pixel unit view vectors ``(H, W, 3)`` of a perspective
    camera (`jaxps.Camera.view_vectors`; default orthographic); ``saturation`` the saturated
    observations, bool, the images' shape (e.g. ``Dataset.saturated`` of `jaxps.io`; for a
    colour dataset fitted on its grey, ``saturated.any(axis=-1)``): left out of the fit like
    shadowed ones (their values are taken as 0, below the shadow threshold; clipped values
    would bend the lobe, and once the loader has divided out the light intensities they are
    no longer at one level the solver could detect); ``materials`` the check of step 4
    (module docs); ``fit_kwargs`` passed to
    [`joint`][jaxps.fit.joint] (e.g. ``max_steps``, ``n_starts``, ``ftol``: default
    `AUTO_FTOL`). The three forescatter families are fitted as one map type (one
    compilation, module docs), except when ``fit_kwargs`` has ``fixed``, ``transforms`` or
    ``starts``, which name the families' own parameters.

    **Returns** an [`AutoMap`][jaxps.fit.AutoMap]. **Raises** ``ValueError`` when no pixel
    of the mask has finite observations, for an unknown family name, or for a
    ``saturation`` that is not a bool array of the images' shape.
    """
    from ..reflectance import by_name

    t0 = time.perf_counter()
    images = np.asarray(images)
    if saturation is not None:
        sat = np.asarray(saturation)
        if sat.shape != images.shape or sat.dtype != bool:
            raise ValueError(
                f"auto_map: saturation must be a bool array of the images' shape "
                f"{images.shape}, got {sat.dtype} {sat.shape} (for colour images fitted on "
                "their grey: saturated.any(axis=-1))")
        images = np.where(sat, np.zeros((), images.dtype), images)
    k = images.shape[0]
    flat = images.reshape(k, -1)
    inside = np.ones(flat.shape[1], bool) if mask is None else np.asarray(mask, bool).ravel()
    with np.errstate(invalid="ignore"):
        inside = inside & np.all(np.isfinite(flat), axis=0) & np.any(flat > 0, axis=0)
    sel = sample_pixels(inside, n_pixels, seed)
    maps = {name: by_name(name) for name in families}
    # The forescatter families as one map type: one compilation for all (jaxps.fit._family);
    # not when the caller names parameters or passes start maps (of the families' classes).
    named = {"fixed", "transforms", "starts"} & set(fit_kwargs)
    shared = {} if named else {name: shared_family_map(m) for name, m in maps.items()}
    shared = {name: m for name, m in shared.items() if m is not None}
    maps.update(shared)
    kwargs = _joint_kwargs(robust, imax, views, flat.shape[1], sel, fit_kwargs)
    sub = flat[:, sel]
    comparison = compare_models(sub, lights, maps, **kwargs)
    mixed, fraction, fit_mask = False, 0.0, None
    if materials:
        wins, fraction = _diffuse_wins(sub, lights, comparison, kwargs)
        mixed = fraction >= MIXED_FRACTION
        # Refitted on the pixels the map explains (step 4), unless too few are left for a
        # fit (a surface matte nearly everywhere: the first fit is kept, the diffuse part
        # offered).
        if mixed and np.sum(~wins) >= max(MIN_REFIT_PIXELS, 0.1 * wins.size):
            fit_mask = ~wins
            comparison = compare_models(sub, lights, maps, mask=fit_mask, **kwargs)
    # (scored as the shared map type: one compilation of the scoring for the three families)
    scores = _consensus(sub, lights, comparison, kwargs, fit_mask)
    comparison = dataclasses.replace(comparison, fits={
        name: as_family_fit(res) if name in shared else res
        for name, res in comparison.fits.items()})
    best = min((r["name"] for r in comparison.rows), key=lambda name: scores[name])
    rmap = comparison.fits[best].rmap
    return AutoMap(rmap=rmap, name=best, comparison=comparison, pixels=sel,
                   seconds=time.perf_counter() - t0,
                   alternatives=(rmap.diffuse_part(),) if mixed else (),
                   diffuse_fraction=fraction, fit_mask=fit_mask, consensus=scores)


def _consensus(sub, lights, comparison: ModelComparison, kwargs, fit_mask) -> dict:
    """Step 3: ``{family: consensus score}`` of every fit's final solution of the subsample
    ``sub (K, n)`` (`jaxps.solver._choose.score_solutions`, at the levels the fits' inner
    solves used), summed over ``fit_mask`` (``None``: every pixel); an unsolved pixel
    scores K."""
    from ..solver._choose import score_solutions

    names = list(comparison.fits)
    fits = [comparison.fits[name] for name in names]
    thr = fits[0].report.extra["shadow_threshold"]  # the fits' inner solves' (one value)
    scores = score_solutions(sub, lights, [f.rmap for f in fits],
                             [f.solve_result for f in fits], shadow_threshold=thr,
                             views=kwargs.get("views"))
    scores = np.where(np.isfinite(scores), scores, float(sub.shape[0]))
    if fit_mask is not None:
        scores = scores[:, np.asarray(fit_mask, bool)]
    return {name: float(np.sum(sc)) for name, sc in zip(names, scores)}


def _joint_kwargs(robust, imax, views, n_total, sel, fit_kwargs) -> dict:
    """The keyword arguments of the fits' [`joint`][jaxps.fit.joint] calls on the subsample
    ``sel`` of ``n_total`` pixels (``views`` given for all of them, or ``None``)."""
    kwargs = dict(n_starts=1, robust=robust, ftol=AUTO_FTOL, hold=AUTO_HOLD)
    kwargs.update(fit_kwargs)
    if imax is not None:
        kwargs["imax"] = imax
    if views is not None:
        v = np.asarray(views).reshape(-1, 3)
        if v.shape[0] != n_total:
            raise ValueError(f"auto_map: views must give one vector per pixel "
                             f"({n_total}), got shape {np.shape(views)}")
        kwargs["views"] = v[sel]
    return kwargs


@dataclasses.dataclass(frozen=True)
class ChannelMaps:
    """Result of [`auto_map_channels`][jaxps.fit.auto_map_channels]: ``grey`` the
    [`AutoMap`][jaxps.fit.AutoMap] of the channels' grey combination (family, materials,
    subsample), and per channel ``rmaps`` (the refitted map), ``fits`` (its
    [`FitResult`][jaxps.fit.FitResult]) and ``alternatives`` (the maps to choose per pixel
    besides it: its diffuse part where the grey fit found the surface mixed, else ``()``);
    ``seconds`` the wall time of all of it."""

    grey: AutoMap
    rmaps: tuple
    fits: tuple
    alternatives: tuple
    seconds: float


def auto_map_channels(
    images: ArrayLike,
    lights: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    imax: float | None = None,
    weights="mean",
    saturation: ArrayLike | None = None,
    views: ArrayLike | None = None,
    robust: bool = True,
    materials: bool = True,
    **auto_kwargs,
) -> ChannelMaps:
    r"""One fitted map per colour channel of ``images (K, *S, C)`` (channels last; e.g.
    ``jaxps solve --map auto --per-channel``), for
    [`jaxps.colour.solve_channels`][] (``rmaps=cm.rmaps, alternatives=cm.alternatives``).

    1. [`auto_map`][jaxps.fit.auto_map] on the grey combination of the channels
       (`jaxps.io.to_grey` with ``weights``): the family, the material check and the
       subsample, from all the light there is;
    2. every channel: a [`joint`][jaxps.fit.joint] fit of that family's parameters on the
       same subsample (the pixels step 4 of `auto_map` kept, if it refitted), **started
       from the grey map**, so only how the channel differs is fitted (typically its diffuse
       albedo relative to a white highlight), and the three fits share the grey fit's
       compilation.

    A channel fitted on its own from the default start instead meets a rougher outer loss
    (its light is a third of the grey's) and, measured on a 96-light colour stress folder
    (``bench_robust``'s broad scene, a spatially varying tint of the diffuse part under a
    white highlight, 16-bit, calibrated light intensities), stopped in a worse fit: combined
    mean error 0.48° with separate ``auto_map`` calls, 0.24° with this (grey alone: 0.17°).

    **Arguments:** ``saturation`` the saturated observations, bool ``(K, *S, C)`` (the grey
    fit leaves out those of any channel, a channel's fit its own); ``mask``, ``imax``,
    ``views``, ``robust``, ``materials`` and ``auto_kwargs`` (``n_pixels``, ``seed``,
    ``families``, the fits' ``max_steps``, ...) as for `auto_map`.

    **Returns** a [`ChannelMaps`][jaxps.fit.ChannelMaps]. **Raises** ``ValueError`` for
    images that are not ``(K, *S, C)``, or as `auto_map` does.
    """
    from ..io import to_grey
    from ..io._images import any_over_channels
    from ._joint import joint

    t0 = time.perf_counter()
    im = np.asarray(images)
    if im.ndim < 3:
        raise ValueError(f"auto_map_channels: images must be (K, *S, C) with channels last, "
                         f"got shape {im.shape}; for one channel use auto_map")
    sat = None
    if saturation is not None:
        sat = np.asarray(saturation)
        if sat.shape != im.shape or sat.dtype != bool:
            raise ValueError(
                f"auto_map_channels: saturation must be a bool array of the images' shape "
                f"{im.shape}, got {sat.dtype} {sat.shape}")
    grey = to_grey(im, weights=weights)
    am = auto_map(grey, lights, mask=mask, imax=imax, robust=robust, views=views,
                  saturation=None if sat is None else any_over_channels(sat),
                  materials=materials, **auto_kwargs)
    # (the channels start from the grey map: not from the caller's start maps)
    fit_kwargs = {k: v for k, v in auto_kwargs.items()
                  if k not in ("families", "n_pixels", "seed", "starts")}
    k = im.shape[0]
    kwargs = _joint_kwargs(robust, imax, views, grey.reshape(k, -1).shape[1], am.pixels,
                           fit_kwargs)
    if am.fit_mask is not None:
        kwargs["mask"] = am.fit_mask
    # In the grey fit's own map type (its compilation, jaxps.fit._family), unless the
    # caller named the families' own parameters (then auto_map fitted those types too).
    named = {"fixed", "transforms", "starts"} & set(auto_kwargs)
    start = None if named else shared_family_map(am.rmap)
    fits = []
    for c in range(im.shape[-1]):
        ch = im[..., c].reshape(k, -1)[:, am.pixels]
        if sat is not None:
            ch = np.where(sat[..., c].reshape(k, -1)[:, am.pixels], np.zeros((), ch.dtype), ch)
        res = joint(ch, lights, am.rmap if start is None else start, **kwargs)
        fits.append(res if start is None else as_family_fit(res))
    rmaps = tuple(f.rmap for f in fits)
    alternatives = tuple((m.diffuse_part(),) if am.alternatives else () for m in rmaps)
    return ChannelMaps(grey=am, rmaps=rmaps, fits=tuple(fits), alternatives=alternatives,
                       seconds=time.perf_counter() - t0)


def _diffuse_wins(sub, lights, comparison: ModelComparison, kwargs):
    """``(wins, fraction)``: ``(N,)`` bool, the subsample's pixels that the chosen fit's
    diffuse part explains clearly better (`jaxps.solve_models` with the map and its diffuse
    part, solved as the fit's inner solves are: the same compiled solver), and their
    fraction of the solved pixels (none, 0 for a map without a diffuse part)."""
    from ..solver import solve_models

    fit = comparison.fits[comparison.rows[0]["name"]]
    diffuse = getattr(fit.rmap, "diffuse_part", None)
    n = sub.shape[1]
    if diffuse is None:
        return np.zeros(n, bool), 0.0
    kw = inner_solve_kwargs(kwargs.get("robust", False), kwargs.get("inner_multistart", True))
    if fit_chunk_size(n) is not None:  # the chunk of the fit's own inner solves
        kw["chunk_size"] = fit_chunk_size(n)
    for key in ("imax", "views", "shadow_threshold"):
        if kwargs.get(key) is not None:
            kw[key] = kwargs[key]
    res = solve_models(sub, lights, (fit.rmap, diffuse()), **kw)
    wins = np.asarray(res.model).reshape(-1) == 1
    solved = np.linalg.norm(np.asarray(res.normals).reshape(-1, 3), axis=-1) > 0
    return wins, float(np.mean(wins[solved])) if solved.any() else 0.0
