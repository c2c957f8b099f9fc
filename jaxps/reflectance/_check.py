r"""Checking that a map really is m-lobed (paper §III, eq. 14–15).

The theorems of §V–VII hold for m-lobed maps only. [`check_m_lobed`][] verifies, on a grid
of lights and profile arguments, every property the definition asks for and reports each one
that fails:

1. every lobe albedo $\rho_j > 0$ and the backscatter $b \ge 0$;
2. every principal direction $p_{lj}$ is a unit vector in the principal plane of $i_l$
   (orthogonal to $r \times i_l$) on the light's side (same azimuth);
3. the zeniths are strictly ordered, $0 < \theta_{l1} < \dots < \theta_{l,m-1} < \pi/2$;
4. every profile $\Phi_j$ is positive and strictly increasing on $(0, 1]$;
5. $R = 0$ in self-shadow and, for maps that are not m-lobed by construction, the class's
   reason (plus numerical evidence where it exists).

The check is numerical (a grid), so it can miss a violation between samples; it never
rejects a correct map. It runs in float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import unit_from_angles
from ._base import AbstractReflectanceMap
from ._mlobed import AbstractMLobedMap


@dataclass(frozen=True)
class MLobedCheck:
    """Result of [`check_m_lobed`][]: ``is_m_lobed`` and the list of failed properties."""

    is_m_lobed: bool
    failures: tuple[str, ...] = field(default_factory=tuple)
    map_name: str = ""

    def __bool__(self) -> bool:
        return self.is_m_lobed

    def __str__(self) -> str:
        if self.is_m_lobed:
            return f"{self.map_name}: m-lobed (all properties of eq. 14-15 hold on the grid)"
        return f"{self.map_name}: NOT m-lobed:\n" + "\n".join(f"  - {f}" for f in self.failures)


def _test_lights(n_zenith: int = 8, n_azimuth: int = 12) -> np.ndarray:
    zen = np.deg2rad(np.linspace(5.0, 85.0, n_zenith))
    azi = np.deg2rad(np.linspace(-180.0, 180.0, n_azimuth, endpoint=False) + 7.0)
    z, a = np.meshgrid(zen, azi, indexing="ij")
    return np.asarray(unit_from_angles(z.ravel(), a.ravel()))


def _visible_normals() -> np.ndarray:
    """A grid of visible normals (n_z > 0)."""
    zen = np.deg2rad(np.linspace(1.0, 89.0, 16))
    azi = np.deg2rad(np.linspace(-180.0, 180.0, 24, endpoint=False))
    z, a = np.meshgrid(zen, azi, indexing="ij")
    return np.asarray(unit_from_angles(z.ravel(), a.ravel()))


# Jitted once per map structure; fixed shapes, so repeated checks do not recompile.
@eqx.filter_jit
def _image(rmap, lights, normals):
    return rmap.image(lights, normals)


@eqx.filter_jit
def _principal_directions(rmap, lights):
    return jax.vmap(rmap.principal_directions)(lights)


@eqx.filter_jit
def _profile(lobe, x):
    return lobe.profile(x)


def check_m_lobed(
    rmap: AbstractReflectanceMap, *, n_zenith: int = 8, n_azimuth: int = 12, n_profile: int = 257
) -> MLobedCheck:
    """Check whether ``rmap`` is a member of the m-lobed family; report what fails.

    **Arguments:**

    - ``rmap``: any reflectance map.
    - ``n_zenith``, ``n_azimuth``: the grid of test lights (zenith 5°–85°).
    - ``n_profile``: number of samples of each profile on $(0, 1]$.

    **Returns:** an [`MLobedCheck`][]; ``bool(result)`` is ``result.is_m_lobed``.
    """
    name = type(rmap).__name__
    failures: list[str] = []
    with jax.enable_x64(True):
        lights = _test_lights(n_zenith, n_azimuth)
        # Self-shadow: R must vanish for every visible normal facing away from the light.
        # One batched call over a fixed grid (per-light selections of varying length would
        # recompile every primitive for every light).
        sample = lights[:: max(1, len(lights) // 12)]
        normals = _visible_normals()
        vals = np.asarray(_image(rmap, jnp.asarray(sample), jnp.asarray(normals)), dtype=float)
        shadowed = sample @ normals.T < -1e-3
        worst_shadow = float(np.max(np.abs(vals[shadowed]))) if np.any(shadowed) else 0.0
        if worst_shadow > 1e-12:
            failures.append(
                f"R is not zero in self-shadow (|R| up to {worst_shadow:.3g} for normals with "
                "iᵀn < 0); eq. (14) requires R = 0 there"
            )

        if not isinstance(rmap, AbstractMLobedMap):
            reason = getattr(rmap, "not_m_lobed_reason", "") or (
                f"{name} is not built from m-lobed lobes (not an AbstractMLobedMap)"
            )
            return MLobedCheck(False, tuple([reason] + failures), name)

        lobes = rmap.lobes
        # 1. albedos and backscatter.
        for j, lobe in enumerate(lobes, start=1):
            rho = float(np.min(np.asarray(lobe.albedo)))
            if not rho > 0:
                failures.append(f"lobe {j} ({type(lobe).__name__}): albedo ρ_{j} = {rho} must be > 0")
        b = float(np.asarray(rmap.backscatter))
        if not b >= 0:
            failures.append(f"backscatter b = {b} must be >= 0")

        # 2-3. principal directions: unit, in the principal plane, same azimuth, ordered zenith.
        jl = jnp.asarray(lights)
        dirs = np.asarray(_principal_directions(rmap, jl), dtype=float)  # (L, m-1, 3)
        norms = np.linalg.norm(dirs, axis=-1)
        if np.max(np.abs(norms - 1.0)) > 1e-9:
            failures.append("a principal direction is not a unit vector")
        plane = np.cross(np.array([0.0, 0.0, 1.0]), lights)
        plane /= np.linalg.norm(plane, axis=-1, keepdims=True)
        off = np.abs(np.einsum("ljk,lk->lj", dirs, plane))
        for j in range(dirs.shape[1]):
            if np.max(off[:, j]) > 1e-7:
                failures.append(
                    f"lobe {j + 1} ({type(lobes[j]).__name__}): principal direction leaves the "
                    f"principal plane of the light (out-of-plane component up to "
                    f"{np.max(off[:, j]):.3g})"
                )
            side = np.einsum("lk,lk->l", dirs[:, j, :2], lights[:, :2])
            if np.min(side) < -1e-9:
                failures.append(
                    f"lobe {j + 1}: principal direction points to the opposite azimuth of the light"
                )
        zen = np.arctan2(np.linalg.norm(dirs[..., :2], axis=-1), dirs[..., 2])  # (L, m-1)
        if np.min(zen) <= 0 or np.max(zen) >= np.pi / 2:
            failures.append(
                f"principal-direction zeniths must lie in (0°, 90°); found "
                f"[{np.degrees(np.min(zen)):.3g}°, {np.degrees(np.max(zen)):.3g}°]"
            )
        if zen.shape[1] > 1 and np.min(np.diff(zen, axis=1)) <= 0:
            l_bad, j_bad = np.unravel_index(np.argmin(np.diff(zen, axis=1)), np.diff(zen, axis=1).shape)
            failures.append(
                f"principal-direction zeniths are not strictly increasing with the lobe index "
                f"(lobes {j_bad + 1} and {j_bad + 2}: {np.degrees(zen[l_bad, j_bad]):.3g}° >= "
                f"{np.degrees(zen[l_bad, j_bad + 1]):.3g}°); order the lobes by zenith"
            )

        # 4. profiles positive and strictly increasing on (0, 1].
        x = jnp.linspace(1.0 / n_profile, 1.0, n_profile, dtype=jnp.float64)
        for j, lobe in enumerate(lobes, start=1):
            phi = np.asarray(_profile(lobe, x), dtype=float)
            if not np.all(np.isfinite(phi)):
                failures.append(f"lobe {j} ({type(lobe).__name__}): profile Φ_{j} is not finite")
                continue
            if np.min(phi) <= 0:
                xb = float(x[int(np.argmin(phi))])
                failures.append(
                    f"lobe {j} ({type(lobe).__name__}): profile Φ_{j} is not positive on (0, 1] "
                    f"(Φ({xb:.3g}) = {np.min(phi):.3g})"
                )
            d = np.diff(phi)
            if np.min(d) <= 0:
                k = int(np.argmin(d))
                failures.append(
                    f"lobe {j} ({type(lobe).__name__}): profile Φ_{j} is not strictly increasing "
                    f"(Φ({float(x[k]):.3g}) = {phi[k]:.4g} >= Φ({float(x[k + 1]):.3g}) = "
                    f"{phi[k + 1]:.4g})"
                )
    return MLobedCheck(not failures, tuple(failures), name)


def require_m_lobed(rmap: AbstractReflectanceMap, what: str = "this analysis") -> None:
    """Raise ``ValueError`` with the reasons if ``rmap`` is not m-lobed."""
    res = check_m_lobed(rmap)
    if not res:
        raise ValueError(
            f"{what} requires an m-lobed reflectance map (Tagare & deFigueiredo eq. 14); "
            f"{res}"
        )
