"""Validation of [`jaxps.solve`][]'s inputs and options: every rejection is a ``ValueError``
that names the argument, what was wrong and how to fix it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..camera import pixel_views
from ..lights import is_concrete, validate
from ._stream import AbstractPixelSource

__all__ = ["MIN_RIG_CONDITION", "inputs", "check_rig", "boolean_mask", "integer", "threshold",
           "saturation", "check_devices"]

#: The smallest ratio of the light matrix's singular values ``s_min / s_max`` accepted: a
#: rig below it is (nearly) coplanar and the normal's component out of the lights' plane is
#: not observable.
MIN_RIG_CONDITION = 0.02


def check_rig(lights: np.ndarray) -> None:
    """Refuse a coplanar or nearly coplanar rig ``(K, 3)``: the ratio of the smallest to the
    largest singular value below `MIN_RIG_CONDITION`. The error names the plane and the
    light rows that lie farthest out of it (those that hold the rig together)."""
    _, sv, vt = np.linalg.svd(lights, full_matrices=False)
    ratio = sv[-1] / sv[0]
    if ratio >= MIN_RIG_CONDITION:
        return
    v = vt[-1]
    out = np.degrees(np.arcsin(np.clip(np.abs(lights @ v), 0.0, 1.0)))
    rows = [int(i) for i in np.argsort(-out)[:3] if out[i] > 1e-3]
    detail = ", ".join(f"row {i}: {out[i]:.2f}°" for i in rows) or "none"
    kind = "coplanar" if ratio < 1e-6 else "nearly coplanar"
    raise ValueError(
        f"solve: the lights are {kind} (singular value ratio {ratio:.2g} < "
        f"{MIN_RIG_CONDITION}): they lie within {out.max():.2f}° of the plane with normal "
        f"({v[0]:.3f}, {v[1]:.3f}, {v[2]:.3f}), so the normal's component along it is not "
        f"observable (ok pixels could be far wrong). Out of the plane: {detail}. Use lights "
        "spread in zenith and azimuth (at least three far from any common plane)"
    )


def boolean_mask(mask):
    """A mask as a boolean array: booleans, or integers that are all 0 or 1. Floats, NaN
    or strings are refused (a float mask is usually an image passed by mistake)."""
    arr = mask if isinstance(mask, np.ndarray | jax.Array) else np.asarray(mask)
    if arr.dtype == bool:
        return arr
    if jnp.issubdtype(arr.dtype, jnp.integer):
        if is_concrete(arr):
            v = np.asarray(arr)
            if v.size and not np.all((v == 0) | (v == 1)):
                raise ValueError(
                    "solve: an integer mask must hold only 0 and 1, got values "
                    f"{np.unique(v)[:6].tolist()}; pass a boolean array (e.g. mask > 0)"
                )
        return arr.astype(bool)
    raise ValueError(
        f"solve: mask must be boolean (or 0/1 integers), got dtype {arr.dtype}; convert it "
        "explicitly, e.g. mask=np.asarray(m) > 0.5"
    )


def integer(name, v, minimum, why=""):
    """``v`` as an int ≥ ``minimum``; ``ValueError`` naming the option otherwise."""
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        if isinstance(v, float | np.floating) and float(v).is_integer():
            v = int(v)
        else:
            raise ValueError(f"solve: {name} must be an integer, got {v!r}")
    if v < minimum:
        raise ValueError(f"solve: {name} must be >= {minimum}{' ' + why if why else ''}, "
                         f"got {v!r}")
    return int(v)


def threshold(name, v, allow_zero=False):
    """A finite non-negative number (or ``None``)."""
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"solve: {name} must be a number, got {v!r}") from None
    if not np.isfinite(f) or f < 0 or (f == 0 and not allow_zero):
        raise ValueError(f"solve: {name} must be a finite number >= 0, got {v!r}")
    return f


def saturation(v, images):
    """``None`` (none), ``"auto"`` (the plateau rule of `jaxps.solver._observations`) or a
    positive level."""
    if v is None or (isinstance(v, str) and v == "auto"):
        return v
    if isinstance(v, str):
        raise ValueError(f"solve: saturation must be a number, 'auto' or None, got {v!r}")
    f = threshold("saturation", v, allow_zero=True)
    if f == 0:
        raise ValueError("solve: saturation must be > 0 (observations >= it are dropped)")
    return f


def saturation_mask(saturation, images, k, shape):
    """``saturation`` as a ``(K, N)`` bool NumPy array when it is a bool array (validated
    against the images' shape ``(K, *shape)``; the images and the mask concrete and in
    memory), else ``None`` (a level, "auto" or None)."""
    from ._stream import AbstractPixelSource

    if saturation is None or isinstance(saturation, str | int | float):
        return None
    if not (is_concrete(saturation) and is_concrete(images)) or \
            isinstance(images, AbstractPixelSource):
        raise ValueError("solve: a saturation mask needs concrete images held in memory (not "
                         "under jit/grad/vmap, not a pixel source); there, give a level, or "
                         "set the saturated observations to 0 (dropped as shadowed)")
    a = np.asarray(saturation)
    if a.dtype != np.bool_:
        if a.ndim == 0:
            return None  # a level as a 0-d array
        raise ValueError(f"solve: saturation must be a number, 'auto', None or a bool array "
                         f"of the images' shape, got an array of dtype {a.dtype}")
    if tuple(a.shape) != (k,) + tuple(shape):
        raise ValueError(f"solve: a saturation mask must have the images' shape "
                         f"{(k,) + tuple(shape)} (True: a saturated observation), got "
                         f"{tuple(a.shape)}")
    return a.reshape(k, -1)


def check_devices(devices):
    """``None``, ``"all"`` or a non-empty list of JAX devices."""
    if devices is None or (isinstance(devices, str) and devices == "all"):
        return devices
    if isinstance(devices, str) or not hasattr(devices, "__iter__"):
        raise ValueError(
            f"solve: devices must be None, 'all' or a list of JAX devices (e.g. "
            f"jax.devices('cpu')), got {devices!r}"
        )
    devs = list(devices)
    if not devs or not all(isinstance(d, jax.Device) for d in devs):
        raise ValueError(
            "solve: devices must be a non-empty list of JAX devices (e.g. jax.devices()), got "
            f"{devices!r}"
        )
    return devs


def views(camera, shape, dtype, views=None):
    """Per-pixel view vectors ``(N, 3)`` of ``camera`` for the pixel ``shape``, in ``dtype``;
    ``None`` without a camera or for an orthographic one (nothing per pixel then). Or the
    given ``views`` ``(*S, 3)`` (unit vectors towards the camera), e.g. of a subsample of
    an image's pixels."""
    if views is not None:
        if camera is not None:
            raise ValueError("solve: give camera= or views=, not both")
        v = jnp.asarray(views, dtype)
        if tuple(v.shape) != tuple(shape) + (3,):
            raise ValueError(f"solve: views must have shape {tuple(shape) + (3,)} (one unit "
                             f"view vector per pixel), got {tuple(v.shape)}")
        if is_concrete(v):
            vn = np.asarray(v, np.float64)
            if not np.all(np.isfinite(vn)) or np.any(np.abs(np.linalg.norm(vn, axis=-1) - 1)
                                                     > 1e-3) or np.any(vn[..., 2] <= 0):
                raise ValueError("solve: views must be finite unit vectors towards the camera "
                                 "(v_z > 0), e.g. Camera.view_vectors(shape)")
        return v.reshape(-1, 3)
    v = pixel_views(camera, shape, dtype, "solve", "images of shape (K, H, W)")
    return None if v is None else v.reshape(-1, 3)


