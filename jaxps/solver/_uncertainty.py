r"""Uncertainty and local identifiability from the Gauss–Newton approximation.

$\mathrm{Cov}(x) = \hat\sigma^2 (J^\top J)^{-1}$ for the unknowns $x = (p, q[, s])$, with
$\hat\sigma^2 = 2C/(n_{used} - d)$ (or ``noise_std``²). The normal's angular variance is
$\operatorname{tr}(J_n \mathrm{Cov}_g J_n^\top)$ with $J_n = \partial n/\partial g$, whose
Gram matrix is $[[1 + q^2, -pq], [-pq, 1 + p^2]]/(1 + p^2 + q^2)^2$. The identifiability is
the normalised determinant $\det(J^\top J)/\prod \mathrm{diag}$ in $[0, 1]$: near 0 the
local Jacobian $[R,\ \partial R/\partial p,\ \partial R/\partial q]$ is singular — Theorem
6.1's $J \approx 0$ (eq. 44).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._evaluate import full_gram
from ._lambertian import adjugate3_sym_entries
from ._problem import Problem


def gauss_newton_summary(a, b, c, d=None, e=None, f=None):
    r"""From the entries of the symmetric Gauss–Newton matrix ($[[a, b], [b, c]]$, or
    $[[a, b, d], [b, c, e], [d, e, f]]$ with the scale), each ``(N,)``: the $(p, q)$ block
    of its inverse ``(i00, i01, i11)``, the ``(s, s)`` entry ``i22`` (0 without the scale),
    and the normalised determinant in [0, 1]. Closed form (adjugate); singular matrices
    give a zero inverse."""
    tiny = jnp.finfo(a.dtype).tiny
    if d is None:
        det = a * c - b * b
        good = det > tiny
        inv_det = jnp.where(good, 1.0 / jnp.where(good, det, 1.0), 0.0)
        i00, i01, i11, i22 = c * inv_det, -b * inv_det, a * inv_det, jnp.zeros_like(a)
        prod_diag = jnp.maximum(a, tiny) * jnp.maximum(c, tiny)
    else:
        (c00, c01, _, c11, _, c22), det = adjugate3_sym_entries(a, b, d, c, e, f)
        good = det > tiny
        inv_det = jnp.where(good, 1.0 / jnp.where(good, det, 1.0), 0.0)
        i00, i01, i11, i22 = c00 * inv_det, c01 * inv_det, c11 * inv_det, c22 * inv_det
        prod_diag = jnp.maximum(a, tiny) * jnp.maximum(c, tiny) * jnp.maximum(f, tiny)
    return (i00, i01, i11), i22, jnp.clip(det / prod_diag, 0.0, 1.0)


def uncertainty(problem: Problem, state, n_used, noise_std=None):
    """``(normal_std_deg, imax_std, identifiability)``, each ``(N,)``, at the solution of
    ``state`` (an `LMState`, whose Gauss–Newton sums are those of the solution) with
    ``n_used`` usable observations (no gradients flow)."""
    p, q, s, cost, sums = jax.lax.stop_gradient((state.p, state.q, state.s, state.cost,
                                                 state.sums))
    (i00, i01, i11), i22, ident = gauss_newton_summary(
        *full_gram(sums, s, not problem.normalized)
    )
    n_par = 2 if problem.normalized else 3
    sigma2 = 2.0 * cost / jnp.maximum(n_used - n_par, 1)
    if noise_std is not None:
        sigma2 = jnp.full_like(sigma2, noise_std**2)
    w2 = 1.0 + p * p + q * q
    var_n = sigma2 * (i00 * (1.0 + q * q) - 2.0 * i01 * p * q + i11 * (1.0 + p * p)) / (w2 * w2)
    normal_std = jnp.degrees(jnp.sqrt(jnp.maximum(var_n, 0.0)))
    if problem.normalized:
        imax_std = jnp.zeros_like(normal_std)
    else:
        imax_std = jnp.sqrt(jnp.maximum(sigma2 * i22, 0.0))
    return normal_std, imax_std, ident
