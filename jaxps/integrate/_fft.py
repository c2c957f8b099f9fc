r"""Frankot–Chellappa: least-squares projection of a gradient field onto integrable surfaces
in the Fourier basis (periodic boundary).

With $z(x, y) = \sum_\omega Z(\omega)\,e^{i(\omega_x x + \omega_y y)}$ the gradients are
$P = i\omega_x Z$ and $Q = i\omega_y Z$, and the closest integrable field in the least-squares
sense has

$$Z(\omega) = \frac{-i\omega_x P(\omega) - i\omega_y Q(\omega)}{\omega_x^2 + \omega_y^2},
\qquad Z(0) = 0 .$$

Frequencies follow SPEC §1: $\omega_x = 2\pi k_c/(W\Delta x)$ along columns and, because $y$
grows *up* (against the row index), $\omega_y = -2\pi k_r/(H\Delta y)$ for the row frequency
$k_r/H$ of ``numpy.fft.fftfreq``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._helpers import _check_field, _check_spacing, normals_to_gradients

__all__ = ["frankot_chellappa", "frankot_chellappa_normals"]


@jax.jit
def _fc(p, q, dx, dy):
    h, w = p.shape
    dt = p.dtype
    wx = (2.0 * np.pi / dx) * jnp.asarray(np.fft.rfftfreq(w), dt)[None, :]
    wy = (-2.0 * np.pi / dy) * jnp.asarray(np.fft.fftfreq(h), dt)[:, None]
    P = jnp.fft.rfft2(p)
    Q = jnp.fft.rfft2(q)
    den = wx * wx + wy * wy
    den = den.at[0, 0].set(1.0)
    # (-i wx P - i wy Q) / den, written as a real-coefficient multiply of -i(wx P + wy Q).
    num = wx * P + wy * Q
    Z = (-1j * num) / den
    Z = Z.at[0, 0].set(0.0)
    return jnp.fft.irfft2(Z, s=(h, w))


def frankot_chellappa(
    p: Float[ArrayLike, "H W"],
    q: Float[ArrayLike, "H W"],
    *,
    dx: float = 1.0,
    dy: float = 1.0,
) -> Float[Array, "H W"]:
    r"""Depth from gradients by the Frankot–Chellappa FFT projection (periodic boundary).

    $$\hat z = \mathcal F^{-1}\Big[\frac{-i\omega_x\,\mathcal F[p] - i\omega_y\,\mathcal F[q]}
    {\omega_x^2 + \omega_y^2}\Big],\qquad \hat Z(0) = 0,$$

    with $\omega_x = 2\pi k_c/(W\Delta x)$ and $\omega_y = -2\pi k_r/(H\Delta y)$ (the minus
    because $y$ points up, SPEC §1). This is the least-squares integrable surface for a
    *periodic* field: exact to float precision on periodic, band-limited input (no content at
    the Nyquist frequency), but a non-periodic surface gets wrap-around errors at the border;
    use [`jaxps.integrate.poisson_dct`][] there. Computed with ``rfft2``/``irfft2``.

    Conventions (SPEC §1): $p = \partial z/\partial x$ along columns (x grows with the column),
    $q = \partial z/\partial y$ with $y$ pointing up, against the row index. Inputs must be
    finite.

    **Arguments:**

    - `p`, `q`: ``(H, W)`` gradients, ``H, W >= 2``.
    - `dx`, `dy`: pixel spacing along $x$ and $y$.

    **Returns:** ``(H, W)`` depth with zero mean (the unknown constant). Linear in ``p, q``
    and differentiable.

    **References:** R. T. Frankot, R. Chellappa, "A method for enforcing integrability in shape
    from shading algorithms", IEEE TPAMI 10(4):439–451, 1988.
    """
    p, q = _check_field("frankot_chellappa", p, q)
    _check_spacing("frankot_chellappa", dx, dy)
    return _fc(p, q, jnp.asarray(dx, p.dtype), jnp.asarray(dy, p.dtype))


def frankot_chellappa_normals(
    normals: Float[ArrayLike, "H W 3"],
    *,
    dx: float = 1.0,
    dy: float = 1.0,
    min_nz: float = 1e-3,
) -> Float[Array, "H W"]:
    r"""[`jaxps.integrate.frankot_chellappa`][] of the gradients of a normal map.

    $p = -n_x/n_z$, $q = -n_y/n_z$ with $n_z$ clamped at ``min_nz`` (see
    [`jaxps.integrate.normals_to_gradients`][]). Non-finite normals are replaced by
    $(0, 0, 1)$ (zero slope) first, since the FFT would spread a NaN over the whole image.

    **Returns:** ``(H, W)`` zero-mean depth.
    """
    normals = jnp.asarray(normals)
    if normals.ndim != 3 or normals.shape[-1] != 3:
        raise ValueError(
            f"frankot_chellappa_normals: normals must have shape (H, W, 3), got {normals.shape}"
        )
    p, q = normals_to_gradients(normals, min_nz=min_nz)
    ok = jnp.isfinite(p) & jnp.isfinite(q)
    return frankot_chellappa(jnp.where(ok, p, 0.0), jnp.where(ok, q, 0.0), dx=dx, dy=dy)