def inputs(images, lights, imax, mask):
    """Validate `jaxps.solve`'s inputs: ``(images, lights, shape, mask_flat, imax_flat,
    dtype)``. Images stay where they are (a NumPy array is not converted here: the chunks
    are); their dtype is a float dtype JAX can hold. Raises ``ValueError`` for a
    non-numeric stack, lights that are not a rig, images that are not ``(K, *S)``, a mask or
    an ``imax`` of another shape, or an ``imax`` that is not finite and positive."""
    if not isinstance(images, np.ndarray | jax.Array | AbstractPixelSource):
        images = np.asarray(images)
    floating = jnp.issubdtype(images.dtype, jnp.floating)
    if not floating and not (jnp.issubdtype(images.dtype, jnp.integer)
                             and images.dtype != bool):
        raise ValueError(f"solve: images must be a numeric array (float or integer), got "
                         f"dtype {images.dtype}")
    dtype = jnp.dtype(jax.dtypes.canonicalize_dtype(
        images.dtype if floating else jnp.result_type(float)))
    if isinstance(images, jax.Array) and images.dtype != dtype:
        images = images.astype(dtype)
    lights = validate(lights, min_lights=3).astype(dtype)
    k = lights.shape[0]
    if images.ndim < 2 or images.shape[0] != k:
        raise ValueError(
            f"solve: images must have shape (K, H, W) or (K, N) with K = {k} (one image per "
            f"light), got {tuple(images.shape)}"
        )
    shape = tuple(images.shape[1:])
    if is_concrete(lights):
        check_rig(np.asarray(lights, dtype=float))
    mask_flat = None
    if mask is not None:
        mask = boolean_mask(mask)
        if tuple(mask.shape) != shape:
            raise ValueError(f"solve: mask shape {tuple(mask.shape)} != image shape {shape}")
        mask_flat = mask.reshape(-1)
    imax_flat = None
    if imax is not None:
        imax_arr = jnp.asarray(imax, dtype)
        if imax_arr.ndim and imax_arr.shape != shape:
            raise ValueError(
                f"solve: imax must be a scalar or have the pixel shape {shape}, got "
                f"{tuple(imax_arr.shape)}"
            )
        if is_concrete(imax_arr):
            iv = np.asarray(imax_arr)
            if not np.all(np.isfinite(iv)) or np.any(iv <= 0):
                raise ValueError("solve: a given imax must be finite and > 0 everywhere")
        imax_flat = jnp.broadcast_to(imax_arr, shape).reshape(-1)
    return images, lights, shape, mask_flat, imax_flat, dtype
