r"""[`jaxps.solve`][]: per-pixel photometric stereo for any reflectance map.

Unnormalized (``imax=None``), eq. (16): $I_l = I_{\max} R(i_l, n)$, unknowns $n$ and
$I_{\max} > 0$. Normalized (``imax`` given), eq. (17): $I_l / I_{\max} = R(i_l, n)$, unknown
$n$. The paper solves (17) with Levenberg–Marquardt (§VIII); jaxps does the same for both.

Pipeline per pixel:

1. **Usable observations**: finite, non-negative values; above ``shadow_threshold`` (dark
   observations are taken as shadowed and dropped) and below ``saturation``. Fewer than
   ``min_lights`` usable observations → ``TOO_FEW_LIGHTS`` (or ``SATURATED``); any NaN,
   inf or negative value → ``INVALID_INPUT``; outside ``mask`` → ``MASKED``.
2. **Initialisation** by Lambertian least squares on the usable observations, corrected
   for the map by an inverse-Lambertian lookup table ([`jaxps.solver._start`]).
3. **Levenberg–Marquardt** in the pole-free gradient chart $g = (p, q)$ with $I_{\max}$
   eliminated by variable projection and clipped positive ([`jaxps.solver._problem`]).
   Backends: ``"fused"`` (jaxps' batched LM, the default, fast), ``"optimistix"``,
   ``"jaxopt"`` (vmapped library solvers).
4. **Safeguard** (``multistart=True``): a second LM run from the best of a few alternative
   starts away from the first solution. The better solution is kept (``result.restarted``
   marks pixels where the restart won). If both explain the data equally well but are more
   than ``ambiguity_angle_deg`` apart, the pixel is ``AMBIGUOUS`` — this is Theorem 6.1's
   non-uniqueness seen per pixel. A locally singular Jacobian
   $[R,\ \partial R/\partial p,\ \partial R/\partial q]$ (normalised Gram determinant below
   ``identifiability_tol``) is also ``AMBIGUOUS``.
5. **Uncertainty** from the Gauss–Newton approximation: $\mathrm{Cov}(x) = \hat\sigma^2
   (J^\top J)^{-1}$, $\hat\sigma^2 = 2C/(n_{used} - d)$ (or ``noise_std``²), propagated to
   the normal's angular standard deviation and to $I_{\max}$.

Gradients of the outputs with respect to the map's parameters, the lights, the images and a
known ``imax`` are given by the implicit function theorem ([`jaxps.solver._implicit`]), not
by unrolling iterations, whenever ``solve`` is called under a JAX transformation.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..geometry import angular_error_deg
from ..lights import is_concrete, validate
from ..reflectance import AbstractReflectanceMap
from ._backends import jaxopt_solve, optimistix_solve
from ._fused import fused_lm
from ._fused import gram as fused_gram
from ._fused import candidate_costs, lightsum
from ._implicit import implicit_solution
from ._lambertian import adjugate3_sym_entries
from ._problem import model
from ._start import INIT_MODES, starting_gradients
from ._status import Status, status_counts

__all__ = ["solve", "SolveResult"]

_BACKENDS = ("fused", "optimistix", "jaxopt")


class SolveResult(eqx.Module):
    """Per-pixel solution of [`jaxps.solve`][] (pixel shape ``S``, e.g. ``(H, W)``)."""

    normals: Float[Array, "*S 3"]
    """Unit normals in the SPEC §1 frame; the zero vector where nothing was solved
    (``MASKED``, ``TOO_FEW_LIGHTS``, ``SATURATED``, ``INVALID_INPUT``)."""
    imax: Float[Array, "*S"]
    """$I_{\\max}$: estimated (eq. 16) or the given value (eq. 17); 0 where not solved."""
    ok: Bool[Array, "*S"]
    """True where ``status == CONVERGED``: the solution is trustworthy."""
    status: Int[Array, "*S"]
    """[`Status`][jaxps.Status] codes (int8)."""
    residual: Float[Array, "*S"]
    """RMS residual over the used observations, in image intensity units."""
    n_used: Int[Array, "*S"]
    """Number of usable observations (lit, unsaturated, valid)."""
    iterations: Int[Array, "*S"]
    """LM iterations until convergence (of the kept start)."""
    normal_std_deg: Float[Array, "*S"]
    """Gauss–Newton angular standard deviation of the normal, degrees."""
    imax_std: Float[Array, "*S"]
    """Gauss–Newton standard deviation of $I_{\\max}$ (0 for eq. 17)."""
    identifiability: Float[Array, "*S"]
    """Normalised Gram determinant of the local Jacobian, in [0, 1]; near 0 = locally
    ambiguous (Theorem 6.1's $J \\approx 0$)."""
    restarted: Bool[Array, "*S"]
    """True where the multi-start safeguard found a better solution than the first run."""
    backend: str = eqx.field(static=True, default="fused")
    normalized: bool = eqx.field(static=True, default=False)

    def summary(self) -> dict[str, int]:
        """Pixel counts per status, e.g. ``{"CONVERGED": 4000, "MASKED": 96}``."""
        return status_counts(self.status)

    def angular_error_deg(self, normals_true: ArrayLike) -> Array:
        """Angle in degrees between the solution and ``normals_true`` (NaN where not ok)."""
        err = angular_error_deg(self.normals, jnp.asarray(normals_true, self.normals.dtype))
        return jnp.where(self.ok, err, jnp.nan)


# ----------------------------------------------------------------------------- core (pure JAX)


def _normal_soa(p, q):
    """Unit normal ``(n_x, n_y, n_z)`` of gradients ``p, q (N,)``, as three ``(N,)``."""
    inv = jax.lax.rsqrt(1.0 + p * p + q * q)
    return -p * inv, -q * inv, inv


def _dot3(a, b):
    """``a · b`` of vectors given as component triples of ``(N,)`` (elementwise: an axis
    reduction ran as a slow single-threaded library call)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _alt_starts(p, q, dtype):
    r"""Alternative starting gradients around the solutions ``p, q (N,)``: a list of C
    ``(p, q)`` pairs.

    Same azimuth with the zenith moved by ±10°, ±20°, ±30° (clipped to [0°, 75°]), and five
    fixed directions (zenith 45° at azimuths 0°, 90°, 180°, 270°, and the camera axis).
    Written without inverse trigonometric functions: $|g| = \tan\theta$ and
    $\tan(\theta + \delta) = (\tan\theta + \tan\delta)/(1 - \tan\theta\tan\delta)$.
    (XLA:CPU's vectorised ``atan`` crashed when compiled with 512-bit vectors.)
    """
    t = jnp.sqrt(p * p + q * q)  # tan(zenith)
    pos = t > 0
    inv_t = jnp.where(pos, 1.0 / jnp.where(pos, t, 1.0), 0.0)
    # Unit vector along g (the normal's azimuth + 180°); azimuth 0 at the camera axis.
    up, uq = jnp.where(pos, p * inv_t, -1.0), q * inv_t
    t_max = np.tan(np.deg2rad(75.0))
    out = []
    for off in (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0):
        td = np.tan(np.deg2rad(off))
        # θ + δ clipped to [0°, 75°]: below 0 where tan θ < -tan δ, above 75° where
        # θ > 75° - δ (never for δ ≤ -15°, as θ < 90°).
        tn = (t + td) / jnp.maximum(1.0 - t * td, 1e-30)
        if off < 0:
            tn = jnp.where(t <= -td, 0.0, tn)
        if 75.0 - off < 90.0:
            tn = jnp.where(t >= np.tan(np.deg2rad(75.0 - off)), t_max, tn)
        tn = jnp.clip(tn, 0.0, t_max)
        out.append((tn * up, tn * uq))
    tf = np.tan(np.deg2rad(45.0))
    for az in (0.0, 90.0, 180.0, 270.0):
        out.append(
            (jnp.full_like(p, -tf * np.cos(np.deg2rad(az))), jnp.full_like(p, -tf * np.sin(np.deg2rad(az))))
        )
    out.append((jnp.zeros_like(p), jnp.zeros_like(p)))
    return out


def _reduced_cost(rmap, lights, g, images, sw, imax):
    r = model(rmap, lights, g)
    rw = sw * r
    iw = sw * images
    if imax is None:
        rr = jnp.sum(rw * rw)
        s = jnp.maximum(jnp.where(rr > 0, jnp.sum(rw * iw) / jnp.where(rr > 0, rr, 1.0), 0.0), 0.0)
    else:
        s = imax
    e = s * rw - iw
    return 0.5 * jnp.sum(e * e)


def _run_backend(backend, rmap, lights, images, sw, imax, p0, q0, opts, n_iter, stop_at=None, s0=None, cost0=None):
    """One solver pass from ``(p0, q0)``; ``images, sw (K, N)``. Returns ``(p, q, s, cost,
    done, iters)``, each ``(N,)``."""
    if backend == "fused":
        st = fused_lm(
            rmap,
            lights,
            images,
            sw,
            imax,
            p0,
            q0,
            n_iter=n_iter,
            max_rotation=opts["max_rotation"],
            xtol=opts["xtol"],
            stol=opts["xtol_std"],
            stop_at=stop_at,
            s0=s0,
            cost0=cost0,
        )
        return st.p, st.q, st.s, st.cost, st.done, st.iters
    # The library backends are vmapped per pixel: rows are pixels.
    images, sw = images.T, sw.T
    g0 = jnp.stack([p0, q0], axis=1)
    s0 = jnp.ones(g0.shape[0], images.dtype)
    if imax is None:
        # Variable-projection start for I_max.
        r0 = jax.vmap(lambda g: model(rmap, lights, g))(g0) * sw
        rr = jnp.sum(r0 * r0, axis=1)
        s0 = jnp.where(rr > 0, jnp.sum(r0 * images * sw, axis=1) / jnp.where(rr > 0, rr, 1.0), 1.0)
        s0 = jnp.maximum(s0, 1e-6)
    if backend == "optimistix":
        g, s, conv, steps = optimistix_solve(
            rmap, lights, images, sw, imax, g0, s0,
            max_steps=opts["library_max_steps"], rtol=opts["library_rtol"], atol=opts["library_atol"],
        )
    else:
        g, s, conv, steps = jaxopt_solve(
            rmap, lights, images, sw, imax, g0, s0,
            max_steps=opts["library_max_steps"], tol=opts["library_tol"],
        )
    if imax is None:
        cost = jax.vmap(lambda gg, im, w: _reduced_cost(rmap, lights, gg, im, w, None))(g, images, sw)
    else:
        cost = jax.vmap(lambda gg, im, w, m: _reduced_cost(rmap, lights, gg, im, w, m))(g, images, sw, imax)
    return g[:, 0], g[:, 1], s, cost, conv, steps.astype(jnp.int32)


def _prefix_count(sel):
    """Inclusive prefix count of the bool vector ``sel (N,)``, int32 ``(N,)``.

    XLA:CPU's ``cumsum`` (and so ``jnp.nonzero``, which takes two of them) ran at ~5 ns
    per element, as long as several LM iterations of a batch; this computes the same by
    blocks of 32 with small triangular matrix products (exact: float32 counts below
    2²⁴), ~7× faster. Lengths that are not a multiple of 32 are padded.
    """
    n = sel.shape[0]
    if n >= 2**24:  # float32 counts would round
        return jnp.cumsum(sel.astype(jnp.int32))
    block = 32

    def csum(x):
        m = x.shape[0]
        if m <= block:
            return x @ jnp.triu(jnp.ones((m, m), x.dtype))
        pad = (-m) % block
        xb = jnp.pad(x, (0, pad)).reshape(-1, block)
        within = xb @ jnp.triu(jnp.ones((block, block), x.dtype))
        tot = within[:, -1]
        return (within + (csum(tot) - tot)[:, None]).reshape(-1)[:m]

    return csum(sel.astype(jnp.float32)).astype(jnp.int32)


def _compact_indices(sel, size):
    """The indices where ``sel (N,)`` is true, in order, padded with ``N`` to ``size``
    entries (as ``jnp.nonzero(sel, size=size, fill_value=N)[0]``, but from one fast prefix
    count and one scatter)."""
    n = sel.shape[0]
    target = jnp.where(sel, _prefix_count(sel) - 1, size)
    return jnp.full((size,), n, jnp.int32).at[target].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop", unique_indices=True
    )


#: Number of times the core has been traced (compiled); lets tests check that chunks reuse
#: one compilation.
TRACE_COUNT = 0

#: The compaction cascade: batch sizes as fractions of the chunk (see ``_solve_core``).
_CASCADE = (4, 64)


def _gauss_newton_summary(a, b, c, d=None, e=None, f=None):
    """From the entries of the symmetric Gauss–Newton matrix ($[[a, b], [b, c]]$, or
    $[[a, b, d], [b, c, e], [d, e, f]]$ with the scale), each ``(N,)``: the $(p, q)$ block
    of its inverse ``(i00, i01, i11)``, the ``(s, s)`` entry ``i22`` (0 without the scale),
    and the normalised determinant $\\det / \\prod \\mathrm{diag}$ in [0, 1]. Closed form
    (adjugate); singular matrices give a zero inverse."""
    dtype = a.dtype
    tiny = jnp.finfo(dtype).tiny
    if d is None:
        det = a * c - b * b
        good = det > tiny
        inv_det = jnp.where(good, 1.0 / jnp.where(good, det, 1.0), 0.0)
        i00, i01, i11, i22 = c * inv_det, -b * inv_det, a * inv_det, jnp.zeros_like(a)
        prod_diag = jnp.maximum(a, tiny) * jnp.maximum(c, tiny)
    else:
        # [[a, b, d], [b, c, e], [d, e, f]] in the (p, q, s) order.
        (c00, c01, _, c11, _, c22), det = adjugate3_sym_entries(a, b, d, c, e, f)
        good = det > tiny
        inv_det = jnp.where(good, 1.0 / jnp.where(good, det, 1.0), 0.0)
        i00, i01, i11, i22 = c00 * inv_det, c01 * inv_det, c11 * inv_det, c22 * inv_det
        prod_diag = jnp.maximum(a, tiny) * jnp.maximum(c, tiny) * jnp.maximum(f, tiny)
    ident = jnp.clip(det / prod_diag, 0.0, 1.0)
    return (i00, i01, i11), i22, ident


def _solve_core(rmap, lights, images, sw, imax, active, n_iter, opts):
    """Solve ``N`` pixels. ``images, sw (K, N)``; ``imax (N,)`` or None; ``active (N,)``;
    ``n_iter`` the (traced) iteration count of the first pass of the fused backend."""
    global TRACE_COUNT
    TRACE_COUNT += 1
    dtype = images.dtype
    backend = opts["backend"]
    p0, q0, s0, cost0 = starting_gradients(rmap, lights, images, sw, imax, opts["init"], with_cost=True)
    npx = p0.shape[0]
    fused = backend == "fused"
    # Pixels are handed on to later passes compacted, in a cascade: the first pass stops
    # once at most a quarter of the chunk is still iterating; those pixels continue as one
    # compacted quarter-size batch until at most a 64th is left, and that rest runs in
    # blocks of a 64th until convergence (second starts: blocks of a 128th). The work is
    # then about proportional to the pixels still iterating (cf. a vmapped while_loop,
    # which runs every pixel to the slowest one), while the batches stay large enough to
    # amortise the fixed cost of an iteration.
    def block_of(frac):
        return max(64, _round_up(npx // frac, 8)) if npx > 64 else npx

    cascade = sorted({block_of(f) for f in _CASCADE}, reverse=True)
    stop_at = cascade[0] if (fused and opts["refine"]) else None
    p, q, s, cost, done, iters = _run_backend(
        backend, rmap, lights, images, sw, imax, p0, q0, opts, n_iter, stop_at=stop_at, s0=s0, cost0=cost0
    )
    keys = ("p", "q", "s", "cost", "done", "iters")
    state = dict(zip(keys, (p, q, s, cost, done, iters)))

    def for_blocks(sel, size, carry, fn):
        """Run ``fn(carry, idx, valid, gi) -> carry`` on the pixels where ``sel``, compacted
        into blocks of ``size`` (as many blocks as needed, so the work is proportional to
        the number of selected pixels and no pixel is left out)."""
        idx_all = _compact_indices(sel, npx + size)
        n_blocks = (jnp.sum(sel) + size - 1) // size

        def body(bk, c):
            idx = jax.lax.dynamic_slice(idx_all, (bk * size,), (size,))
            valid = idx < npx
            return fn(c, idx, valid, jnp.minimum(idx, npx - 1))

        return jax.lax.fori_loop(0, n_blocks, body, carry)

    def run_on(gi, valid, p_start, q_start, steps, stop=0, s_start=None, cost_start=None):
        sw_i = sw[:, gi] * valid[None, :]
        return dict(zip(keys, _run_backend(
            backend, rmap, lights, images[:, gi], sw_i, None if imax is None else imax[gi],
            p_start, q_start, opts, steps, stop_at=stop if fused else None, s0=s_start, cost0=cost_start,
        )))

    def merged(st, idx, take, new):
        out = dict(st)
        for k_, v in new.items():
            cur = st[k_]
            old = cur[jnp.minimum(idx, npx - 1)]
            out[k_] = cur.at[idx].set(jnp.where(take, v, old), mode="drop")
        return out

    budget = n_iter + opts["refine_steps"]  # iterations per pixel, all passes together

    def refine_until(stop):
        def refine(st, idx, valid, gi):
            """Continue the pixels of one block from where ``st`` left them, until at most
            ``stop`` of them are still iterating (or the iteration budget is spent)."""
            spent = jnp.max(jnp.where(valid, st["iters"][gi], 0))
            new = run_on(
                gi, valid, st["p"][gi], st["q"][gi], jnp.maximum(budget - spent, 0), stop,
                st["s"][gi], st["cost"][gi],
            )
            new["iters"] = new["iters"] + st["iters"][gi]
            # The refinement starts where the previous pass stopped and LM never increases
            # the cost, so its result is taken (a cost comparison would hinge on rounding:
            # the same point evaluated in a differently sized loop can differ in the last
            # bit).
            return merged(st, idx, valid & jnp.isfinite(new["cost"]), new)

        return refine

    def run_cascade(st, sel):
        """The unconverged pixels of ``st`` among ``sel`` through the compacted passes."""
        for i, size in enumerate(cascade):
            stop = cascade[i + 1] if i + 1 < len(cascade) else 0
            st = for_blocks(sel & ~st["done"], size, st, refine_until(stop))
        return st

    if opts["refine"] and fused:
        state = run_cascade(state, active)

    restarted = jnp.zeros(npx, bool)
    ambiguous = jnp.zeros(npx, bool)
    mode = opts["multistart"]
    if mode:
        first = state
        nobs = lightsum(sw * sw)
        scale = lightsum(images * images * sw * sw) / jnp.maximum(nobs, 1.0)
        floor = 0.5 * nobs * (opts["ambiguity_rtol"] ** 2) * scale
        if mode == "all" or lights.shape[0] <= 4:
            sel, size = active, npx
        else:
            # More than four lights: Theorem 6.1's twin solutions are non-generic, so only
            # suspicious pixels get the second start: not converged, or a cost well above
            # the image's typical cost both per observation and relative to the pixel's
            # brightness (the local minima of sharp lobes misfit systematically; noise
            # alone does not put a pixel above both). Typical = median over a subsample
            # of ~256 pixels.
            stride = max(1, npx // 256)  # (XLA:CPU sorts slowly: ~0.15 ms for 1024)
            per_obs = first["cost"] / jnp.maximum(nobs, 1.0)
            rel = first["cost"] / jnp.maximum(scale, 1e-30)
            sub = active[::stride]
            typ_obs = jnp.nanmedian(jnp.where(sub, per_obs[::stride], jnp.nan))
            typ_rel = jnp.nanmedian(jnp.where(sub, rel[::stride], jnp.nan))
            high = (per_obs > 10.0 * typ_obs) & (rel > 10.0 * typ_rel) & (first["cost"] > floor)
            sel, size = active & (~first["done"] | high), block_of(128)
        eps_rel = 1e-10 if dtype == jnp.float64 else 1e-5

        whole = size == npx and fused and opts["refine"]

        def second(alt, idx, valid, gi):
            """The second start of the selected pixels: the best far-away candidate, then LM.
            On the whole chunk (K ≤ 4) this pass stops like the first one, and its
            stragglers go through the cascade below."""
            # The cheapest candidate at least restart_min_angle_deg from the first solution
            # (candidates unrolled: struct-of-arrays costs, a running minimum).
            p1, q1 = first["p"][gi], first["q"][gi]
            n1 = _normal_soa(p1, q1)
            min_cos = np.cos(np.deg2rad(opts["restart_min_angle_deg"]))
            cands = _alt_starts(p1, q1, dtype)
            costs = candidate_costs(
                rmap, lights, images[:, gi], sw[:, gi], None if imax is None else imax[gi], cands
            )
            best_c = jnp.full(gi.shape, jnp.inf, dtype)
            pa, qa = p1, q1
            for (cp, cq), cc in zip(cands, costs):
                far = _dot3(_normal_soa(cp, cq), n1) < min_cos
                cc = jnp.where(far & jnp.isfinite(cc), cc, jnp.inf)
                take = cc < best_c
                best_c = jnp.where(take, cc, best_c)
                pa, qa = jnp.where(take, cp, pa), jnp.where(take, cq, qa)
            if whole:
                new = run_on(gi, valid, pa, qa, n_iter, stop_at)
            else:
                new = run_on(gi, valid, pa, qa, budget)
            return merged(alt, idx, valid, new)

        def second_starts():
            """Second starts of the selected pixels, and the comparison with the first."""
            alt = dict(
                p=jnp.zeros_like(first["p"]), q=jnp.zeros_like(first["q"]), s=jnp.zeros_like(first["s"]),
                cost=jnp.full_like(first["cost"], jnp.inf), done=jnp.zeros(npx, bool), iters=jnp.zeros(npx, jnp.int32),
            )
            alt = for_blocks(sel, size, alt, second)
            if whole:
                alt = run_cascade(alt, sel)

            # Compare the two solutions of every selected pixel (elementwise over the chunk).
            cost1, cost2 = first["cost"], alt["cost"]
            # Costs closer than float resolution are ties: keep the first solution then.
            tie = 0.5 * nobs * eps_rel**2 * scale
            better = sel & jnp.isfinite(cost2) & (cost2 < cost1 * (1.0 - 1e-3) - tie)
            c_best = jnp.minimum(cost1, cost2)
            c_other = jnp.maximum(cost1, cost2)
            both_fit = c_other <= jnp.maximum(2.0 * c_best, floor)
            cos_apart = _dot3(_normal_soa(alt["p"], alt["q"]), _normal_soa(first["p"], first["q"]))
            apart = cos_apart < np.cos(np.deg2rad(opts["ambiguity_angle_deg"]))
            ambiguous = sel & both_fit & apart & first["done"] & alt["done"]
            restarted = better & apart
            return {k_: jnp.where(better, alt[k_], first[k_]) for k_ in keys}, ambiguous, restarted

        # Nothing selected (the usual case with many lights on clean data): skip the pass
        # and its bookkeeping over the chunk.
        state, ambiguous, restarted = jax.lax.cond(
            jnp.any(sel), second_starts, lambda: (first, jnp.zeros(npx, bool), jnp.zeros(npx, bool))
        )

    p, q, s, cost, done, iters = (state[k_] for k_ in keys)

    if opts["loss"] != "l2":
        # Robust loss by iteratively reweighted least squares (IRLS): the weights of the
        # M-estimator are recomputed from the residuals, then LM is rerun from the solution.
        for _ in range(opts["irls_passes"]):
            g = jnp.stack([p, q], axis=1)
            pred = jax.vmap(lambda gg: model(rmap, lights, gg))(g).T * (s if imax is None else imax)[None, :]
            e = pred - images
            if opts["robust_scale"] is None:
                scale_px = 0.05 * jnp.max(images * (sw > 0), axis=0, keepdims=True) + 1e-12
            else:
                scale_px = jnp.asarray(opts["robust_scale"], dtype)
            u = jnp.abs(e) / scale_px
            if opts["loss"] == "huber":
                w = jnp.where(u <= 1.0, 1.0, 1.0 / jnp.maximum(u, 1.0))
            else:  # cauchy
                w = 1.0 / (1.0 + u * u)
            sw = jnp.where(sw > 0, jnp.sqrt(w), 0.0).astype(dtype)
            p, q, s, cost, done, iters = _run_backend(backend, rmap, lights, images, sw, imax, p, q, opts, n_iter)

    if opts["differentiable"]:
        # Differentiable re-attachment of the solution (implicit function theorem); the
        # forward value is unchanged. Top-level (concrete) calls cannot be differentiated
        # and skip it.
        x = jnp.stack([p, q, s] if imax is None else [p, q], axis=1)
        x = implicit_solution((rmap, lights, images.T, imax), jax.lax.stop_gradient(x), sw.T)
        p, q = x[:, 0], x[:, 1]
        s = x[:, 2] if imax is None else imax

    # Local Jacobian, uncertainty, identifiability (elementwise over the pixels).
    p_ng, q_ng, s_ng = (jax.lax.stop_gradient(v) for v in (p, q, s))
    n_used = lightsum((sw > 0).astype(jnp.int32))
    n_par = 3 if imax is None else 2
    entries = fused_gram(rmap, lights, p_ng, q_ng, sw, s_ng, imax is None)
    (i00, i01, i11), i22, ident = _gauss_newton_summary(*entries)
    dof = jnp.maximum(n_used - n_par, 1)
    sigma2 = 2.0 * jax.lax.stop_gradient(cost) / dof
    if opts["noise_std"] is not None:
        sigma2 = jnp.full_like(sigma2, opts["noise_std"] ** 2)
    # Var of the normal's direction: trace(J_n Cov_g J_nᵀ) with J_n = ∂n/∂g, whose Gram
    # matrix is [[1 + q², -pq], [-pq, 1 + p²]] / (1 + p² + q²)².
    w2 = 1.0 + p_ng * p_ng + q_ng * q_ng
    var_n = sigma2 * (i00 * (1.0 + q_ng * q_ng) - 2.0 * i01 * p_ng * q_ng + i11 * (1.0 + p_ng * p_ng)) / (w2 * w2)
    normal_std = jnp.degrees(jnp.sqrt(jnp.maximum(var_n, 0.0)))
    imax_std = jnp.sqrt(jnp.maximum(sigma2 * i22, 0.0)) if imax is None else jnp.zeros_like(normal_std)
    ambiguous = ambiguous | (ident < opts["identifiability_tol"])

    nx, ny, nz = _normal_soa(p, q)
    finite = jnp.isfinite(nx) & jnp.isfinite(ny) & jnp.isfinite(nz) & jnp.isfinite(s)
    status = jnp.where(done, int(Status.CONVERGED), int(Status.MAX_STEPS))
    status = jnp.where(ambiguous, int(Status.AMBIGUOUS), status)
    status = jnp.where(finite, status, int(Status.NONFINITE))
    residual = jnp.sqrt(2.0 * jax.lax.stop_gradient(cost) / jnp.maximum(n_used, 1))
    # Inactive pixels: zero out.
    def on(v):
        return jnp.where(active, v, jnp.zeros((), v.dtype))

    return dict(
        normals=jnp.stack([on(nx), on(ny), on(nz)], axis=-1), imax=on(s), status=status,
        residual=on(residual), iterations=on(iters), normal_std_deg=on(normal_std),
        imax_std=on(imax_std), identifiability=on(ident), restarted=restarted & active,
    )


#: XLA options for the compiled core on CPU: 512-bit vectors (measured 10–20 % per LM
#: iteration on this 2-core AVX-512 CPU; plain XLA prefers 256-bit). Used only for float32
#: solves of maps built from jaxps' own classes (see ``_vector512_safe``); clear this dict
#: to compile every solve with XLA's defaults.
CPU_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}


def _vector512_safe(rmap, dtype) -> bool:
    """Whether the core may be compiled with ``CPU_COMPILER_OPTIONS``: float32, and every
    part of the map one of jaxps' own classes (no ``CustomLobe``, no user subclass or
    function). XLA:CPU's out-of-line vector intrinsics (seen: ``atan``, which ``arctan``,
    ``arctan2``, ``arcsin`` and ``arccos`` lower to) crashed with a misaligned load when
    called from 512-bit code; jaxps' maps and the core avoid them, user code may not."""
    if dtype != jnp.float32 or not CPU_COMPILER_OPTIONS:
        return False

    def ok(obj):
        if isinstance(obj, eqx.Module):
            cls = type(obj)
            if not cls.__module__.startswith("jaxps.") or cls.__name__ == "CustomLobe":
                return False
            return all(ok(getattr(obj, f.name, None)) for f in dataclasses.fields(obj))
        if isinstance(obj, (list, tuple)):
            return all(ok(v) for v in obj)
        if isinstance(obj, dict):
            return all(ok(v) for v in obj.values())
        return not callable(obj)

    return ok(rmap)


