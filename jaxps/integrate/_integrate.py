"""One entry point from a normal map (and optional mask) to a depth map."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._dct import poisson_dct
from ._fft import frankot_chellappa
from ._helpers import _check_mask, normals_to_gradients
from ._masked import masked_poisson

__all__ = ["integrate"]

_METHODS = ("auto", "fft", "dct", "masked")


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
        - ``"auto"`` (default): ``"masked"`` if a mask is given, else ``"dct"``.

      With ``"fft"``/``"dct"`` and a mask, the gradients outside the mask (and non-finite
      ones) are set to 0 and the gauge is a zero mean over the mask.
    - `weights`: per-pixel confidence, ``"masked"`` only.
    - `dx`, `dy`: pixel spacing. `min_nz`: clamp of $n_z$ (grazing normals).
    - `fill_value`: depth outside the mask.
    - `tol`, `max_steps`: CG settings of ``"masked"``.

    **Returns:** ``(H, W)`` depth, zero mean over the mask (or the image).
    """
    if method not in _METHODS:
        raise ValueError(f"integrate: method must be one of {_METHODS}, got {method!r}")
    normals = jnp.asarray(normals)
    if normals.ndim != 3 or normals.shape[-1] != 3:
        raise ValueError(f"integrate: normals must have shape (H, W, 3), got {normals.shape}")
    p, q = normals_to_gradients(normals, min_nz=min_nz)
    if method == "auto":
        method = "dct" if mask is None else "masked"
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
