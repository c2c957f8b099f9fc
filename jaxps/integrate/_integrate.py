"""One entry point from a normal map (and optional mask) to a depth map, for any camera."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ..camera import Camera
from ._bilateral import bilateral
from ._dct import poisson_dct
from ._fft import frankot_chellappa
from ._helpers import _check_mask, normals_to_gradients
from ._masked import masked_poisson
from ._perspective import _check_camera, perspective_poisson

__all__ = ["integrate"]

_METHODS = ("auto", "fft", "dct", "masked", "perspective", "bilateral")
_ORTHOGRAPHIC = ("fft", "dct", "masked")


def _check_facing(normals, mask) -> None:
    """Concrete normals inside the mask must face the camera (n_z > 0): a normal with
    n_z <= 0 and a non-zero tilt has no finite surface gradient (it used to be clamped into a
    slope of ~1000 and integrated into depths of thousands without a word). Zero vectors
    (unsolved pixels) are allowed: their gradient is taken as 0."""
    import numpy as np

    from ..lights import is_concrete

    if not is_concrete(normals) or (mask is not None and not is_concrete(mask)):
        return
    n = np.asarray(normals)
    inside = np.ones(n.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if inside.shape != n.shape[:2]:
        return  # the mask check below names the mismatch
    with np.errstate(invalid="ignore"):
        tilted = np.hypot(n[..., 0], n[..., 1]) > 0
        bad = inside & np.all(np.isfinite(n), axis=-1) & tilted & (n[..., 2] <= 0)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(
            f"integrate: {int(bad.sum())} normals inside the mask face away from the camera "
            f"(n_z <= 0; first at row {r}, column {c}: {n[r, c].tolist()}), which no surface "
            "z(x, y) seen by the camera has; flip them (n -> -n if the sign is wrong) or leave "
            "them out of the mask"
        )


def integrate(
    normals: Float[ArrayLike, "H W 3"],
    mask: Bool[ArrayLike, "H W"] | None = None,
    method: str = "auto",
    *,
    weights: Float[ArrayLike, "H W"] | None = None,
    dx: float = 1.0,
    dy: float = 1.0,
    min_nz: float = 1e-3,
    fill_value: float = 0.0,
    tol: float | None = None,
    max_steps: int = 2000,
    camera: Camera | None = None,
    mean_depth: float | None = None,
    depth_at: tuple[int, int, float] | None = None,
    k: float = 2.0,
    iterations: int = 100,
) -> Float[Array, "H W"]:
    r"""Depth map from a normal map: $p = -n_x/n_z$, $q = -n_y/n_z$, then one integrator.

    **Arguments:**

    - `normals`: ``(H, W, 3)`` normals in the SPEC §1 frame (need not be unit; NaN allowed
      outside ``mask``).
    - `mask`: optional ``(H, W)`` boolean object mask.
    - `method`:
        - ``"fft"``: [`jaxps.integrate.frankot_chellappa`][] (periodic; for periodic data);
        - ``"dct"``: [`jaxps.integrate.poisson_dct`][] (rectangle, Neumann boundary);
        - ``"masked"``: [`jaxps.integrate.masked_poisson`][] (only the mask's pixels);
        - ``"perspective"``: [`jaxps.integrate.perspective_poisson`][] (log-depth least
          squares; needs a perspective `camera`);
        - ``"bilateral"``: [`jaxps.integrate.bilateral`][] (discontinuity-preserving, BiNI;
          either camera);
        - ``"auto"`` (default): ``"perspective"`` for a perspective camera; otherwise
          ``"masked"`` if a mask is given, else ``"dct"``.

        ``"fft"``, ``"dct"`` and ``"masked"`` are orthographic: with a perspective camera they
        raise (their heights would be distorted). With ``"fft"``/``"dct"`` and a mask, the
        gradients outside the mask (and non-finite ones) are set to 0 and the gauge is a zero
        mean over the mask.

    - `weights`: per-pixel confidence, ``"masked"`` and ``"perspective"`` only.
    - `dx`, `dy`: pixel spacing without a camera (default 1); with a `camera` leave them at 1
      (an orthographic camera carries its own, `Camera.orthographic(dx, dy)`). `min_nz`:
      clamp of $n_z$ (grazing normals; of $s$ for ``"perspective"``).
    - `fill_value`: depth outside the mask.
    - `tol`, `max_steps`: CG settings of ``"masked"``/``"perspective"``/``"bilateral"``
      (per solve).
    - `camera`: [`jaxps.Camera`][]; ``None`` (default) is orthographic.
    - `mean_depth`, `depth_at`: the scale of a perspective depth (default: mean depth 1), see
      [`jaxps.integrate.perspective_poisson`][].
    - `k`, `iterations`: stiffness and number of solves of ``"bilateral"``.

    **Returns:** ``(H, W)``: orthographic, a height (towards the camera) with zero mean over
    the mask (or the image); perspective, the depth $d > 0$ along the optical axis.
    """
    if method not in _METHODS:
        raise ValueError(f"integrate: method must be one of {_METHODS}, got {method!r}")
    normals = jnp.asarray(normals)
    if normals.ndim != 3 or normals.shape[-1] != 3:
        raise ValueError(f"integrate: normals must have shape (H, W, 3), got {normals.shape}")
    _check_facing(normals, mask)
    if camera is None:
        is_perspective = False
    else:
        camera = _check_camera("integrate", camera)
        is_perspective = camera.is_perspective
        if (dx, dy) != (1.0, 1.0):
            raise ValueError(
                "integrate: with a camera the pixel spacing comes from it; pass "
                "camera=Camera.orthographic(dx, dy), or dx, dy without a camera"
            )
        if not is_perspective:
            dx, dy = 1.0 / camera.fx, 1.0 / camera.fy
    if method == "auto":
        if is_perspective:
            method = "perspective"
        else:
            method = "dct" if mask is None else "masked"
    if is_perspective and method in _ORTHOGRAPHIC:
        raise ValueError(
            f"integrate: method {method!r} is orthographic and the camera is perspective; use "
            "method='perspective' or 'bilateral' (or 'auto')"
        )
    if method == "perspective" and not is_perspective:
        raise ValueError(
            "integrate: method='perspective' needs a perspective camera "
            "(camera=jaxps.Camera.perspective(K))"
        )
    if (mean_depth is not None or depth_at is not None) and not is_perspective:
        raise ValueError("integrate: mean_depth and depth_at need a perspective camera")
    if method == "perspective":
        return perspective_poisson(
            normals, mask, camera, mean_depth=mean_depth, depth_at=depth_at, weights=weights,
            min_nz=min_nz, tol=tol, max_steps=max_steps, fill_value=fill_value,
        )
    if method == "bilateral":
        if weights is not None:
            raise ValueError("integrate: weights are not used by method='bilateral'")
        if camera is None:
            camera = Camera.orthographic(dx, dy)
        return bilateral(
            normals, mask, camera, k=k, iterations=iterations, mean_depth=mean_depth,
            depth_at=depth_at, tol=tol, max_steps=max_steps, fill_value=fill_value,
        )
    p, q = normals_to_gradients(normals, min_nz=min_nz)
    if method == "masked":
        m = jnp.ones(p.shape, bool) if mask is None else mask
        return masked_poisson(
            p, q, m, weights=weights, dx=dx, dy=dy, tol=tol, max_steps=max_steps,
            fill_value=fill_value,
        )
    if weights is not None:
        raise ValueError(f"integrate: weights are only used by method='masked', not {method!r}")
    valid = jnp.isfinite(p) & jnp.isfinite(q)
    if mask is not None:
        valid = valid & _check_mask("integrate", mask, p.shape)
    p = jnp.where(valid, p, 0.0)
    q = jnp.where(valid, q, 0.0)
    solver = frankot_chellappa if method == "fft" else poisson_dct
    z = solver(p, q, dx=dx, dy=dy)
    if mask is None:
        return z
    n = jnp.maximum(jnp.sum(valid), 1)
    z = z - jnp.sum(jnp.where(valid, z, 0.0)) / n
    return jnp.where(valid, z, fill_value)