def _core_split(rmap_dyn, lights, images, sw, imax, active, n_iter, dyn_opts, rmap_static, static_opts):
    return _solve_core(
        eqx.combine(rmap_dyn, rmap_static), lights, images, sw, imax, active, n_iter,
        {**dict(static_opts), **dyn_opts},
    )


_compiled = {}


def _compiled_call(split_fn, rmap, dtype, opts, arrays, extra_static=(), top_level=True):
    """Call ``split_fn(rmap_dyn, *arrays, dyn_opts, rmap_static, static_opts, *extra_static)``
    jitted: the map's array leaves and the array options are traced, the rest is static
    (one compilation per map structure and option set). Compiler options are only allowed
    on a top-level jit, so a call under an outer transformation (``top_level=False``) uses
    XLA's defaults, as do float64 solves and user-defined maps (see ``_vector512_safe``)."""
    rmap_dyn, rmap_static = eqx.partition(rmap, eqx.is_array)
    dyn_opts = {k: v for k, v in opts.items() if isinstance(v, jax.Array)}
    static_opts = tuple(sorted((k, v) for k, v in opts.items() if k not in dyn_opts))
    wide = top_level and jax.default_backend() == "cpu" and _vector512_safe(rmap, dtype)
    key = (split_fn, jax.default_backend(), top_level, wide)
    if key not in _compiled:
        first_static = len(arrays) + 2
        _compiled[key] = jax.jit(
            split_fn,
            static_argnums=tuple(range(first_static, first_static + 2 + len(extra_static))),
            compiler_options=dict(CPU_COMPILER_OPTIONS) if wide else None,
        )
    return _compiled[key](rmap_dyn, *arrays, dyn_opts, rmap_static, static_opts, *extra_static)


