r"""The per-pixel photometric-stereo problem, written for one pixel (vmapped by the callers).

Unknowns: the surface gradient $g = (p, q)$, which parametrises every visible normal without
a pole, $n(g) = (-p, -q, 1)/\sqrt{1 + p^2 + q^2}$, and for the unnormalized equation (16)
the illuminant strength $s = I_{\max} > 0$.

Weighted residuals with usable-observation weights $w_l \in \{0, 1\}$:

$$e_l = \sqrt{w_l}\,(s\,R(i_l, n(g)) - I_l),\qquad C = \tfrac12 \textstyle\sum_l e_l^2 .$$

For eq. (16) $s$ is eliminated in closed form (variable projection, Golub & Pereyra 1973):
$s^*(g) = \sum w R I / \sum w R^2$, clipped to stay positive; the reduced residual
$e(g) = s^* R - I$ has the exact Jacobian

$$J = s^* D - R\,c^\top,\qquad c = (s^* R^\top D + e^\top D)/R^\top R,$$

with $D = \partial R/\partial g$ (all weighted). For eq. (17) $s$ is the given $I_{\max}$ and
$J = s D$.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def normal_of(g):
    """Unit normal of gradient ``g = (p, q)``: ``(-p, -q, 1)/sqrt(1 + p² + q²)``."""
    p, q = g[0], g[1]
    inv = jax.lax.rsqrt(1.0 + p * p + q * q)
    return jnp.stack([-p * inv, -q * inv, inv])


def model(rmap, lights, g):
    """$R(i_l, n(g))$ for all lights: ``(K,)``."""
    n = normal_of(g)
    return jax.vmap(lambda light: rmap(light, n))(lights)


def full_cost(x, rmap, lights, images, sw, imax):
    """$C$ as a function of all unknowns ``x``: ``(p, q, s)`` for eq. (16) (``imax is None``),
    ``(p, q)`` for eq. (17). Used by the implicit-function-theorem backward pass and the
    library backends."""
    g = x[:2]
    s = x[2] if imax is None else imax
    e = sw * (s * model(rmap, lights, g) - images)
    return 0.5 * jnp.sum(e * e)


def residuals(x, rmap, lights, images, sw, imax):
    """Weighted residual vector ``(K,)`` as a function of the unknowns ``x`` (see full_cost)."""
    g = x[:2]
    s = x[2] if imax is None else imax
    return sw * (s * model(rmap, lights, g) - images)
