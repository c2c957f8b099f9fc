r"""[`jaxps.solve`][]: per-pixel photometric stereo for any reflectance map.

Unnormalized (``imax=None``), eq. (16): $I_l = I_{\max} R(i_l, n)$, unknowns $n$ and
$I_{\max} > 0$. Normalized (``imax`` given), eq. (17): $I_l / I_{\max} = R(i_l, n)$, unknown
$n$. The paper solves (17) with Levenberg–Marquardt (§VIII); jaxps does the same for both.

Pipeline per pixel:

1. **Usable observations**: finite, non-negative values; above ``shadow_threshold`` (dark
   observations are taken as shadowed and dropped) and below ``saturation``. Fewer than
   ``min_lights`` usable observations → ``TOO_FEW_LIGHTS`` (or ``SATURATED``); any NaN,
   inf or negative value → ``INVALID_INPUT``; outside ``mask`` → ``MASKED``.
2. **Initialisation** by Lambertian least squares on the usable observations, corrected
   for the map by an inverse-Lambertian lookup table ([`jaxps.solver._start`]).
3. **Levenberg–Marquardt** in the pole-free gradient chart $g = (p, q)$ with $I_{\max}$
   eliminated by variable projection and clipped positive ([`jaxps.solver._problem`]).
   Backends: ``"fused"`` (jaxps' batched LM, the default, fast), ``"optimistix"``,
   ``"jaxopt"`` (vmapped library solvers).
4. **Safeguard** (``multistart=True``): a second LM run from the best of a few alternative
   starts away from the first solution, on its observations and the dark ones (which the
   map must then predict dark). The solution that explains more of the observations
   (a truncated-quadratic consensus over the usable and the dark ones,
   [`jaxps.solver._multistart`]), else the cheaper one, is kept (``result.restarted``
   marks pixels where the restart won). If both explain the data equally well but are more
   than ``ambiguity_angle_deg`` apart, the pixel is ``AMBIGUOUS`` — this is Theorem 6.1's
   non-uniqueness seen per pixel. A locally singular Jacobian
   $[R,\ \partial R/\partial p,\ \partial R/\partial q]$ (normalised Gram determinant below
   ``identifiability_tol``) is also ``AMBIGUOUS``.
5. **Uncertainty** from the Gauss–Newton approximation: $\mathrm{Cov}(x) = \hat\sigma^2
   (J^\top J)^{-1}$, $\hat\sigma^2 = 2C/(n_{used} - d)$ (or ``noise_std``²), propagated to
   the normal's angular standard deviation and to $I_{\max}$.

Stages: [`jaxps.solver._core`]; how the chunks are compiled and run:
[`jaxps.solver._dispatch`]; the options: [`jaxps.solver._options`].

Gradients of the outputs with respect to the map's parameters, the lights, the images and a
known ``imax`` are given by the implicit function theorem ([`jaxps.solver._implicit`]), not
by unrolling iterations, whenever ``solve`` is called under a JAX transformation.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float

from ..camera import Camera
from ..lights import is_concrete
from ..reflectance import AbstractReflectanceMap
from . import _options
from . import _validate as valid
from ._dispatch import solve_chunked, solve_traced
from ._observations import mark_saturated
from ._options import SolverOptions
from ._result import SolveResult
from ._stream import AbstractPixelSource, AbstractSink

__all__ = ["solve", "SolveResult"]


def solve(
    images: Float[ArrayLike, "K *S"],
    lights: Float[ArrayLike, "K 3"],
    rmap: AbstractReflectanceMap,
    *,
    imax: Float[ArrayLike, "*S"] | float | None = None,
    mask: Bool[ArrayLike, "*S"] | None = None,
    backend: str = "fused",
    max_steps: int | None = None,
    multistart: bool | str = True,
    init: str = "auto",
    shadow_threshold: float | None = None,
    saturation: float | str | Bool[ArrayLike, "K *S"] | None = "auto",
    min_lights: int = 3,
    noise_std: float | None = None,
    model_tolerance: float = 0.0,
    max_rotation: float = 0.2,
    xtol: float | None = None,
    xtol_std: float | None = None,
    ambiguity_angle_deg: float = 2.0,
    ambiguity_rtol: float = 1e-3,
    identifiability_tol: float = 1e-3,
    loss: str = "l2",
    robust_scale: float | None = None,
    robust: bool = False,
    robust_threshold: float = 3.0,
    robust_passes: int = 8,
    robust_scale_from: str = "inliers",
    chunk_size: int = 65536,
    refine_steps: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    devices: list | str | None = None,
    distributed: bool = False,
    camera: Camera | None = None,
    views: Float[ArrayLike, "*S 3"] | None = None,
    sink: AbstractSink | None = None,
) -> SolveResult | None:
    r"""Solve the photometric stereo equations at every pixel (paper eq. 16 or 17).

    **Arguments:**

    - ``images``: ``(K, H, W)`` or ``(K, N)`` linear intensities, one image per light; or
      an ``AbstractPixelSource`` ``(K, H, W)`` read in row bands (images larger than
      memory: `jaxps.solver._stream`).
    - ``lights``: ``(K, 3)`` unit light directions (K ≥ 3, not coplanar).
    - ``rmap``: any [`AbstractReflectanceMap`][jaxps.reflectance.AbstractReflectanceMap].
    - ``imax``: ``None`` → unnormalized eq. (16), $I_{\max}$ estimated per pixel; a scalar
      or an ``(H, W)`` map → normalized eq. (17), only the normal is solved.
    - ``mask``: boolean ``(H, W)``; pixels outside are ``MASKED`` and not solved.
    - ``backend``: ``"fused"`` (default), ``"optimistix"`` or ``"jaxopt"``.
    - ``max_steps``: LM iterations of the first pass (fused: default 12 in float32 / 20 in
      float64, ending earlier once at most a quarter of the chunk is still iterating; library
      backends: maximum, default 100).
    - ``multistart``: the restart safeguard and the ambiguity test. ``True`` (default,
      "auto"): every pixel gets a second start when K ≤ 4 (where Theorem 6.1's twin
      solutions occur); with more lights only suspicious pixels (not converged, at most
      one observation more than unknowns, a cost ten times the image's typical cost both
      per observation and relative to the pixel's brightness with a residual above three
      noise standard deviations, or an observation darker
      than the solution's model by 5 noise standard deviations), processed in compacted
      blocks (no pixel is left out). ``"all"``: every
      pixel. ``False``: off.
    - ``init``: the starting normals. ``"lambertian"``: Lambertian least squares on the
      usable observations. ``"table"``: per pixel the better (lower reduced cost) of that
      and the map's inverse-Lambertian table, which undoes the distortion a forescatter
      lobe puts into the Lambertian estimate (see [`jaxps.solver._start`]; ~40 % fewer
      LM iterations for eq. 12; the two starts are the LM loop's first trials).
      ``"auto"`` (default): ``"lambertian"`` for Lambertian maps, else ``"table"``.
    - ``shadow_threshold``: observations ≤ this are dropped as shadowed (default
      ``1e-3 × max(images)``).
    - ``saturation``: observations ≥ this are dropped as saturated. ``"auto"`` (default):
      the stack's maximum when it is a plateau (more than ``max(K, 10⁻³ n)`` values equal
      it exactly, as a clipped sensor leaves), else none; ``None``: none. Or a ``(K, *S)``
      bool array of the saturated observations (images divided by light intensities or made
      grey show no plateau: ``Dataset.saturated`` of `jaxps.io.load_diligent`; in memory).
    - ``min_lights``: usable observations needed per pixel (≥ 3).
    - ``noise_std``: known noise level for the uncertainty (default: from the residual).
    - ``model_tolerance``: the misfit $\tau$, relative to the intensity, that the ok test
      allows besides the noise (default 0); ~0.01 for real calibrations with many lights
      ([`jaxps.solver._noise`]). Traced: a new value does not recompile.
    - ``max_rotation``: LM step limit, radians of normal rotation per iteration.
    - ``xtol``: convergence when a step rotates the normal by less than this (radians;
      default 1e-4 in float32, i.e. 0.006°, 1e-10 in float64). Near the solution LM
      converges quadratically, so the error left after an accepted step of size δ is of
      order δ² (noise-free float32 round trips stay at ~5e-6° median); on noisy data a
      rejected step below ``xtol`` means the cost is at its float resolution.
    - ``xtol_std``: also converged when an accepted Gauss–Newton step rotates the normal by
      less than this many of its own standard deviations ($\sigma^2 (J^\top J)^{-1}$ from
      the residual): noisy pixels stop once they move far less than their uncertainty
      (default 0.05 in float32; 0, i.e. off, in float64, where full convergence is wanted,
      e.g. for gradients compared with finite differences). Used only where the pixel has
      at least 4 degrees of freedom (usable lights minus unknowns), so that the residual
      estimates the noise. Fused backend only.
    - ``ambiguity_angle_deg``, ``ambiguity_rtol``, ``identifiability_tol``: the ambiguity
      test (see the module docs).
    - ``loss``: ``"l2"`` (default), or a robust ``"huber"`` / ``"cauchy"`` loss against
      specular outliers, solved by three passes of iteratively reweighted LM with scale
      ``robust_scale`` (intensity units; default 5 % of the pixel's brightest usable value).
      Gradients then treat the final weights as fixed.
    - ``robust``: outlier-aware solving ([`jaxps.solver._robust`]): a trimmed Lambertian
      start, then the map's residuals decide per observation what is an inlier
      (``robust_threshold`` robust standard deviations, default 3; at most
      ``robust_passes`` reclassifications, default 8, fewer once one moves the inliers of
      at most 3 % of the pixels; the robust scale of a reclassification is that of the
      current inliers; ``robust_scale_from="usable"``: of every usable observation, the
      looser cut of the fits in `jaxps.fit`, which keep in the observations a better map
      may come to explain). Cast shadows and highlights the map does not explain
      are dropped; ``result.inliers (K, *S)`` says which observations were kept.
    - ``chunk_size``: pixels per compiled call; all chunks reuse one compilation.
    - ``refine_steps``: pixels not converged after the first pass continue, compacted: as
      one batch of a quarter of the chunk until at most a 64th is left, then in blocks of a
      64th, each until all its pixels converge, within ``max_steps + refine_steps``
      iterations per pixel in all (default ``3 × max_steps``; 0 disables, and the first
      pass then runs all ``max_steps``). Fused backend only.
    - ``progress``: optional ``progress(done, total)`` callback after each chunk.
    - ``devices``: ``None`` (default device), ``"all"`` or a list of JAX devices: each
      chunk's pixel axis is sharded over them (e.g. CPU devices made with
      ``XLA_FLAGS=--xla_force_host_platform_device_count=2``). With ``distributed``,
      ``"all"`` is this process's devices.
    - ``distributed``: solve one image with all the processes of a ``jax.distributed`` job
      ([`jaxps.distributed`][]: `jaxps.distributed.initialize` first). Every process calls
      ``solve`` with the same arguments (the whole image), solves a contiguous run of the
      chunks and returns the **whole** result, the same bits as one process solving it
      alone with the same ``chunk_size`` ([`jaxps.solver._multihost`]); an image of fewer
      chunks than processes leaves some processes idle (lower ``chunk_size``). In a single
      process: an ordinary solve.

    - ``views``: instead of ``camera``, the per-pixel unit view vectors ``(*S, 3)``
      directly (e.g. ``camera.view_vectors((H, W))[rows, cols]`` for a subsample of
      pixels given as ``(K, N)`` images).
    - ``camera``: a [`jaxps.Camera`][]. Perspective: each pixel's view vector
      (``camera.view_vectors((H, W))``, SPEC §1) enters the map (e.g. the specular
      direction $(i + r)/\lVert i + r\rVert$ of every pixel); needs ``(K, H, W)`` images.
      ``None`` or orthographic (default): $r = (0, 0, 1)$, the same computation as without
      a camera. The start's inverse-Lambertian table stays the orthographic one (see
      [`jaxps.solver._start`]); the LM iterations use the per-pixel views.

    - ``sink``: an ``AbstractSink`` (`jaxps.solver._stream`) that receives each
      chunk's per-pixel outputs (host arrays) instead of image-sized device arrays; ``solve``
      then returns ``None``. Not under transformations.

    **Returns:** a [`SolveResult`][jaxps.SolveResult] with maps of shape ``(H, W)`` (``None``
    with a ``sink``).

    A converged pixel is ``ok`` only if its residual passes the goodness-of-fit test of
    [`jaxps.solver._noise`] (against ``noise_std`` when given, else a noise level estimated
    from the images and the fits); otherwise its status is ``POOR_FIT``. The images are
    solved in units of a per-pixel scale, so any finite positive intensity scale gives the
    same normals.

    **Raises** ``ValueError`` for wrong shapes, K < 3, coplanar or non-unit lights, bad
    ``imax`` or options. Bad *pixels* never raise: they get a status code.

    Under ``jax.jit``/``jax.grad`` (traced inputs) all pixels are solved in one call and
    gradients flow by the implicit function theorem.
    """
    min_lights = valid.integer("min_lights", min_lights, 3,
                          "(two normal angles and I_max need three observations)")
    chunk_size = valid.integer("chunk_size", chunk_size, 1)
    if max_steps is not None:
        max_steps = valid.integer("max_steps", max_steps, 1)
    if refine_steps is not None:
        refine_steps = valid.integer("refine_steps", refine_steps, 0)
    devices = valid.check_devices(devices)
    if not isinstance(distributed, bool):
        raise ValueError(f"solve: distributed must be True or False, got {distributed!r}")
    if not isinstance(rmap, AbstractReflectanceMap):
        raise TypeError(
            f"solve: rmap must be a jaxps reflectance map, got {type(rmap).__name__}; "
            "e.g. jaxps.reflectance.tagare_eq12()"
        )
    images, lights, shape, mask_flat, imax_flat, dtype = valid.inputs(images, lights, imax, mask)
    views = valid.views(camera, shape, dtype, views)  # (N, 3), or None: orthographic
    thr = valid.threshold("shadow_threshold", shadow_threshold, allow_zero=True)
    sat_mask = valid.saturation_mask(saturation, images, lights.shape[0], shape)
    sat = None if sat_mask is not None else valid.saturation(saturation, images)
    f64 = dtype == jnp.float64
    if max_steps is None:
        max_steps = SolverOptions.default_max_steps(backend, f64)
    if refine_steps is None:
        refine_steps = 3 * int(max_steps)
    # Under an outer transformation the inputs may be concrete constants while everything
    # computed here is a tracer: both must be concrete for the chunked path.
    traced = _under_transformation() or not all(
        is_concrete(x)
        for x in jax.tree_util.tree_leaves(
            eqx.filter((rmap, lights, images, imax_flat, mask_flat, views), eqx.is_array)
        )
    )
    opts = SolverOptions.resolve(
        f64=f64, backend=backend, multistart=multistart, init=init, max_rotation=max_rotation,
        xtol=xtol, xtol_std=xtol_std, noise_std=noise_std,
        ambiguity_angle_deg=ambiguity_angle_deg, ambiguity_rtol=ambiguity_rtol,
        identifiability_tol=identifiability_tol, loss=loss, robust_scale=robust_scale,
        robust=robust, robust_threshold=robust_threshold, robust_passes=robust_passes,
        robust_scale_from=robust_scale_from, refine=bool(refine_steps), differentiable=traced,
        max_steps=int(max_steps),
    )
    # The iteration counts are traced (one compilation for any count); cached device
    # scalars outside transformations (creating one is an eager dispatch per call).
    as_int32 = jnp.int32 if traced else _int32_scalar
    n_iter, n_refine = as_int32(int(max_steps)), as_int32(int(refine_steps))
    tol = _options.model_tolerance(model_tolerance)
    k = lights.shape[0]
    if traced and distributed:
        raise ValueError("solve: distributed=True needs concrete inputs (not under jit, grad "
                         "or vmap): each process solves its chunks of the image")
    source = isinstance(images, AbstractPixelSource)
    if traced and (source or sink is not None):
        raise ValueError("solve: a pixel source or a sink needs concrete inputs (not under "
                         "jit/grad/vmap)")
    if distributed and sink is not None:
        raise ValueError("solve: distributed=True does not take a sink (each process would "
                         "write its own chunks); gather the result and write it on process 0")
    if sat_mask is not None:  # the flagged observations replaced in a copy
        images, thr, sat = mark_saturated(images, sat_mask, thr, dtype)
    if traced:
        images_kn = jnp.asarray(images).reshape(k, -1)
        mask_arr = jnp.ones(images_kn.shape[1], bool) if mask_flat is None else mask_flat
        return solve_traced(rmap, lights, images_kn, mask_arr, imax_flat, thr, sat, n_iter,
                            n_refine, opts, int(min_lights), shape, backend,
                            None if views is None else jnp.asarray(views).T, model_tol=tol)
    host = images if source else np.asarray(images).reshape(k, -1)
    return solve_chunked(
        rmap, lights, host, None if mask_flat is None else np.asarray(mask_flat),
        None if imax_flat is None else np.asarray(imax_flat), thr, sat, n_iter, n_refine, opts,
        int(min_lights), shape, backend, chunk_size, progress, devices, dtype,
        None if views is None else np.asarray(views), distributed, sink, model_tol=tol,
    )


def _under_transformation() -> bool:
    """Whether ``solve`` runs under ``jit``/``grad``/``vmap`` (inputs may then be concrete
    constants while everything computed from them is traced)."""
    try:
        from jax._src import core as jax_core

        return not jax_core.trace_state_clean()
    except (ImportError, AttributeError):  # pragma: no cover - other JAX versions
        return isinstance(jnp.zeros((), bool), jax.core.Tracer)


@functools.lru_cache(maxsize=64)
def _int32_scalar(v: int):
    """A device int32 scalar (cached; only outside transformations)."""
    return jnp.int32(v)
