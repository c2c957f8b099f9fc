r"""Distant point lights: constructors and validation.

A light is a unit vector $i_l$ pointing from the surface *towards* the light, in the viewer
frame of [`jaxps.geometry`][] (``+z`` to the camera). A rig of $K$ lights is an array of shape
``(K, 3)``. Angles in this module are in **degrees** (argument names end in ``_deg``).

Validation rule (used by ``render``, ``solve`` and the analysis functions): a rig must be a
finite real array of shape ``(K, 3)``, every row must have unit norm within ``atol`` (default
``1e-3``; rows are then re-normalised exactly) and lie strictly in the upper hemisphere
(zenith < 90°, i.e. $i_z > 0$). ``validate(..., normalize=True)`` instead accepts any non-zero
rows and scales them to unit length (use it for light files that store un-normalised vectors).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .geometry import angles_from_unit

__all__ = ["from_angles", "ring", "dome", "validate", "to_angles", "is_concrete"]


def is_concrete(x) -> bool:
    """True when ``x`` holds concrete values (not a tracer under jit/vmap/grad). A type
    check: converting the value to test it would copy (and wait for) device arrays."""
    return not isinstance(x, jax.core.Tracer)


def from_angles(zenith_deg: ArrayLike, azimuth_deg: ArrayLike) -> Float[Array, "K 3"]:
    r"""Unit lights from zenith and azimuth in **degrees**.

    $i = (\sin\theta\cos\phi, \sin\theta\sin\phi, \cos\theta)$. The two arguments broadcast
    together; the result is flattened to ``(K, 3)`` with ``K`` the broadcast size (a pair of
    scalars gives ``(1, 3)``).

    **Raises** ``ValueError`` for non-finite angles or a zenith outside ``[0, 90)`` degrees.

    ```python
    >>> import jaxps
    >>> jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0]).shape
    (3, 3)

    ```
    """
    zen = np.asarray(zenith_deg, dtype=float)
    azi = np.asarray(azimuth_deg, dtype=float)
    try:
        zen, azi = np.broadcast_arrays(zen, azi)
    except ValueError as e:
        raise ValueError(
            f"from_angles: zenith_deg shape {zen.shape} and azimuth_deg shape {azi.shape} do "
            "not broadcast together"
        ) from e
    if not (np.all(np.isfinite(zen)) and np.all(np.isfinite(azi))):
        raise ValueError("from_angles: zenith_deg and azimuth_deg must be finite (got NaN/inf)")
    if np.any(zen < 0) or np.any(zen >= 90):
        bad = zen[(zen < 0) | (zen >= 90)].ravel()[:3]
        raise ValueError(
            f"from_angles: light zenith must lie in [0, 90) degrees (the light must be above "
            f"the surface, facing the camera side); got {bad.tolist()}"
        )
    # Computed in NumPy float64 (the angles are concrete here), then converted: no per-shape
    # compilation of eager JAX ops, and correctly rounded in float32 too.
    z, a = np.deg2rad(zen.ravel()), np.deg2rad(azi.ravel())
    unit = np.stack([np.sin(z) * np.cos(a), np.sin(z) * np.sin(a), np.cos(z)], axis=-1)
    return jnp.asarray(unit, dtype=jnp.result_type(float))


def ring(k: int, zenith_deg: float, azimuth0_deg: float = 0.0) -> Float[Array, "k 3"]:
    r"""``k`` lights at one zenith, evenly spaced in azimuth: $\phi_j = \phi_0 + 360° j/k$.

    This is the rig of Theorem 7.1 (``k = 2m`` lights m-illuminate every visible normal).
    """
    if int(k) != k or k < 1:
        raise ValueError(f"ring: k must be a positive integer, got {k!r}")
    az = azimuth0_deg + 360.0 * np.arange(int(k)) / int(k)
    return from_angles(zenith_deg, az)


def dome(k: int, max_zenith_deg: float = 50.0) -> Float[Array, "k 3"]:
    r"""``k`` lights spread evenly over the cap of zenith ≤ ``max_zenith_deg``: a
    DiLiGenT-like light dome (DiLiGenT: 96 lights, zenith up to about 50°).

    Fibonacci (golden-angle) spiral on the cap: light $j$ has
    $\cos\theta_j = 1 - \frac{j + 1/2}{k}(1 - \cos\theta_{\max})$ (equal cap area per light)
    and azimuth $\phi_j = j \cdot 180°(3 - \sqrt 5)$.
    """
    if int(k) != k or k < 1:
        raise ValueError(f"dome: k must be a positive integer, got {k!r}")
    if not 0.0 < float(max_zenith_deg) < 90.0:
        raise ValueError(f"dome: max_zenith_deg must lie in (0, 90), got {max_zenith_deg!r}")
    j = np.arange(int(k)) + 0.5
    cos_t = 1.0 - j / int(k) * (1.0 - np.cos(np.deg2rad(max_zenith_deg)))
    az = np.rad2deg(np.arange(int(k)) * np.pi * (3.0 - np.sqrt(5.0)))
    return from_angles(np.rad2deg(np.arccos(cos_t)), az)


def to_angles(lights: Float[Array, "K 3"]) -> tuple[Array, Array]:
    """Zenith and azimuth of each light, in **degrees** (azimuth in ``(-180, 180]``)."""
    # angles_from_unit reports azimuth 0 at the pole; a bare atan2 gives NaN on XLA:CPU
    # for (flushed) denormal x and y components.
    zen, azi = angles_from_unit(jnp.asarray(lights))
    return jnp.degrees(zen), jnp.degrees(azi)


def validate(
    lights: ArrayLike,
    *,
    min_lights: int = 1,
    normalize: bool = False,
    atol: float = 1e-3,
    name: str = "lights",
) -> Float[Array, "K 3"]:
    """Check a light rig and return it as a ``(K, 3)`` array of exact unit vectors.

    **Arguments:**

    - ``lights``: array-like of shape ``(K, 3)`` (a single ``(3,)`` light is accepted as K=1).
    - ``min_lights``: the least ``K`` accepted (the solver needs 3).
    - ``normalize``: if True, any non-zero row is scaled to unit norm; if False (default),
      rows must already be unit within ``atol`` and are only re-normalised exactly.
    - ``name``: the argument name used in error messages.

    **Raises** ``ValueError`` naming what is wrong and how to fix it. Under ``jit`` (tracer
    input) the value checks are skipped and only shapes are checked.
    """
    arr = jnp.asarray(lights)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[-1] != 3:
        raise ValueError(
            f"{name} must have shape (K, 3) (one unit vector per light); got shape "
            f"{tuple(arr.shape)}"
        )
    k = arr.shape[0]
    if k < min_lights:
        raise ValueError(
            f"{name}: need at least {min_lights} light(s), got K={k}"
            + (
                " (photometric stereo needs three lights for the two normal angles and I_max)"
                if min_lights >= 3
                else ""
            )
        )
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    if not is_concrete(arr):
        return arr
    a = np.asarray(arr, dtype=float)
    if not np.all(np.isfinite(a)):
        rows = np.where(~np.all(np.isfinite(a), axis=1))[0][:5]
        raise ValueError(f"{name}: rows {rows.tolist()} contain NaN or inf")
    norms = np.linalg.norm(a, axis=1)
    if normalize:
        if np.any(norms == 0):
            rows = np.where(norms == 0)[0][:5]
            raise ValueError(f"{name}: rows {rows.tolist()} are zero vectors; cannot normalise")
    else:
        bad = np.abs(norms - 1.0) > atol
        if np.any(bad):
            rows = np.where(bad)[0][:5]
            raise ValueError(
                f"{name}: rows {rows.tolist()} are not unit vectors (norms "
                f"{np.round(norms[rows], 6).tolist()}, tolerance {atol}); pass unit directions "
                "or call jaxps.lights.validate(lights, normalize=True) to rescale them"
            )
    unit = a / np.where(norms == 0, 1.0, norms)[:, None]
    if np.any(unit[:, 2] <= 0):
        rows = np.where(unit[:, 2] <= 0)[0][:5]
        zen = np.degrees(np.arccos(np.clip(unit[rows, 2], -1, 1)))
        raise ValueError(
            f"{name}: rows {rows.tolist()} have zenith >= 90 degrees ({np.round(zen, 3).tolist()}"
            "); lights must be in the upper hemisphere (z > 0, towards the camera)"
        )
    return jnp.asarray(unit, dtype=arr.dtype)