# ----------------------------------------------------------------------------- input handling


def _observations_impl(images_kn, mask_flat, shadow_threshold, saturation, min_lights):
    """Usable-observation weights and the pre-solve status of every pixel:
    ``clean, sw (K, N)``, ``status, active, n_used (N,)``. Sums over the lights are unrolled
    (elementwise over the pixels)."""
    flat = images_kn  # (K, N)
    k = flat.shape[0]
    valid_obs = jnp.isfinite(flat) & (flat >= 0)
    pixel_valid = functools.reduce(jnp.logical_and, [valid_obs[l] for l in range(k)])
    clean = jnp.where(valid_obs, flat, 0.0)
    if shadow_threshold is None:
        peak = jnp.max(clean) if clean.size else jnp.asarray(1.0, clean.dtype)
        thr = 1e-3 * peak
    else:
        thr = jnp.asarray(shadow_threshold, clean.dtype)
    lit = clean > thr
    unsat = jnp.ones_like(lit) if saturation is None else clean < saturation
    usable = lit & unsat & valid_obs
    n_lit = sum((lit[l] & valid_obs[l]).astype(jnp.int32) for l in range(k))
    n_used = sum(usable[l].astype(jnp.int32) for l in range(k))
    status = jnp.full(flat.shape[1], int(Status.CONVERGED), jnp.int32)
    status = jnp.where(n_used < min_lights, int(Status.TOO_FEW_LIGHTS), status)
    status = jnp.where((n_used < min_lights) & (n_lit >= min_lights), int(Status.SATURATED), status)
    status = jnp.where(pixel_valid, status, int(Status.INVALID_INPUT))
    status = jnp.where(mask_flat, status, int(Status.MASKED))
    active = status == int(Status.CONVERGED)
    sw = jnp.where(usable & active[None, :], 1.0, 0.0).astype(clean.dtype)
    return clean, sw, status, active, n_used


