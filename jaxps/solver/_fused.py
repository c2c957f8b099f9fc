r"""jaxps' own batched Levenberg–Marquardt: branch-free iterations for all pixels at once.

Why not a vmapped ``while_loop``? Under ``vmap`` a while loop runs every pixel until the
slowest one converges, and the tiny per-pixel linear algebra of library solvers lowers to
batched LAPACK calls (PERFORMANCE-NOTES). Here every iteration is the same straight-line
code for every pixel:

1. the model and its two partials are evaluated at the current point (for m-lobed maps
   through their lobes, eq. 14: each profile's value and slope by one scalar JVP; other
   maps by linearising with respect to the normal), then the variable projection of $s$,
   giving the cost, $J^\top J$ and $J^\top e$ of the reduced problem
   (see [`jaxps.solver._problem`]);
2. damped 2×2 system $(J^\top J + \lambda\,\bar d\, I)\,\delta = -J^\top e$ solved in closed
   form ($\bar d$ = mean diagonal of $J^\top J$, Marquardt's scaling made isotropic);
3. the step is limited to ``max_rotation`` radians of normal rotation, using
   $\lVert\partial n/\partial g\rVert \le 1/\sqrt{1+\lVert g\rVert^2}$ — plain Gauss–Newton
   diverges near the specular ring;
4. only the cost is evaluated at the trial point (model values, no partials);
5. accept/reject with ``where``: accepted steps shrink $\lambda$ (×0.3), rejected ones grow
   it (×5).

A pixel is *converged* once an accepted step moves the normal by less than ``xtol`` radians
or (near Gauss–Newton) by less than ``stol`` of its own standard deviation, or its cost is
below the float floor, or its relative cost decrease is below ``ftol``; converged pixels are
frozen. The loop runs ``n_iter`` iterations, or stops as soon as at most ``stop_at`` pixels
are unconverged (the solver hands those on to a compacted pass).

**Layout, for XLA:CPU.** XLA:CPU has no multi-output loop fusion: every array a fusion
produces is its own loop, into which cheap producers are duplicated (recomputed) and which
re-reads all of its inputs (``optimization_barrier`` does not stop the duplication). So:

- the state is a struct of ``(N,)`` arrays and the K lights are unrolled in Python, so that
  everything is elementwise over the pixels (no ``(N, K)`` reductions);
- values shared by several consumers are *materialised* once
  ([`materialize`][jaxps.solver._fused.materialize]): each lobe's profile value and slope,
  the per-light model and partials, then $s$ and the projection coefficients
  $c = (s R^\top D + e^\top D)/R^\top R$; pairs of values that are consumed together share
  one loop as the real and imaginary parts of a complex array (half the loops and half the
  re-reading of the per-light inputs);
- the residuals $e_l = sR_l - I_l$ and Jacobian rows $J_l = sD_l - R_l c^\top$ are formed
  explicitly (not from expanded sums, which lose float32 precision) for $C$, $J^\top J$
  and $J^\top e$;
- the carried state is $(p, q, \lambda)$, the converged flag, the iteration count and the
  cost and $I_{\max}$ of the kept point (carrying $J^\top J$ of the accepted point made
  every one of a dozen loop outputs recompute its share of the evaluation).

Measured on the 2-core CPU (eq. 12, K = 8, 65 536 px, float32): one iteration went from
8.0 ms (vmapped per-pixel code) to 2.0 ms.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class LMState(NamedTuple):
    """The result of [`fused_lm`][]: a struct of ``(N,)`` arrays."""

    p: jax.Array  # gradient p
    q: jax.Array  # gradient q
    s: jax.Array  # I_max (the variable-projection optimum, or the given imax)
    cost: jax.Array  # ½‖e‖²
    lam: jax.Array  # damping
    done: jax.Array  # bool: converged
    iters: jax.Array  # int32: iterations taken

    @property
    def g(self):
        return jnp.stack([self.p, self.q], axis=1)


def materialize(tree):
    """Force XLA:CPU to compute the floating (real or complex) array leaves of ``tree`` once
    and store them (other leaves pass through).

    A conditional boundary stops XLA from fusing (and so recomputing) the producer into
    every consumer. Both branches return the same values (``-(-v)`` keeps the simplifier
    from merging them), so the data-dependent predicate does not affect the result.
    Must be applied outside ``vmap`` (under ``vmap`` the conditional becomes a select).
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    sel = [i for i, v in enumerate(leaves) if jnp.ndim(v) >= 1 and jnp.issubdtype(jnp.result_type(v), jnp.inexact)]
    if not sel:
        return tree
    vals = [leaves[i] for i in sel]
    pred = jnp.real(vals[0].reshape(-1)[0]) > -jnp.inf
    vals = jax.lax.cond(pred, lambda t: t, lambda t: [-(-v) for v in t], vals)
    for i, v in zip(sel, vals):
        leaves[i] = v
    return jax.tree_util.tree_unflatten(treedef, leaves)


