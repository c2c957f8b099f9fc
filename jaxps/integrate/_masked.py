r"""Least-squares integration over an arbitrary object mask, matrix-free.

The functional is that of [`jaxps.integrate.poisson_dct`][] restricted to the 4-neighbour
pairs (edges) whose two pixels are both valid, each edge weighted by the mean confidence of its
two pixels:

$$E(z) = \sum_{e = (a, b)} w_e\,\Big(\frac{z_b - z_a}{h_e} - \frac{g_a + g_b}{2}\Big)^2,
\qquad w_e = \tfrac12(c_a + c_b),$$

with $g = p$, $h_e = \Delta x$ on horizontal edges ($b$ right of $a$) and $g = q$,
$h_e = \Delta y$ on vertical edges ($b$ *above* $a$, since $y$ points up). Its normal equations
$D^\top W D\,z = D^\top W g$ (a weighted graph Laplacian: the Poisson equation on the mask with
natural boundary) are solved by preconditioned conjugate gradients. The preconditioner is the
unweighted Neumann Laplacian of the whole rectangle, inverted exactly by the DCT and restricted
to the mask; on a disc it cuts the iteration count from ~300 to ~6 at 256².
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._dct import _dx_op, _dx_t, _dy_op, _dy_t, _edge_targets, _normal_rhs, _solve_neumann
from ._helpers import _check_field, _check_mask, _check_spacing

__all__ = ["masked_poisson", "MaskedInfo"]


class MaskedInfo(NamedTuple):
    """Diagnostics of [`jaxps.integrate.masked_poisson`][].

    - `num_steps`: conjugate-gradient iterations taken.
    - `rel_residual`: final $\\lVert b - Az\\rVert_2 / \\lVert b\\rVert_2$ of the normal equations
      (recomputed, not the recursive estimate).
    - `converged`: whether the recursive CG residual met ``tol`` before ``max_steps`` (in
      float32 the recomputed residual can sit a little above ``tol``).
    """

    num_steps: Int[Array, ""]
    rel_residual: Float[Array, ""]
    converged: Bool[Array, ""]


def _pcg(matvec, b, precond, tol, max_steps, stabilise_every=10):
    """Preconditioned CG for a symmetric positive semi-definite ``matvec`` with consistent
    ``b``; starts from ``precond(b)``. Returns ``(x, (num_steps, rel_residual))``.

    Why not ``lineax.CG``: measured with ``benchmarks/bench_masked_cg.py`` (lineax 0.1.1,
    float32), it returns NaN on these systems, because its breakdown test rejects any step
    length above ``1 / (100 eps n)`` (0.27 at 612×512), which depends on the preconditioner's
    scale; with the preconditioner scaled by 10⁶ to pass it, it stops later (it also bounds the
    last step ``||Δx||``) and is no faster: 15 ms against 15 ms at 256², 139 against 87 ms
    (15 against 9 steps) at 612×512.
    """
    bnorm = jnp.linalg.norm(b)
    safe_bnorm = jnp.where(bnorm > 0, bnorm, 1.0)
    x = precond(b)
    r = b - matvec(x)
    z = precond(r)
    gamma = jnp.vdot(r, z)
    thresh = tol * safe_bnorm

    def cond(state):
        _, r, _, gamma, k = state
        return (jnp.linalg.norm(r) > thresh) & (k < max_steps) & (gamma > 0)

    def body(state):
        x, r, d, gamma, k = state
        ad = matvec(d)
        dad = jnp.vdot(d, ad)
        alpha = jnp.where(dad > 0, gamma / jnp.where(dad > 0, dad, 1.0), 0.0)
        x = x + alpha * d
        k = k + 1
        r = lax.cond(
            k % stabilise_every == 0, lambda: b - matvec(x), lambda: r - alpha * ad
        )
        z = precond(r)
        gamma_new = jnp.vdot(r, z)
        beta = jnp.where(gamma > 0, gamma_new / jnp.where(gamma > 0, gamma, 1.0), 0.0)
        # A non-positive d^T A d means breakdown (d in the null space): stop via gamma = 0.
        gamma_new = jnp.where(dad > 0, gamma_new, 0.0)
        return x, r, z + beta * d, gamma_new, k

    x, _, _, _, k = lax.while_loop(cond, body, (x, r, z, gamma, jnp.asarray(0)))
    res = jnp.linalg.norm(b - matvec(x)) / safe_bnorm
    return x, (k, res)


@functools.partial(jax.jit, static_argnames=("tol", "max_steps", "precondition"))
def _masked(p, q, valid, c, dx, dy, fill_value, *, tol, max_steps, precondition):
    dt = p.dtype
    vf = valid.astype(dt)
    c = jnp.where(valid, c, 0.0)
    p = jnp.where(valid, p, 0.0)
    q = jnp.where(valid, q, 0.0)
    # Edge weights: both endpoints valid, mean confidence.
    wx = vf[:, 1:] * vf[:, :-1] * 0.5 * (c[:, 1:] + c[:, :-1])
    wy = vf[1:, :] * vf[:-1, :] * 0.5 * (c[1:, :] + c[:-1, :])
    # Pixels touching at least one edge of positive weight: the unknowns that are determined.
    zx = jnp.zeros_like(wx[:, :1])
    zy = jnp.zeros_like(wy[:1, :])
    degree = (
        jnp.concatenate([zx, wx], 1) + jnp.concatenate([wx, zx], 1)
        + jnp.concatenate([zy, wy], 0) + jnp.concatenate([wy, zy], 0)
    )
    linked = degree > 0
    lf = linked.astype(dt)

    def matvec(z):
        return _dx_t(wx * _dx_op(z)) / dx**2 + _dy_t(wy * _dy_op(z)) / dy**2

    # Diagonal scaling of the preconditioner by the mean weight of each pixel's edges, so that
    # the DCT inverse of the unweighted Laplacian also fits a weighted one: M = S L^-1 S.
    ex = vf[:, 1:] * vf[:, :-1]
    ey = vf[1:] * vf[:-1]
    nedges = (
        jnp.concatenate([zx, ex], 1) + jnp.concatenate([ex, zx], 1)
        + jnp.concatenate([zy, ey], 0) + jnp.concatenate([ey, zy], 0)
    )
    mean_w = jnp.where(linked, degree / jnp.where(linked, nedges, 1.0), 1.0)
    scale = lf / jnp.sqrt(mean_w)

    if precondition:
        def precond(r):
            return scale * _solve_neumann(scale * r, dx, dy)
    else:
        def precond(r):
            return lf * r

    gx, gy = _edge_targets(p, q)
    b = _normal_rhs(wx * gx, wy * gy, dx, dy)
    solve = functools.partial(_pcg, precond=precond, tol=tol, max_steps=max_steps)
    z, (k, res) = lax.custom_linear_solve(matvec, b, solve, symmetric=True, has_aux=True)
    n = jnp.maximum(jnp.sum(lf), 1.0)
    z = z - jnp.sum(lf * z) / n
    z = jnp.where(linked, z, 0.0)
    z = jnp.where(valid, z, fill_value)
    info = MaskedInfo(k, res, k < max_steps)
    return z, info


def masked_poisson(
    p: Float[ArrayLike, "H W"],
    q: Float[ArrayLike, "H W"],
    mask: Bool[ArrayLike, "H W"],
    *,
    weights: Float[ArrayLike, "H W"] | None = None,
    dx: float = 1.0,
    dy: float = 1.0,
    tol: float | None = None,
    max_steps: int = 2000,
    fill_value: float = 0.0,
    precondition: bool = True,
    return_info: bool = False,
) -> Float[Array, "H W"] | tuple[Float[Array, "H W"], MaskedInfo]:
    r"""Least-squares depth from gradients over the pixels of an arbitrary mask.

    Minimises

    $$E(z) = \sum_{\text{edges } (a,b)\subset\text{mask}} \tfrac12(c_a + c_b)
    \Big(\frac{z_b - z_a}{h} - \frac{g_a + g_b}{2}\Big)^2$$

    over all 4-neighbour pairs with both pixels valid (horizontal: $g = p$, $h = \Delta x$,
    $b$ right of $a$; vertical: $g = q$, $h = \Delta y$, $b$ above $a$ — $y$ points up,
    SPEC §1). The normal equations, a weighted graph Laplacian, are solved matrix-free by
    conjugate gradients preconditioned with the DCT Neumann solver of the bounding rectangle
    (see the module docstring). With the full mask and unit weights this is exactly
    [`jaxps.integrate.poisson_dct`][].

    Pixels outside ``mask``, or with non-finite ``p``/``q``/``weights``, are ignored: NaN there
    is fine (and common: normal maps store NaN or zeros off the object). The gauge is fixed by
    a zero mean over the determined pixels; if the mask has several connected components only
    that overall mean is fixed (each component's offset is arbitrary). Mask pixels with no
    valid 4-neighbour are undetermined and get depth 0.

    Differentiable in ``p``, ``q`` and ``weights`` (implicit differentiation through
    ``jax.lax.custom_linear_solve``: the backward pass is one more CG solve).

    **Arguments:**

    - `p`, `q`: ``(H, W)`` gradients ($p = \partial z/\partial x$, $q = \partial z/\partial y$).
    - `mask`: ``(H, W)`` boolean array of pixels to integrate.
    - `weights`: optional ``(H, W)`` non-negative per-pixel confidence (e.g. the photometric
      solver's, or $n_z^2$ to tame steep rims). Default 1.
    - `dx`, `dy`: pixel spacing.
    - `tol`: relative residual $\lVert b - Az\rVert/\lVert b\rVert$ to stop at; default
      ``1e-5`` in float32 and ``1e-10`` in float64.
    - `max_steps`: CG iteration limit (not an error when reached; see ``return_info``).
    - `fill_value`: depth written outside the mask (default 0; ``jnp.nan`` also works but
      then mask before summing a loss).
    - `precondition`: use the DCT preconditioner (default) or plain CG.
    - `return_info`: also return a [`jaxps.integrate.MaskedInfo`][].

    **Returns:** ``(H, W)`` depth, or ``(depth, info)``.

    **References:** the functional is the masked form of Simchony et al. (1990), as in e.g.
    Y. Quéau, J.-D. Durou, J.-F. Aujol, "Normal integration: a survey", JMIV 60, 2018.
    """
    p, q = _check_field("masked_poisson", p, q)
    _check_spacing("masked_poisson", dx, dy)
    mask = _check_mask("masked_poisson", mask, p.shape)
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"masked_poisson: max_steps must be a positive int, got {max_steps!r}")
    if tol is None:
        tol = 1e-10 if p.dtype == jnp.float64 else 1e-5
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ValueError(f"masked_poisson: tol must be a float in (0, 1), got {tol!r}")
    if weights is None:
        c = jnp.ones_like(p)
    else:
        c = jnp.asarray(weights)
        if c.shape != p.shape:
            raise ValueError(
                f"masked_poisson: weights shape {c.shape} does not match the grid {p.shape}"
            )
        try:
            cmin = np.nanmin(np.asarray(c, dtype=float))
        except Exception:  # traced: cannot check
            cmin = 0.0
        if cmin < 0:
            raise ValueError("masked_poisson: weights must be non-negative")
        c = c.astype(p.dtype)
    valid = mask & jnp.isfinite(p) & jnp.isfinite(q) & jnp.isfinite(c)
    z, info = _masked(
        p, q, valid, c, jnp.asarray(dx, p.dtype), jnp.asarray(dy, p.dtype),
        jnp.asarray(fill_value, p.dtype), tol=float(tol), max_steps=max_steps,
        precondition=bool(precondition),
    )
    return (z, info) if return_info else z
