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
3. the trial point is evaluated (model and its two partials by forward-mode JVPs with
   respect to the normal, variable projection of $s$, see [`jaxps.solver._problem`]);
4. accept/reject with ``where``: accepted steps shrink $\lambda$ (×0.3), rejected ones grow
   it (×5).

A pixel is *converged* once an accepted step moves the normal by less than ``xtol`` radians
(or its cost is below the float floor, or, near Gauss–Newton, its relative cost decrease is
below ``ftol``); converged pixels are frozen.

**Layout, for XLA:CPU.** XLA:CPU emits one loop per output of a fusion and recomputes every
shared sub-expression in each of them (``optimization_barrier`` does not stop it). So:

- the state is a struct of ``(N,)`` arrays and the K lights are unrolled in Python, so that
  everything is elementwise over the pixels (no ``(N, K)`` reductions);
- the per-light model values and partials are *materialised* once
  ([`materialize`][jaxps.solver._fused.materialize]); then $s$ and the projection
  coefficients $c = (s R^\top D + e^\top D)/R^\top R$ (from the sums $RR, RI, RD, ID$) are
  materialised, and the residuals $e_l = sR_l - I_l$ and Jacobian rows
  $J_l = sD_l - R_l c^\top$ are formed explicitly (not from expanded sums, which lose
  float32 precision) for $C$, $J^\top J$ and $J^\top e$;
- the trial point and its cost are materialised before the accept/reject update.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class LMState(NamedTuple):
    p: jax.Array  # (N,) gradient p
    q: jax.Array  # (N,) gradient q
    s: jax.Array  # (N,) I_max
    cost: jax.Array  # (N,)
    a: jax.Array  # (N,) JᵀJ[0, 0]
    b: jax.Array  # (N,) JᵀJ[0, 1]
    c: jax.Array  # (N,) JᵀJ[1, 1]
    g0: jax.Array  # (N,) Jᵀe[0]
    g1: jax.Array  # (N,) Jᵀe[1]
    lam: jax.Array  # (N,)
    done: jax.Array  # (N,) bool
    iters: jax.Array  # (N,) int32

    @property
    def g(self):
        return jnp.stack([self.p, self.q], axis=1)