def lightsum(x):
    """``Σ_l x[l]`` of a ``(K, N)`` array, unrolled over the K lights: one elementwise loop
    over the pixels (XLA's reductions of such arrays ran single-threaded)."""
    return sum(x[l] for l in range(x.shape[0]))


def _normal_and_tangents(p, q):
    """Unit normal n(p, q) and ∂n/∂p, ∂n/∂q, each ``(N, 3)``."""
    w2 = 1.0 + p * p + q * q
    inv = jax.lax.rsqrt(w2)
    inv3 = inv / w2
    n = jnp.stack([-p * inv, -q * inv, inv], axis=-1)
    dndp = jnp.stack([-(1.0 + q * q) * inv3, p * q * inv3, -p * inv3], axis=-1)
    dndq = jnp.stack([p * q * inv3, -(1.0 + p * p) * inv3, -q * inv3], axis=-1)
    return n, dndp, dndq


def _lobe_form(rmap):
    """The lobes and backscatter of an m-lobed map evaluated by eq. (14) itself, or None
    for any other map (which is then differentiated as a black box)."""
    from ..reflectance._lobes import AbstractLobe
    from ..reflectance._mlobed import AbstractMLobedMap, Lambertian

    if not isinstance(rmap, AbstractMLobedMap):
        return None
    own_call = type(rmap).__call__ in (AbstractMLobedMap.__call__, Lambertian.__call__)
    lobes = rmap.lobes
    if not own_call or any(type(lb).__call__ is not AbstractLobe.__call__ for lb in lobes):
        return None
    return lobes, rmap.backscatter


def _rows_dot(dirs, vs):
    """``dirs (K, 3)`` against ``vs (N, 3)``: ``(K, N)``, written elementwise."""
    return dirs[:, 0:1] * vs[None, :, 0] + dirs[:, 1:2] * vs[None, :, 1] + dirs[:, 2:3] * vs[None, :, 2]


def _mlobed_stacked(form, lights, p, q, sw_t, partials=True):
    """Eq. (14) and its partials for all K lights as ``(K, N)`` arrays (weighted by
    ``sw_t``): ``(R, ∂R/∂p, ∂R/∂q)`` materialised (R and ∂R/∂p as one complex array), or
    just R with ``partials=False``."""
    from ..reflectance._lobes import NormalLobe

    lobes, back = form
    n, dndp, dndq = _normal_and_tangents(p, q)
    k = lights.shape[0]
    lit = _rows_dot(lights, n) > 0
    total = back
    dp = dq = 0.0
    for lobe in lobes:
        dirs = jnp.stack([lobe.principal_direction(lights[l]) for l in range(k)])
        x = _rows_dot(dirs, n)
        if not partials:
            total = total + lobe.albedo * lobe.profile(x)
            continue
        phi, dphi = jax.jvp(lobe.profile, (x,), (jnp.ones_like(x),))
        if not isinstance(lobe, NormalLobe):  # max(x, 0) is cheaper to recompute
            (z,) = materialize([jax.lax.complex(phi, dphi)])  # one loop for both
            phi, dphi = jnp.real(z), jnp.imag(z)
        total = total + lobe.albedo * phi
        dp = dp + lobe.albedo * dphi * _rows_dot(dirs, dndp)
        dq = dq + lobe.albedo * dphi * _rows_dot(dirs, dndq)
    w = 1.0 if sw_t is None else sw_t
    r = jnp.where(lit, total, 0.0) * w
    if not partials:
        return materialize(r)
    # R and ∂R/∂p share a loop as one complex array (see _paired_sums).
    (z,) = materialize([jax.lax.complex(r, jnp.where(lit, dp, 0.0) * w)])
    return jnp.real(z), jnp.imag(z), materialize(jnp.where(lit, dq, 0.0) * w)


