r"""Theorem 6.1 for a rig: is $(I_{\max}, n)$ globally unique on the lit region $A$?

**Theorem 6.1 (paper §VI).** For three lights, *if the normalized equation (17) is uniquely
solvable*, the unnormalized equation (16) has two distinct solutions
$(I_{\max,1}, n_1) \ne (I_{\max,2}, n_2)$, i.e. $R(n_2) = \beta R(n_1)$ with $\beta > 0$,
iff $J$ of eq. (44) vanishes somewhere in $A$. Since $A$ is connected for the rigs of
interest, this is: **$J$ keeps one sign on $A$ ⇔ unique**.

[`theorem61`][jaxps.uniqueness.theorem61] samples $A$ on a cell-centred $(\theta, \phi)$
grid and tests the sign of the pole-free $\tilde J = J/\sin\theta$ (same sign as $J$ for
$\theta > 0$, no spurious zero at the pole; [`jaxps.uniqueness._jacobian`][]). It checks the
theorem's hypothesis with [`jaxps.uniqueness.normalized_uniqueness`][] (a proof by Lemma 5.3
for m-lobed maps where it applies, else the numerical search), and when $J$ changes sign it
produces a witness pair with [`jaxps.uniqueness.find_witness`][].

**What is proven and what is evidence.**

- $K = 3$, $J$ one-signed on the samples, normalized equation proven unique: unique by
  Theorem 6.1, up to the sampling of $A$ (a sign change confined between samples, thinner
  than the grid spacing, would be missed; raise ``resolution`` to tighten).
- $K = 3$, $J$ changes sign: not unique (Theorem 6.1), and the witness, refined to rounding
  level in float64, certifies it directly.
- $K > 3$: the paper has no theorem. Locally, $(I_{\max}, n)$ is unique near $n$ iff
  $[R, \partial_\theta R, \partial_\phi R]$ has rank 3, i.e. the normalised smallest singular
  value $s(n) > 0$ (inverse function theorem); globally, the search for parallel intensity
  vectors is multi-start numerical evidence. A found witness is a certificate of
  non-uniqueness; ``unique=True`` for $K > 3$ is evidence, never a proof (``proven=False``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import ArrayLike

from ..reflectance import AbstractReflectanceMap
from ._common import (
    as_rig,
    check_resolution_fits,
    hemisphere_grid,
    in_view_frame,
    lit_mask,
)
from ._jacobian import _local_flat
from ._normalized import NormalizedReport, normalized_uniqueness
from ._search import SearchResult, Witness, search_pairs


@dataclass(frozen=True)
class Theorem61Report:
    r"""The result of [`theorem61`][jaxps.uniqueness.theorem61]. Arrays are numpy.

    - ``unique``: the verdict for the unnormalized equation (16) on $A$; ``proven``: whether
      it is a proof (module docstring) or numerical evidence; ``basis``: why, in words.
    - ``k``: number of lights; ``lit_fraction``: solid-angle fraction of the visible
      hemisphere inside $A$.
    - ``min_J``, ``max_J``: extremes of $J$ (eq. 44, $(\theta,\phi)$ chart) over the sampled
      $A$ ($K = 3$; NaN otherwise); ``min_J_pole_free``, ``max_J_pole_free`` of
      $\tilde J = J/\sin\theta$; ``min_J_normalized``, ``max_J_normalized`` of
      $\hat J = \tilde J/\lVert R\rVert^3$.
    - ``min_sigma``: least normalised singular value $s$ over $A$ (any $K$) and
      ``argmin_sigma`` the normal where it occurs.
    - ``sign_changes``: whether $\tilde J$ fails to keep one strict sign on the sampled $A$
      (it changes sign, or vanishes); ``sign_change_cells``:
      boolean ``(n_theta, n_phi)``, samples with a lit neighbour of the other sign;
      ``sign_change_points``: ``(N, 2)`` $(\theta, \phi)$ in radians of the zero crossings,
      linearly interpolated along the grid edges (samples of the curve $J = 0$).
    - ``witness``: when not unique, two lit normals with $R(n_2) = \beta R(n_1)$ (float64);
      ``search``: the search result (None if not run).
    - ``normalized``: the [`NormalizedReport`][jaxps.uniqueness.NormalizedReport] for the
      theorem's hypothesis.
    - ``lights``: the rig ``(K, 3)``; ``theta``, ``phi`` (radians), ``lit``, ``J``,
      ``J_pole_free``, ``J_normalized``, ``sigma``: the sampled grid (NaN outside $A$).
    """

    unique: bool
    proven: bool
    basis: str
    k: int
    lit_fraction: float
    min_J: float
    max_J: float
    min_J_pole_free: float
    max_J_pole_free: float
    min_J_normalized: float
    max_J_normalized: float
    min_sigma: float
    argmin_sigma: np.ndarray
    sign_changes: bool
    sign_change_cells: np.ndarray
    sign_change_points: np.ndarray
    witness: Witness | None
    search: SearchResult | None
    normalized: NormalizedReport
    lights: np.ndarray = field(repr=False)
    theta: np.ndarray = field(repr=False)
    phi: np.ndarray = field(repr=False)
    lit: np.ndarray = field(repr=False)
    J: np.ndarray = field(repr=False)
    J_pole_free: np.ndarray = field(repr=False)
    J_normalized: np.ndarray = field(repr=False)
    sigma: np.ndarray = field(repr=False)

    def __str__(self) -> str:
        lines = [
            f"Theorem 6.1 ({self.k} lights): (I_max, n) "
            + ("UNIQUE" if self.unique else "NOT unique")
            + (" (proven)" if self.proven else " (numerical evidence)"),
            f"  basis: {self.basis}",
            f"  lit region A: {100 * self.lit_fraction:.1f}% of the visible hemisphere",
        ]
        if self.k == 3:
            lines.append(
                f"  J on A: [{self.min_J:.4g}, {self.max_J:.4g}]; J/sinθ: "
                f"[{self.min_J_pole_free:.4g}, {self.max_J_pole_free:.4g}]; "
                f"sign changes: {self.sign_changes} ({len(self.sign_change_points)} crossings)"
            )
        lines.append(f"  min normalised singular value s on A: {self.min_sigma:.4g}")
        if self.witness is not None:
            lines.append(f"  {self.witness}")
        return "\n".join(lines)


def _sign_changes(jt, lit, theta, phi):
    """Grid edges (θ and periodic φ neighbours, both lit) across which ``jt`` changes sign."""
    sgn = np.sign(jt)
    cells = np.zeros(jt.shape, bool)
    pts = []
    # theta edges
    a, b = slice(None, -1), slice(1, None)
    e = lit[a] & lit[b] & (sgn[a] * sgn[b] < 0)
    cells[a] |= e
    cells[b] |= e
    i, j = np.nonzero(e)
    t = jt[i, j] / (jt[i, j] - jt[i + 1, j])
    pts.append(np.stack([theta[i] + t * (theta[i + 1] - theta[i]), phi[j]], -1))
    # phi edges (periodic)
    nxt = np.roll(np.arange(jt.shape[1]), -1)
    e = lit & lit[:, nxt] & (sgn * sgn[:, nxt] < 0)
    cells |= e
    cells[:, nxt] |= e
    i, j = np.nonzero(e)
    t = jt[i, j] / (jt[i, j] - jt[i, nxt[j]])
    dphi = phi[1] - phi[0]
    ph = phi[j] + t * dphi
    ph = (ph + np.pi) % (2 * np.pi) - np.pi
    pts.append(np.stack([theta[i], ph], -1))
    return cells, np.concatenate(pts)


def theorem61(
    rmap: AbstractReflectanceMap,
    lights: ArrayLike,
    *,
    resolution: int | tuple[int, int] = 90,
    search: bool | None = None,
    azimuth: float | None = None,
    n1: ArrayLike | None = None,
    min_separation_deg: float = 2.0,
    n_starts: int = 96,
    sigma_tol: float = 1e-4,
    seed: int = 0,
    view: ArrayLike | None = None,
) -> Theorem61Report:
    r"""Decide whether $I_{\max}$ and $n$ are globally unique on the lit region $A$
    (Theorem 6.1 for three lights; its generalisation for more, see the module docstring).

    **Arguments:**

    - ``rmap``: any reflectance map; ``lights``: ``(K, 3)`` unit directions, $K \ge 3$.
    - ``resolution``: zenith samples of the grid on the visible hemisphere (azimuth gets
      four times as many), or a pair ``(n_theta, n_phi)``. Default 90: 1° cells.
    - ``search``: run the global witness search. ``None`` (default): when $J$ changes sign
      ($K = 3$) and always for $K > 3$.
    - ``azimuth`` (radians), ``n1``: restrict the witness search to the vertical plane of that
      azimuth and/or fix the first normal (see [`jaxps.uniqueness.find_witness`][]).
    - ``min_separation_deg``, ``n_starts``, ``seed``: search settings.
    - ``sigma_tol``: for $K > 3$, the local condition is $\min_A s >$ ``sigma_tol``.
    - ``view``: the unit view vector of the pixel analysed (a perspective camera's
      `jaxps.Camera.view_vectors` at that pixel); default $(0, 0, 1)$. The analysis then
      runs on the rig rotated into the view's frame
      (`jaxps.uniqueness._common.in_view_frame`): the hemisphere, the zeniths and the
      normals of the report are those of that frame (map a normal back with
      ``jaxps.reflectance.view_rotation(n, view)``).

    **Returns:** a [`Theorem61Report`][jaxps.uniqueness.Theorem61Report]. Its ``unique`` is
    "$J$ keeps one sign on $A$" (``not sign_changes``) combined with the theorem's
    hypothesis (normalized uniqueness) and any witness found; ``proven`` says whether it is a
    proof.

    The grid runs in the dtype of ``lights`` (float32 by default); the witness is always
    refined in float64.
    """
    lights = in_view_frame(as_rig(lights, min_lights=3), view)
    k = lights.shape[0]
    grid = hemisphere_grid(resolution, lights.dtype)
    flat = grid.normals.reshape(-1, 3)
    jt, jh, s = (np.asarray(x, dtype=np.float64).reshape(grid.shape)
                 for x in _local_flat(rmap, lights, flat))
    lit = np.asarray(lit_mask(lights, grid.normals))
    check_resolution_fits(grid, lit)
    sin_t = np.sin(grid.theta)[:, None]
    weights = np.asarray(grid.weights, dtype=np.float64)
    lit_fraction = float(np.sum(weights * lit) / np.sum(weights))

    def on_a(x):
        return np.where(lit, x, np.nan)

    j = on_a(jt * sin_t)
    s_a = on_a(s)
    kmin = np.nanargmin(s_a)
    argmin_sigma = np.asarray(flat, dtype=np.float64)[kmin]
    min_sigma = float(s_a.ravel()[kmin])

    norm = normalized_uniqueness(
        rmap, lights, search=False, min_separation_deg=min_separation_deg, seed=seed
    )
    if not norm.proven:
        norm = normalized_uniqueness(
            rmap, lights, search=True, min_separation_deg=min_separation_deg, seed=seed,
            n_starts=n_starts,
        )
    if k == 3:
        cells, points = _sign_changes(jt, lit, grid.theta, grid.phi)
        vals = jt[lit]
        one_sign = bool(np.all(vals > 0) or np.all(vals < 0))
        # Not one-signed without a crossing edge: J vanishes on samples of A (e.g. a
        # Lambertian map with coplanar lights, det L = 0).
        sign_changes = not one_sign
        stats = (np.nanmin(j), np.nanmax(j), np.nanmin(on_a(jt)), np.nanmax(on_a(jt)),
                 np.nanmin(on_a(jh)), np.nanmax(on_a(jh)))
    else:
        cells = np.zeros(grid.shape, bool)
        points = np.zeros((0, 2))
        sign_changes = False
        one_sign = min_sigma > sigma_tol
        stats = (np.nan,) * 6
        j = np.full(grid.shape, np.nan)

    run_search = search if search is not None else (k > 3 or not one_sign)
    res = None
    if run_search:
        res = search_pairs(
            rmap, lights, normalized=False, n1=n1, azimuth=azimuth,
            min_separation_deg=min_separation_deg, n_starts=n_starts, seed=seed,
        )
    witness = res.witness if res is not None else None
    if witness is None and norm.witness is not None:
        witness = norm.witness  # R(n2) = 1·R(n1): also a witness for (16)

    norm_basis = (
        "the normalized equation is proven unique" if norm.proven
        else ("the normalized equation is NOT unique" if not norm.unique
              else "the normalized equation is unique by numerical search only")
    )
    if witness is not None:
        unique, proven = False, True
        basis = ("a witness pair with R(n2) = β R(n1) was found and refined to a relative "
                 f"residual of {witness.residual:.1e}")
        if k == 3 and sign_changes:
            basis = "J changes sign on A (Theorem 6.1) and " + basis
    elif k == 3:
        if sign_changes:
            unique, proven = False, bool(norm.proven)
            what = "changes sign" if cells.any() else "vanishes"
            basis = f"J {what} on A: not unique by Theorem 6.1" + (
                "" if run_search else " (witness search not run)"
            ) + ("" if norm.proven else f"; but {norm_basis}, so the theorem's hypothesis "
                 "is not proven")
        else:
            unique = bool(norm.unique)
            proven = bool(norm.proven)
            basis = f"J keeps one sign on the sampled A (Theorem 6.1) and {norm_basis}"
    else:
        unique = bool(one_sign and norm.unique)
        proven = False
        basis = (
            f"K = {k} > 3: no theorem; local rank condition "
            + (f"holds (min s = {min_sigma:.3g} > {sigma_tol:g})" if one_sign
               else f"fails (min s = {min_sigma:.3g} <= {sigma_tol:g})")
            + ("; the global search found no parallel pair (numerical evidence)"
               if res is not None else "")
        )
    return Theorem61Report(
        unique=unique, proven=proven, basis=basis, k=k, lit_fraction=lit_fraction,
        min_J=float(stats[0]), max_J=float(stats[1]), min_J_pole_free=float(stats[2]),
        max_J_pole_free=float(stats[3]), min_J_normalized=float(stats[4]),
        max_J_normalized=float(stats[5]), min_sigma=min_sigma, argmin_sigma=argmin_sigma,
        sign_changes=sign_changes, sign_change_cells=cells, sign_change_points=points,
        witness=witness, search=res, normalized=norm, lights=np.asarray(lights),
        theta=grid.theta, phi=grid.phi, lit=lit,
        J=j, J_pole_free=on_a(jt) if k == 3 else np.full(grid.shape, np.nan),
        J_normalized=on_a(jh) if k == 3 else np.full(grid.shape, np.nan), sigma=s_a,
    )
