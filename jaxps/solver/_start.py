r"""Starting normals for the per-pixel solve: Lambertian least squares, corrected for the map.

**Lambertian start.** Weighted Lambertian least squares on the usable observations,
$\tilde n = (L^\top W L)^{-1} L^\top W I$ (solved by the 3×3 adjugate, elementwise over the
pixels), taken as the gradient $g_L = (-\tilde n_x, -\tilde n_y)/\tilde n_z$.

**Why it is not enough.** For a map with a forescatter lobe the Lambertian estimate is a
strongly distorted function $n_L = \mathcal L(n)$ of the true normal: under 8 lights at
zenith 40° and the eq. (12) map, a normal 4° off the camera axis is estimated at 13°, one
at 20° at 43° (errors up to 23°), and LM then needs 5–11 iterations instead of 2–3
(its Gauss–Newton steps are poor that far from the solution of so sharp a lobe).

**Inverse-Lambertian table** (``init="table"``, the default for maps other than
Lambertian). $\mathcal L$ depends only on the map and the lights, not on $I_{\max}$ (the
least-squares direction is scale-free), so it is tabulated once per solve: the map is
rendered at a grid of ``TABLE_SAMPLES``² normals (zenith ≤ 80°, lit lights only), each
sample's Lambertian estimate is binned on a ``TABLE_BINS``² grid over $(n_{L,x}, n_{L,y})
\in [-1, 1]^2$, and each bin keeps the sample whose estimate is nearest its centre; empty
bins (where $\mathcal L$ expands) take a neighbour's entry (``TABLE_FILL`` passes). Each
entry also stores its own estimate $u_b$ and $A_b \approx \partial g/\partial u$ from
central differences with the neighbouring entries, so a pixel whose Lambertian estimate is
$u$ starts from $g_b + A_b(u - u_b)$: $\mathcal L^{-1}$ to first order within the bin.
Where $\mathcal L$ folds (several normals with one estimate, e.g. Phong lobes) or a pixel's
usable lights differ from the lit ones, the entry can be wrong, so each pixel starts from
whichever of the two candidates has the lower reduced cost (eq. 16 with $I_{\max}$
projected out, or eq. 17). Measured (K = 8, 256², eq. 12, float32, noise-free / 1 %):
median start error 7.5° → 0.21° / 0.62°, worst 23° → 3.8° / 10°; LM iterations 4.0 → 2.2
on average (max 11 → 4); the start costs ~2 ms (table ~0.4, two cost evaluations ~1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._fused import candidate_costs, materialize, model_rows
from ._lambertian import adjugate3_sym_entries

__all__ = ["lambertian_start", "inverse_lambertian_table", "table_lookup", "starting_gradients"]

#: Samples per axis of the normal grid the table is built from (about 0.78 × this² normals
#: inside zenith 80°).
TABLE_SAMPLES = 128
#: Bins per axis of the table over the Lambertian estimate's $(n_x, n_y)$.
TABLE_BINS = 64
#: Passes that fill empty bins from their 8 neighbours.
TABLE_FILL = 3
#: Largest sample zenith, degrees.
TABLE_MAX_ZENITH_DEG = 80.0
#: Largest first-order correction of a table entry (gradient units, ~17° at the axis).
TABLE_MAX_CORRECTION = 0.3

#: The values of ``solve(init=...)``.
INIT_MODES = ("auto", "lambertian", "table")


def lambertian_start(lights, images, sw):
    """Starting gradients ``(p0, q0)``, each ``(N,)``, from weighted Lambertian least
    squares; ``lights (K, 3)``, ``images, sw (K, N)`` (``sw`` the square-root weights)."""
    w = sw * sw
    wi = w * images
    k = lights.shape[0]
    # Weighted normal equations m = Σ_l w_l l_l l_lᵀ, b = Σ_l w_l I_l l_l, unrolled over the
    # lights, solved by the adjugate: everything elementwise over the pixels (the einsums
    # and stacked 3×3 systems ran as single-threaded contractions and strided copies).
    def msum(i, j):
        return sum(w[l] * lights[l, i] * lights[l, j] for l in range(k))

    m00, m01, m02, m11, m12, m22 = msum(0, 0), msum(0, 1), msum(0, 2), msum(1, 1), msum(1, 2), msum(2, 2)
    b0, b1, b2 = (sum(wi[l] * lights[l, i] for l in range(k)) for i in range(3))
    (c00, c01, c02, c11, c12, c22), det = adjugate3_sym_entries(m00, m01, m02, m11, m12, m22)
    scale = (m00 + m11 + m22) / 3.0
    good = jnp.abs(det) > 1e-6 * scale**3  # as solve3x3_sym
    x0 = c00 * b0 + c01 * b1 + c02 * b2
    x1 = c01 * b0 + c11 * b1 + c12 * b2
    x2 = c02 * b0 + c12 * b1 + c22 * b2
    # Only the direction matters (the 1/det scale cancels in p, q); where the system is
    # singular, start at the camera axis. Keep the start visible and away from grazing
    # (zenith <= ~80°).
    sign = jnp.where(det < 0, -1.0, 1.0)
    x0, x1, x2 = (jnp.where(good, sign * x, v) for x, v in ((x0, 0.0), (x1, 0.0), (x2, 1.0)))
    nz = jnp.maximum(x2, 0.18 * jnp.sqrt(x0 * x0 + x1 * x1) + 1e-30)
    return -x0 / nz, -x1 / nz


def _unit_xy(p, q):
    """``(n_x, n_y)`` of the normals of gradients ``p, q``."""
    inv = jax.lax.rsqrt(1.0 + p * p + q * q)
    return -p * inv, -q * inv


def _bin_of(nx, ny, bins):
    """Flat table bin ``(N,)`` int32 of normals with components ``nx, ny``, and their
    offset from the bin centre in bin widths."""
    fx = (nx + 1.0) * (0.5 * bins)
    fy = (ny + 1.0) * (0.5 * bins)
    bx = jnp.clip(jnp.floor(fx), 0, bins - 1)
    by = jnp.clip(jnp.floor(fy), 0, bins - 1)
    off = jnp.sqrt((fx - bx - 0.5) ** 2 + (fy - by - 0.5) ** 2)
    return (bx * bins + by).astype(jnp.int32), off


def inverse_lambertian_table(rmap, lights, dtype, samples=None, bins=None, fill=None):
    r"""The table of $\mathcal L^{-1}$ (see the module docs): a complex ``(bins², 4)``
    array, one row per bin of the Lambertian estimate's $u = (n_x, n_y)$ (row-major, $n_x$
    first): the entry's gradient $g = p + iq$, its estimate $u(g) = u_x + iu_y$, and the
    rows $(A_{00} + iA_{01},\ A_{10} + iA_{11})$ of $A \approx \partial g/\partial u$ there
    (central differences between the neighbouring entries; 0 at edges and folds); NaN rows
    where the bin is empty. ``lights (K, 3)``; pure JAX (traceable in the map's parameters
    and the lights)."""
    samples = TABLE_SAMPLES if samples is None else int(samples)
    bins = TABLE_BINS if bins is None else int(bins)
    fill = TABLE_FILL if fill is None else int(fill)
    u = (np.arange(samples) + 0.5) / samples * 2.0 - 1.0
    x, y = (v.ravel() for v in np.meshgrid(u, u, indexing="ij"))
    r2 = x * x + y * y
    keep = r2 <= np.sin(np.deg2rad(TABLE_MAX_ZENITH_DEG)) ** 2
    x, y, z = x[keep], y[keep], np.sqrt(1.0 - r2[keep])
    m = x.size
    ps, qs = jnp.asarray(-x / z, dtype), jnp.asarray(-y / z, dtype)
    r = model_rows(rmap, lights, ps, qs)  # (K, M)
    lit = (r > 0).astype(dtype)
    ul = _unit_xy(*lambertian_start(lights, r, lit))  # the samples' estimates u
    b, off = _bin_of(*ul, bins)
    # Per bin, the sample nearest the centre: a scatter-min of (quantised offset, index).
    big = np.iinfo(np.int32).max
    key = jnp.minimum(off * 1000.0, 2000.0).astype(jnp.int32) * m + jnp.arange(m, dtype=jnp.int32)
    usable = sum(lit[l] for l in range(lit.shape[0])) >= 3
    key = jnp.where(usable, key, big)
    best = jnp.full((bins * bins,), big, jnp.int32).at[b].min(key)
    idx = jnp.where(best < big, best % m, -1).reshape(bins, bins)
    for _ in range(fill):  # empty bins take a neighbour's entry
        pad = jnp.pad(idx, 1, constant_values=-1)
        for dx, dy in ((0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (1, 1), (-1, 1), (1, -1)):
            idx = jnp.where(idx < 0, pad[1 + dx : 1 + dx + bins, 1 + dy : 1 + dy + bins], idx)
    idx = idx.reshape(-1)
    filled = (idx >= 0).reshape(bins, bins)
    safe = jnp.maximum(idx, 0)
    # Entries: the sample's gradient g and its estimate u (materialised: XLA would fuse the
    # fill passes into every consumer).
    gp, gq, ux, uy = (
        v.reshape(bins, bins)
        for v in materialize((ps[safe], qs[safe], ul[0][safe], ul[1][safe]))
    )
    # ∂g/∂u by central differences between the neighbouring entries along both table axes
    # (Δg = A Δu for the two difference pairs), where both neighbours exist and the
    # differences are not degenerate (a fold or an edge): the first-order correction of
    # the lookup (table_lookup).
    def diff(v, axis):
        lo = jnp.roll(v, 1, axis)
        hi = jnp.roll(v, -1, axis)
        return hi - lo

    both = filled
    for axis in (0, 1):
        for shift in (1, -1):
            both = both & jnp.roll(filled, shift, axis)
    edge = np.zeros((bins, bins), bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    both = both & ~edge
    dux, duy, dgp, dgq = (diff(v, 0) for v in (ux, uy, gp, gq))  # along n_x
    eux, euy, egp, egq = (diff(v, 1) for v in (ux, uy, gp, gq))  # along n_y
    det = dux * euy - eux * duy
    regular = both & (jnp.abs(det) > 1e-3 * (dux * dux + duy * duy + eux * eux + euy * euy) + 1e-30)
    inv_det = jnp.where(regular, 1.0 / jnp.where(regular, det, 1.0), 0.0)
    # A = [Δg_x Δg_y] [Δu_x Δu_y]⁻¹.
    a00 = (dgp * euy - egp * duy) * inv_det
    a01 = (egp * dux - dgp * eux) * inv_det
    a10 = (dgq * euy - egq * duy) * inv_det
    a11 = (egq * dux - dgq * eux) * inv_det
    rows = jnp.stack(
        [jax.lax.complex(gp, gq), jax.lax.complex(ux, uy), jax.lax.complex(a00, a01), jax.lax.complex(a10, a11)],
        axis=-1,
    ).reshape(bins * bins, 4)
    # Stored once: XLA:CPU would otherwise fuse (recompute) the table into every lookup.
    return materialize(jnp.where(filled.reshape(-1, 1), rows, jnp.nan))


def table_lookup(table, p0, q0):
    r"""The table start of pixels whose Lambertian start is ``p0, q0 (N,)``: ``(p, q)``.

    With the bin's entry $g_b$, its estimate $u_b$ and $A_b \approx \partial g/\partial u$,
    the pixel's estimate $u$ gives $g = g_b + A_b(u - u_b)$ (first order in the offset
    within the bin; the correction is limited to ``TABLE_MAX_CORRECTION`` in gradient
    units). The Lambertian start itself where the bin is empty."""
    bins = int(round(np.sqrt(table.shape[0])))
    ux, uy = _unit_xy(p0, q0)
    row = table[_bin_of(ux, uy, bins)[0]]  # (N, 4): one gather
    du_x = ux - jnp.real(row[:, 1])
    du_y = uy - jnp.imag(row[:, 1])
    dp = jnp.real(row[:, 2]) * du_x + jnp.imag(row[:, 2]) * du_y
    dq = jnp.real(row[:, 3]) * du_x + jnp.imag(row[:, 3]) * du_y
    size = jnp.sqrt(dp * dp + dq * dq)
    shrink = jnp.minimum(1.0, TABLE_MAX_CORRECTION / jnp.maximum(size, 1e-30))
    tp, tq = jnp.real(row[:, 0]) + shrink * dp, jnp.imag(row[:, 0]) + shrink * dq
    ok = jnp.isfinite(tp) & jnp.isfinite(tq)
    return jnp.where(ok, tp, p0), jnp.where(ok, tq, q0)


def _is_lambertian(rmap) -> bool:
    """Whether the map is (statically) Lambertian, where the Lambertian start is exact."""
    from ..reflectance._directions import LightDirection
    from ..reflectance._lobes import NormalLobe
    from ..reflectance._mlobed import Lambertian, MLobedMap

    if type(rmap) is Lambertian:
        return True
    if type(rmap) is MLobedMap and all(
        type(lb) is NormalLobe and type(lb.direction) is LightDirection for lb in rmap.lobes
    ):
        try:
            return float(rmap.backscatter) == 0.0
        except (TypeError, jax.errors.ConcretizationTypeError):
            return False
    return False


def starting_gradients(rmap, lights, images, sw, imax, init="auto", with_cost=False):
    """Starting gradients ``(p0, q0)``, each ``(N,)``: the Lambertian start, or (``init``
    ``"table"``, or ``"auto"`` for non-Lambertian maps) the better by reduced cost of the
    Lambertian and the inverse-Lambertian-table start. ``images, sw (K, N)``, ``imax (N,)``
    or None. With ``with_cost``: ``(p0, q0, s0, cost0)``, the last two the projected
    I_max and the cost at the start where they were evaluated (the table start), else
    None."""
    if init not in INIT_MODES:
        raise ValueError(f"init must be one of {INIT_MODES}, got {init!r}")
    p0, q0 = lambertian_start(lights, images, sw)
    if init == "lambertian" or (init == "auto" and _is_lambertian(rmap)):
        return (p0, q0, None, None) if with_cost else (p0, q0)
    table = inverse_lambertian_table(rmap, lights, images.dtype)
    pt, qt = table_lookup(table, p0, q0)
    (s0, c0), (st, ct) = candidate_costs(rmap, lights, images, sw, imax, [(p0, q0), (pt, qt)], with_scale=True)
    take = jnp.isfinite(ct) & ~(ct >= c0)
    p, q = jnp.where(take, pt, p0), jnp.where(take, qt, q0)
    if not with_cost:
        return p, q
    return p, q, jnp.where(take, st, s0), jnp.where(take, ct, c0)
