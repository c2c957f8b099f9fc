r"""Batched evaluation of the reduced problem: I_max, cost, $J^\top J$ and $J^\top e$ of
all pixels, in one pass over the light blocks, elementwise over the pixels.

**One pass, with a reference scale.** With a reference scale $s_0$ (the I_max of the point
the LM step starts from), one pass accumulates, for $e'_l = s_0 R_l - I_l$ (all weighted) and
$D = \partial R/\partial g$, the ten sums $R^\top R$, $R^\top D_p$, $R^\top D_q$,
$D_p^\top D_p$, $D_p^\top D_q$, $D_q^\top D_q$, $e'^\top D_p$, $e'^\top D_q$, $e'^\top R$,
$e'^\top e'$ (`gauss_newton_sums`). The projected scale is $s = s_0 + \delta$ with
$\delta = -e'^\top R / R^\top R$ (clipped so that $s \ge s_{\min}$), and since
$e = e' + \delta R$ every sum moves to $s$ exactly (`rereference`); in particular

$$C = \tfrac12\,(e'^\top e' + 2\delta\, e'^\top R + \delta^2 R^\top R).$$

Near convergence $\delta$ and $e'$ are small, so no large terms cancel (expanding
$\sum (sR - I)^2$ into $s^2\sum R^2 - 2s\sum RI + \sum I^2$ would lose float32 precision).

**Where the reference comes from** (`reference_scale`). With all lights in one block
(K ≤ 8) the pass projects first, $s_0 = R^\top I / R^\top R$ over the block, and forms
$e'$ at that exact scale ($\delta = 0$ up to rounding). With several blocks the reference
is the scale of the point the step starts from; a point without one (a fresh start) takes
the projection over the first light block, in a short pass of values only. (Before, a
fresh start was evaluated with $s_0 = 0$ and then once more with its own scale: one more
pass per start. Without either, the cost of a start loses its small terms to cancellation
in float32 and LM stops early at some pixels: measured p99.9 error 2.6e-2° instead of
2.6e-4°, K = 8.)

**Gauss–Newton.** With $c = (s R^\top D + e^\top D)/R^\top R$ the reduced Jacobian
$J = sD - Rc^\top$ gives

$$J^\top J = s^2 D^\top D - s\,(c\,R^\top D + D^\top R\,c^\top) + c\,c^\top R^\top R,\qquad
J^\top e = s\,D^\top e - c\,R^\top e,$$

and the full Gauss–Newton matrix of $(p, q, s)$ (for the uncertainty) is
$[[s^2 D^\top D,\ s D^\top R], [s R^\top D,\ R^\top R]]$. For eq. (17), $c = 0$.

So one LM iteration is one pass over the lights: the sums of an accepted trial are those of
the next point (the previous design took three passes, with every light unrolled). The pass
is a `Problem.fold`, so the traced size does not depend on K.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._xla import any_true, materialize, paired_sums
from ._problem import Problem, normal_and_tangents, normal_from_gradient


def scale_floor(dtype):
    """The lower bound of a projected I_max (keeps it positive)."""
    return jnp.asarray(1e-12 if dtype == jnp.float64 else 1e-20, dtype)


def project_scale(s_ref, f, g, s_min):
    r"""The variable projection of I_max from a reference: $s = \max(s_0 - F/G, s_{\min})$
    (``s_min`` where $G = 0$: no usable light)."""
    pos = g > 0
    return jnp.maximum(jnp.where(pos, s_ref - f / jnp.where(pos, g, 1.0), s_min), s_min)


#: The sums of `gauss_newton_sums`, in order.
SUM_KEYS = ("rr", "rdp", "rdq", "dpdp", "dpdq", "dqdq", "edp", "edq", "er", "ee")


def _projection(rw, wi, s_ref):
    """$R^\top I / R^\top R$ over one light block (``(B, N)`` weighted values and images),
    ``s_ref`` where $R^\top R = 0$."""
    ((rr, ri),) = paired_sums([((rw, rw), (rw, wi))])
    pos = rr > 0
    return jnp.where(pos, ri / jnp.where(pos, rr, 1.0), s_ref)


def reference_scale(problem: Problem, p, q, s_ref, fresh):
    """The reference scale of a pass at gradients ``p, q`` (module docs): ``s_ref``, and
    where ``fresh (N,)`` (no scale of its own) the projection over the first light block,
    computed only when some pixel is fresh. (With one block the pass projects itself.)"""
    if problem.lights.shape[0] == 1:
        return s_ref

    def first_block():
        r = problem.rmap.shading(problem.lights[0], jnp.stack(normal_from_gradient(p, q)), (),
                                 problem.views)[0]
        return jnp.where(fresh, _projection(r * problem.sw[0], problem.wi[0], s_ref), s_ref)

    return jax.lax.cond(any_true(fresh), first_block, lambda: s_ref)


def gauss_newton_sums(problem: Problem, p, q, s):
    """The ten sums of the module docs at gradients ``p, q`` with the residuals
    $e = s_0 R - I$ (each ``(N,)``), as a dict (`SUM_KEYS`), and the reference $s_0$: ``s``
    with several light blocks or a given I_max (eq. 17), else the block's own projection
    (module docs). The map
    sees the problem's per-pixel views (``problem.views``, ``None``: the default view)."""
    rmap = problem.rmap
    views = problem.views
    one_block = problem.lights.shape[0] == 1 and not problem.normalized

    def block(acc, args, lights, images, sw, wi):
        pt, qt, st = args
        n, dndp, dndq = normal_and_tangents(pt, qt)
        r, (dp, dq) = rmap.shading(lights, n, (dndp, dndq), views)
        # R and ∂R/∂p share a loop as one complex array (jaxps._xla).
        (z,) = materialize([jax.lax.complex(r * sw, dp * sw)])
        rw, dpw = jnp.real(z), jnp.imag(z)
        dqw = materialize(dq * sw)
        if one_block:
            st = materialize(_projection(rw, wi, st))
            acc = acc[:-1] + (st,)
        e = st * rw - wi
        sums = paired_sums([
            ((rw, rw), (rw, dpw)), ((rw, dqw), (dpw, dpw)), ((dpw, dqw), (dqw, dqw)),
            ((e, dpw), (e, dqw)), ((e, rw), (e, e)),
        ])
        flat = [v for pair in sums for v in pair]
        return tuple(a + v for a, v in zip(acc, flat)) + acc[len(flat):]

    zero = jnp.zeros_like(p)
    s = s + zero
    out = problem.fold(block, (p, q, s), (zero,) * len(SUM_KEYS) + (s,))
    return dict(zip(SUM_KEYS, out[:-1])), out[-1]


