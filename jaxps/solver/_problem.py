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


def model_and_jacobian(rmap, lights, g):
    """``(R (K,), D (K, 2))`` with ``D = ∂R/∂g`` by forward mode (two JVPs)."""
    basis = jnp.eye(2, dtype=g.dtype)

    def push(t):
        return jax.jvp(lambda gg: model(rmap, lights, gg), (g,), (t,))

    r, d = jax.vmap(push, out_axes=(None, -1))(basis)
    return r, d


def model_and_partials(rmap, lights, g):
    """``(R, ∂R/∂p, ∂R/∂q)``, each ``(K,)``, by two forward-mode JVPs. (Separate JVPs
    rather than a vmap over the tangent basis: no ``(K, 2)`` intermediate, which XLA:CPU
    lays out badly under the pixel vmap.)"""

    def f(gg):
        return model(rmap, lights, gg)

    r, dp = jax.jvp(f, (g,), (jnp.array([1.0, 0.0], g.dtype),))
    _, dq = jax.jvp(f, (g,), (jnp.array([0.0, 1.0], g.dtype),))
    return r, dp, dq


def reduced_from_partials(r, dp, dq, images, sw, imax, s_min):
    """As [`reduced_quantities`][] from the partials; returns ``(s, cost, a, b, c, g0, g1)``."""
    rw = sw * r
    iw = sw * images
    dpw = sw * dp
    dqw = sw * dq
    if imax is None:
        rr = jnp.sum(rw * rw)
        ri = jnp.sum(rw * iw)
        pos = rr > 0
        rr_safe = jnp.where(pos, rr, 1.0)
        s = jnp.maximum(jnp.where(pos, ri / rr_safe, s_min), s_min)
        e = s * rw - iw
        inv_rr = jnp.where(pos, 1.0 / rr_safe, 0.0)
        cp = (s * jnp.sum(rw * dpw) + jnp.sum(e * dpw)) * inv_rr
        cq = (s * jnp.sum(rw * dqw) + jnp.sum(e * dqw)) * inv_rr
        jp = s * dpw - rw * cp
        jq = s * dqw - rw * cq
    else:
        s = imax
        e = s * rw - iw
        jp = s * dpw
        jq = s * dqw
    return (
        s,
        0.5 * jnp.sum(e * e),
        jnp.sum(jp * jp),
        jnp.sum(jp * jq),
        jnp.sum(jq * jq),
        jnp.sum(jp * e),
        jnp.sum(jq * e),
    )


def reduced_quantities(r, d, images, sw, imax, s_min):
    """Residual, cost, JᵀJ (a, b, c) and Jᵀe of the (variable-projected) problem.

    ``r (K,)``, ``d (K, 2)`` model and Jacobian; ``images (K,)``; ``sw (K,)`` square-root
    weights; ``imax`` the known I_max or ``None`` for eq. (16). Returns
    ``(s, cost, (a, b, c), (g0, g1))``.
    """
    rw = sw * r
    iw = sw * images
    dw = sw[:, None] * d
    if imax is None:
        rr = jnp.sum(rw * rw)
        ri = jnp.sum(rw * iw)
        rr_safe = jnp.where(rr > 0, rr, 1.0)
        s = jnp.maximum(jnp.where(rr > 0, ri / rr_safe, s_min), s_min)
        e = s * rw - iw
        rd = rw @ dw  # (2,)
        ed = e @ dw  # (2,)
        cvec = jnp.where(rr > 0, (s * rd + ed) / rr_safe, 0.0)
        jac = s * dw - rw[:, None] * cvec[None, :]
    else:
        s = imax
        e = s * rw - iw
        jac = s * dw
    cost = 0.5 * jnp.sum(e * e)
    a = jnp.sum(jac[:, 0] * jac[:, 0])
    b = jnp.sum(jac[:, 0] * jac[:, 1])
    c = jnp.sum(jac[:, 1] * jac[:, 1])
    gvec = jac.T @ e
    return s, cost, (a, b, c), gvec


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
