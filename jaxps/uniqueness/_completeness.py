r"""Completeness of photometric inversion (paper §VII, Theorem 7.1).

A light $i$ *illuminates* $n$ iff $i^\top n > 0$; $n$ is *k-illuminated* if $k$ lights do.
For convex surfaces (self-shadow only) and visible normals (zenith $< \pi/2$):

- **Lemma 7.1**: lowering every light to the smallest zenith of the rig (keeping azimuths)
  keeps every illumination.
- **Lemma 7.2**: for lights at one zenith, an azimuth gap $\Delta\phi > \pi$ between
  consecutive lights leaves some visible normal with no light.
- **Theorem 7.1**: $k^* = 2k$ lights are necessary and sufficient to k-illuminate every
  visible normal; they should be at one zenith with gaps $0 < \Delta\phi \le \pi$, and the
  uniform ring $\phi_j = 2\pi(j-1)/(2k)$ suffices ([`optimal_rig`][]).

[`completeness`][jaxps.uniqueness.completeness] computes, for any rig, the **exact**
minimum over the open visible hemisphere of the number of lights illuminating a normal.
The count is constant on the cells, arcs and vertices of the arrangement cut out by the
terminator great circles $i_l^\top n = 0$, and lower on the boundaries than inside (a normal
on a terminator is not lit by that light). So the minimum is attained at a vertex
(intersection of two terminators, where both lights count 0), on an arc, or in a cell; all
three are enumerated (vertices; midpoints of the arcs between consecutive vertices and the
horizon; points just off both sides of every arc) plus a grid. Exact up to floating point
(float64), for convex surfaces; cast shadows are not modelled.

For lights at one zenith this reduces to: the minimum number of lights in a **closed**
half-circle of azimuths (a normal near the horizon at azimuth $\psi$ is lit exactly by the
lights within $\pm 90°$ of $\psi$, including those at exactly $90°$ whose $i^\top n =
\cos\theta_i\cos\theta_n > 0$).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..lights import ring
from ._common import as_rig, zenith_azimuth_deg

#: Angular tolerance (degrees) for "all lights at one zenith".
SAME_ZENITH_TOL_DEG = 1e-3

# Candidate normals with n_z below this are horizon points up to rounding (not visible).
_HORIZON = 1e-9


def illumination_count(
    lights: Float[ArrayLike, "K 3"], normals: Float[ArrayLike, "*S 3"], tol: float = 0.0
) -> Int[Array, "*S"]:
    r"""Number of lights illuminating each normal, $\#\{l : i_l^\top n > \mathrm{tol}\}$
    (numpy int, float64 arithmetic). ``tol = 0`` is the paper's definition; a small positive
    ``tol`` (e.g. 1e-9) treats normals on a terminator up to rounding as not lit, as
    [`completeness`][jaxps.uniqueness.completeness] does for its worst normals."""
    lights = np.asarray(as_rig(lights), dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    return np.sum(normals @ lights.T > tol, axis=-1)


def optimal_rig(k: int, zenith_deg: float = 45.0, azimuth0_deg: float = 0.0) -> Float[Array, "n 3"]:
    r"""The optimal rig of Theorem 7.1: $2k$ lights at one zenith, uniform azimuths
    $\phi_j = \phi_0 + 360° (j-1)/(2k)$; every visible normal is k-illuminated, and no rig of
    fewer lights does it. ``zenith_deg`` in $(0, 90)$ degrees.
    """
    if int(k) != k or k < 1:
        raise ValueError(f"optimal_rig: k must be a positive integer, got {k!r}")
    if not 0.0 < zenith_deg < 90.0:
        raise ValueError(f"optimal_rig: zenith_deg must be in (0, 90), got {zenith_deg}")
    return ring(2 * int(k), zenith_deg, azimuth0_deg)


@dataclass(frozen=True)
class Theorem71Check:
    r"""The hypotheses of Theorem 7.1 for a rig (angles in degrees).

    - ``same_zenith``: all lights at one zenith in $(0°, 90°)$ (within
      ``SAME_ZENITH_TOL_DEG``); ``zenith_deg`` the common (or smallest) zenith.
    - ``azimuth_gaps_deg``: the counter-clockwise gaps between consecutive lights;
      ``gaps_ok``: all in $(0, 180]$ (Lemma 7.2; needed for 1-illumination).
    - ``uniform``: the azimuths are uniformly spaced (the sufficient rig of the proof).
    - ``conditions_hold``: ``same_zenith and gaps_ok``.
    - ``k_theorem``: the $k$ the theorem guarantees, $K/2$ for a uniform ring of even $K$
      (else None); ``k_bound``: $\lfloor K/2 \rfloor$, the most any rig of $K$ lights achieves.
    - ``k_half_circle``: for one-zenith rigs, the least number of lights in a closed
      half-circle of azimuths (the exact minimum count, module docstring); None otherwise.
    """

    same_zenith: bool
    zenith_deg: float
    azimuth_gaps_deg: np.ndarray
    gaps_ok: bool
    uniform: bool
    conditions_hold: bool
    k_theorem: int | None
    k_bound: int
    k_half_circle: int | None


def theorem71_conditions(lights: ArrayLike) -> Theorem71Check:
    """Check the placement conditions of Theorem 7.1 (see [`Theorem71Check`][])."""
    lights = np.asarray(as_rig(lights), dtype=np.float64)
    k = len(lights)
    zen, azi = zenith_azimuth_deg(lights)
    same = bool(np.ptp(zen) <= SAME_ZENITH_TOL_DEG and zen.min() > SAME_ZENITH_TOL_DEG)
    a = np.sort(np.mod(azi, 360.0))
    gaps = np.diff(np.concatenate([a, a[:1] + 360.0]))
    tol = SAME_ZENITH_TOL_DEG
    gaps_ok = bool(k >= 2 and np.all(gaps > tol) and np.all(gaps <= 180.0 + tol))
    uniform = bool(k >= 2 and np.ptp(gaps) <= tol)
    khc = None
    if same and k >= 1:
        # Closed half-circles [ψ − 90°, ψ + 90°]: the count only changes when an endpoint
        # crosses a light, so try ψ at the lights ± 90° and between consecutive such angles.
        cand = np.concatenate([a + 90.0, a - 90.0])
        cand = np.sort(np.mod(cand, 360.0))
        mids = 0.5 * (cand + np.roll(cand, -1) + np.where(np.roll(cand, -1) < cand, 360, 0))
        psi = np.concatenate([cand, mids])
        d = np.abs(((a[None, :] - psi[:, None]) + 180.0) % 360.0 - 180.0)
        khc = int(np.min(np.sum(d <= 90.0 + 1e-9, axis=1)))
    return Theorem71Check(
        same_zenith=same, zenith_deg=float(zen.min()), azimuth_gaps_deg=gaps, gaps_ok=gaps_ok,
        uniform=uniform, conditions_hold=bool(same and gaps_ok),
        k_theorem=(k // 2) if (same and uniform and k % 2 == 0) else None, k_bound=k // 2,
        k_half_circle=khc,
    )


@dataclass(frozen=True)
class CompletenessReport:
    r"""Result of [`completeness`][jaxps.uniqueness.completeness].

    - ``min_count``: $\min_n \#\{l : i_l^\top n > 0\}$ over visible normals (exact);
      ``k_illuminated(k)`` tells whether every visible normal is k-illuminated.
    - ``worst_normals``: ``(N, 3)`` unit normals attaining the minimum (a representative
      sample of each place), with ``worst_zenith_deg`` and ``worst_azimuth_deg``. Some lie
      exactly on a terminator ($i_l^\top n = 0$ up to rounding): count them with
      ``illumination_count(lights, n, tol=1e-9)``.
    - ``theorem71``: the [`Theorem71Check`][jaxps.uniqueness.Theorem71Check].
    - ``theta``, ``phi`` (radians), ``counts``: the count on a cell-centred grid (for
      pictures; its minimum can exceed ``min_count``, which also looks at the arcs).
    """

    min_count: int
    worst_normals: np.ndarray
    worst_zenith_deg: np.ndarray
    worst_azimuth_deg: np.ndarray
    theorem71: Theorem71Check
    theta: np.ndarray
    phi: np.ndarray
    counts: np.ndarray

    def k_illuminated(self, k: int) -> bool:
        """Whether every visible normal is lit by at least ``k`` lights."""
        return self.min_count >= k

    def __str__(self) -> str:
        t = self.theorem71
        return (
            f"completeness: every visible normal is lit by >= {self.min_count} light(s); "
            f"worst at zenith {self.worst_zenith_deg[0]:.2f}°, azimuth "
            f"{self.worst_azimuth_deg[0]:.2f}° ({len(self.worst_normals)} sample(s)); "
            f"Theorem 7.1 conditions {'hold' if t.conditions_hold else 'fail'}"
            + (f", guaranteed k = {t.k_theorem}" if t.k_theorem else "")
        )


def _circle_points(light: np.ndarray, others: np.ndarray, eps: float):
    """Points on the visible half of the terminator of ``light`` (arc midpoints between
    vertices) and points just off both sides of them."""
    light = light / np.linalg.norm(light)
    # Orthonormal basis (e1 horizontal, e2) of the plane light^⊥; e1 ⟂ e_z so the visible
    # half is the half with positive e2 component along z.
    e1 = np.cross([0.0, 0.0, 1.0], light)
    if np.linalg.norm(e1) < 1e-12:
        return np.zeros((0, 3)), np.zeros((0, 3))  # terminator is the horizon
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(light, e1)
    if e2[2] < 0:
        e1, e2 = -e1, -e2
    # Circle c(α) = cos α e1 + sin α e2, visible for α in (0, π). Vertices with other circles:
    # i_m·c = 0 → α = atan2(-i_m·e1, i_m·e2) mod π.
    a1 = others @ e1
    a2 = others @ e2
    alphas = np.mod(np.arctan2(-a1, a2), np.pi)
    alphas = alphas[(np.abs(a1) + np.abs(a2)) > 1e-12]
    # Vertices on the horizon (lights of opposite azimuth) are not visible normals.
    alphas = alphas[(alphas > _HORIZON) & (alphas < np.pi - _HORIZON)]
    cuts = np.unique(np.concatenate([[0.0, np.pi], alphas]))
    mids = 0.5 * (cuts[:-1] + cuts[1:])
    on = np.cos(mids)[:, None] * e1 + np.sin(mids)[:, None] * e2
    off = np.concatenate([on + eps * light, on - eps * light])
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    return on, off


def completeness(lights: ArrayLike, *, resolution: int = 90) -> CompletenessReport:
    r"""How many lights illuminate each visible normal, at worst (paper §VII).

    **Arguments:** ``lights`` ``(K, 3)`` unit directions; ``resolution`` the zenith samples
    of the picture grid (azimuth 4×).

    **Returns:** a [`CompletenessReport`][jaxps.uniqueness.CompletenessReport]: the exact
    minimum count over the open visible hemisphere (module docstring), where it is attained,
    and the hypotheses of Theorem 7.1.

    ```python
    >>> from jaxps import uniqueness as u
    >>> u.completeness(u.optimal_rig(3, 30.0)).min_count
    3

    ```
    """
    lights = np.asarray(as_rig(lights), dtype=np.float64)
    lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)
    k = len(lights)
    eps = 1e-7
    zero_tol = 1e-12

    def count(n, exclude=None):
        d = n @ lights.T
        lit = d > zero_tol
        if exclude is not None:
            lit[np.arange(len(n))[:, None], exclude] = False
        return np.sum(lit, axis=1)

    pts, cnt = [], []
    # Vertices: ±(i_a × i_b) in the open hemisphere, not lit by a or b.
    for a in range(k):
        for b in range(a + 1, k):
            c = np.cross(lights[a], lights[b])
            nc = np.linalg.norm(c)
            if nc < 1e-12:
                continue
            v = c / nc
            if abs(v[2]) <= _HORIZON:
                continue  # on the horizon: not a visible normal
            v = v if v[2] > 0 else -v
            pts.append(v[None])
            cnt.append(count(v[None], np.array([[a, b]])))
    # Arcs and both sides of each arc.
    for a in range(k):
        on, off = _circle_points(lights[a], np.delete(lights, a, axis=0), eps)
        if len(on):
            pts.append(on)
            cnt.append(count(on, np.full((len(on), 1), a)))
        if len(off):
            off = off[off[:, 2] > _HORIZON]
            pts.append(off)
            cnt.append(count(off))
    # Picture grid (also covers cells when no terminator crosses the visible hemisphere).
    n_theta, n_phi = int(resolution), 4 * int(resolution)
    theta = (np.arange(n_theta) + 0.5) * (0.5 * np.pi / n_theta)
    phi = -np.pi + (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    grid = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    counts = count(grid.reshape(-1, 3)).reshape(t.shape)
    pts.append(grid.reshape(-1, 3))
    cnt.append(counts.ravel())
    pts = np.concatenate(pts)
    cnt = np.concatenate(cnt)
    m = int(cnt.min())
    worst = pts[cnt == m]
    # Keep a readable, de-duplicated sample of the worst places.
    _, keep = np.unique(np.round(worst, 6), axis=0, return_index=True)
    worst = worst[np.sort(keep)][:64]
    zen, azi = zenith_azimuth_deg(worst)
    return CompletenessReport(
        min_count=m, worst_normals=worst, worst_zenith_deg=zen, worst_azimuth_deg=azi,
        theorem71=theorem71_conditions(lights), theta=theta, phi=phi, counts=counts,
    )
