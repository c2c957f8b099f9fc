"""jaxps.reflectance: the paper's numbers, profiles, directions, the m-lobed check, invariants,
transforms and gradients (AD against central finite differences in float64)."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    COMPARATORS,
    ISOTROPIC,
    M_LOBED,
    MAP_FACTORIES,
    assert_grad_matches_fd,
    assert_grad_matches_fd_batched,
    fd_grad,
    lights,
    make_map,
    ravel_params,
    rotation_z,
    scaled_zenith_map,
    tree_allclose,
    unit,
    unit_normals,
    zenith_function_map,
)
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from jax.flatten_util import ravel_pytree

import jaxps
import jaxps.reflectance as rf
from jaxps.geometry import angles_from_unit, specular_direction

pytestmark = pytest.mark.usefixtures("strict_promotion")

# Jitted once, reused by every test and hypothesis example (cache keyed on map structure).
B = 6  # every batched evaluation below uses B (light, normal) pairs: one compile per map/dtype


@eqx.filter_jit
def _pairs(rmap, lights_, normals):
    """R and its gradients w.r.t. the map's parameters, the light and the normal, for each of
    the (light, normal) pairs ``lights_[b], normals[b]`` (shapes ``(B, 3)``): jit ∘ vmap ∘ grad."""

    def one(light, normal):
        return eqx.filter_value_and_grad(lambda a: a[0](a[1], a[2]))((rmap, light, normal))

    values, (g_map, g_l, g_n) = jax.vmap(one)(lights_, normals)
    return values, g_map, g_l, g_n


def _values(rmap, lights_, normals):
    return _pairs(rmap, lights_, normals)[0]


def _rig25(dtype=None):
    return jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0]).astype(dtype or jnp.float32)


# ---------------------------------------------------------------------------------------------
# SPEC §6: the paper's numbers
# ---------------------------------------------------------------------------------------------


def test_eq12_witness_intensities(dtype):
    """Eq. (12) under the 25° rig at the two witness normals (paper §VIII, Fig. 16)."""
    rmap = rf.tagare_eq12()
    rig = _rig25(dtype)
    r50 = rmap.image(rig, unit(50.0, 0.0, dtype))
    r20 = rmap.image(rig, unit(20.83, 0.0, dtype))
    assert r50.dtype == dtype and r50.shape == (3,)
    # The paper prints 5 decimals: the true values lie within 5e-6 (+ float32 rounding).
    atol = 5e-6 if dtype == jnp.float64 else 6e-6
    np.testing.assert_allclose(r50, [0.51117, 0.21174, 0.21174], atol=atol, rtol=0)
    np.testing.assert_allclose(r20, [1.36762, 0.56662, 0.56662], atol=atol, rtol=0)
    a, b = np.asarray(r50, float), np.asarray(r20, float)
    beta = a @ b / (a @ a)
    assert abs(beta - 2.6757) < 2e-4
    cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    assert np.degrees(np.arccos(min(cos, 1.0))) < 0.02  # nearly parallel: I_max, n not unique


def test_eq12_refined_witness_is_exactly_parallel(x64):
    """SPEC §6: refining the second normal to exact parallelism gives 20.840°, β = 2.67487."""
    from scipy.optimize import brentq

    rmap, rig = rf.tagare_eq12(), _rig25(jnp.float64)

    def r(zen):
        return np.asarray(rmap.image(rig, unit(zen, 0.0, jnp.float64)))

    a = r(50.0)
    zen = brentq(lambda t: r(t)[0] * a[1] - r(t)[1] * a[0], 20.5, 21.5, xtol=1e-10)
    assert abs(zen - 20.840) < 5e-4
    np.testing.assert_allclose(r(zen) / a, 2.67487, atol=1e-5)


def test_eq12_is_not_normalised():
    """max R > 1 (SPEC §2): at n = n_s it is 1 + 0.5 cos(θ_i/2); I_max is a free scale."""
    rmap = rf.tagare_eq12()
    light = _rig25()[0]
    np.testing.assert_allclose(
        rmap(light, specular_direction(light)), 1 + 0.5 * np.cos(np.deg2rad(12.5)), rtol=3e-6
    )
    zen = jnp.deg2rad(jnp.linspace(0.0, 60.0, 241))
    vals = rmap.image(light[None], jaxps.geometry.unit_from_angles(zen, 0.0))
    assert 1.48 < float(vals.max()) < 1.5


# ---------------------------------------------------------------------------------------------
# Profiles and the safe arccos²
# ---------------------------------------------------------------------------------------------


_arccos2_and_slope = jax.jit(jax.vmap(jax.value_and_grad(rf.arccos_squared)))


def test_arccos_squared_values_and_slope(x64):
    x = jnp.concatenate([jnp.linspace(-0.99, 0.999999, 2001), 1.0 - jnp.logspace(-12, -1, 50)])
    f, dfdx = _arccos2_and_slope(x)
    xn = np.asarray(x)
    np.testing.assert_allclose(f, np.arccos(xn) ** 2, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(dfdx, -2.0 * np.arccos(xn) / np.sqrt(1.0 - xn**2), rtol=1e-8)
    # At x = 1 (n = n_s): slope -2, and continuous just above 1 (rounding of n_sᵀn).
    f, dfdx = _arccos2_and_slope(jnp.array([-1.0, 1.0, 1.0 + 1e-12, 1.0 + 1e-7]))
    np.testing.assert_allclose(f[0], np.pi**2, rtol=1e-12)
    np.testing.assert_allclose(dfdx[1:], -2.0, rtol=1e-6)
    np.testing.assert_allclose(dfdx[1], -2.0, rtol=1e-12)
    assert float(f[1]) == 0.0 and np.all((-1e-6 < f[2:]) & (f[2:] <= 0.0))


def test_arccos_squared_float32_finite():
    # (At x = -1, n = -n_s, which is never visible, the slope is genuinely infinite.)
    x = jnp.array([-0.9999, 0.0, 0.999, 1.0 - 1e-7, 1.0, 1.0 + 1e-7], jnp.float32)
    f, g = _arccos2_and_slope(x)
    assert f.dtype == jnp.float32 and np.all(np.isfinite(f)) and np.all(np.isfinite(g))
    np.testing.assert_allclose(g[4], -2.0, rtol=1e-6)


def test_arccos_squared_float32_matches_float64():
    # The float32 path (polynomial, hand-written derivative) against the exact formula.
    x = jnp.linspace(-0.9999, 0.9999, 20001, dtype=jnp.float32)
    f, g = _arccos2_and_slope(x)
    xn = np.asarray(x, np.float64)
    ref = np.arccos(xn) ** 2
    np.testing.assert_allclose(f, ref, rtol=2e-6, atol=2e-6)
    np.testing.assert_allclose(g, -2.0 * np.arccos(xn) / np.sqrt(1.0 - xn**2), rtol=1e-5)
    # The derivative rule is itself differentiable (Hessians through the solver).
    h = jax.vmap(jax.grad(jax.grad(rf.arccos_squared)))(x[::100])
    href = (2.0 / (1.0 - xn[::100] ** 2)) * (1.0 - xn[::100] * np.arccos(xn[::100]) / np.sqrt(1.0 - xn[::100] ** 2))
    np.testing.assert_allclose(h, href, rtol=2e-3)


def test_profiles_match_their_formulas(x64):
    x = jnp.linspace(0.0, 1.0, 101)
    xn = np.asarray(x)
    ts = rf.TorranceSparrowLobe(1.0, 2.578)
    np.testing.assert_allclose(ts.profile(x), np.exp(-((2.578 * np.arccos(xn)) ** 2)), rtol=1e-12)
    ph = rf.PhongLobe(1.0, 7.5)
    np.testing.assert_allclose(ph.profile(x), xn**7.5, rtol=1e-12, atol=1e-300)
    assert float(ph.profile(-0.3)) == 0.0
    c = 0.3
    tr = rf.TrowbridgeReitzLobe(1.0, c)
    np.testing.assert_allclose(tr.profile(x), (c**2 / (xn**2 * (c**2 - 1) + 1)) ** 2, rtol=1e-12)
    np.testing.assert_allclose(tr.profile(jnp.array([-0.5, 0.0, 1.0])), [c**4, c**4, 1.0])
    nl = rf.NormalLobe(1.0)
    np.testing.assert_allclose(nl.profile(jnp.array([-0.5, 0.25])), [0.0, 0.25])
    # Every forescatter profile peaks at 1 for x = 1, with a finite slope there.
    for lobe in (ts, ph, tr):
        np.testing.assert_allclose(lobe.profile(1.0), 1.0, rtol=1e-12)
        assert np.isfinite(jax.grad(lobe.profile)(1.0))


def test_trowbridge_reitz_slope_at_peak(x64):
    c = 0.3
    slope = jax.grad(rf.TrowbridgeReitzLobe(1.0, c).profile)(1.0)
    np.testing.assert_allclose(slope, 4 * (1 - c**2) / c**2, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# Maps: values, structure, principal directions
# ---------------------------------------------------------------------------------------------


def test_eq11_is_the_sum_of_its_lobes(x64):
    rmap = rf.three_lobed(rf.PhongLobe(0.7, 9.0), 0.4, 0.05)
    light, normal = unit(35.0, 20.0), unit(15.0, -40.0)
    ns = specular_direction(light)
    expected = 0.7 * float(ns @ normal) ** 9.0 + 0.4 * float(light @ normal) + 0.05
    np.testing.assert_allclose(rmap(light, normal), expected, rtol=1e-12)
    assert rmap.m == 3 and rmap.is_isotropic
    np.testing.assert_allclose(rmap.backscatter, 0.05)


def test_lambertian_values(x64):
    rmap = rf.Lambertian(0.7)
    light, normal = unit(30.0, 10.0), unit(20.0, 100.0)
    np.testing.assert_allclose(rmap(light, normal), 0.7 * float(light @ normal), rtol=1e-12)
    assert rmap.m == 2 and float(rmap.backscatter) == 0.0
    np.testing.assert_allclose(rmap.principal_directions(light), light[None])


def test_eq12_principal_directions(x64):
    light = unit(40.0, 75.0)
    dirs = rf.tagare_eq12().principal_directions(light)
    assert dirs.shape == (2, 3)
    zen, azi = angles_from_unit(dirs)
    np.testing.assert_allclose(np.degrees(zen), [20.0, 40.0], atol=1e-10)
    np.testing.assert_allclose(np.degrees(azi), [75.0, 75.0], atol=1e-10)


@eqx.filter_jit
def _direction(d, light):
    return d(light)


@eqx.filter_jit
def _direction_jacobian(d, light):
    return jax.jacfwd(d)(light)


@pytest.mark.parametrize("scale", [0.25, 0.5, 0.8, 1.0])
def test_scaled_zenith_direction(x64, scale):
    d = rf.ScaledZenithDirection(scale)
    for zen, azi in [(30.0, 40.0), (70.0, -150.0), (1e-6, 10.0), (5e-5, 30.0), (2e-4, 30.0)]:
        p = _direction(d, unit(zen, azi))
        pz, pa = angles_from_unit(p)
        np.testing.assert_allclose(np.degrees(pz), scale * zen, rtol=1e-10)
        np.testing.assert_allclose(np.degrees(pa), azi, atol=1e-7)
        np.testing.assert_allclose(jnp.linalg.norm(p), 1.0, atol=1e-14)
    # s = 1/2 is n_s, s = 1 is the light itself
    if scale == 0.5:
        np.testing.assert_allclose(
            _direction(d, unit(50.0, 20.0)), specular_direction(unit(50.0, 20.0)), atol=1e-14
        )
    # At the pole: p = r, and dp_xy/di_xy = s (the direction is smooth there).
    pole = jnp.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(d(pole), pole)
    jac = _direction_jacobian(d, pole)
    np.testing.assert_allclose(jac[:2, :2], scale * np.eye(2), atol=1e-12)
    np.testing.assert_allclose(jac[2], 0.0, atol=1e-12)


def test_zenith_function_direction(x64):
    d = rf.ZenithFunctionDirection(lambda t, p: t * (0.5 + 0.1 * jnp.cos(p)), isotropic=False)
    assert not d.is_isotropic
    for zen, azi in [(30.0, 0.0), (30.0, 90.0), (60.0, 180.0)]:
        pz, pa = angles_from_unit(d(unit(zen, azi)))
        np.testing.assert_allclose(
            np.degrees(pz), zen * (0.5 + 0.1 * np.cos(np.deg2rad(azi))), rtol=1e-10
        )
        np.testing.assert_allclose(np.cos(pa - np.deg2rad(azi)), 1.0, atol=1e-12)
    assert rf.ZenithFunctionDirection(lambda t, p: 0.5 * t, isotropic=True).is_isotropic


def test_isotropy_flags():
    assert rf.tagare_eq12().is_isotropic
    assert scaled_zenith_map().is_isotropic
    assert not zenith_function_map().is_isotropic
    assert scaled_zenith_map().m == 4


def test_non_isotropic_map_is_not_rotation_invariant(x64):
    rmap = zenith_function_map()
    rot = jnp.asarray(rotation_z(np.deg2rad(90.0)))
    light, normal = unit(40.0, 0.0), unit(25.0, 10.0)
    assert abs(float(rmap(light, normal) - rmap(rot @ light, rot @ normal))) > 1e-3


def test_image_shapes():
    rig = _rig25()
    rmap = rf.Lambertian()  # AbstractReflectanceMap.image is shared by every map
    assert rmap.image(rig, jnp.array([0.0, 0.0, 1.0])).shape == (3,)
    assert rmap.image(rig, jnp.tile(jnp.array([0.0, 0.0, 1.0]), (4, 5, 1))).shape == (3, 4, 5)
    assert rmap.image(rig[:1], jnp.zeros((0, 3))).shape == (1, 0)


# ---------------------------------------------------------------------------------------------
# Parameters: validation, by_name
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make,exc,match",
    [
        (lambda: rf.TrowbridgeReitzLobe(1.0, 1.0), ValueError, "roughness must be < 1"),
        (lambda: rf.TrowbridgeReitzLobe(1.0, 0.0), ValueError, "roughness must be > 0"),
        (lambda: rf.PhongLobe(1.0, -2.0), ValueError, "exponent must be > 0"),
        (lambda: rf.TorranceSparrowLobe(float("nan")), ValueError, "albedo must be finite"),
        (lambda: rf.NormalLobe(-0.1), ValueError, "albedo must be >= 0"),
        (lambda: rf.Lambertian(-1.0), ValueError, "Lambertian: albedo"),
        (lambda: rf.MLobedMap(()), ValueError, "at least one lobe"),
        (lambda: rf.MLobedMap((rf.Lambertian(),)), TypeError, "lobes must be"),
        (lambda: rf.MLobedMap((rf.NormalLobe(),), -0.1), ValueError, "backscatter must be >= 0"),
        (lambda: rf.tagare_eq12(c=-1.0), ValueError, "roughness must be > 0"),
        (lambda: rf.HybridMap(1.5), ValueError, "weight"),
        (lambda: rf.PhongMirror(k_d=-1.0), ValueError, "k_d"),
        (lambda: rf.BlinnPhong(exponent=0.0), ValueError, "exponent"),
        (lambda: rf.LommelSeeliger(-1.0), ValueError, "albedo"),
    ],
)
def test_bad_parameters_raise(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


def test_parameter_checks_are_skipped_under_jit():
    # Fitting code builds maps from traced parameters: no concrete check, no error.
    out = jax.jit(
        lambda a: rf.Lambertian(a)(jnp.array([0.0, 0.0, 1.0]), jnp.array([0.0, 0.0, 1.0]))
    )(2.0)
    np.testing.assert_allclose(out, 2.0)


@pytest.mark.parametrize("name", rf.MAP_NAMES)
def test_by_name(name):
    rmap = rf.by_name(name)
    assert isinstance(rmap, rf.AbstractMLobedMap)
    assert np.isfinite(float(rmap(jnp.array([0.0, 0.0, 1.0]), jnp.array([0.0, 0.0, 1.0]))))


def test_by_name_normalises_and_rejects():
    assert rf.by_name(" Tagare_EQ12 ").m == 3
    with pytest.raises(ValueError, match="unknown reflectance map 'cook-torrance'.*lambertian"):
        rf.by_name("cook-torrance")


# ---------------------------------------------------------------------------------------------
# The m-lobed check
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", M_LOBED)
def test_check_accepts_m_lobed_maps(name):
    res = rf.check_m_lobed(make_map(name))
    assert res and res.is_m_lobed and res.failures == (), str(res)
    assert "m-lobed (all properties" in str(res)
    rf.require_m_lobed(make_map(name))


@pytest.mark.parametrize("name", COMPARATORS)
def test_check_rejects_comparators_with_reason(name):
    rmap = make_map(name)
    res = rf.check_m_lobed(rmap)
    assert not res
    assert res.failures[0] == type(rmap).not_m_lobed_reason != ""
    assert "NOT m-lobed" in str(res) and type(rmap).not_m_lobed_reason in str(res)
    with pytest.raises(ValueError, match="requires an m-lobed reflectance map"):
        rf.require_m_lobed(rmap, "the uniqueness test")


@pytest.mark.parametrize("name", ["blinn_phong", "kube_pentland", "phong_mirror"])
def test_check_reports_light_leaking_into_self_shadow(name):
    res = rf.check_m_lobed(make_map(name))
    assert any("not zero in self-shadow" in f for f in res.failures), str(res)


def _rotated_specular(light):
    return jnp.asarray(rotation_z(np.deg2rad(10.0))) @ specular_direction(light)


BROKEN = {
    "non_monotone_profile": (
        lambda: rf.MLobedMap(
            (
                rf.CustomLobe(1.0, lambda x: jnp.sin(3.0 * x), rf.SpecularDirection()),
                rf.NormalLobe(0.5),
            )
        ),
        r"lobe 1 \(CustomLobe\): profile Φ_1 is not strictly increasing",
    ),
    "direction_off_principal_plane": (
        lambda: rf.MLobedMap(
            (
                rf.TorranceSparrowLobe(1.0, 2.578, rf.CustomDirection(_rotated_specular)),
                rf.NormalLobe(0.5),
            )
        ),
        r"lobe 1 \(TorranceSparrowLobe\): principal direction leaves the principal plane",
    ),
    "zeniths_out_of_order": (
        lambda: rf.MLobedMap((rf.NormalLobe(0.5), rf.TorranceSparrowLobe(1.0, 2.578))),
        "zeniths are not strictly increasing with the lobe index",
    ),
    "non_positive_profile": (
        lambda: rf.MLobedMap((rf.CustomLobe(1.0, lambda x: x - 0.5, rf.LightDirection()),)),
        r"profile Φ_1 is not positive",
    ),
    "zero_albedo": (
        lambda: rf.MLobedMap((rf.TorranceSparrowLobe(0.0, 2.578), rf.NormalLobe(0.5))),
        r"albedo ρ_1 = 0.0 must be > 0",
    ),
    "opposite_azimuth": (
        lambda: rf.MLobedMap(
            (
                rf.CustomLobe(
                    1.0, lambda x: x, rf.CustomDirection(lambda i: i * jnp.array([-1.0, -1.0, 1.0]))
                ),
            )
        ),
        "opposite azimuth",
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_check_rejects_broken_lobes_with_reason(case):
    make, match = BROKEN[case]
    res = rf.check_m_lobed(make())
    assert not res
    assert any(re.search(match, f) for f in res.failures), str(res)
    with pytest.raises(ValueError, match="NOT m-lobed"):
        rf.require_m_lobed(make())


def test_check_only_reports_the_broken_property():
    res = rf.check_m_lobed(BROKEN["direction_off_principal_plane"][0]())
    assert len(res.failures) == 1, str(res)


# ---------------------------------------------------------------------------------------------
# Hypothesis: invariants (float64; the evaluators are jitted once per map)
# ---------------------------------------------------------------------------------------------

pair_lights = st.lists(lights(85.0), min_size=B, max_size=B).map(np.stack)
pair_normals = st.lists(unit_normals(89.0), min_size=B, max_size=B).map(np.stack)


@pytest.mark.parametrize("name", ISOTROPIC)
@settings(max_examples=20, deadline=None)
@given(rig=pair_lights, normals=pair_normals, angle=st.floats(-np.pi, np.pi))
def test_isotropic_maps_invariant_under_rotation_about_z(name, rig, normals, angle):
    with jax.enable_x64(True):
        rmap = make_map(name)
        rot = rotation_z(angle)
        a = _values(rmap, jnp.asarray(rig), jnp.asarray(normals))
        b = _values(rmap, jnp.asarray(rig @ rot.T), jnp.asarray(normals @ rot.T))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", M_LOBED)
@settings(max_examples=20, deadline=None)
@given(rig=pair_lights, normals=pair_normals)
def test_m_lobed_maps_vanish_in_self_shadow(name, rig, normals):
    with jax.enable_x64(True):
        rmap = make_map(name)
        vals = np.asarray(_values(rmap, jnp.asarray(rig), jnp.asarray(normals)))
        lit = np.sum(rig * normals, axis=-1) > 0
        np.testing.assert_array_equal(vals[~lit], 0.0)
        assert np.all(vals[lit] >= float(rmap.backscatter))


@settings(max_examples=30, deadline=None)
@given(light=lights(), normal=unit_normals(), albedo=st.floats(0.0, 10.0))
def test_lambertian_linear_in_albedo(light, normal, albedo):
    with jax.enable_x64(True):
        ls, ns = jnp.tile(jnp.asarray(light), (B, 1)), jnp.tile(jnp.asarray(normal), (B, 1))
        one = float(_values(rf.Lambertian(1.0), ls, ns)[0])
        np.testing.assert_allclose(one, max(float(light @ normal), 0.0), rtol=1e-12, atol=1e-15)
        got = _values(rf.Lambertian(albedo), ls, ns)[0]
        np.testing.assert_allclose(got, albedo * one, rtol=1e-12, atol=1e-15)


@settings(max_examples=30, deadline=None)
@given(light=lights())
def test_inner_principal_direction_in_cone_of_outer_ones(light):
    """Eq. (15): p_2 = β_1 p_1 + β_3 p_3 with β > 0 (all directions share one azimuth)."""
    with jax.enable_x64(True):
        assume(np.degrees(np.arccos(light[2])) > 0.5)  # at the pole the p_j coincide
        p = np.asarray(scaled_zenith_map().principal_directions(jnp.asarray(light)))
        beta, *_ = np.linalg.lstsq(p[[0, 2]].T, p[1], rcond=None)
        np.testing.assert_allclose(p[[0, 2]].T @ beta, p[1], atol=1e-10)
        assert np.all(beta > 0)


# ---------------------------------------------------------------------------------------------
# Transforms: jit, vmap, grad in float32 and float64, for every map
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(MAP_FACTORIES))
def test_jit_vmap_grad_every_map(name):
    """float32 here; in float64 every map goes through the same jit ∘ vmap ∘ grad evaluator
    in the hypothesis and finite-difference tests below (which check the dtypes)."""
    dtype = jnp.float32
    rmap = make_map(name)
    rig = jaxps.lights.from_angles(
        [0.0, 25.0, 60.0, 80.0, 45.0, 10.0], [0.0, 120.0, -30.0, 200.0, 90.0, 0.0]
    )
    normals = jnp.stack(
        [unit(z, a, dtype) for z, a in [(0, 0), (12.5, 120), (70, 0), (85, 20), (0, 0), (80, 180)]]
    )
    v, g_map, gl, gn = _pairs(rmap, rig.astype(dtype), normals)
    assert v.shape == (B,) and gl.shape == gn.shape == (B, 3)
    assert v.dtype == dtype and gl.dtype == dtype and gn.dtype == dtype
    eager = jnp.stack([rmap(i, n) for i, n in zip(rig, normals, strict=True)])
    np.testing.assert_allclose(v, eager, rtol=1e-5, atol=1e-6)
    for leaf in jax.tree_util.tree_leaves((gl, gn, g_map)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    flat, _ = ravel_pytree(eqx.filter(g_map, eqx.is_inexact_array))
    assert flat.dtype == dtype and flat.size > 0


# ---------------------------------------------------------------------------------------------
# Gradients against central finite differences (float64), at the delicate points
# ---------------------------------------------------------------------------------------------


def _near_shadow(sign: float):
    """Light at zenith 40°, and a normal with iᵀn = sign·1e-3 off the principal plane."""
    light = np.asarray(unit(40.0, 20.0, jnp.float64))
    a = np.deg2rad(20.0)
    t0 = np.array(
        [
            -np.cos(np.deg2rad(40.0)) * np.cos(a),
            -np.cos(np.deg2rad(40.0)) * np.sin(a),
            np.sin(np.deg2rad(40.0)),
        ]
    )
    e = np.array([-np.sin(a), np.cos(a), 0.0])
    t = np.cos(0.6) * t0 + np.sin(0.6) * e  # unit, orthogonal to the light, n_z > 0
    d = sign * 1e-3
    normal = np.sqrt(1 - d * d) * t + d * light
    np.testing.assert_allclose(light @ normal, d, atol=1e-15)
    return light, normal


def _point(kind: str):
    z = np.array([0.0, 0.0, 1.0])
    light = np.asarray(unit(30.0, 40.0, jnp.float64))
    if kind == "generic":
        return light, np.asarray(unit(20.0, -30.0, jnp.float64))
    if kind == "shadow_inside":
        return _near_shadow(+1.0)
    if kind == "shadow_outside":
        return _near_shadow(-1.0)
    if kind == "specular":  # n = n_s: arccos at 1
        return light, np.asarray(specular_direction(jnp.asarray(light)))
    if kind == "pole_light":
        return z, np.asarray(unit(35.0, 60.0, jnp.float64))
    if kind == "pole_normal":
        return light, z
    if kind == "pole_both":  # also n = n_s
        return z, z
    raise AssertionError(kind)


POINTS = (
    "generic",
    "shadow_inside",
    "shadow_outside",
    "specular",
    "pole_light",
    "pole_normal",
    "pole_both",
)
# A non-isotropic direction θ_p = f(θ_i, φ_i) is not differentiable in the light at the pole
# (φ_i is undefined there): only finiteness is asserted for that case.
NOT_SMOOTH_IN_LIGHT = {
    ("zenith_function_mlobed", "pole_light"),
    ("zenith_function_mlobed", "pole_both"),
}


@pytest.mark.parametrize("point", POINTS)
@pytest.mark.parametrize("name", list(MAP_FACTORIES))
def test_gradients_match_finite_differences(x64, name, point):
    rmap = make_map(name)
    light, normal = (jnp.asarray(v, jnp.float64) for v in _point(point))
    tile = lambda v: jnp.tile(v, (B, 1))  # noqa: E731
    values, g_map, g_l, g_n = _pairs(rmap, tile(light), tile(normal))
    assert values.dtype == g_l.dtype == g_n.dtype == jnp.float64

    # w.r.t. the normal and the light: the 2·3 = B perturbed points in one batched call
    assert_grad_matches_fd_batched(
        lambda ns: _values(rmap, tile(light), ns), g_n[0], normal, rtol=1e-6, atol=1e-7
    )
    if (name, point) in NOT_SMOOTH_IN_LIGHT:
        assert np.all(np.isfinite(np.asarray(g_l)))
    else:
        assert_grad_matches_fd_batched(
            lambda ls: _values(rmap, ls, tile(normal)), g_l[0], light, rtol=1e-6, atol=1e-7
        )
    # w.r.t. every parameter of the map
    theta, rebuild = ravel_params(rmap)
    assert theta.dtype == jnp.float64 and tree_allclose(rebuild(theta), rmap, rtol=0, atol=0)
    g_first = jax.tree_util.tree_map(lambda leaf: leaf[0], eqx.filter(g_map, eqx.is_inexact_array))
    g_theta, _ = ravel_pytree(g_first)
    assert_grad_matches_fd(
        lambda th: _values(rebuild(th), tile(light), tile(normal))[0],
        lambda th: g_theta,
        theta,
        rtol=1e-6,
        atol=1e-7,
    )


def test_forescatter_gradient_at_specular_is_not_halved(x64):
    """At n = n_s the 3-D gradient of eq. (12) is 2 c² ρ_fsc n_s + ρ_norm i (no clip artefacts)."""
    rmap = rf.tagare_eq12()
    light = unit(25.0, 0.0, jnp.float64)
    ns = specular_direction(light)
    g_n = _pairs(rmap, jnp.tile(light, (B, 1)), jnp.tile(ns, (B, 1)))[3][0]
    np.testing.assert_allclose(g_n, 2 * 2.578**2 * ns + 0.5 * light, rtol=1e-10)


def test_fd_helper_refuses_float32():
    with pytest.raises(AssertionError, match="float64"):
        fd_grad(lambda x: jnp.sum(x), jnp.zeros(2, jnp.float32))