_observations = eqx.filter_jit(_observations_impl)


def _prepare(images, lights, imax, mask, shadow_threshold, saturation, min_lights):
    images = jnp.asarray(images)
    if not jnp.issubdtype(images.dtype, jnp.floating):
        images = images.astype(jnp.result_type(float))
    lights = validate(lights, min_lights=3).astype(images.dtype)
    k = lights.shape[0]
    if images.ndim < 2 or images.shape[0] != k:
        raise ValueError(
            f"solve: images must have shape (K, H, W) or (K, N) with K = {k} (one image per "
            f"light), got {tuple(images.shape)}"
        )
    shape = images.shape[1:]
    if is_concrete(lights):
        lv = np.asarray(lights, dtype=float)
        sv = np.linalg.svd(lv, compute_uv=False)
        if sv[-1] < 1e-6 * sv[0]:
            raise ValueError(
                "solve: the lights are coplanar (the K×3 light matrix has rank < 3), so the "
                "normal is not determined; use at least three non-coplanar light directions"
            )
    if mask is None:
        n = int(np.prod(shape))
        mask_flat = jnp.ones(n, bool) if _under_transformation() else _all_true(n)
    else:
        mask = jnp.asarray(mask, bool)
        if mask.shape != shape:
            raise ValueError(f"solve: mask shape {tuple(mask.shape)} != image shape {shape}")
        mask_flat = mask.reshape(-1)
    if imax is None:
        imax_flat = None
    else:
        imax_arr = jnp.asarray(imax, images.dtype)
        if imax_arr.ndim and imax_arr.shape != shape:
            raise ValueError(
                f"solve: imax must be a scalar or have the pixel shape {shape}, got "
                f"{tuple(imax_arr.shape)}"
            )
        if is_concrete(imax_arr):
            iv = np.asarray(imax_arr)
            if not np.all(np.isfinite(iv)) or np.any(iv <= 0):
                raise ValueError("solve: a given imax must be finite and > 0 everywhere")
        imax_flat = jnp.broadcast_to(imax_arr, shape).reshape(-1)
    thr = None if shadow_threshold is None else float(shadow_threshold)
    sat = None if saturation is None else float(saturation)
    return images.reshape(k, -1), lights, shape, mask_flat, imax_flat, (thr, sat, int(min_lights))