def _model_and_partials(rmap, lights, p, q, sw_t=None):
    r"""Per-light ``(R_l, ∂R_l/∂p, ∂R_l/∂q)``, lists of ``(N,)``.

    For an m-lobed map (eq. 14) the structure is used: with $x_j = p_{lj}^\top n$,
    $R_l = \sum_j \rho_j\Phi_j(x_j) + b$ and $\partial R_l/\partial g = \sum_j
    \rho_j\Phi_j'(x_j)\, p_{lj}^\top \partial n/\partial g$ where lit ($i_l^\top n > 0$),
    else 0, evaluated for all lights at once on ``(K, N)`` arrays (one loop per quantity,
    not one per light). Each profile's value and slope (one scalar JVP) are materialised
    once, so the profile's polynomial/branch code is not recomputed for each output.
    Other maps are linearised with respect to the normal as a black box, light by light.
    With weights ``sw_t (K, N)`` the three are returned multiplied by them.
    """
    form = _lobe_form(rmap)
    if form is not None:
        rw, dpw, dqw = _mlobed_stacked(form, lights, p, q, sw_t)
        return [rw[l] for l in range(rw.shape[0])], [dpw[l] for l in range(rw.shape[0])], [dqw[l] for l in range(rw.shape[0])]
    n, dndp, dndq = _normal_and_tangents(p, q)
    rs, dps, dqs = [], [], []
    for l in range(lights.shape[0]):
        light = lights[l]
        def f(nb, light=light):
            return jax.vmap(lambda nv: rmap(light, nv))(nb)

        # Linearise once and store the linearisation's residuals: evaluating the two JVPs
        # directly made each of r, ∂r/∂p and ∂r/∂q its own loop, each recomputing the map.
        r, lin = jax.linearize(f, n)
        lin = materialize(lin)
        rs.append(r)
        dps.append(lin(dndp))
        dqs.append(lin(dndq))
    if sw_t is not None:
        rs, dps, dqs = ([sw_t[l] * v[l] for l in range(len(v))] for v in (rs, dps, dqs))
    # R and ∂R/∂p share a loop as one complex array (see _paired_sums).
    zs = materialize([jax.lax.complex(r, d) for r, d in zip(rs, dps)])
    return [jnp.real(z) for z in zs], [jnp.imag(z) for z in zs], materialize(dqs)


def gram(rmap, lights, p, q, sw, s, with_scale: bool):
    r"""Entries of the Gauss–Newton matrix $J^\top J$ of the full problem at gradients
    ``(p, q)``, each ``(N,)``: ``(a, b, c)`` of $[[a, b], [b, c]]$ for the unknowns $(p, q)$,
    or with ``with_scale`` ``(a, b, c, d, e, f)`` of $[[a, b, d], [b, c, e], [d, e, f]]$ for
    $(p, q, s)$; $J_l = w_l\,(s\,\partial R_l/\partial p,\ s\,\partial R_l/\partial q,\ R_l)$
    with the weights ``sw (K, N)``, ``s (N,)``. Elementwise over the pixels."""
    rs, dps, dqs = _model_and_partials(rmap, lights, p, q, sw)
    jp = [s * d for d in dps]
    jq = [s * d for d in dqs]
    if not with_scale:
        ((a, b),) = _paired_sums([((jp, jp), (jp, jq))])
        return a, b, materialize(sum(x * x for x in jq))
    (a, b), (c, d), (e, f) = _paired_sums([((jp, jp), (jp, jq)), ((jq, jq), (jp, rs)), ((jq, rs), (rs, rs))])
    return a, b, c, d, e, f


