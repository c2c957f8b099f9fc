r"""Global search for pairs of lit normals with equal or parallel intensity vectors.

A **witness** of non-uniqueness is a pair of distinct normals $n_1 \ne n_2$ in the lit
region $A$ and a scale $\beta > 0$ with

$$R(n_2) = \beta\,R(n_1)$$

($\beta = 1$ for the normalized equation (17); $\beta = I_{\max,1}/I_{\max,2}$ for the
unnormalized equation (16), Theorem 6.1). Such a pair makes the two equations ambiguous:
$I = I_{\max}R(n)$ has the solutions $(I_{\max}, n_1)$ and $(I_{\max}/\beta, n_2)$.

**Method.** Both normals are written in the pole-free gradient chart
$n = (a, b, 1)/\sqrt{1+a^2+b^2}$. Starting points are (i) the pairs of grid samples of $A$
whose features $f$ ($f = R$ normalized, $f = R/\lVert R\rVert$ unnormalized) are closest
relative to their separation, $\lVert f(n_i) - f(n_j)\rVert/\lVert n_i - n_j\rVert$, and
(ii) random separated pairs. From each, a vmapped Levenberg–Marquardt iteration minimises the
*deflated* residual $(f(n_1) - f(n_2))/\lVert n_1 - n_2\rVert$, which is not small on the
trivial solutions $n_1 = n_2$ (where it tends to the local stretch of $f$), then a
minimum-norm Gauss–Newton polish solves $R(n_2) - \beta R(n_1) = 0$ in float64 to rounding
level. A candidate is accepted if both normals are in $A$, their angle is at least
``min_separation_deg`` and the relative residual
$\lVert R(n_2) - \beta R(n_1)\rVert/\lVert R(n_2)\rVert$ is below ``tol``.

**What this proves.** A returned witness is a certificate of non-uniqueness (up to the
printed residual, ~1e-15). *Not* finding one is numerical evidence only: the search is
multi-start and local; it can miss pairs in tiny regions, and pairs closer than
``min_separation_deg`` are not looked for (those are governed by the local conditions of
[`jaxps.uniqueness._jacobian`][]).
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from ..reflectance import AbstractReflectanceMap
from ._common import (
    as_rig,
    cast_tree,
    chart_normal,
    hemisphere_grid,
    intensities,
    zenith_azimuth_deg,
)


@dataclass(frozen=True)
class Witness:
    r"""Two distinct lit normals with $R(n_2) = \beta R(n_1)$ (float64, numpy).

    Fields: ``n1``, ``n2`` unit normals ``(3,)``; ``beta`` ($= 1$ for the normalized
    equation); ``R1``, ``R2`` the intensity vectors; ``residual`` the relative residual
    $\lVert R(n_2) - \beta R(n_1)\rVert/\lVert R(n_2)\rVert$; ``separation_deg`` the angle
    between the normals; ``normalized`` which equation it is a witness for.
    """

    n1: np.ndarray
    n2: np.ndarray
    beta: float
    R1: np.ndarray
    R2: np.ndarray
    residual: float
    separation_deg: float
    normalized: bool

    @property
    def n1_zenith_azimuth_deg(self) -> tuple[float, float]:
        z, a = zenith_azimuth_deg(self.n1)
        return float(z), float(a)

    @property
    def n2_zenith_azimuth_deg(self) -> tuple[float, float]:
        z, a = zenith_azimuth_deg(self.n2)
        return float(z), float(a)

    def __str__(self) -> str:
        z1, a1 = self.n1_zenith_azimuth_deg
        z2, a2 = self.n2_zenith_azimuth_deg
        eq = "R(n2) = R(n1)" if self.normalized else f"R(n2) = {self.beta:.6g}·R(n1)"
        return (
            f"witness: n1 (zenith {z1:.4f}°, azimuth {a1:.4f}°), n2 (zenith {z2:.4f}°, "
            f"azimuth {a2:.4f}°), {eq}, relative residual {self.residual:.2e}, "
            f"separation {self.separation_deg:.3f}°"
        )


# ----------------------------------------------------------------------------------------
# One parametrisation for every search mode, so that one compilation serves them all:
# z = (a1, b1, a2, b2, log β) with gradient-chart coordinates (a, b) of n1 and n2. The mode
# is data: ``fix_n1`` replaces n1 by a given normal, ``plane`` puts both normals in the
# vertical plane of azimuth phi0 (n = chart(s·d), d = (cos phi0, sin phi0), s = a), and
# ``free`` (5,) marks the coordinates the solver may move (log β is frozen at 0 for the
# normalized equation).
# ----------------------------------------------------------------------------------------


def _unpack(z, n1_fixed, direction, fix_n1, plane):
    def normal(ab):
        return chart_normal(jnp.where(plane, ab[0] * direction, ab))

    n1 = jnp.where(fix_n1, n1_fixed, normal(z[0:2]))
    return n1, normal(z[2:4]), jnp.exp(z[4])


def _residual(rmap, lights, z, n1_fixed, direction, fix_n1, plane, deflate):
    r"""$(R(n_2) - \beta R(n_1))/\lVert R(n_1)\rVert$, divided by $\lVert n_1 - n_2\rVert$
    when ``deflate``, plus a penalty that is zero deeper than 1e-3 inside $A$."""
    n1, n2, beta = _unpack(z, n1_fixed, direction, fix_n1, plane)
    r1 = intensities(rmap, lights, n1)
    r2 = intensities(rmap, lights, n2)
    main = (r2 - beta * r1) / jnp.sqrt(jnp.sum(r1 * r1) + 1e-300)
    sep = jnp.sqrt(jnp.sum((n1 - n2) ** 2) + 1e-30)
    main = main / jnp.where(deflate, sep, 1.0)
    # Keep the iterates inside A: outside it shadowed components vanish and spurious equal
    # vectors appear.
    pen = 100.0 * jnp.concatenate(
        [jnp.maximum(1e-3 - lights @ n1, 0.0), jnp.maximum(1e-3 - lights @ n2, 0.0)]
    )
    return jnp.concatenate([main, pen])


def _lm_two_stage(fun, z0, free, n_steps, n_polish, max_step):
    """Levenberg–Marquardt with a fixed number of branch-free steps (accept/reject by
    ``where``): ``n_steps`` on the deflated residual, then ``n_polish`` on the plain one
    (with the damping reset, so that it ends as Gauss–Newton, quadratically convergent).
    Coordinates with ``free == 0`` do not move."""

    def cost(z, deflate):
        r = fun(z, deflate)
        c = 0.5 * jnp.sum(r * r)
        return jnp.where(jnp.isfinite(c), c, jnp.inf)

    eye = jnp.eye(z0.shape[0], dtype=z0.dtype)

    def body(i, state):
        z, lam = state
        deflate = i < n_steps
        lam = jnp.where(i == n_steps, 1e-6, lam)
        # One trace of the residual gives both its value and its Jacobian.
        jm, r = jax.jacfwd(lambda v: (fun(v, deflate),) * 2, has_aux=True)(z)
        jm = jm * free[None, :]
        g = jm.T @ r
        a = jm.T @ jm
        a = a + lam * (jnp.diag(jnp.diag(a)) + 1e-9 * eye) + jnp.diag(1.0 - free)
        step = -jnp.linalg.solve(a, g)
        norm = jnp.sqrt(jnp.sum(step * step))
        step = step * jnp.minimum(1.0, max_step / jnp.maximum(norm, 1e-30))
        z_new = z + step
        ok = cost(z_new, deflate) < 0.5 * jnp.sum(r * r)
        return (
            jnp.where(ok, z_new, z),
            jnp.clip(jnp.where(ok, lam * 0.3, lam * 4.0), 1e-15, 1e8),
        )

    z, _ = jax.lax.fori_loop(
        0, n_steps + n_polish, body, (z0, jnp.asarray(1e-2, z0.dtype))
    )
    return z


@eqx.filter_jit
def _solve_batch(rmap, lights, z0, n1_fixed, direction, fix_n1, plane, free, n_steps,
                 n_polish):
    def one(z):
        n1, n2, _ = _unpack(z, n1_fixed, direction, fix_n1, plane)
        r1 = intensities(rmap, lights, n1)
        r2 = intensities(rmap, lights, n2)
        # Best scale for the start (unused, frozen at 0, for the normalized equation).
        beta0 = jnp.sum(r1 * r2) / jnp.maximum(jnp.sum(r1 * r1), 1e-300)
        z = z.at[4].set(jnp.where(free[4] > 0, jnp.log(jnp.maximum(beta0, 1e-300)), 0.0))

        def fun(v, deflate):
            return _residual(rmap, lights, v, n1_fixed, direction, fix_n1, plane, deflate)

        z = _lm_two_stage(fun, z, free, n_steps, n_polish, 0.25)
        n1, n2, beta = _unpack(z, n1_fixed, direction, fix_n1, plane)
        r1 = intensities(rmap, lights, n1)
        r2 = intensities(rmap, lights, n2)
        res = jnp.sqrt(jnp.sum((r2 - beta * r1) ** 2) / jnp.maximum(jnp.sum(r2 * r2), 1e-300))
        return n1, n2, beta, r1, r2, res

    return jax.vmap(one)(z0)


@eqx.filter_jit
def _features(rmap, lights, normals, normalized):
    r = jax.vmap(lambda n: intensities(rmap, lights, n))(normals)
    if normalized:
        return r
    return r / jnp.sqrt(jnp.sum(r * r, axis=-1, keepdims=True))


def _pair_candidates(f_a, n_a, f_b, n_b, min_chord, n_best):
    """Best (i, j) pairs by ‖f_i − f_j‖/‖n_i − n_j‖ with ‖n_i − n_j‖ ≥ min_chord (numpy)."""
    df2 = (
        np.sum(f_a**2, 1)[:, None] + np.sum(f_b**2, 1)[None, :] - 2.0 * f_a @ f_b.T
    )
    dn2 = np.maximum(2.0 - 2.0 * n_a @ n_b.T, 0.0)
    ratio = np.sqrt(np.maximum(df2, 0.0) / np.maximum(dn2, 1e-300))
    ratio[dn2 < min_chord**2] = np.inf
    j = np.argmin(ratio, axis=1)
    best = ratio[np.arange(len(j)), j]
    order = np.argsort(best)
    order = order[np.isfinite(best[order])][:n_best]
    return order, j[order]


def _subsample(idx, n_max, rng):
    if len(idx) <= n_max:
        return idx
    return np.sort(rng.choice(idx, n_max, replace=False))


@dataclass(frozen=True)
class SearchResult:
    """All accepted witnesses of one search (best first) and how hard it looked."""

    witnesses: tuple[Witness, ...]
    n_starts: int
    best_residual: float

    @property
    def found(self) -> bool:
        return bool(self.witnesses)

    @property
    def witness(self) -> Witness | None:
        return self.witnesses[0] if self.witnesses else None


def search_pairs(
    rmap: AbstractReflectanceMap,
    lights,
    *,
    normalized: bool,
    n1=None,
    azimuth: float | None = None,
    min_separation_deg: float = 2.0,
    n_starts: int = 96,
    resolution: int = 30,
    n_steps: int = 60,
    n_polish: int = 10,
    tol: float = 1e-9,
    seed: int = 0,
) -> SearchResult:
    """The search of this module's docstring; returns a [`SearchResult`][]. Always float64."""
    with jax.enable_x64(True):
        lights64 = jnp.asarray(np.asarray(as_rig(lights), dtype=np.float64))
        rmap64 = cast_tree(rmap, jnp.float64)
        rng = np.random.default_rng(seed)
        min_chord = 2.0 * np.sin(0.5 * np.deg2rad(min_separation_deg))
        lights_np = np.asarray(lights64)
        direction = np.zeros(2)
        if azimuth is not None:
            direction = np.array([np.cos(azimuth), np.sin(azimuth)])
        n1_fixed = np.array([0.0, 0.0, 1.0])
        if n1 is not None:
            n1_fixed = np.asarray(n1, dtype=np.float64).reshape(3)
            n1_fixed = n1_fixed / np.linalg.norm(n1_fixed)
            if n1_fixed[2] <= 0 or np.min(lights_np @ n1_fixed) <= 0:
                raise ValueError("search: n1 must be a visible normal lit by every light")

        # Sample normals: the hemisphere grid, or the vertical plane of the given azimuth.
        if azimuth is None:
            grid = hemisphere_grid(resolution, jnp.float64)
            cand = np.asarray(grid.normals).reshape(-1, 3)
        else:
            t = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 8 * resolution + 2)[1:-1]
            cand = np.stack(
                [np.sin(t) * direction[0], np.sin(t) * direction[1], np.cos(t)], axis=-1
            )
        lit = np.min(cand @ lights_np.T, axis=1) > 0
        cand = cand[lit]
        if len(cand) < 2:
            return SearchResult((), 0, np.inf)
        feats = np.asarray(_features(rmap64, lights64, jnp.asarray(cand), normalized))

        def coords(n):  # chart coordinates (a, b); in the plane (s, 0) with s = (a, b)·d
            ab = n[:, :2] / n[:, 2:3]
            if azimuth is None:
                return ab
            return np.stack([ab @ direction, np.zeros(len(ab))], axis=1)

        n_grid = n_starts // 2
        if n1 is None:
            sub = _subsample(np.arange(len(cand)), 1500, rng)
            i, j = _pair_candidates(feats[sub], cand[sub], feats[sub], cand[sub], min_chord,
                                    n_grid)
            pa, pb = cand[sub][i], cand[sub][j]
            # Random separated pairs.
            ri = rng.integers(0, len(cand), 8 * n_starts)
            rj = rng.integers(0, len(cand), 8 * n_starts)
            far = np.sum((cand[ri] - cand[rj]) ** 2, 1) >= min_chord**2
            ri, rj = ri[far][: n_starts - len(pa)], rj[far][: n_starts - len(pa)]
            pa = np.concatenate([pa, cand[ri]])
            pb = np.concatenate([pb, cand[rj]])
            z0 = np.concatenate([coords(pa), coords(pb), np.zeros((len(pa), 1))], axis=1)
        else:
            f1 = np.asarray(_features(rmap64, lights64, jnp.asarray(n1_fixed[None]), normalized))
            far = np.sum((cand - n1_fixed) ** 2, 1) >= min_chord**2
            d = np.linalg.norm(feats - f1, axis=1) / np.maximum(
                np.linalg.norm(cand - n1_fixed, axis=1), 1e-300
            )
            d[~far] = np.inf
            order = np.argsort(d)
            order = order[np.isfinite(d[order])]
            pick = order[:n_grid]
            rest = rng.permutation(order[n_grid:])[: n_starts - len(pick)]
            c2 = coords(cand[np.concatenate([pick, rest])])
            z0 = np.concatenate([np.zeros_like(c2), c2, np.zeros((len(c2), 1))], axis=1)
        if len(z0) == 0:
            return SearchResult((), 0, np.inf)
        # Pad to a fixed batch so that repeated calls reuse one compilation.
        n0 = len(z0)
        if n0 < n_starts:
            z0 = np.concatenate([z0, z0[np.arange(n_starts - n0) % n0]])
        plane = azimuth is not None
        free = np.array([n1 is None, n1 is None and not plane, 1, not plane, not normalized],
                        dtype=np.float64)
        out = _solve_batch(
            rmap64, lights64, jnp.asarray(z0), jnp.asarray(n1_fixed), jnp.asarray(direction),
            jnp.asarray(n1 is not None), jnp.asarray(plane), jnp.asarray(free), int(n_steps),
            int(n_polish),
        )
        n1s, n2s, betas, r1s, r2s, res = (np.asarray(o) for o in out)

    margin1 = np.min(n1s @ lights_np.T, axis=1)
    margin2 = np.min(n2s @ lights_np.T, axis=1)
    sep = np.degrees(
        np.arctan2(np.linalg.norm(np.cross(n1s, n2s), axis=1), np.sum(n1s * n2s, axis=1))
    )
    finite = np.isfinite(res) & np.all(np.isfinite(n1s), 1) & np.all(np.isfinite(n2s), 1)
    ok = (
        finite & (margin1 > 0) & (margin2 > 0) & (n1s[:, 2] > 0) & (n2s[:, 2] > 0)
        & (sep >= min_separation_deg) & (res <= tol) & (betas > 0)
    )
    in_a = finite & (margin1 > 0) & (margin2 > 0)
    best_res = float(np.min(np.where(in_a & (sep >= min_separation_deg), res, np.inf)))
    idx = np.where(ok)[0]
    idx = idx[np.argsort(-sep[idx])]
    wits = tuple(
        Witness(n1s[k], n2s[k], float(betas[k]), r1s[k], r2s[k], float(res[k]), float(sep[k]),
                bool(normalized))
        for k in idx
    )
    return SearchResult(wits, n0, best_res)