def solve(
    images: Float[ArrayLike, "K *S"],
    lights: Float[ArrayLike, "K 3"],
    rmap: AbstractReflectanceMap,
    *,
    imax: Float[ArrayLike, "*S"] | float | None = None,
    mask: Bool[ArrayLike, "*S"] | None = None,
    backend: str = "fused",
    max_steps: int | None = None,
    multistart: bool | str = True,
    init: str = "auto",
    shadow_threshold: float | None = None,
    saturation: float | None = None,
    min_lights: int = 3,
    noise_std: float | None = None,
    max_rotation: float = 0.2,
    xtol: float | None = None,
    xtol_std: float | None = None,
    ambiguity_angle_deg: float = 2.0,
    ambiguity_rtol: float = 1e-3,
    identifiability_tol: float = 1e-3,
    loss: str = "l2",
    robust_scale: float | None = None,
    chunk_size: int = 65536,
    refine_steps: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    devices: list | str | None = None,
) -> SolveResult:
    r"""Solve the photometric stereo equations at every pixel (paper eq. 16 or 17).

    **Arguments:**

    - ``images``: ``(K, H, W)`` or ``(K, N)`` linear intensities, one image per light.
    - ``lights``: ``(K, 3)`` unit light directions (K ≥ 3, not coplanar).
    - ``rmap``: any [`AbstractReflectanceMap`][jaxps.reflectance.AbstractReflectanceMap].
    - ``imax``: ``None`` → unnormalized eq. (16), $I_{\max}$ estimated per pixel; a scalar
      or an ``(H, W)`` map → normalized eq. (17), only the normal is solved.
    - ``mask``: boolean ``(H, W)``; pixels outside are ``MASKED`` and not solved.
    - ``backend``: ``"fused"`` (default), ``"optimistix"`` or ``"jaxopt"``.
    - ``max_steps``: LM iterations of the first pass (fused: default 12 in float32 / 20 in
      float64, ending earlier once at most a quarter of the chunk is still iterating; library
      backends: maximum, default 100).
    - ``multistart``: the restart safeguard and the ambiguity test. ``True`` (default,
      "auto"): every pixel gets a second start when K ≤ 4 (where Theorem 6.1's twin
      solutions occur); with more lights only suspicious pixels (not converged, or a cost
      ten times the image's typical cost both per observation and relative to the pixel's
      brightness), processed in compacted blocks (no pixel is left out). ``"all"``: every
      pixel. ``False``: off.
    - ``init``: the starting normals. ``"lambertian"``: Lambertian least squares on the
      usable observations. ``"table"``: per pixel the better (lower reduced cost) of that
      and the map's inverse-Lambertian table, which undoes the distortion a forescatter
      lobe puts into the Lambertian estimate (see [`jaxps.solver._start`]; about 2 ms
      per chunk of 65 536 px for the table and the two cost evaluations, and ~40 % fewer
      LM iterations for eq. 12). ``"auto"`` (default): ``"lambertian"`` for Lambertian
      maps, else ``"table"``.
    - ``shadow_threshold``: observations ≤ this are dropped as shadowed (default
      ``1e-3 × max(images)``).
    - ``saturation``: observations ≥ this are dropped as saturated (default: none).
    - ``min_lights``: usable observations needed per pixel (≥ 3).
    - ``noise_std``: known noise level for the uncertainty (default: from the residual).
    - ``max_rotation``: LM step limit, radians of normal rotation per iteration.
    - ``xtol``: convergence when a step rotates the normal by less than this (radians;
      default 1e-4 in float32, i.e. 0.006°, 1e-10 in float64). Near the solution LM
      converges quadratically, so the error left after an accepted step of size δ is of
      order δ² (noise-free float32 round trips stay at ~5e-6° median); on noisy data a
      rejected step below ``xtol`` means the cost is at its float resolution.
    - ``xtol_std``: also converged when an accepted Gauss–Newton step rotates the normal by
      less than this many of its own standard deviations ($\sigma^2 (J^\top J)^{-1}$ from
      the residual): noisy pixels stop once they move far less than their uncertainty
      (default 0.05 in float32; 0, i.e. off, in float64, where full convergence is wanted,
      e.g. for gradients compared with finite differences). Used only where the pixel has
      at least 4 degrees of freedom (usable lights minus unknowns), so that the residual
      estimates the noise. Fused backend only.
    - ``ambiguity_angle_deg``, ``ambiguity_rtol``, ``identifiability_tol``: the ambiguity
      test (see the module docs).
    - ``loss``: ``"l2"`` (default), or a robust ``"huber"`` / ``"cauchy"`` loss against
      specular outliers, solved by three passes of iteratively reweighted LM with scale
      ``robust_scale`` (intensity units; default 5 % of the pixel's brightest usable value).
      Gradients then treat the final weights as fixed.
    - ``chunk_size``: pixels per compiled call; all chunks reuse one compilation.
    - ``refine_steps``: pixels not converged after the first pass continue, compacted: as
      one batch of a quarter of the chunk until at most a 64th is left, then in blocks of a
      64th, each until all its pixels converge, within ``max_steps + refine_steps``
      iterations per pixel in all (default ``3 × max_steps``; 0 disables, and the first
      pass then runs all ``max_steps``). Fused backend only.
    - ``progress``: optional ``progress(done, total)`` callback after each chunk.
    - ``devices``: ``None`` (default device), ``"all"`` or a list of JAX devices: each
      chunk's pixel axis is sharded over them (e.g. CPU devices made with
      ``XLA_FLAGS=--xla_force_host_platform_device_count=2``; for several hosts initialise
      ``jax.distributed`` first and pass ``"all"`` — each process must then call ``solve``
      on the same global arrays).

    **Returns:** a [`SolveResult`][jaxps.SolveResult] with maps of shape ``(H, W)``.

    **Raises** ``ValueError`` for wrong shapes, K < 3, coplanar or non-unit lights, bad
    ``imax`` or options. Bad *pixels* never raise: they get a status code.

    Under ``jax.jit``/``jax.grad`` (traced inputs) all pixels are solved in one call and
    gradients flow by the implicit function theorem.
    """
    if backend not in _BACKENDS:
        raise ValueError(f"solve: backend must be one of {_BACKENDS}, got {backend!r}")
    if loss not in ("l2", "huber", "cauchy"):
        raise ValueError(f"solve: loss must be 'l2', 'huber' or 'cauchy', got {loss!r}")
    if min_lights < 3:
        raise ValueError("solve: min_lights must be >= 3 (two normal angles and I_max)")
    if not isinstance(rmap, AbstractReflectanceMap):
        raise TypeError(
            f"solve: rmap must be a jaxps reflectance map, got {type(rmap).__name__}; "
            "e.g. jaxps.reflectance.tagare_eq12()"
        )
    images_kn, lights, shape, mask_flat, imax_flat, obs = _prepare(
        images, lights, imax, mask, shadow_threshold, saturation, min_lights
    )
    dtype = images_kn.dtype
    f64 = dtype == jnp.float64
    if max_steps is None:
        max_steps = (20 if f64 else 12) if backend == "fused" else 100
    if refine_steps is None:
        refine_steps = 3 * int(max_steps)
    opts = dict(
        backend=backend,
        max_steps=int(max_steps),
        multistart=_multistart_mode(multistart),
        init=_init_mode(init),
        max_rotation=float(max_rotation),
        xtol=float(xtol if xtol is not None else (1e-10 if f64 else 1e-4)),
        xtol_std=float(xtol_std if xtol_std is not None else (0.0 if f64 else 0.05)),
        noise_std=noise_std,
        ambiguity_angle_deg=float(ambiguity_angle_deg),
        ambiguity_rtol=float(ambiguity_rtol),
        identifiability_tol=float(identifiability_tol),
        loss=loss,
        robust_scale=None if robust_scale is None else float(robust_scale),
        irls_passes=3,
        restart_min_angle_deg=8.0,
        refine=bool(refine_steps),
        library_max_steps=int(max_steps),
        library_rtol=1e-8 if f64 else 1e-5,
        library_atol=1e-10 if f64 else 1e-6,
        library_tol=1e-12 if f64 else 1e-5,
    )
    # Under an outer jit the inputs may be concrete constants while everything computed
    # here is a tracer (the probe): both must be concrete for the chunked path.
    traced = _under_transformation() or not all(
        is_concrete(x)
        for x in jax.tree_util.tree_leaves(eqx.filter((rmap, lights, images_kn, imax, mask_flat), eqx.is_array))
    )
    npx = images_kn.shape[1]
    # The fused backend's iteration counts are traced arguments (one compilation for any
    # count); everything else in the options is static.
    # (Cached device scalars, except under a transformation, where they would be tracers.)
    as_int32 = jnp.int32 if traced else _int32_scalar
    n_steps = as_int32(opts["max_steps"])
    core_opts = dict(opts, max_steps=None, refine_steps=as_int32(int(refine_steps)), differentiable=traced)
    stat = (obs, tuple(shape), backend, imax is not None)
    single_device = devices is None or (devices != "all" and len(list(devices)) <= 1) or (
        devices == "all" and len(jax.devices()) == 1
    )
    if traced or npx == 0:
        return _compiled_call(
            _whole_split, rmap, dtype, core_opts, (lights, images_kn, mask_flat, imax_flat, n_steps), (stat,),
            top_level=False,
        )
    if single_device and npx <= int(chunk_size) and (mask is None or np.mean(np.asarray(mask_flat)) >= 0.75):
        # One chunk holds the image and (nearly) every pixel is to be solved: one
        # computation from the images to the result (pixels found unusable on the way are
        # carried along, flagged and zeroed, rather than gathered out).
        res = _compiled_call(
            _whole_split, rmap, dtype, core_opts, (lights, images_kn, mask_flat, imax_flat, n_steps), (stat,)
        )
        if progress is not None:
            jax.block_until_ready(res.status)
            progress(npx, npx)
        return res

    clean, sw, status0, active, n_used = _observations(images_kn, mask_flat, *obs)
    # Concrete inputs: solve only the active pixels, in fixed-size chunks (one compilation).
    idx = np.nonzero(np.asarray(active))[0]
    n_act = idx.size
    results = {}
    if n_act:
        n_dev = 1
        sharding = None
        if devices is not None:
            devs = jax.devices() if devices == "all" else list(devices)
            n_dev = len(devs)
            if n_dev > 1:
                mesh = jax.sharding.Mesh(np.asarray(devs), ("px",))
                sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("px"))
        csize = min(int(chunk_size), _round_up(n_act, 256))
        csize = _round_up(csize, max(n_dev, 1))
        n_chunks = math.ceil(n_act / csize)
        pad = n_chunks * csize - n_act
        idx_p = np.concatenate([idx, np.full(pad, idx[0] if n_act else 0)])
        act_p = np.concatenate([np.ones(n_act, bool), np.zeros(pad, bool)])
        pieces = []
        for c in range(n_chunks):
            sl = jnp.asarray(idx_p[c * csize:(c + 1) * csize])
            args = [*_gather_rows(clean, sw, imax_flat, sl), jnp.asarray(act_p[c * csize:(c + 1) * csize])]
            if sharding is not None:
                args = [None if a is None else jax.device_put(a, sharding) for a in args]
            pieces.append(_compiled_call(_core_split, rmap, dtype, core_opts, (lights, *args, n_steps)))
            if progress is not None:
                jax.block_until_ready(pieces[-1]["status"])  # report work done, not dispatched
                progress(min((c + 1) * csize, n_act), n_act)
        if len(pieces) == 1:
            results = {key: v[:n_act] for key, v in pieces[0].items()}
        else:
            for key in pieces[0]:
                results[key] = jnp.concatenate([p[key] for p in pieces], axis=0)[:n_act]
    out = _scatter(results, jnp.asarray(idx), npx, dtype)
    return _assemble(out, status0, active, n_used, shape, backend, imax is not None)