def evaluate_cost(rmap, lights, p, q, wi, sw_t, imax, s_min):
    """``(s, cost)``, each ``(N,)``, at gradients ``(p, q)`` (model values only); ``wi`` the
    weighted images ``(K, N)``, ``sw_t (K, N)`` the weights."""
    k = lights.shape[0]
    form = _lobe_form(rmap)
    if form is not None:
        r_all = _mlobed_stacked(form, lights, p, q, sw_t, partials=False)
        rw = [r_all[l] for l in range(k)]
    else:
        n = _normal_and_tangents(p, q)[0]
        rw = materialize([sw_t[l] * jax.vmap(lambda nv, light=lights[l]: rmap(light, nv))(n) for l in range(k)])
    if imax is None:
        ((rr, ri),) = _paired_sums([((rw, rw), (rw, wi))])
        pos = rr > 0
        s = jnp.maximum(jnp.where(pos, ri / jnp.where(pos, rr, 1.0), s_min), s_min)
        s = materialize(s)
    else:
        s = imax
    e = [s * r - i for r, i in zip(rw, wi)]  # explicit residuals: float32 precision
    return s, 0.5 * sum(x * x for x in e)


def model_rows(rmap, lights, p, q):
    """The model $R(i_l, n(p, q))$ of all lights at gradients ``p, q (N,)``, as one
    ``(K, N)`` array (m-lobed maps by eq. 14, others light by light)."""
    form = _lobe_form(rmap)
    if form is not None:
        return _mlobed_stacked(form, lights, p, q, None, partials=False)
    n = _normal_and_tangents(p, q)[0]
    return jnp.stack([jax.vmap(lambda nv, light=lights[l]: rmap(light, nv))(n) for l in range(lights.shape[0])])


def _weighted_rows(images, sw):
    """``(wi, sw, s_min)``: the weighted images ``(K, N)`` (stored once), the weights and
    the lower bound on I_max; ``images, sw (K, N)``."""
    dtype = images.dtype
    wi = materialize(sw * images)
    return wi, sw, jnp.asarray(1e-12 if dtype == jnp.float64 else 1e-20, dtype)


def candidate_costs(rmap, lights, images, sw, imax, cands, with_scale=False):
    """Costs of the reduced problem at each candidate gradient in the list ``cands`` (of
    ``(p, q)`` pairs of ``(N,)``), a list of ``(N,)`` (``images, sw (K, N)``; ``imax (N,)``
    or None): one struct-of-arrays evaluation per candidate. With ``with_scale`` a list of
    ``(s, cost)`` pairs (``s`` the projected I_max, or ``imax``)."""
    wi, sw_t, s_min = _weighted_rows(images, sw)
    out = [evaluate_cost(rmap, lights, cp, cq, wi, sw_t, imax, s_min) for cp, cq in cands]
    return out if with_scale else [c for _, c in out]


def _paired_sums(pairs):
    """``[(Σ x y, Σ u v), ...]`` over lights, each pair computed in one loop over the
    pixels: XLA:CPU gives every output array its own loop, which re-reads all the
    per-light inputs, so two sums share a loop as the real and imaginary part of one
    complex array (half the memory traffic)."""
    packed = materialize(
        [jax.lax.complex(sum(x * y for x, y in zip(*xy)), sum(u * v for u, v in zip(*uv))) for xy, uv in pairs]
    )
    return [(jnp.real(z), jnp.imag(z)) for z in packed]


