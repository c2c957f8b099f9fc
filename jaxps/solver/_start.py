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
projected out, or eq. 17): the LM loop evaluates both as its first trials
([`jaxps.solver._lm`]). Measured (K = 8, 256², eq. 12, float32, noise-free / 1 %):
median start error 7.5° → 0.21° / 0.62°, worst 23° → 3.8° / 10°; LM iterations 4.0 → 2.2
on average (max 11 → 4). For concrete inputs the table is built once per solve on the host
(`host_table`); under a transformation, in the traced solve.

**Perspective cameras.** The table is built for the orthographic view $r = (0, 0, 1)$ (it is
one table per map and rig, not per pixel), also when the problem carries per-pixel views
(`Problem.views`). With a perspective camera it is then an approximation of
$\mathcal L^{-1}$ at pixels away from the principal point (DiLiGenT's view vectors are
within 6° of the axis, so the entry is off by a fraction of the lobe's width; the
Lambertian start does not depend on the view at all). The LM loop compares both
candidates by their cost *with* the pixel's view and iterates with it, so the solution is
that of the perspective problem either way (measured: eq. 12, 8 lights at 40°, views 5-10°
off the axis, median error 6e-6°, 3.0 LM iterations on average against 3.1 for the
orthographic problem).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._xla import materialize, paired_sums, rowsum
from ._evaluate import model_rows
from ._exported import stored_call
from ._lambertian import adjugate3_sym_entries
from ._problem import Problem, normal_from_gradient

__all__ = [
    "lambertian_start", "normal_equation_sums", "adjugate_solution", "visible_gradient",
    "inverse_lambertian_table", "host_table", "table_lookup",
    "starting_gradients", "uses_table",
]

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


def normal_equation_sums(lights, w, wI):
    r"""The weighted Lambertian normal equations of one light block, summed over its ``B``
    lights: $m = \sum_l w_l i_l i_l^\top$ (the six entries ``m00, m01, m02, m11, m12,
    m22``) and $r = \sum_l w_l I_l i_l$ (``r0, r1, r2``), each ``(N,)``, from ``lights
    (B, 3)``, weights ``w`` and weighted images ``wI = w I``, each ``(B, N)``. Elementwise
    over the pixels (the einsums and stacked 3×3 systems ran as single-threaded contractions
    and strided copies)."""
    col = [lights[:, i : i + 1] for i in range(3)]
    sums = paired_sums([
        ((w, col[0] * col[0]), (w, col[0] * col[1])),
        ((w, col[0] * col[2]), (w, col[1] * col[1])),
        ((w, col[1] * col[2]), (w, col[2] * col[2])),
        ((wI, col[0]), (wI, col[1])),
    ])
    return tuple(v for pair in sums for v in pair) + (materialize(rowsum(wI * col[2])),)


def adjugate_solution(m00, m01, m02, m11, m12, m22, r0, r1, r2):
    """``(x, det, good)`` for the symmetric 3×3 system ``m x = r`` (entries ``(N,)``):
    ``x = adj(m) r`` (three ``(N,)``; ``det · m⁻¹ r``), the determinant, and where the
    system is regular (as `solve3x3_sym`)."""
    (c00, c01, c02, c11, c12, c22), det = adjugate3_sym_entries(m00, m01, m02, m11, m12, m22)
    scale = (m00 + m11 + m22) / 3.0
    good = jnp.abs(det) > 1e-6 * scale**3
    x = (c00 * r0 + c01 * r1 + c02 * r2, c01 * r0 + c11 * r1 + c12 * r2,
         c02 * r0 + c12 * r1 + c22 * r2)
    return x, det, good


def visible_gradient(x0, x1, x2):
    """The gradients ``(p, q)`` of the normal along ``(x0, x1, x2)``, kept visible and away
    from grazing (zenith <= ~80°)."""
    nz = jnp.maximum(x2, 0.18 * jnp.sqrt(x0 * x0 + x1 * x1) + 1e-30)
    return -x0 / nz, -x1 / nz