def materialize(tree):
    """Force XLA:CPU to compute the floating leaves of ``tree`` once and store them.

    A conditional boundary stops XLA from fusing (and so recomputing) the producer into
    every consumer. Both branches return the same values (``-(-v)`` keeps the simplifier
    from merging them), so the data-dependent predicate does not affect the result.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    pred = leaves[0].reshape(-1)[0] > -jnp.inf
    return jax.lax.cond(pred, lambda t: t, lambda t: jax.tree_util.tree_map(lambda v: -(-v), t), tree)


def _normal_and_tangents(p, q):
    """Unit normal n(p, q) and ∂n/∂p, ∂n/∂q, each ``(N, 3)``."""
    w2 = 1.0 + p * p + q * q
    inv = jax.lax.rsqrt(w2)
    inv3 = inv / w2
    n = jnp.stack([-p * inv, -q * inv, inv], axis=-1)
    dndp = jnp.stack([-(1.0 + q * q) * inv3, p * q * inv3, -p * inv3], axis=-1)
    dndq = jnp.stack([p * q * inv3, -(1.0 + p * p) * inv3, -q * inv3], axis=-1)
    return n, dndp, dndq


def evaluate(rmap, lights, p, q, images_t, sw_t, imax, s_min):
    """``(s, cost, a, b, c, g0, g1)``, each ``(N,)``, at gradients ``(p, q)``.

    ``images_t, sw_t (K, N)``; ``imax (N,)`` or ``None`` (eq. 16, variable projection).
    """
    n, dndp, dndq = _normal_and_tangents(p, q)
    k = lights.shape[0]
    rs, dps, dqs = [], [], []
    for l in range(k):
        light = lights[l]

        def f(nv, light=light):
            return rmap(light, nv)

        def one(nv, tp, tq, f=f):
            r, dp = jax.jvp(f, (nv,), (tp,))
            _, dq = jax.jvp(f, (nv,), (tq,))
            return r, dp, dq

        r, dp, dq = jax.vmap(one)(n, dndp, dndq)
        rs.append(r)
        dps.append(dp)
        dqs.append(dq)
    rs, dps, dqs = materialize((rs, dps, dqs))
    w = [sw_t[l] for l in range(k)]
    wi = [w[l] * images_t[l] for l in range(k)]
    rw = [w[l] * rs[l] for l in range(k)]
    dpw = [w[l] * dps[l] for l in range(k)]
    dqw = [w[l] * dqs[l] for l in range(k)]

    def ssum(xs, ys):
        return sum(x * y for x, y in zip(xs, ys))

    rdp, rdq = ssum(rw, dpw), ssum(rw, dqw)
    if imax is None:
        rr, ri = ssum(rw, rw), ssum(rw, wi)
        pos = rr > 0
        inv_rr = jnp.where(pos, 1.0 / jnp.where(pos, rr, 1.0), 0.0)
        s = jnp.maximum(jnp.where(pos, ri * inv_rr, s_min), s_min)
        # c = (s Rᵀ D + eᵀ D)/RᵀR with eᵀD = s RᵀD − IᵀD.
        cp = (2.0 * s * rdp - ssum(wi, dpw)) * inv_rr
        cq = (2.0 * s * rdq - ssum(wi, dqw)) * inv_rr
        s, cp, cq = materialize((s, cp, cq))
        jp = [s * d - r * cp for r, d in zip(rw, dpw)]
        jq = [s * d - r * cq for r, d in zip(rw, dqw)]
    else:
        s = imax
        jp = [s * d for d in dpw]
        jq = [s * d for d in dqw]
    # Explicit residuals and Jacobian rows (not expanded sums): float32 precision.
    e = [s * r - i for r, i in zip(rw, wi)]
    cost = 0.5 * ssum(e, e)
    a, b, c = ssum(jp, jp), ssum(jp, jq), ssum(jq, jq)
    g0, g1 = ssum(jp, e), ssum(jq, e)
    return s, cost, a, b, c, g0, g1


def fused_lm(
    rmap,
    lights,
    images,
    sw,
    imax,
    g0,
    *,
    n_iter,
    max_rotation: float = 0.2,
    xtol: float = 1e-6,
    ftol: float | None = None,
    lam0: float = 1e-3,
) -> LMState:
    """Run ``n_iter`` LM iterations on all pixels.

    **Arguments:** ``images (N, K)``, ``sw (N, K)`` square-root weights, ``imax (N,)`` or
    ``None`` (eq. 16), ``g0 (N, 2)`` starting gradients; ``n_iter`` may be traced. Returns
    the final [`LMState`][] (a struct of ``(N,)`` arrays).
    """
    dtype = images.dtype
    s_min = jnp.asarray(1e-12 if dtype == jnp.float64 else 1e-20, dtype)
    tiny = jnp.finfo(dtype).tiny
    cost_floor = jnp.asarray(jnp.finfo(dtype).eps, dtype) ** 2
    if ftol is None:
        ftol = 1e-10 if dtype == jnp.float64 else 1e-5
    images_t = images.T
    sw_t = sw.T

    def ev(p, q):
        return evaluate(rmap, lights, p, q, images_t, sw_t, imax, s_min)

    p0, q0 = g0[:, 0], g0[:, 1]
    s, cost, a, b, c, gr0, gr1 = ev(p0, q0)
    n = g0.shape[0]
    scale = jnp.sum(images * images * sw * sw, axis=1) + tiny
    state = LMState(
        p0, q0, s, cost, a, b, c, gr0, gr1,
        jnp.full((n,), lam0, dtype),
        cost <= cost_floor * scale,
        jnp.zeros((n,), jnp.int32),
    )

    def body(it, st: LMState) -> LMState:
        damp = st.lam * 0.5 * (st.a + st.c) + tiny
        a_d = st.a + damp
        c_d = st.c + damp
        det = a_d * c_d - st.b * st.b
        det = jnp.where(det > 0, det, tiny)
        d0 = -(c_d * st.g0 - st.b * st.g1) / det
        d1 = -(a_d * st.g1 - st.b * st.g0) / det
        metric = jax.lax.rsqrt(1.0 + st.p * st.p + st.q * st.q)  # bound on |dn/dg|
        rot = jnp.sqrt(d0 * d0 + d1 * d1) * metric
        shrink = jnp.minimum(1.0, max_rotation / jnp.maximum(rot, tiny))
        step = rot * shrink
        p_t, q_t = materialize((st.p + d0 * shrink, st.q + d1 * shrink))
        s_t, cost_t, a_t, b_t, c_t, g0_t, g1_t = ev(p_t, q_t)
        cost_t = materialize(cost_t)
        ok_t = jnp.isfinite(cost_t) & jnp.isfinite(a_t) & jnp.isfinite(c_t)
        accept = ok_t & (cost_t < st.cost) & ~st.done
        small = step <= xtol
        # Converged: an accepted step below xtol, a cost at the float floor, or (near
        # Gauss-Newton, lam < 1) a relative cost decrease below ftol.
        tiny_gain = (st.cost - cost_t) <= ftol * st.cost
        newly_done = accept & (small | (cost_t <= cost_floor * scale) | (tiny_gain & (st.lam < 1.0)))
        # A rejected step already below xtol: the cost is at its float floor, converged.
        newly_done = newly_done | (~accept & small & ~st.done)
        lam = jnp.where(accept, jnp.maximum(st.lam * 0.3, 1e-9), jnp.minimum(st.lam * 5.0, 1e9))

        def pick(new, old):
            return jnp.where(accept, new, old)

        return LMState(
            pick(p_t, st.p),
            pick(q_t, st.q),
            pick(s_t, st.s),
            pick(cost_t, st.cost),
            pick(a_t, st.a),
            pick(b_t, st.b),
            pick(c_t, st.c),
            pick(g0_t, st.g0),
            pick(g1_t, st.g1),
            jnp.where(st.done, st.lam, lam),
            st.done | newly_done,
            jnp.where(st.done, st.iters, it + 1).astype(jnp.int32),
        )

    return jax.lax.fori_loop(0, n_iter, body, state)