def rereference(sums, delta):
    r"""The sums of residuals $e' = s_0 R - I$ moved to the scale $s_0 + \delta$
    ($e = e' + \delta R$): exact, no pass over the lights."""
    out = dict(sums)
    out["edp"] = sums["edp"] + delta * sums["rdp"]
    out["edq"] = sums["edq"] + delta * sums["rdq"]
    out["er"] = sums["er"] + delta * sums["rr"]
    out["ee"] = sums["ee"] + delta * (2.0 * sums["er"] + delta * sums["rr"])
    return out


def evaluate(problem: Problem, p, q, s_ref, fresh=None):
    """``(s, cost, sums)`` at gradients ``p, q``, in one pass: the projected I_max (the given
    imax for eq. 17), the cost, and the ten Gauss–Newton sums at that scale; ``s_ref`` the
    reference scale of the pass, ``fresh (N,)`` (or None) the points without one
    (`reference_scale`; module docs: the cost is exact in the change of scale)."""
    if problem.normalized:
        sums = gauss_newton_sums(problem, p, q, problem.imax)[0]
        return problem.imax, jnp.maximum(0.5 * sums["ee"], 0.0), sums
    if fresh is not None:
        s_ref = reference_scale(problem, p, q, s_ref, fresh)
    sums, s_ref = gauss_newton_sums(problem, p, q, s_ref)
    s = project_scale(s_ref, sums["er"], sums["rr"], scale_floor(p.dtype))
    sums = rereference(sums, s - s_ref)
    return s, jnp.maximum(0.5 * sums["ee"], 0.0), sums


def reduced_normal_equations(sums, s, normalized: bool):
    r"""$J^\top J = [[a, b], [b, c]]$ and $J^\top e = (g_0, g_1)$ of the reduced problem from
    the sums of `gauss_newton_sums` (module docs): ``(a, b, c, g0, g1)``, each ``(N,)``."""
    s2 = s * s
    if normalized:
        return s2 * sums["dpdp"], s2 * sums["dpdq"], s2 * sums["dqdq"], s * sums["edp"], \
            s * sums["edq"]
    rr = sums["rr"]
    cp, cq = projection_slopes(sums, s)
    a = s2 * sums["dpdp"] - 2.0 * s * cp * sums["rdp"] + cp * cp * rr
    b = s2 * sums["dpdq"] - s * (cp * sums["rdq"] + cq * sums["rdp"]) + cp * cq * rr
    c = s2 * sums["dqdq"] - 2.0 * s * cq * sums["rdq"] + cq * cq * rr
    g0 = s * sums["edp"] - cp * sums["er"]
    g1 = s * sums["edq"] - cq * sums["er"]
    return jnp.maximum(a, 0.0), b, jnp.maximum(c, 0.0), g0, g1


def projection_slopes(sums, s):
    r"""$c = (s R^\top D + e^\top D)/R^\top R$ (module docs; 0 where $R^\top R = 0$) from the
    sums at the point: ``(c_p, c_q)``, each ``(N,)`` (eq. 16)."""
    rr = sums["rr"]
    pos = rr > 0
    inv_rr = jnp.where(pos, 1.0 / jnp.where(pos, rr, 1.0), 0.0)
    return (s * sums["rdp"] + sums["edp"]) * inv_rr, (s * sums["rdq"] + sums["edq"]) * inv_rr


def scale_slope(sums, s, f0, f1):
    r"""The change $-c^\top\delta g$ of the projected I_max for a step $\delta g = -(f_0, f_1)$
    of the gradient ($\partial s^*/\partial g = -c$, module docs), from the sums at the point
    (eq. 16 only)."""
    cp, cq = projection_slopes(sums, s)
    return cp * f0 + cq * f1


def full_gram(sums, s, with_scale: bool):
    r"""Entries of the Gauss–Newton matrix of the full problem: ``(a, b, c)`` of
    $[[a, b], [b, c]]$ for $(p, q)$, or with ``with_scale`` ``(a, b, c, d, e, f)`` of
    $[[a, b, d], [b, c, e], [d, e, f]]$ for $(p, q, s)$."""
    s2 = s * s
    a, b, c = s2 * sums["dpdp"], s2 * sums["dpdq"], s2 * sums["dqdq"]
    if not with_scale:
        return a, b, c
    return a, b, c, s * sums["rdp"], s * sums["rdq"], sums["rr"]


def model_rows(rmap, lights, p, q, views=None):
    """The model $R(i_l, n(p, q), r)$ of all lights ``(K, 3)`` at gradients ``p, q (N,)``, one
    ``(K, N)`` array (vectorised over the lights; for the start table and IRLS); ``views``
    per-pixel view vectors ``(3, N)`` or ``None`` (the default view)."""
    return rmap.shading(lights, jnp.stack(normal_from_gradient(p, q)), (), views)[0]
