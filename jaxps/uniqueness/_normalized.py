r"""Uniqueness of the normalized equation $I/I_{\max} = R(n)$ (paper §V, eq. 17–39).

**The theorems.** For the standard rig of eq. (18)–(19) (three lights at one zenith
$\theta_i$, azimuths $0, \pm\phi_i$) and an m-lobed map:

| result | needs | unique if |
|---|---|---|
| Lemma 5.1 | general map | $\pi > \phi_i > \pi/2$ ⇒ every $H_j$ invertible |
| Lemma 5.2 | isotropic map | $\pi > \phi_i > 0$ ⇒ every $H_j$ invertible |
| Theorem 5.1 | m = 2 | $H_1$ invertible |
| Theorem 5.2a | m = 3 | $\pi > \phi_i > \pi/2$ |
| Theorem 5.2b | m = 3, isotropic | $\pi > \phi_i > \arccos(\tan\theta_1/\tan\theta_2)$ (30) |
| Theorem 5.3 | m > 3 | $\pi > \phi_i > \pi/2$ |

$H_j = [p_{1j}\ p_{2j}\ p_{3j}]^\top$ stacks the $j$-th principal directions of the three
lights. Theorem 5.1's proof uses only the invertibility of $H_1$, so it is checked for any
three lights.

**Lemma 5.3, exactly.** All of 5.2a/b and 5.3 are proved through Lemma 5.3: if
$n_1 \ne n_2$ give equal intensities then, row by row, $x = n_1 - n_2$ satisfies
$(p_{l1}^\top x)(p_{l,m-1}^\top x) < 0$ (by monotonicity of the $\Phi_j$ and eq. 15); the
Appendix (Lemma B) shows that the solutions with $p_{l1}^\top x > 0 > p_{l,m-1}^\top x$
have $x_z > 0$ and the others $x_z < 0$, so uniqueness follows if the polyhedral cone

$$C = \{x : p_{l1}^\top x \ge 0,\ p_{l,m-1}^\top x \le 0,\ l = 1..K\} \setminus \{0\}$$

is empty (C* = −C). The theorems only bound $\phi_i$ so that the $x$–$z$ plane separates two
of the sets. [`lemma53_cone`][jaxps.uniqueness.lemma53_cone] decides $C = \emptyset$
exactly, for *any* rig of $K$ lights, by the linear program
$\max t$ s.t. $p_{l1}^\top x \ge t$, $-p_{l,m-1}^\top x \ge t$, $x = (a, b, 1)$,
$|a|, |b| \le 100$, solved by vertex enumeration (depth $t^* < 0$ ⇔ $C \cap \{x_z > 0\}$
empty), plus the degenerate horizontal solutions $x \perp$ every principal plane (lights in
one vertical plane) and, for m = 2, the null space of $H_1$. $C$ empty ⇔ the proof of
Lemma 5.3 applies: a proof of uniqueness for every map with those principal directions.

**The numbers (SPEC §4), settled.** For the 25° rig with azimuths $0, \pm\phi$ and eq. (12)
($\theta_1 = 12.5°$, $\theta_2 = 25°$): (30) as read gives $\phi > 61.613°$; the exact
Lemma 5.3 cone test changes verdict at the same angle (bisection: 61.613°), so (30) is the
exact reach of the paper's argument and the paper's "$\phi \ge 60°$ suffices" is *not*
implied by it ($\tan(\theta/2)/\tan\theta < 1/2$ strictly, so the paper's step
$\cos^{-1}(1/\rho)$ is wrong for $\rho = 2$). The numerical global search (below) finds no
pair of distinct lit normals with equal intensities for any $\phi$ from 5° to 175° in 5°
steps (96 starts each), nor at 1°, 2°, 10°, 30°, 50°, 60° with 512 starts: the normalized
equation for eq. (12) is (numerically) unique far below both bounds, so the paper's 60° claim is true for this map,
but as an instance of a property its proof does not establish. See
[`normalized_uniqueness_sweep`][jaxps.uniqueness.normalized_uniqueness_sweep] for the
measured values.

**Numerical check.** [`normalized_uniqueness`][jaxps.uniqueness.normalized_uniqueness] also
runs the global search of [`jaxps.uniqueness.find_witness`][] with ``normalized=True`` (any
map, any number of lights): a witness disproves uniqueness; none found is evidence only.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import jax
import numpy as np
from jaxtyping import ArrayLike

from ..lights import from_angles
from ..reflectance import AbstractMLobedMap, AbstractReflectanceMap, check_m_lobed
from ._common import as_rig, zenith_azimuth_deg
from ._search import SearchResult, Witness, search_pairs

#: Tolerance (degrees) for "equal zeniths" and the symmetry of eq. (18)–(19).
STANDARD_RIG_TOL_DEG = 1e-3


def principal_triplets(rmap: AbstractMLobedMap, lights: ArrayLike) -> np.ndarray:
    r"""The matrices $H_j$ of Lemma 5.1/5.2 (eq. 20): ``H[j, l] = p_lj``.

    **Arguments:** an m-lobed ``rmap``; ``lights`` ``(K, 3)``.

    **Returns:** numpy float64 array ``(m − 1, K, 3)``; for $K = 3$, ``H[j]`` is
    $H_{j+1} = [p_{1,j+1}\ p_{2,j+1}\ p_{3,j+1}]^\top$.
    """
    if not isinstance(rmap, AbstractMLobedMap):
        raise ValueError(
            f"principal_triplets needs an m-lobed map (eq. 14); {type(rmap).__name__} has no "
            "principal directions"
        )
    lights = as_rig(lights)
    with jax.enable_x64(True):
        p = jax.vmap(lambda light: rmap.principal_directions(light))(
            np.asarray(lights, dtype=np.float64)
        )
        p = np.asarray(p, dtype=np.float64)  # (K, m-1, 3)
    return np.transpose(p, (1, 0, 2))


@dataclass(frozen=True)
class StandardRig:
    """Whether a rig is the standard rig of eq. (18)–(19), and its angles in degrees."""

    is_standard: bool
    zenith_deg: float = float("nan")
    phi_deg: float = float("nan")
    first: int = -1
    reason: str = ""


def standard_rig(lights: ArrayLike, tol_deg: float = STANDARD_RIG_TOL_DEG) -> StandardRig:
    r"""Recognise the rig of eq. (18)–(19): three lights at one zenith $\theta_i \in (0, 90°)$,
    azimuths $a$, $a + \phi_i$, $a - \phi_i$ (any common rotation $a$, any order).

    **Returns:** a [`StandardRig`][] with ``phi_deg`` $= \phi_i \in (0, 180]$ and ``first``
    the index of the light playing light 1.
    """
    lights = np.asarray(as_rig(lights), dtype=np.float64)
    if lights.shape[0] != 3:
        return StandardRig(False, reason=f"the standard rig has three lights, not {len(lights)}")
    zen, azi = zenith_azimuth_deg(lights)
    if np.ptp(zen) > tol_deg:
        return StandardRig(False, reason=f"zeniths differ ({np.round(zen, 4).tolist()}°)")
    if zen.min() <= tol_deg:
        return StandardRig(False, reason="a light on the view axis has no azimuth")
    for first in range(3):
        others = [i for i in range(3) if i != first]
        d = [((azi[i] - azi[first] + 180.0) % 360.0) - 180.0 for i in others]
        phi = abs(d[0])
        if abs(d[0] + d[1]) <= tol_deg and tol_deg < phi < 180.0 - tol_deg:
            return StandardRig(True, float(np.mean(zen)), float(phi), first)
    return StandardRig(False, reason="azimuths are not of the form a, a ± φ")


def lemma53_cone(
    first: np.ndarray, last: np.ndarray, box: float = 100.0, tol: float = 1e-6
) -> tuple[bool, float, np.ndarray]:
    r"""Decide whether the cone $C$ of Lemma 5.3 (module docstring) is empty.

    **Arguments:** ``first`` ``(K, 3)`` the first principal directions $p_{l1}$ and ``last``
    ``(K, 3)`` the last ones $p_{l,m-1}$; for m = 2 pass the same array twice, then $C$ is
    the null space of $H_1$ minus 0 (the proof of Theorem 5.1). ``box`` bounds the chart
    $x = (a, b, 1)$; ``tol`` is the relative tolerance of the degenerate cases below.

    Besides the LP over $x_z = 1$, a row $l$ also holds when $p_{l1}^\top x =
    p_{l,m-1}^\top x = 0$, i.e. $x$ horizontal and normal to the principal plane of light $l$;
    that $x$ serves every row iff all principal directions have parallel horizontal parts
    (all lights in one vertical plane, e.g. the mirror-symmetric rig): then $C \ne \emptyset$.
    Both degenerate tests are decided with relative tolerance ``tol``, conservatively
    (near-degenerate counts as not empty).

    **Returns:** ``(empty, depth, x)``: ``depth`` is the LP value $t^*$ ($C$ is empty iff
    $t^* < 0$; for m = 2, minus the smallest singular value of $H_1$), ``x`` a unit vector of
    $C$ (or the most nearly feasible one).
    """
    first = np.asarray(first, dtype=np.float64)
    last = np.asarray(last, dtype=np.float64)
    if first.shape == last.shape and np.array_equal(first, last):
        _, sv, vt = np.linalg.svd(first)
        smin = sv[-1] if len(sv) == 3 else 0.0
        empty = bool(len(sv) == 3 and smin > tol * sv[0])
        return empty, -float(smin) if empty else 0.0, vt[-1]
    horiz = np.concatenate([first[:, :2], last[:, :2]])
    hsv = np.linalg.svd(horiz, compute_uv=False)
    if hsv[-1] <= tol * max(hsv[0], 1e-300):
        # All horizontal parts parallel: the horizontal x normal to them is in C.
        d = horiz[np.argmax(np.linalg.norm(horiz, axis=1))]
        x = np.array([-d[1], d[0], 0.0])
        return False, 0.0, x / max(np.linalg.norm(x), 1e-300)
    # Constraints G v <= h on v = (a, b, t): -p1·x + t <= 0, p2·x + t <= 0, |a|,|b| <= box.
    g = [np.column_stack([-first[:, 0], -first[:, 1], np.ones(len(first))]),
         np.column_stack([last[:, 0], last[:, 1], np.ones(len(last))])]
    h = [first[:, 2], -last[:, 2]]
    g.append(np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]))
    h.append(np.full(4, box))
    g = np.concatenate(g)
    h = np.concatenate(h)
    combos = np.array(list(itertools.combinations(range(len(g)), 3)))
    a = g[combos]  # (C, 3, 3)
    b = h[combos]
    det = np.linalg.det(a)
    good = np.abs(det) > 1e-12
    v = np.full((len(combos), 3), np.nan)
    v[good] = np.linalg.solve(a[good], b[good][..., None])[..., 0]
    feasible = good & np.all(v @ g.T <= h + 1e-10 * (1 + np.abs(h)), axis=1)
    if not np.any(feasible):
        return True, -np.inf, np.array([0.0, 0.0, 1.0])
    k = np.argmax(np.where(feasible, v[:, 2], -np.inf))
    x = np.array([v[k, 0], v[k, 1], 1.0])
    depth = float(v[k, 2])
    return depth < 0, depth, x / np.linalg.norm(x)


@dataclass(frozen=True)
class NormalizedReport:
    r"""Uniqueness of the normalized equation for one rig and map.

    Verdict fields are ``True`` (condition holds), ``False`` (it does not) or ``None`` (not
    applicable; ``notes`` says why). ``theorem*`` fields are the *sufficient* conditions as
    stated in the paper; ``lemma53_cone_empty`` is the exact content of their common proof.

    - ``unique``: False if a witness was found; True if a theorem or the cone test proves it
      (``proven``) or, failing a proof, if the search found nothing (numerical evidence).
    - ``m``, ``is_m_lobed``, ``is_isotropic``; ``standard`` the [`StandardRig`][] test.
    - ``h_det``: $\det H_j$ for each $j$ (three lights), ``h_invertible``.
    - ``lemma51``, ``lemma52``, ``theorem51``, ``theorem52a``, ``theorem52b``, ``theorem53``.
    - ``eq30_bound_deg``: $\arccos(\tan\theta_1/\tan\theta_2)$ of (30);
      ``paper_bound_deg``: the paper's simplification $\arccos(\theta_1/\theta_2)$ (60° for
      $\theta_1 = \theta_2/2$).
    - ``lemma53_cone_empty``, ``cone_depth``.
    - ``search``: the [`SearchResult`][jaxps.uniqueness._search.SearchResult] (or None);
      ``witness``: two distinct lit normals with $R(n_1) = R(n_2)$, if found.
    """

    unique: bool
    proven: bool
    m: int | None
    is_m_lobed: bool
    is_isotropic: bool | None
    standard: StandardRig
    h_det: tuple[float, ...] | None
    h_invertible: bool | None
    lemma51: bool | None
    lemma52: bool | None
    theorem51: bool | None
    theorem52a: bool | None
    theorem52b: bool | None
    theorem53: bool | None
    eq30_bound_deg: float | None
    paper_bound_deg: float | None
    lemma53_cone_empty: bool | None
    cone_depth: float | None
    search: SearchResult | None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def witness(self) -> Witness | None:
        return None if self.search is None else self.search.witness

    def __str__(self) -> str:
        def fmt(v):
            return "n/a" if v is None else ("holds" if v else "fails")

        lines = [
            f"normalized equation (17): {'UNIQUE' if self.unique else 'NOT unique'}"
            + (" (proven)" if self.proven else (" (numerical evidence)" if self.unique else "")),
        ]
        if self.standard.is_standard:
            lines.append(
                f"  standard rig: zenith {self.standard.zenith_deg:.4g}°, "
                f"φ = {self.standard.phi_deg:.4g}°"
            )
        for name in ("lemma51", "lemma52", "theorem51", "theorem52a", "theorem52b", "theorem53",
                     "lemma53_cone_empty"):
            lines.append(f"  {name}: {fmt(getattr(self, name))}")
        if self.eq30_bound_deg is not None:
            lines.append(
                f"  bound (30): φ > {self.eq30_bound_deg:.4f}°; paper's claim: φ >= "
                f"{self.paper_bound_deg:.4f}°"
            )
        if self.cone_depth is not None:
            lines.append(f"  Lemma 5.3 cone LP depth t* = {self.cone_depth:.4g}")
        if self.search is not None:
            lines.append(
                f"  numerical search ({self.search.n_starts} starts): "
                + (str(self.witness) if self.witness else "no witness found")
            )
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def normalized_uniqueness(
    rmap: AbstractReflectanceMap,
    lights: ArrayLike,
    *,
    search: bool = True,
    min_separation_deg: float = 2.0,
    n_starts: int = 96,
    resolution: int = 30,
    seed: int = 0,
) -> NormalizedReport:
    r"""Check the normalized equation (17) for a rig: Lemmas 5.1/5.2 (invertibility of the
    $H_j$), the sufficient conditions of Theorems 5.1, 5.2a, 5.2b, 5.3, the exact Lemma 5.3
    cone test, and a numerical global search for two distinct lit normals with equal
    intensity vectors (module docstring).

    **Arguments:**

    - ``rmap``: any map; the theorems need an m-lobed one (checked with
      [`jaxps.reflectance.check_m_lobed`][]) and are reported ``None`` otherwise.
    - ``lights``: ``(K, 3)``; the theorems are stated for the standard rig (18)–(19), the
      cone test and the search work for any $K \ge 1$.
    - ``search``: run the numerical search (default True); the other arguments tune it
      (see [`jaxps.uniqueness.find_witness`][]).

    **Returns:** a [`NormalizedReport`][jaxps.uniqueness.NormalizedReport].
    """
    lights = as_rig(lights)
    k = lights.shape[0]
    notes: list[str] = []
    mcheck = check_m_lobed(rmap)
    is_ml = bool(mcheck)
    std = standard_rig(lights)
    m = iso = h_det = h_inv = None
    l51 = l52 = t51 = t52a = t52b = t53 = None
    b30 = bpaper = None
    cone_empty = depth = None
    if not is_ml:
        notes.append(f"theorems not applicable: {mcheck}")
    else:
        m = rmap.m
        iso = rmap.is_isotropic
        h = principal_triplets(rmap, lights)  # (m-1, K, 3)
        if k == 3:
            h_det = tuple(float(np.linalg.det(hj)) for hj in h)
            h_inv = bool(min(abs(d) for d in h_det) > 1e-10)
        else:
            h_inv = bool(all(np.linalg.matrix_rank(hj, tol=1e-10) == 3 for hj in h))
        # Strict inequalities of the theorems, with the rig-recognition tolerance: a float32
        # rig "at 90°" must not pass "φ > 90°" by rounding.
        tol = STANDARD_RIG_TOL_DEG
        phi = std.phi_deg
        in_a = bool(std.is_standard and 90.0 + tol < phi < 180.0 - tol)
        if std.is_standard:
            l51 = in_a
            l52 = bool(tol < phi < 180.0 - tol) if iso else None
        else:
            notes.append(f"Lemmas 5.1/5.2, Theorems 5.2a/b, 5.3: rig is not (18)-(19): "
                         f"{std.reason}")
        if m == 2:
            t51 = h_inv if k == 3 else None
            if k != 3:
                notes.append("Theorem 5.1 is stated for three lights")
        if m == 3 and std.is_standard:
            t52a = in_a
            if iso:
                zen = np.degrees(np.arctan2(np.linalg.norm(h[:, 0, :2], axis=-1), h[:, 0, 2]))
                th1, th2 = np.deg2rad(zen[0]), np.deg2rad(zen[1])
                b30 = float(np.degrees(np.arccos(np.tan(th1) / np.tan(th2))))
                bpaper = float(np.degrees(np.arccos(th1 / th2)))
                t52b = bool(b30 + tol < phi < 180.0 - tol)
            else:
                notes.append("Theorem 5.2b needs an isotropic map")
        if m > 3 and std.is_standard:
            t53 = in_a
        cone_empty, depth, _ = lemma53_cone(h[0], h[-1])
        cone_empty = bool(cone_empty)
    proven = bool(any(v is True for v in (t51, t52a, t52b, t53, cone_empty)))
    res = None
    if search:
        res = search_pairs(
            rmap, lights, normalized=True, min_separation_deg=min_separation_deg,
            n_starts=n_starts, resolution=resolution, seed=seed,
        )
    found = res is not None and res.found
    if found and proven:
        notes.append("a witness contradicts a proof: check the map's m-lobed properties")
    return NormalizedReport(
        unique=not found, proven=proven and not found, m=m, is_m_lobed=is_ml, is_isotropic=iso,
        standard=std, h_det=h_det, h_invertible=h_inv, lemma51=l51, lemma52=l52,
        theorem51=t51, theorem52a=t52a, theorem52b=t52b, theorem53=t53,
        eq30_bound_deg=b30, paper_bound_deg=bpaper, lemma53_cone_empty=cone_empty,
        cone_depth=depth, search=res, notes=tuple(notes),
    )


@dataclass(frozen=True)
class NormalizedSweep:
    r"""Result of [`normalized_uniqueness_sweep`][]: one row per azimuth $\phi$ (degrees).

    Arrays (length ``len(phi_deg)``): ``theorem52a``, ``theorem52b``, ``cone_empty``,
    ``cone_depth``, ``numerical_unique``; ``witnesses`` (None where none was found).
    Scalars: ``eq30_bound_deg`` (30), ``paper_bound_deg`` (the paper's 60°),
    ``cone_threshold_deg`` (bisected angle where the Lemma 5.3 cone becomes empty),
    ``numerical_threshold_deg`` (the smallest swept $\phi$ from which on every swept angle is
    numerically unique; NaN if the largest is not).
    """

    zenith_deg: float
    phi_deg: np.ndarray
    theorem52a: np.ndarray
    theorem52b: np.ndarray
    cone_empty: np.ndarray
    cone_depth: np.ndarray
    numerical_unique: np.ndarray
    witnesses: tuple[Witness | None, ...]
    eq30_bound_deg: float
    paper_bound_deg: float
    cone_threshold_deg: float
    numerical_threshold_deg: float

    def __str__(self) -> str:
        rows = [
            f"normalized equation, rig: zenith {self.zenith_deg}°, azimuths 0, ±φ",
            f"  (30): φ > {self.eq30_bound_deg:.4f}°   paper: φ >= {self.paper_bound_deg:.4f}°"
            f"   exact Lemma 5.3 cone: φ > {self.cone_threshold_deg:.4f}°",
            f"  numerically unique for every swept φ >= {self.numerical_threshold_deg:.4g}°",
            "   φ[°]   5.2a  5.2b  cone  numerical",
        ]
        for i, p in enumerate(self.phi_deg):
            rows.append(
                f"  {p:6.2f}  {'yes' if self.theorem52a[i] else ' no'}   "
                f"{'yes' if self.theorem52b[i] else ' no'}   "
                f"{'yes' if self.cone_empty[i] else ' no'}   "
                f"{'unique' if self.numerical_unique[i] else 'NOT unique'}"
            )
        return "\n".join(rows)


def _rig(zenith_deg, phi_deg):
    return from_angles(zenith_deg, [0.0, phi_deg, -phi_deg])


def normalized_uniqueness_sweep(
    rmap: AbstractMLobedMap,
    zenith_deg: float = 25.0,
    azimuths_deg: ArrayLike = tuple(np.arange(5.0, 180.0, 5.0)),
    *,
    n_starts: int = 96,
    resolution: int = 30,
    min_separation_deg: float = 2.0,
    seed: int = 0,
) -> NormalizedSweep:
    r"""Map, for the standard rig at ``zenith_deg`` with azimuths $0, \pm\phi$, the range of
    $\phi$ where the normalized equation is unique: the theorems' verdicts, the exact Lemma 5.3
    cone test and the numerical global search, for each $\phi$ in ``azimuths_deg``
    (degrees, in $(0, 180)$).

    **Returns:** a [`NormalizedSweep`][jaxps.uniqueness.NormalizedSweep].

    For eq. (12) at 25° (measured, module docstring): (30) gives 61.613°, the exact cone
    test the same 61.613°, the paper claims 60°, and the search finds the equation unique at
    every swept $\phi$ from 5° to 175°.
    """
    phis = np.asarray(azimuths_deg, dtype=float).ravel()
    if np.any(phis <= 0) or np.any(phis >= 180):
        raise ValueError("normalized_uniqueness_sweep: azimuths_deg must lie in (0, 180)")
    if not check_m_lobed(rmap):
        raise ValueError(f"normalized_uniqueness_sweep needs an m-lobed map: {check_m_lobed(rmap)}")
    reps = [
        normalized_uniqueness(
            rmap, _rig(zenith_deg, p), n_starts=n_starts, resolution=resolution,
            min_separation_deg=min_separation_deg, seed=seed,
        )
        for p in phis
    ]

    def cone_depth_at(p):
        h = principal_triplets(rmap, _rig(zenith_deg, p))
        return lemma53_cone(h[0], h[-1])[1]

    # Bisect the cone verdict between the last non-empty and the first empty sample.
    depth = np.array([r.cone_depth for r in reps], dtype=float)
    empty = np.array([bool(r.lemma53_cone_empty) for r in reps])
    cone_thr = float("nan")
    if np.any(empty) and np.any(~empty):
        hi = phis[np.argmax(empty)]
        lo = phis[:np.argmax(empty)].max() if np.argmax(empty) > 0 else 1e-6
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if cone_depth_at(mid) < 0:
                hi = mid
            else:
                lo = mid
        cone_thr = 0.5 * (lo + hi)
    num = np.array([r.unique for r in reps])
    if num[-1]:
        bad = np.where(~num)[0]
        num_thr = float(phis[bad[-1] + 1]) if len(bad) else float(phis[0])
    else:
        num_thr = float("nan")
    first = reps[0]
    b30 = first.eq30_bound_deg if first.eq30_bound_deg is not None else float("nan")
    bp = first.paper_bound_deg if first.paper_bound_deg is not None else float("nan")
    return NormalizedSweep(
        zenith_deg=float(zenith_deg), phi_deg=phis,
        theorem52a=np.array([bool(r.theorem52a) for r in reps]),
        theorem52b=np.array([bool(r.theorem52b) for r in reps]),
        cone_empty=empty, cone_depth=depth, numerical_unique=num,
        witnesses=tuple(r.witness for r in reps), eq30_bound_deg=b30, paper_bound_deg=bp,
        cone_threshold_deg=cone_thr, numerical_threshold_deg=num_thr,
    )