def lambertian_start(problem: Problem):
    """Starting gradients ``(p0, q0)``, each ``(N,)``, from weighted Lambertian least
    squares on the problem's usable observations (weights ``sw²``): the normal equations
    folded over the light blocks (`normal_equation_sums`), solved by the adjugate."""
    def block(acc, args, lights, images, sw, wi):
        return tuple(a + v for a, v in zip(acc, normal_equation_sums(lights, sw * sw, sw * wi)))

    zero = jnp.zeros(problem.n_pixels, problem.dtype)
    x, det, good = adjugate_solution(*problem.fold(block, (), (zero,) * 9))
    # Only the direction matters (the 1/det scale cancels in p, q); where the system is
    # singular, start at the camera axis.
    sign = jnp.where(det < 0, -1.0, 1.0)
    return visible_gradient(*(jnp.where(good, sign * v, d) for v, d in zip(x, (0.0, 0.0, 1.0))))


def _unit_xy(p, q):
    """``(n_x, n_y)`` of the normals of gradients ``p, q``."""
    return normal_from_gradient(p, q)[:2]


def _bin_of(nx, ny, bins, xp=jnp):
    """Flat table bin ``(N,)`` int32 of normals with components ``nx, ny``, and their
    offset from the bin centre in bin widths."""
    fx = (nx + 1.0) * (0.5 * bins)
    fy = (ny + 1.0) * (0.5 * bins)
    bx = xp.clip(xp.floor(fx), 0, bins - 1)
    by = xp.clip(xp.floor(fy), 0, bins - 1)
    off = xp.sqrt((fx - bx - 0.5) ** 2 + (fy - by - 0.5) ** 2)
    return (bx * bins + by).astype(np.int32), off


def table_samples(samples=None):
    """The gradients ``(p, q)`` (NumPy float64 ``(M,)``) of the normals the table is built
    from: a ``samples``² grid over $(n_x, n_y)$ within zenith ``TABLE_MAX_ZENITH_DEG``."""
    samples = TABLE_SAMPLES if samples is None else int(samples)
    u = (np.arange(samples) + 0.5) / samples * 2.0 - 1.0
    x, y = (v.ravel() for v in np.meshgrid(u, u, indexing="ij"))
    r2 = x * x + y * y
    keep = r2 <= np.sin(np.deg2rad(TABLE_MAX_ZENITH_DEG)) ** 2
    x, y, z = x[keep], y[keep], np.sqrt(1.0 - r2[keep])
    return -x / z, -y / z


def inverse_lambertian_table(rmap, lights, dtype, samples=None, bins=None, fill=None):
    r"""The table of $\mathcal L^{-1}$ (see the module docs): a complex ``(bins², 4)``
    array, one row per bin of the Lambertian estimate's $u = (n_x, n_y)$ (row-major, $n_x$
    first): the entry's gradient $g = p + iq$, its estimate $u(g) = u_x + iu_y$, and the
    rows $(A_{00} + iA_{01},\ A_{10} + iA_{11})$ of $A \approx \partial g/\partial u$ there
    (central differences between the neighbouring entries; 0 at edges and folds); NaN rows
    where the bin is empty. ``lights (K, 3)``; pure JAX (traceable in the map's parameters
    and the lights). [`host_table`][] builds the same table for concrete inputs."""
    ps, qs = (jnp.asarray(v, dtype) for v in table_samples(samples))
    ux, uy, usable = _table_estimates_traced(rmap, lights, ps, qs)  # the estimates u
    return _table_from_estimates(ps, qs, ux, uy, usable > 0.5, bins, fill, jnp)


