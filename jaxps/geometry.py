r"""Geometry of the viewer frame (SPEC §1, paper §II).

Conventions, fixed for the whole library:

* Orthographic camera looking down $-z$; the **view vector** is $r = (0, 0, 1)$.
* Image arrays are indexed ``[row, col]``. $x$ grows with the column (to the right), $y$ grows
  *up* (against the row index), $z$ points to the camera. The frame is right-handed.
* A unit vector from zenith $\theta$ (from $+z$) and azimuth $\phi$ (from $+x$,
  counter-clockwise): $u(\theta, \phi) = (\sin\theta\cos\phi, \sin\theta\sin\phi, \cos\theta)$.
* Surface gradients $p = \partial z/\partial x$, $q = \partial z/\partial y$ and the normal
  $n = (-p, -q, 1) / \sqrt{1 + p^2 + q^2}$.
* The specular (half-way) direction of light $i$ is $n_s = (i + r)/\lVert i + r\rVert$; it has
  zenith $\theta_i/2$ and the light's azimuth.

Angles are in **radians** in this module (argument names ``theta``/``phi``); the light
constructors in [`jaxps.lights`][] take degrees (argument names ``*_deg``).
All functions work on a single vector or broadcast over leading axes, and are jit/vmap/grad
compatible with finite gradients everywhere, including the pole $\theta = 0$.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "VIEW",
    "dot3",
    "unit_from_angles",
    "angles_from_unit",
    "normal_from_gradient",
    "gradient_from_normal",
    "specular_direction",
    "principal_plane_normal",
    "angular_error_deg",
    "safe_norm",
]

#: The view vector r = (0, 0, 1) of the orthographic camera (SPEC §1).
VIEW = (0.0, 0.0, 1.0)


def dot3(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Dot product over the last axis of length 3, written out as ``a0*b0 + a1*b1 + a2*b2``.

    Unlike ``jnp.dot`` (a ``dot_general``, which XLA:CPU emits as a separate library call
    under ``vmap``), this is elementwise and fuses with the surrounding computation.
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def safe_norm(x: Float[Array, "... d"], axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm with a finite (zero) gradient at ``x = 0``.

    Uses the double-``where`` trick so that ``grad`` of the norm at the origin is 0, not NaN.
    """
    x = jnp.asarray(x)
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def unit_from_angles(theta: ArrayLike, phi: ArrayLike) -> Float[Array, "... 3"]:
    r"""Unit vector $u(\theta, \phi) = (\sin\theta\cos\phi, \sin\theta\sin\phi, \cos\theta)$.

    **Arguments:** ``theta`` zenith and ``phi`` azimuth, in radians, broadcast together.

    **Returns:** array of shape ``broadcast(theta, phi).shape + (3,)``.
    """
    theta, phi = jnp.broadcast_arrays(jnp.asarray(theta), jnp.asarray(phi))
    st = jnp.sin(theta)
    return jnp.stack([st * jnp.cos(phi), st * jnp.sin(phi), jnp.cos(theta)], axis=-1)


def angles_from_unit(v: Float[Array, "... 3"]) -> tuple[Array, Array]:
    r"""Zenith and azimuth (radians) of vectors ``v`` (need not be unit).

    $\theta = \operatorname{atan2}(\lVert v_{xy}\rVert, v_z)$, $\phi = \operatorname{atan2}(v_y, v_x)$;
    at the pole the azimuth is reported as 0.
    """
    v = jnp.asarray(v)
    rho = safe_norm(v[..., :2])
    theta = jnp.arctan2(rho, v[..., 2])
    at_pole = rho == 0
    phi = jnp.where(
        at_pole, 0.0, jnp.arctan2(v[..., 1], jnp.where(at_pole, 1.0, v[..., 0]))
    )
    return theta, phi


def normal_from_gradient(p: ArrayLike, q: ArrayLike) -> Float[Array, "... 3"]:
    r"""Unit normal $n = (-p, -q, 1)/\sqrt{1 + p^2 + q^2}$ from gradients $p = z_x$, $q = z_y$.

    Shapes: ``p``, ``q`` broadcast to ``S``; returns ``S + (3,)``.
    """
    p, q = jnp.broadcast_arrays(jnp.asarray(p), jnp.asarray(q))
    inv = 1.0 / jnp.sqrt(1.0 + p * p + q * q)
    return jnp.stack([-p * inv, -q * inv, inv], axis=-1)


def gradient_from_normal(
    n: Float[Array, "... 3"], min_nz: float = 1e-3
) -> tuple[Array, Array]:
    r"""Gradients $p = -n_x/n_z$, $q = -n_y/n_z$ of normals ``n`` (shape ``S + (3,)``).

    $n_z$ is clamped below at ``min_nz`` (> 0) so that grazing normals give large but finite
    slopes instead of infinities. Returns ``(p, q)``, each of shape ``S``.
    """
    n = jnp.asarray(n)
    nz = jnp.maximum(n[..., 2], min_nz)
    return -n[..., 0] / nz, -n[..., 1] / nz


def specular_direction(
    light: Float[Array, "... 3"], view: Float[Array, "... 3"] | None = None
) -> Float[Array, "... 3"]:
    r"""Half-way direction $n_s = (i + r)/\lVert i + r\rVert$ (paper §II, eq. 5).

    For the default view $r = (0,0,1)$ and a light of zenith $\theta_i$, $n_s$ has zenith
    $\theta_i/2$ and the light's azimuth. Well defined for every light in the upper hemisphere.
    """
    light = jnp.asarray(light)
    light, r = jnp.broadcast_arrays(
        light, jnp.asarray(VIEW if view is None else view, dtype=light.dtype)
    )
    h = light + r
    return h / jnp.linalg.norm(h, axis=-1, keepdims=True)


def principal_plane_normal(
    light: Float[Array, "... 3"], view: Float[Array, "... 3"] | None = None
) -> Float[Array, "... 3"]:
    r"""Unit normal of the principal plane of ``light`` (the plane spanned by $i$ and $r$).

    Returns $(r \times i)/\lVert r\times i\rVert$; for a light on the view axis the plane is
    not defined and the zero vector is returned.
    """
    light = jnp.asarray(light)
    r = jnp.broadcast_to(jnp.asarray(VIEW if view is None else view, dtype=light.dtype), light.shape)
    c = jnp.cross(r, light)
    nrm = safe_norm(c, keepdims=True)
    return jnp.where(nrm > 0, c / jnp.where(nrm > 0, nrm, 1.0), 0.0)


def angular_error_deg(
    a: Float[Array, "... 3"], b: Float[Array, "... 3"]
) -> Float[Array, "..."]:
    r"""Angle in **degrees** between vectors ``a`` and ``b`` (broadcast over leading axes).

    Uses $\operatorname{atan2}(\lVert a\times b\rVert, a\cdot b)$, accurate for tiny angles
    (unlike ``arccos`` of the dot product).
    """
    a, b = jnp.broadcast_arrays(jnp.asarray(a), jnp.asarray(b))
    cross = safe_norm(jnp.cross(a, b))
    dot = jnp.sum(a * b, axis=-1)
    return jnp.degrees(jnp.arctan2(cross, dot))