def find_witness(
    rmap: AbstractReflectanceMap,
    lights: ArrayLike,
    *,
    normalized: bool = False,
    n1: ArrayLike | None = None,
    azimuth: float | None = None,
    min_separation_deg: float = 2.0,
    n_starts: int = 96,
    resolution: int = 30,
    tol: float = 1e-9,
    seed: int = 0,
) -> Witness | None:
    r"""Search for two distinct lit normals with parallel (unnormalized, eq. 16) or equal
    (normalized, eq. 17) intensity vectors; see the module docstring for the method.

    **Arguments:**

    - ``rmap``: any reflectance map; ``lights``: ``(K, 3)`` unit directions, $K \ge 1$.
    - ``normalized``: search $R(n_1) = R(n_2)$ (True) or $R(n_2) = \beta R(n_1)$, $\beta>0$.
    - ``n1``: optional fixed first normal (unit ``(3,)``, lit by every light); then only
      $n_2$ (and $\beta$) are solved for. For three lights and the unnormalized equation this
      is a square system, solved by Newton to rounding level.
    - ``azimuth``: optional azimuth $\phi_0$ in **radians**: search only in the vertical plane
      of that azimuth, $n = (\sin t\cos\phi_0, \sin t\sin\phi_0, \cos t)$ with signed
      $t \in (-\pi/2, \pi/2)$ (negative $t$ is azimuth $\phi_0 + \pi$). Along azimuth 0 of the
      symmetric rig $R_2 = R_3$, and the parallel pairs form a curve $(t_1, t_2)$: fix ``n1``
      to pick one point of it.
    - ``min_separation_deg``: the least angle between $n_1$ and $n_2$ (degrees).
    - ``n_starts``, ``resolution``, ``seed``: multi-start size, sampling grid of $A$
      (zenith samples; azimuth uses 4×), random seed. ``tol``: acceptance threshold on the
      relative residual.

    **Returns:** the [`Witness`][jaxps.uniqueness.Witness] with the largest separation, in
    float64, or ``None``. ``None`` is numerical evidence of uniqueness, not a proof.

    ```python
    >>> import jax.numpy as jnp, jaxps
    >>> from jaxps import uniqueness as u
    >>> L = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    >>> n1 = jaxps.geometry.unit_from_angles(jnp.deg2rad(50.0), 0.0)
    >>> w = u.find_witness(jaxps.reflectance.tagare_eq12(), L, n1=n1, azimuth=0.0)
    >>> round(w.n2_zenith_azimuth_deg[0], 2), round(w.beta, 4)
    (20.84, 2.6749)

    ```
    """
    return search_pairs(
        rmap, lights, normalized=normalized, n1=n1, azimuth=azimuth,
        min_separation_deg=min_separation_deg, n_starts=n_starts, resolution=resolution,
        tol=tol, seed=seed,
    ).witness