def host_table(rmap, lights, dtype):
    """`inverse_lambertian_table` for a concrete map and lights, built outside the compiled
    solver: the map is rendered at the samples by a small compiled function, the rest
    (Lambertian estimates, binning, filling, differences) runs in NumPy (in the solver's
    chunk it took ~1 s of compile time and, at K = 96, 13 ms per chunk). The last few
    tables are kept (keyed by the map's structure and values and the lights), so repeated
    solves with one map and rig build it once. Returns a NumPy complex array."""
    leaves, treedef = jax.tree_util.tree_flatten(rmap)
    key = (treedef, tuple(_leaf_key(v) for v in leaves), _leaf_key(lights),
           jnp.dtype(dtype).name)
    if key not in _HOST_TABLES:
        if len(_HOST_TABLES) >= 8:
            _HOST_TABLES.pop(next(iter(_HOST_TABLES)))
        _HOST_TABLES[key] = _build_host_table(rmap, lights, dtype)
    return _HOST_TABLES[key]


_HOST_TABLES: dict = {}


def _leaf_key(v):
    if hasattr(v, "shape") and hasattr(v, "dtype"):
        a = np.asarray(v)
        return a.dtype.str, a.shape, a.tobytes()
    return type(v).__name__, repr(v)


def _build_host_table(rmap, lights, dtype, samples=None, bins=None, fill=None):
    ps, qs = table_samples(samples)
    ux, uy, usable = (np.asarray(v, np.float64) for v in stored_call(
        "table", _table_estimates, _table_estimates_traced, {}, rmap,
        jnp.asarray(lights, dtype), jnp.asarray(ps, dtype), jnp.asarray(qs, dtype)))
    table = _table_from_estimates(ps, qs, ux, uy, usable > 0.5, bins, fill, np)
    return table.astype(np.complex128 if dtype == jnp.float64 else np.complex64)


def _table_estimates_traced(rmap, lights, ps, qs):
    """The samples' Lambertian estimates ``(u_x, u_y)`` and whether each has ≥ 3 lit lights
    (as a float), from the map rendered at them: a small compiled function, elementwise
    over the samples (the same in NumPy float64, with einsums, took 37-134 ms per table at
    K = 96, more than a 1000-pixel robust solve; a joint fit builds one per evaluation)."""
    r = model_rows(rmap, lights, ps, qs)  # (K, M)
    lit = (r > 0).astype(r.dtype)
    ux, uy = _unit_xy(*lambertian_start(Problem.build(rmap, lights, r, lit)))
    return ux, uy, (jnp.sum(lit, axis=0) >= 3).astype(r.dtype)


_table_estimates = eqx.filter_jit(_table_estimates_traced)