def evaluate(rmap, lights, p, q, wi, sw_t, imax, s_min):
    r"""``(s, cost, a, b, c, g0, g1)``, each ``(N,)``, at gradients ``(p, q)``: the cost,
    $J^\top J = [[a, b], [b, c]]$ and $J^\top e = (g_0, g_1)$ of the reduced problem.

    ``wi``: the weighted images ``(K, N)``; ``sw_t (K, N)`` the weights;
    ``imax (N,)`` or ``None`` (eq. 16, variable projection).
    """
    rw, dpw, dqw = _model_and_partials(rmap, lights, p, q, sw_t)
    if imax is None:
        (rr, ri), (rdp, rdq), (idp, idq) = _paired_sums(
            [((rw, rw), (rw, wi)), ((rw, dpw), (rw, dqw)), ((wi, dpw), (wi, dqw))]
        )
        pos = rr > 0
        inv_rr = jnp.where(pos, 1.0 / jnp.where(pos, rr, 1.0), 0.0)
        s = jnp.maximum(jnp.where(pos, ri * inv_rr, s_min), s_min)
        # c = (s Rᵀ D + eᵀ D)/RᵀR with eᵀD = s RᵀD − IᵀD.
        cp = (2.0 * s * rdp - idp) * inv_rr
        cq = (2.0 * s * rdq - idq) * inv_rr
        s, cp, cq = materialize((s, cp, cq))
        jp = [s * d - r * cp for r, d in zip(rw, dpw)]
        jq = [s * d - r * cq for r, d in zip(rw, dqw)]
    else:
        s = imax
        jp = [s * d for d in dpw]
        jq = [s * d for d in dqw]
    # Explicit residuals and Jacobian rows (not expanded sums): float32 precision.
    e = [s * r - i for r, i in zip(rw, wi)]
    (a, b), (c, g0), (g1, cost2) = _paired_sums([((jp, jp), (jp, jq)), ((jq, jq), (jp, e)), ((jq, e), (e, e))])
    return s, 0.5 * cost2, a, b, c, g0, g1