@jax.jit
def _gather_rows(clean, sw, imax_flat, sl):
    """The rows ``sl`` of one chunk, gathered in one dispatch."""
    return clean[:, sl], sw[:, sl], None if imax_flat is None else imax_flat[sl]


def _init_mode(init):
    if init not in INIT_MODES:
        raise ValueError(f"solve: init must be one of {INIT_MODES}, got {init!r}")
    return init


def _under_transformation() -> bool:
    """Whether ``solve`` runs under ``jit``/``grad``/``vmap`` (inputs may then be concrete
    constants while everything computed from them is traced)."""
    try:
        from jax._src import core as jax_core

        return not jax_core.trace_state_clean()
    except (ImportError, AttributeError):  # pragma: no cover - other JAX versions
        return isinstance(jnp.zeros((), bool), jax.core.Tracer)


@functools.lru_cache(maxsize=64)
def _int32_scalar(v: int):
    """A device int32 scalar (cached: creating one is an eager dispatch per call; only
    outside transformations)."""
    return jnp.int32(v)


@functools.lru_cache(maxsize=8)
def _all_true(n: int):
    """The all-true pixel mask of ``n`` pixels (cached, as ``_int32_scalar``)."""
    return jnp.ones(n, bool)


def _multistart_mode(m):
    if m in (True, "auto"):
        return True
    if m in (False, None, "off"):
        return False
    if m == "all":
        return "all"
    raise ValueError(f"solve: multistart must be True/'auto', 'all' or False, got {m!r}")


