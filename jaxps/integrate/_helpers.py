r"""Gradient/normal conversions and input checks shared by the integrators.

Conventions (SPEC §1): arrays are indexed ``[row, col]``; $x$ grows with the column, $y$
grows *up* (against the row index), $z$ points to the camera, so

$$p = \frac{\partial z}{\partial x} = \frac{1}{\Delta x}\frac{\partial z}{\partial c},
\qquad q = \frac{\partial z}{\partial y} = -\frac{1}{\Delta y}\frac{\partial z}{\partial r},
\qquad n = \frac{(-p, -q, 1)}{\sqrt{1 + p^2 + q^2}}$$

($r$ the row, $c$ the column index).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float

from ..geometry import gradient_from_normal, normal_from_gradient

__all__ = ["normals_to_gradients", "depth_to_gradients", "depth_to_normals"]


def _float_dtype(*xs) -> np.dtype:
    """Result float dtype of the inputs (float32 unless x64 is on and an input is float64)."""
    return jnp.result_type(*[jnp.asarray(x).dtype for x in xs], jnp.float32)


def _check_field(name: str, p, q) -> tuple[Array, Array]:
    """Validate a gradient pair: real, 2-D, same shape, at least 2×2. Returns float arrays."""
    p = jnp.asarray(p)
    q = jnp.asarray(q)
    if p.ndim != 2 or q.ndim != 2:
        raise ValueError(
            f"{name}: p and q must be 2-D (H, W) arrays, got shapes {p.shape}, {q.shape}"
        )
    if p.shape != q.shape:
        raise ValueError(f"{name}: p and q must have the same shape, got {p.shape} and {q.shape}")
    if p.shape[0] < 2 or p.shape[1] < 2:
        raise ValueError(f"{name}: the grid must be at least 2×2, got {p.shape}")
    if jnp.iscomplexobj(p) or jnp.iscomplexobj(q):
        raise ValueError(f"{name}: p and q must be real")
    dt = _float_dtype(p, q)
    return p.astype(dt), q.astype(dt)


def _check_spacing(name: str, dx, dy) -> None:
    """Raise for a concrete non-positive or non-finite pixel spacing (traced values pass)."""
    for label, v in (("dx", dx), ("dy", dy)):
        try:
            val = np.asarray(v, dtype=float)
        except Exception:  # a tracer: cannot check, trust the caller
            continue
        if val.shape != () or not np.isfinite(val) or val <= 0:
            raise ValueError(f"{name}: {label} must be a positive finite scalar, got {v!r}")


def _check_mask(name: str, mask, shape) -> Array:
    mask = jnp.asarray(mask)
    if mask.shape != tuple(shape):
        raise ValueError(f"{name}: mask shape {mask.shape} does not match the grid {tuple(shape)}")
    return mask.astype(bool)


def normals_to_gradients(
    normals: Float[ArrayLike, "H W 3"], min_nz: float = 1e-3
) -> tuple[Float[Array, "H W"], Float[Array, "H W"]]:
    r"""Surface gradients $p = -n_x/n_z$, $q = -n_y/n_z$ of a normal map.

    Thin wrapper of [`jaxps.geometry.gradient_from_normal`][]: $n_z$ is clamped below at
    ``min_nz`` so that grazing (or zero, e.g. outside an object mask) normals give large but
    finite slopes. Normals need not be unit: only ratios enter. NaN normals give NaN
    gradients (the masked integrator ignores them outside its mask).

    **Arguments:**

    - `normals`: array of shape ``(H, W, 3)`` (any leading shape works).
    - `min_nz`: positive lower bound applied to $n_z$.

    **Returns:** ``(p, q)``, each of shape ``(H, W)``, in depth units per unit of $x$/$y$
    (per pixel if the normals came from a pixel grid with unit spacing).
    """
    normals = jnp.asarray(normals)
    if normals.shape[-1:] != (3,):
        raise ValueError(
            f"normals_to_gradients: normals must end in an axis of 3, got {normals.shape}"
        )
    if not (isinstance(min_nz, (int, float)) and min_nz > 0):
        raise ValueError(f"normals_to_gradients: min_nz must be a positive number, got {min_nz!r}")
    return gradient_from_normal(normals, min_nz=min_nz)


def _one_axis_gradient(z: Array, valid: Array, axis: int) -> Array:
    r"""$\partial z/\partial\,$index along ``axis``: central where both neighbours are valid,
    one-sided where one is, 0 where none (outside the array counts as invalid)."""
    n = z.shape[axis]
    pad = [(0, 0)] * z.ndim
    pad[axis] = (1, 1)
    zpad = jnp.pad(z, pad)
    vpad = jnp.pad(valid, pad)  # pads with False
    zp = lax.slice_in_dim(zpad, 2, n + 2, axis=axis)
    zm = lax.slice_in_dim(zpad, 0, n, axis=axis)
    vp = lax.slice_in_dim(vpad, 2, n + 2, axis=axis) & valid
    vm = lax.slice_in_dim(vpad, 0, n, axis=axis) & valid
    both = 0.5 * (zp - zm)
    return jnp.where(vp & vm, both, jnp.where(vp, zp - z, jnp.where(vm, z - zm, 0.0)))


def depth_to_gradients(
    depth: Float[ArrayLike, "H W"],
    mask: Bool[ArrayLike, "H W"] | None = None,
    *,
    dx: float = 1.0,
    dy: float = 1.0,
) -> tuple[Float[Array, "H W"], Float[Array, "H W"]]:
    r"""Gradients of a depth map by finite differences, in the SPEC §1 frame.

    $p = (z_{r,c+1} - z_{r,c-1}) / (2\Delta x)$ and
    $q = -(z_{r+1,c} - z_{r-1,c}) / (2\Delta y)$ (the minus sign because $y$ points up, against
    the row index). Where a neighbour is missing (image border, or outside ``mask``) the
    one-sided difference is used; a pixel with no valid neighbour along an axis gets 0.
    Outside ``mask`` both gradients are 0. Non-finite depths count as outside the mask.

    **Arguments:**

    - `depth`: ``(H, W)`` depth map, $z$ towards the camera.
    - `mask`: optional ``(H, W)`` boolean array of valid pixels.
    - `dx`, `dy`: pixel spacing along $x$ (columns) and $y$ (rows).

    **Returns:** ``(p, q)`` of shape ``(H, W)``.
    """
    depth = jnp.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth_to_gradients: depth must be 2-D (H, W), got shape {depth.shape}")
    _check_spacing("depth_to_gradients", dx, dy)
    depth = depth.astype(_float_dtype(depth))
    valid = jnp.isfinite(depth)
    if mask is not None:
        valid = valid & _check_mask("depth_to_gradients", mask, depth.shape)
    z = jnp.where(valid, depth, 0.0)
    p = _one_axis_gradient(z, valid, axis=1) / dx
    q = -_one_axis_gradient(z, valid, axis=0) / dy
    return jnp.where(valid, p, 0.0), jnp.where(valid, q, 0.0)


def depth_to_normals(
    depth: Float[ArrayLike, "H W"],
    mask: Bool[ArrayLike, "H W"] | None = None,
    *,
    dx: float = 1.0,
    dy: float = 1.0,
) -> Float[Array, "H W 3"]:
    r"""Unit normals $n = (-p, -q, 1)/\sqrt{1+p^2+q^2}$ of a depth map.

    The gradients are those of [`jaxps.integrate.depth_to_gradients`][] (central differences,
    one-sided at borders and mask edges). Outside ``mask`` (and at non-finite depths) the
    normal is the zero vector, as in [`jaxps.surfaces.Surface`][].

    **Returns:** array of shape ``(H, W, 3)``.
    """
    depth = jnp.asarray(depth)
    p, q = depth_to_gradients(depth, mask, dx=dx, dy=dy)
    valid = jnp.isfinite(depth)
    if mask is not None:
        valid = valid & jnp.asarray(mask, bool)
    return jnp.where(valid[..., None], normal_from_gradient(p, q), 0.0)