def fused_lm(
    rmap,
    lights,
    images,
    sw,
    imax,
    p0,
    q0,
    *,
    n_iter,
    max_rotation: float = 0.2,
    xtol: float = 1e-6,
    stol: float = 5e-2,
    ftol: float | None = None,
    lam0: float = 1e-3,
    stop_at=None,
    s0=None,
    cost0=None,
) -> LMState:
    r"""Run ``n_iter`` LM iterations on all pixels.

    **Arguments:** ``images (K, N)``, ``sw (K, N)`` square-root weights, ``imax (N,)`` or
    ``None`` (eq. 16), ``p0, q0 (N,)`` the starting gradients; ``n_iter`` may be traced. With
    ``stop_at`` (an int, may be traced) the loop ends as soon as at most that many pixels
    are unconverged (0: when all have converged). ``xtol`` (radians) and ``stol`` (standard
    deviations of the normal) bound a negligible step. ``s0, cost0 (N,)``: $I_{\max}$ and
    the cost at the start when the caller knows them (else evaluated here). The cost and
    $I_{\max}$ of the point kept are carried through the loop (no evaluation after it).
    Returns the final [`LMState`][].
    """
    dtype = images.dtype
    tiny = jnp.finfo(dtype).tiny
    cost_floor = jnp.asarray(jnp.finfo(dtype).eps, dtype) ** 2
    if ftol is None:
        ftol = 1e-10 if dtype == jnp.float64 else 1e-5
    wi, sw_t, s_min = _weighted_rows(images, sw)  # loop-invariant

    def full(p, q):
        return materialize(evaluate(rmap, lights, p, q, wi, sw_t, imax, s_min))

    def cost_at(p, q):
        return evaluate_cost(rmap, lights, p, q, wi, sw_t, imax, s_min)

    n = p0.shape[0]
    scale = lightsum(wi * wi) + tiny
    n_par = 3 if imax is None else 2
    dof = lightsum(sw * sw) - n_par
    # The statistical test needs a residual that estimates the noise: with fewer than 4
    # degrees of freedom (e.g. 3 lights) it would stop pixels that are still far from
    # their minimum, so it is off there (sigma2_factor = 0).
    sigma2_factor = jnp.where(dof >= 4, 2.0 / jnp.maximum(dof, 1.0), 0.0)
    floor = cost_floor * scale

    def propose(p, q, lam, a, b, c, g0_, g1_):
        """The damped, rotation-limited step from ``(p, q)``: the trial point, the step's
        normal rotation and the bound on |dn/dg|."""
        damp = lam * 0.5 * (a + c) + tiny
        a_d = a + damp
        c_d = c + damp
        det = a_d * c_d - b * b
        det = jnp.where(det > 0, det, tiny)
        d0 = -(c_d * g0_ - b * g1_) / det
        d1 = -(a_d * g1_ - b * g0_) / det
        metric = jax.lax.rsqrt(1.0 + p * p + q * q)  # bound on |dn/dg|
        rot = jnp.sqrt(d0 * d0 + d1 * d1) * metric
        shrink = jnp.minimum(1.0, max_rotation / jnp.maximum(rot, tiny))
        p_t, q_t = materialize((p + d0 * shrink, q + d1 * shrink))
        return p_t, q_t, rot * shrink, metric

    def decide(it, lam, done, iters, cost, a, b, c, step, metric, cost_t):
        """Accept/reject the trial and update the damping, the converged flags and the
        iteration counts."""
        accept = jnp.isfinite(cost_t) & (cost_t < cost) & ~done
        small = step <= xtol
        # Statistically negligible: an accepted Gauss-Newton-like step (lam < 1) below stol
        # standard deviations of the normal's direction (sigma^2 (J^T J)^-1 with
        # sigma^2 = 2C/(n - P)): noisy pixels stop once they move far less than their own
        # uncertainty (noise-free ones, with sigma ~ 0, fall back to xtol).
        det_jtj = a * c - b * b
        var_g = sigma2_factor * cost * (a + c) / jnp.where(det_jtj > 0, det_jtj, jnp.inf)
        negligible = small | ((step <= stol * metric * jnp.sqrt(var_g)) & (lam < 1.0))
        # Converged: an accepted negligible step, a cost at the float floor, or (near
        # Gauss-Newton, lam < 1) a relative cost decrease below ftol.
        tiny_gain = (cost - cost_t) <= ftol * cost
        newly_done = accept & (negligible | (cost_t <= floor) | (tiny_gain & (lam < 1.0)))
        # A rejected step already below xtol: the cost is at its float floor, converged.
        newly_done = newly_done | (~accept & small & ~done)
        lam_new = jnp.where(accept, jnp.maximum(lam * 0.3, 1e-9), jnp.minimum(lam * 5.0, 1e9))
        return (
            accept,
            jnp.where(done, lam, lam_new),
            done | newly_done,
            jnp.where(done, iters, it + 1).astype(jnp.int32),
        )

    def body(it, st):
        p, q, lam, done, iters = st[:5]
        s, cost, a, b, c, g0_, g1_ = full(p, q)
        done = done | (cost <= floor)  # already at the float floor: nothing to improve
        p_t, q_t, step, metric = propose(p, q, lam, a, b, c, g0_, g1_)
        s_t, cost_t = materialize(cost_at(p_t, q_t))
        accept, lam, done_new, iters = decide(it, lam, done, iters, cost, a, b, c, step, metric, cost_t)
        return (
            jnp.where(accept, p_t, p), jnp.where(accept, q_t, q), lam, done_new, iters,
            jnp.where(accept, s_t, s), jnp.where(accept, cost_t, cost),
        )

    if cost0 is None:
        s0, cost0 = cost_at(p0, q0)
    elif imax is not None:
        s0 = imax
    state = (p0, q0, jnp.full((n,), lam0, dtype), jnp.zeros((n,), bool), jnp.zeros((n,), jnp.int32), s0, cost0)
    if stop_at is None:
        out = jax.lax.fori_loop(0, n_iter, body, state)
    else:
        # Stop early once at most ``stop_at`` pixels are still iterating (the caller hands
        # those to a compacted pass), so the batch does not run to its slowest pixel.
        def cond(c):
            it, st = c
            return (it < n_iter) & (jnp.sum(~st[3]) > stop_at)

        _, out = jax.lax.while_loop(cond, lambda c: (c[0] + 1, body(c[0], c[1])), (0, state))
    p, q, lam, done, iters, s, cost = out
    return LMState(p, q, s, cost, lam, done | (cost <= floor), iters)