def _table_from_estimates(ps, qs, ux, uy, usable, bins, fill, xp):
    """The table (see `inverse_lambertian_table`) from the samples' gradients ``ps, qs``,
    their Lambertian estimates ``ux, uy`` and whether they are usable (≥ 3 lit lights), in
    the array namespace ``xp`` (``jax.numpy`` or ``numpy``)."""
    bins = TABLE_BINS if bins is None else int(bins)
    fill = TABLE_FILL if fill is None else int(fill)
    on_host = xp is np
    keep = (lambda t: t) if on_host else materialize
    m = ps.shape[0]
    b, off = _bin_of(ux, uy, bins, xp)
    # Per bin, the sample nearest the centre: a scatter-min of (quantised offset, index).
    big = np.iinfo(np.int32).max
    key = xp.minimum(off * 1000.0, 2000.0).astype(np.int32) * m + xp.arange(m, dtype=np.int32)
    key = xp.where(usable, key, big)
    best = xp.full((bins * bins,), big, np.int32)
    if on_host:
        np.minimum.at(best, b, key)
    else:
        best = best.at[b].min(key)
    idx = xp.where(best < big, best % m, -1).reshape(bins, bins)

    # Empty bins take a neighbour's entry: ``fill`` passes over the 8 neighbours (of the
    # pass's starting table); in JAX one loop (traced once: the unrolled passes took
    # ~0.45 s of compile time).
    def fill_pass(_, idx):
        pad = xp.pad(idx, 1, constant_values=-1)
        for dx, dy in ((0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (1, 1), (-1, 1), (1, -1)):
            idx = xp.where(idx < 0, pad[1 + dx : 1 + dx + bins, 1 + dy : 1 + dy + bins], idx)
        return idx

    if on_host:
        for i in range(fill):
            idx = fill_pass(i, idx)
    else:
        idx = jax.lax.fori_loop(0, fill, fill_pass, idx)
    idx = idx.reshape(-1)
    filled = (idx >= 0).reshape(bins, bins)
    safe = xp.maximum(idx, 0)
    # Entries: the sample's gradient g and its estimate u (materialised: XLA would fuse the
    # fill passes into every consumer), stacked (4, bins, bins).
    ent = keep(xp.stack([ps[safe], qs[safe], ux[safe], uy[safe]]).reshape(4, bins, bins))
    # ∂g/∂u by central differences between the neighbouring entries along both table axes
    # (Δg = A Δu for the two difference pairs), where both neighbours exist and the
    # differences are not degenerate (a fold or an edge): the first-order correction of
    # the lookup (table_lookup).
    both = filled
    for axis in (0, 1):
        for shift in (1, -1):
            both = both & xp.roll(filled, shift, axis)
    edge = np.zeros((bins, bins), bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    both = both & ~edge
    d0 = xp.roll(ent, -1, 1) - xp.roll(ent, 1, 1)  # along n_x: (Δg_p, Δg_q, Δu_x, Δu_y)
    d1 = xp.roll(ent, -1, 2) - xp.roll(ent, 1, 2)  # along n_y
    dgp, dgq, dux, duy = d0[0], d0[1], d0[2], d0[3]
    egp, egq, eux, euy = d1[0], d1[1], d1[2], d1[3]
    det = dux * euy - eux * duy
    regular = both & (xp.abs(det) > 1e-3 * (dux * dux + duy * duy + eux * eux + euy * euy) + 1e-30)
    inv_det = xp.where(regular, 1.0 / xp.where(regular, det, 1.0), 0.0)
    # A = [Δg_x Δg_y] [Δu_x Δu_y]⁻¹.
    a00 = (dgp * euy - egp * duy) * inv_det
    a01 = (egp * dux - dgp * eux) * inv_det
    a10 = (dgq * euy - egq * duy) * inv_det
    a11 = (egq * dux - dgq * eux) * inv_det
    rows = xp.stack(
        [ent[0] + 1j * ent[1], ent[2] + 1j * ent[3], a00 + 1j * a01, a10 + 1j * a11], axis=-1
    ).reshape(bins * bins, 4)
    # Stored once: XLA:CPU would otherwise fuse (recompute) the table into every lookup.
    return keep(xp.where(filled.reshape(-1, 1), rows, xp.nan))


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


def starting_gradients(problem: Problem, init="auto", table=None):
    """The candidate starts ``(p0, q0, pt, qt)``, each ``(N,)``: the Lambertian start and,
    when ``init`` uses the table (`uses_table`), the inverse-Lambertian-table start (else
    ``None, None``). The LM loop starts each pixel from the better of the two by reduced
    cost (a forced trial of [`levenberg_marquardt`][jaxps.solver._lm.levenberg_marquardt]).
    ``table``: the map's table when already built (`host_table`), else built here."""
    if init not in INIT_MODES:
        raise ValueError(f"init must be one of {INIT_MODES}, got {init!r}")
    p0, q0 = lambertian_start(problem)
    rmap = problem.rmap
    if not uses_table(rmap, init):
        return p0, q0, None, None
    if table is None:
        table = inverse_lambertian_table(rmap, problem.real_lights, problem.dtype)
    pt, qt = table_lookup(table, p0, q0)
    return p0, q0, pt, qt


def uses_table(rmap, init: str) -> bool:
    """Whether ``init`` uses the inverse-Lambertian table for ``rmap``."""
    return init == "table" or (init == "auto" and not rmap.is_lambertian())
