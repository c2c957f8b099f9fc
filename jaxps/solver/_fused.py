r"""jaxps' own batched Levenberg–Marquardt: a fixed number of branch-free iterations for all
pixels at once.

Why not a vmapped ``while_loop``? Under ``vmap`` a while loop runs every pixel until the
slowest one converges, and the tiny per-pixel linear algebra of library solvers lowers to
batched LAPACK calls (PERFORMANCE-NOTES). Here every iteration is the same straight-line
code for every pixel:

1. damped 2×2 system $(J^\top J + \lambda\,\bar d\, I)\,\delta = -J^\top e$ solved in closed
   form ($\bar d$ = mean diagonal of $J^\top J$, Marquardt's scaling made isotropic);
2. the step is limited to ``max_rotation`` radians of normal rotation, using
   $\lVert\partial n/\partial g\rVert \le 1/\sqrt{1+\lVert g\rVert^2}$ — plain Gauss–Newton
   diverges near the specular ring;
3. the trial point is evaluated (model, Jacobian by two JVPs, variable projection of $s$,
   see [`jaxps.solver._problem`]);
4. accept/reject with ``where``: accepted steps shrink $\lambda$ (×0.3), rejected ones grow
   it (×5).

A pixel is *converged* once an accepted step moves the normal by less than ``xtol`` radians
(or its cost is below the float floor); converged pixels are frozen.

The per-pixel code is written for one pixel and vmapped; the 3-vector dot products of the
maps are written elementwise ([`jaxps.geometry.dot3`][]) so that XLA fuses them, and the
float32 Torrance–Sparrow lobe avoids XLA:CPU's slow ``acos`` (see
[`jaxps.reflectance.arccos_squared`][]). The state per pixel is 11 numbers.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._problem import model_and_jacobian, reduced_quantities


class LMState(NamedTuple):
    g: jax.Array  # (N, 2)
    s: jax.Array  # (N,)
    cost: jax.Array  # (N,)
    jtj: jax.Array  # (N, 3)
    jtr: jax.Array  # (N, 2)
    lam: jax.Array  # (N,)
    done: jax.Array  # (N,) bool
    iters: jax.Array  # (N,) int32


def _evaluate(rmap, lights, g, images, sw, imax, s_min):
    r, d = model_and_jacobian(rmap, lights, g)
    s, cost, (a, b, c), gvec = reduced_quantities(r, d, images, sw, imax, s_min)
    return s, cost, jnp.stack([a, b, c]), gvec


def fused_lm(
    rmap,
    lights,
    images,
    sw,
    imax,
    g0,
    *,
    n_iter: int,
    max_rotation: float = 0.2,
    xtol: float = 1e-6,
    ftol: float | None = None,
    lam0: float = 1e-3,
) -> LMState:
    """Run ``n_iter`` LM iterations on all pixels.

    **Arguments:** ``images (N, K)``, ``sw (N, K)`` square-root weights, ``imax (N,)`` or
    ``None`` (eq. 16), ``g0 (N, 2)`` starting gradients. Returns the final [`LMState`][].
    """
    dtype = images.dtype
    s_min = jnp.asarray(1e-12 if dtype == jnp.float64 else 1e-20, dtype)
    tiny = jnp.finfo(dtype).tiny
    cost_floor = jnp.asarray(jnp.finfo(dtype).eps, dtype) ** 2
    if ftol is None:
        ftol = 1e-10 if dtype == jnp.float64 else 1e-5

    if imax is None:
        ev = jax.vmap(lambda g, im, w: _evaluate(rmap, lights, g, im, w, None, s_min))

        def evaluate(g):
            return ev(g, images, sw)
    else:
        ev = jax.vmap(lambda g, im, w, m: _evaluate(rmap, lights, g, im, w, m, s_min))

        def evaluate(g):
            return ev(g, images, sw, imax)

    s, cost, jtj, jtr = evaluate(g0)
    n = g0.shape[0]
    scale = jnp.sum(images * images * sw * sw, axis=1) + tiny
    state = LMState(
        g0, s, cost, jtj, jtr,
        jnp.full((n,), lam0, dtype),
        cost <= cost_floor * scale,
        jnp.zeros((n,), jnp.int32),
    )

    def body(it, st: LMState) -> LMState:
        a, b, c = st.jtj[:, 0], st.jtj[:, 1], st.jtj[:, 2]
        damp = st.lam * 0.5 * (a + c) + tiny
        a_d = a + damp
        c_d = c + damp
        det = a_d * c_d - b * b
        det = jnp.where(det > 0, det, tiny)
        gr0, gr1 = st.jtr[:, 0], st.jtr[:, 1]
        d0 = -(c_d * gr0 - b * gr1) / det
        d1 = -(a_d * gr1 - b * gr0) / det
        gnorm2 = jnp.sum(st.g * st.g, axis=1)
        metric = jax.lax.rsqrt(1.0 + gnorm2)  # bound on |dn/dg|
        rot = jnp.sqrt(d0 * d0 + d1 * d1) * metric
        shrink = jnp.minimum(1.0, max_rotation / jnp.maximum(rot, tiny))
        g_t = st.g + jnp.stack([d0 * shrink, d1 * shrink], axis=1)
        s_t, cost_t, jtj_t, jtr_t = evaluate(g_t)
        ok_t = jnp.isfinite(cost_t) & jnp.all(jnp.isfinite(jtj_t), axis=1)
        accept = ok_t & (cost_t < st.cost) & ~st.done
        small = (rot * shrink) <= xtol
        # Converged: an accepted step below xtol, a cost at the float floor, or (near
        # Gauss-Newton, lam < 1) a relative cost decrease below ftol.
        tiny_gain = (st.cost - cost_t) <= ftol * st.cost
        newly_done = accept & (small | (cost_t <= cost_floor * scale) | (tiny_gain & (st.lam < 1.0)))
        # A rejected step already below xtol: the cost is at its float floor, converged.
        newly_done = newly_done | (~accept & small & ~st.done)
        lam = jnp.where(accept, jnp.maximum(st.lam * 0.3, 1e-9), jnp.minimum(st.lam * 5.0, 1e9))
        sel = accept[:, None]
        return LMState(
            jnp.where(sel, g_t, st.g),
            jnp.where(accept, s_t, st.s),
            jnp.where(accept, cost_t, st.cost),
            jnp.where(sel, jtj_t, st.jtj),
            jnp.where(sel, jtr_t, st.jtr),
            jnp.where(st.done, st.lam, lam),
            st.done | newly_done,
            jnp.where(st.done, st.iters, it + 1).astype(jnp.int32),
        )

    return jax.lax.fori_loop(0, n_iter, body, state)
