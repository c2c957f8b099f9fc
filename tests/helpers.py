"""Test helpers: finite differences, tree comparison, hypothesis strategies, map registry."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import strategies as st
from jax.flatten_util import ravel_pytree

import jaxps.reflectance as rf
from jaxps.geometry import unit_from_angles

# ---------------------------------------------------------------------------------------------
# Finite differences and comparisons
# ---------------------------------------------------------------------------------------------


def fd_grad(f: Callable, x, eps: float = 1e-6) -> np.ndarray:
    """Central-difference gradient of a scalar ``f`` at the float64 vector ``x``.

    ``(f(x + eps e_i) - f(x - eps e_i)) / (2 eps)`` for every coordinate ``i``. Asserts that
    ``x`` (and hence the evaluation) is float64: in float32 central differences carry
    ~1e-7/eps of rounding error and say nothing about a gradient.
    """
    x = jnp.asarray(x)
    assert x.dtype == jnp.float64, f"fd_grad needs float64 (enable x64), got {x.dtype}"
    assert x.ndim == 1
    g = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        e = jnp.zeros_like(x).at[i].set(eps)
        fp, fm = f(x + e), f(x - e)
        assert jnp.asarray(fp).dtype == jnp.float64, "f must evaluate in float64"
        g[i] = (float(fp) - float(fm)) / (2.0 * eps)
    return g


def assert_grad_matches_fd(
    f: Callable, grad_f: Callable, x, *, eps: float = 1e-6, rtol: float = 1e-6, atol: float = 1e-8
) -> np.ndarray:
    """Assert that ``grad_f(x)`` is finite and equals the central difference of ``f`` at ``x``."""
    g = np.asarray(grad_f(jnp.asarray(x)), dtype=float)
    assert np.all(np.isfinite(g)), f"non-finite gradient {g}"
    fd = fd_grad(f, x, eps)
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=atol, err_msg="AD gradient != central FD")
    return g


def fd_grad_batched(f_batch: Callable, x, eps: float = 1e-6) -> np.ndarray:
    """Central differences like [`fd_grad`][], with all ``2 d`` perturbed points evaluated in
    one call: ``f_batch`` maps ``(2d, d)`` points to ``(2d,)`` values (e.g. a jitted vmap)."""
    x = jnp.asarray(x)
    assert x.dtype == jnp.float64, f"fd_grad_batched needs float64 (enable x64), got {x.dtype}"
    d = x.shape[0]
    e = eps * jnp.eye(d, dtype=x.dtype)
    vals = np.asarray(f_batch(jnp.concatenate([x[None] + e, x[None] - e])))
    assert vals.dtype == np.float64 and vals.shape == (2 * d,)
    return (vals[:d] - vals[d:]) / (2.0 * eps)


def assert_grad_matches_fd_batched(
    f_batch: Callable, grad, x, *, eps: float = 1e-6, rtol: float = 1e-6, atol: float = 1e-8
) -> None:
    """Assert that the gradient ``grad`` at ``x`` is finite and equals [`fd_grad_batched`][]."""
    g = np.asarray(grad, dtype=float)
    assert np.all(np.isfinite(g)), f"non-finite gradient {g}"
    fd = fd_grad_batched(f_batch, x, eps)
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=atol, err_msg="AD gradient != central FD")


def tree_allclose(x, y, *, rtol: float = 1e-5, atol: float = 1e-8) -> bool:
    """True when two pytrees have the same structure and all array leaves are close."""
    if jax.tree_util.tree_structure(x) != jax.tree_util.tree_structure(y):
        return False
    for a, b in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y), strict=True):
        if eqx.is_array_like(a) and eqx.is_array_like(b):
            a, b = np.asarray(a), np.asarray(b)
            if a.shape != b.shape or not np.allclose(a, b, rtol=rtol, atol=atol):
                return False
        elif a != b:
            return False
    return True


def ravel_params(module):
    """Flat float vector of a module's inexact-array leaves and the inverse map."""
    params, static = eqx.partition(module, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    return flat, lambda v: eqx.combine(unravel(v), static)


# ---------------------------------------------------------------------------------------------
# Hypothesis strategies (angles in degrees; vectors returned as float64 NumPy arrays)
# ---------------------------------------------------------------------------------------------


def _unit(zen_deg: float, azi_deg: float) -> np.ndarray:
    z, a = np.deg2rad(zen_deg), np.deg2rad(azi_deg)
    return np.array([np.sin(z) * np.cos(a), np.sin(z) * np.sin(a), np.cos(z)])


def _angle(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def unit_normals(max_zenith_deg: float = 89.0):
    """Unit normals in the visible (upper) hemisphere, zenith in [0, max_zenith_deg]."""
    return st.builds(_unit, _angle(0.0, max_zenith_deg), _angle(-180.0, 180.0))


def lights(max_zenith_deg: float = 85.0):
    """Unit light directions with zenith in [0, max_zenith_deg] (< 85° by default)."""
    return st.builds(_unit, _angle(0.0, max_zenith_deg), _angle(-180.0, 180.0))


def light_rigs(k_min: int = 1, k_max: int = 6, max_zenith_deg: float = 85.0):
    """Rigs of K unit lights as ``(K, 3)`` arrays."""
    return st.lists(lights(max_zenith_deg), min_size=k_min, max_size=k_max).map(np.stack)


def rotation_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# The maps every test parametrizes over (built on demand, so they take the current precision)
# ---------------------------------------------------------------------------------------------


def wobble_zenith(theta, phi):
    """A non-isotropic principal-direction zenith: θ_p = θ_i (0.5 + 0.1 cos φ_i)."""
    return theta * (0.5 + 0.1 * jnp.cos(phi))


def scaled_zenith_map() -> rf.MLobedMap:
    """Isotropic four-lobed map (m = 4) with ScaledZenithDirection lobes and b > 0."""
    return rf.MLobedMap(
        (
            rf.TorranceSparrowLobe(0.8, 2.0, rf.ScaledZenithDirection(0.5)),
            rf.PhongLobe(0.3, 5.0, rf.ScaledZenithDirection(0.75)),
            rf.NormalLobe(0.4),
        ),
        0.05,
    )


def zenith_function_map() -> rf.MLobedMap:
    """Non-isotropic three-lobed map with a ZenithFunctionDirection forescatter lobe."""
    return rf.MLobedMap(
        (
            rf.PhongLobe(0.7, 8.0, rf.ZenithFunctionDirection(wobble_zenith, isotropic=False)),
            rf.NormalLobe(0.5),
        ),
        0.02,
    )


MAP_FACTORIES: dict[str, Callable[[], rf.AbstractReflectanceMap]] = {
    "tagare_eq12": rf.tagare_eq12,
    "lambertian": lambda: rf.Lambertian(0.8),
    "phong_three_lobed": lambda: rf.phong_three_lobed(0.9, 0.4, 0.05, 12.0),
    "trowbridge_reitz_three_lobed": lambda: rf.trowbridge_reitz_three_lobed(0.9, 0.4, 0.05, 0.3),
    "scaled_zenith_mlobed": scaled_zenith_map,
    "zenith_function_mlobed": zenith_function_map,
    "phong_mirror": lambda: rf.PhongMirror(0.5, 0.4, 10.0, 0.05),
    "blinn_phong": lambda: rf.BlinnPhong(0.5, 0.4, 10.0, 0.05),
    "lommel_seeliger": lambda: rf.LommelSeeliger(0.6),
    "hybrid": lambda: rf.HybridMap(0.3),
    "kube_pentland": lambda: rf.KubePentland(0.9),
}

M_LOBED = (
    "tagare_eq12",
    "lambertian",
    "phong_three_lobed",
    "trowbridge_reitz_three_lobed",
    "scaled_zenith_mlobed",
    "zenith_function_mlobed",
)
COMPARATORS = tuple(k for k in MAP_FACTORIES if k not in M_LOBED)
# Maps whose value is invariant under a common rotation of light and normal about z.
ISOTROPIC = tuple(k for k in MAP_FACTORIES if k != "zenith_function_mlobed")


def make_map(name: str) -> rf.AbstractReflectanceMap:
    return MAP_FACTORIES[name]()


def unit(zen_deg: float, azi_deg: float, dtype=None) -> jnp.ndarray:
    """Unit vector from zenith/azimuth in degrees, as a JAX array of the current precision."""
    return unit_from_angles(jnp.deg2rad(jnp.asarray(zen_deg, dtype)), jnp.deg2rad(azi_deg))