def _round_up(x, m):
    return int(math.ceil(x / m) * m)


@eqx.filter_jit
def _scatter(results, idx, npx, dtype):
    zeros = {
        "normals": jnp.zeros((npx, 3), dtype),
        "imax": jnp.zeros(npx, dtype),
        "status": jnp.zeros(npx, jnp.int32),
        "residual": jnp.zeros(npx, dtype),
        "iterations": jnp.zeros(npx, jnp.int32),
        "normal_std_deg": jnp.zeros(npx, dtype),
        "imax_std": jnp.zeros(npx, dtype),
        "identifiability": jnp.zeros(npx, dtype),
        "restarted": jnp.zeros(npx, bool),
    }
    if not results:
        return zeros
    return {k: v.at[idx].set(results[k].astype(v.dtype)) for k, v in zeros.items()}


def _assemble_impl(out, status0, active, n_used, shape, backend, normalized):
    status = jnp.where(active, out["status"], status0).astype(jnp.int8)
    imax_out = out["imax"]
    ok = status == int(Status.CONVERGED)

    def rs(x, extra=()):
        return x.reshape(tuple(shape) + extra)

    return SolveResult(
        normals=rs(out["normals"], (3,)),
        imax=rs(imax_out),
        ok=rs(ok),
        status=rs(status),
        residual=rs(out["residual"]),
        n_used=rs(jnp.where(active, n_used, n_used).astype(jnp.int32)),
        iterations=rs(out["iterations"].astype(jnp.int32)),
        normal_std_deg=rs(out["normal_std_deg"]),
        imax_std=rs(out["imax_std"]),
        identifiability=rs(out["identifiability"]),
        restarted=rs(out["restarted"]),
        backend=backend,
        normalized=normalized,
    )


_assemble = eqx.filter_jit(_assemble_impl)


def _whole_split(rmap_dyn, lights, images_kn, mask_flat, imax, n_iter, dyn_opts, rmap_static, static_opts, stat):
    """Observations, core and result in one computation (one chunk holds every pixel)."""
    obs, shape, backend, normalized = stat
    clean, sw, status0, active, n_used = _observations_impl(images_kn, mask_flat, *obs)
    out = _core_split(rmap_dyn, lights, clean, sw, imax, active, n_iter, dyn_opts, rmap_static, static_opts)
    return _assemble_impl(out, status0, active, n_used, shape, backend, normalized)
