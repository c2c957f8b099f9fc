r"""The usable-observation rule, shared by [`jaxps.solve`][] and [`jaxps.fit`][].

An observation $I_{lp}$ is *valid* when finite and non-negative, and *usable* when also above
the shadow threshold (darker ones are taken as shadowed and dropped; default
$10^{-3}\max I$ over the valid values of the whole image) and below ``saturation``. Per
pixel (solver only): any invalid observation → ``INVALID_INPUT``; fewer than ``min_lights``
usable → ``TOO_FEW_LIGHTS``, or ``SATURATED`` when enough were lit but saturated; outside
the mask → ``MASKED``. Everything is vectorised over the lights (no per-light code).

**Saturation** (``saturation="auto"``, the default of [`jaxps.solve`][]): a clipped sensor
leaves a plateau at its largest value. When more than ``max(K, 10⁻³ n_valid)`` valid
observations equal the stack's maximum exactly, observations at that maximum are taken as
saturated; a rendered or unclipped stack has no such plateau and nothing is dropped.
Images divided by per-light (and per-channel) intensities, or colour channels combined into
grey, no longer show the plateau: the loaders find it in the stack as read
(`raw_saturation`) and hand the solver a mask of saturated observations
(``solve(saturation=<bool array>)``, `mark_saturated`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._status import Status

#: Default shadow threshold as a fraction of the brightest valid observation.
SHADOW_FRACTION = 1e-3


def image_peak(images):
    """``(peak, n_at_peak, n_valid)``: the largest finite non-negative value of ``images``
    (any shape; 0 when there is none), how many values equal it, and how many are valid.
    NumPy arrays are reduced on the host in slices (no whole-image temporary), others with
    JAX."""
    if isinstance(images, np.ndarray):
        flat = images.reshape(images.shape[0], -1) if images.ndim > 1 else images[None]
        step = max(1, (1 << 22) // max(flat.shape[0], 1))
        peak, n_valid = 0.0, 0
        for i in range(0, flat.shape[1], step):
            v = flat[:, i : i + step]
            with np.errstate(invalid="ignore"):
                ok = np.isfinite(v) & (v >= 0)
            n_valid += int(np.count_nonzero(ok))
            if ok.any():
                peak = max(peak, float(np.max(v, where=ok, initial=0.0)))
        n_peak = 0
        if n_valid:
            for i in range(0, flat.shape[1], step):
                n_peak += int(np.count_nonzero(flat[:, i : i + step] == peak))
        return peak, n_peak, n_valid
    x = jnp.asarray(images)
    valid = jnp.isfinite(x) & (x >= 0)
    peak = jnp.max(jnp.where(valid, x, 0.0), initial=0.0)
    return peak, jnp.sum(valid & (x == peak)), jnp.sum(valid)


def auto_saturation(peak, n_peak, n_valid, n_lights):
    """The saturation level of ``saturation="auto"`` (module docs): ``peak`` when the
    plateau holds more than ``max(K, 10⁻³ n_valid)`` values, else ``inf`` (none)."""
    if isinstance(peak, float):
        plateau = n_peak > max(n_lights, 1e-3 * n_valid) and peak > 0
        return peak if plateau else float("inf")
    plateau = (n_peak > jnp.maximum(n_lights, 1e-3 * n_valid)) & (peak > 0)
    return jnp.where(plateau, peak, jnp.inf)


def raw_saturation(raw, n_lights):
    """The saturated observations of a stack *as read* (before linearisation and the
    division by the lights' intensities, which turn one clipped sensor value into a
    different number per light and channel, so that the plateau rule cannot see it
    afterwards): ``raw >= peak`` (same shape as ``raw``, e.g. ``(K, H, W, C)``) where the
    plateau rule of the module docs holds, else ``None``."""
    raw = np.asarray(raw)
    peak, n_peak, n_valid = image_peak(raw)
    level = auto_saturation(peak, n_peak, n_valid, n_lights)
    if not np.isfinite(level):
        return None
    return raw >= level


def mark_saturated(images, saturated, threshold, dtype, in_place=False):
    """``(images', threshold, level)`` for ``solve(saturation=<bool array>)``: the
    observations flagged in ``saturated (K, N)`` set to ``level``, twice the largest valid
    unflagged value (so that ``saturation=level`` drops exactly them, and they count as
    lit, i.e. ``SATURATED`` where too few usable remain), a copy of ``images (K, N)`` in
    ``dtype``; ``threshold`` (``None``: `SHADOW_FRACTION` of that largest value, which the
    sentinels must not raise). ``images`` concrete, in memory; ``in_place``: written into
    ``images`` itself (a NumPy array of ``dtype``, the caller's own: the command line's grey
    stack), no copy."""
    images = np.asarray(images).reshape(saturated.shape)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(images) & (images >= 0) & ~saturated
    peak = float(np.max(images, where=ok, initial=0.0))
    del ok
    if threshold is None:
        threshold = SHADOW_FRACTION * peak
    level = min(2.0 * peak, float(np.finfo(dtype).max)) if peak > 0 else 1.0
    if in_place:
        np.copyto(images, np.asarray(level, images.dtype), where=saturated)
        return images, threshold, level
    out = np.where(saturated, np.asarray(level, dtype), np.asarray(images, dtype))
    return out, threshold, level


def default_shadow_threshold(images):
    """``SHADOW_FRACTION × max`` over the finite, non-negative values of ``images`` (any
    shape; NumPy arrays are reduced on the host without a copy, others with JAX). 0 when
    there is none."""
    if isinstance(images, np.ndarray):
        peak = 0.0
        # In slices: a 25-megapixel stack is reduced without a whole-image temporary.
        flat = images.reshape(images.shape[0], -1) if images.ndim > 1 else images[None]
        step = max(1, (1 << 22) // max(flat.shape[0], 1))
        for i in range(0, flat.shape[1], step):
            v = flat[:, i : i + step]
            with np.errstate(invalid="ignore"):
                ok = np.isfinite(v) & (v >= 0)
            if ok.any():
                peak = max(peak, float(np.max(v, where=ok, initial=0.0)))
        return SHADOW_FRACTION * peak
    x = jnp.asarray(images)
    valid = jnp.isfinite(x) & (x >= 0)
    return SHADOW_FRACTION * jnp.max(jnp.where(valid, x, 0.0), initial=0.0)


def usable(images, threshold, saturation=None):
    """``(valid, clean, usable)`` for observations ``images`` (any shape): valid (finite,
    non-negative), the values with invalid ones set to 0, and usable (valid, above
    ``threshold``, below ``saturation`` if given)."""
    valid = jnp.isfinite(images) & (images >= 0)
    clean = jnp.where(valid, images, 0.0)
    ok = valid & (clean > threshold)
    if saturation is not None:
        ok = ok & (clean < saturation)
    return valid, clean, ok


def observations(images, mask, threshold, saturation, min_lights):
    """The solver's view of the observations ``images (K, N)`` of the pixels in
    ``mask (N,)``: ``(clean, sw)`` ``(K, N)`` (the cleaned values and the 0/1 square-root
    weights, 0 outside active pixels) and ``(status, active, n_used)`` ``(N,)`` (the
    pre-solve status, whether the pixel is solved, its usable count). ``saturation`` may
    be ``inf`` (none)."""
    valid, clean, ok = usable(images, threshold, saturation)
    lit = valid & (clean > threshold)
    n_lit = jnp.sum(lit, axis=0, dtype=jnp.int32)
    n_used = jnp.sum(ok, axis=0, dtype=jnp.int32)
    status = jnp.full(images.shape[1], int(Status.CONVERGED), jnp.int32)
    few = n_used < min_lights
    status = jnp.where(few, int(Status.TOO_FEW_LIGHTS), status)
    status = jnp.where(few & (n_lit >= min_lights), int(Status.SATURATED), status)
    status = jnp.where(jnp.all(valid, axis=0), status, int(Status.INVALID_INPUT))
    status = jnp.where(mask, status, int(Status.MASKED))
    active = status == int(Status.CONVERGED)
    sw = jnp.where(ok & active[None, :], 1.0, 0.0).astype(clean.dtype)
    return clean, sw, status, active, n_used
