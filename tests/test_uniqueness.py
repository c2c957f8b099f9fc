"""Tests of jaxps.uniqueness: Theorem 6.1, the normalized equation (§V), completeness (§VII),
rig optimisation and the Fig. 16 picture, against the paper's numbers (SPEC §6)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxps
import jaxps.reflectance as rf
from jaxps import uniqueness as u
from jaxps.geometry import unit_from_angles
from jaxps.lights import from_angles, ring

pytestmark = pytest.mark.usefixtures("strict_promotion")

PAPER_AZ = [0.0, 120.0, -120.0]


@pytest.fixture(scope="module")
def eq12():
    return rf.tagare_eq12()


@pytest.fixture(scope="module")
def paper_rig():
    return from_angles(25.0, PAPER_AZ)


@pytest.fixture(scope="module")
def paper_report(eq12, paper_rig):
    with jax.numpy_rank_promotion("raise"):
        return u.theorem61(eq12, paper_rig)


def _r64(rmap, lights, n):
    """Intensity vector recomputed independently in float64, for checking witnesses."""
    with jax.enable_x64(True):
        lights = jnp.asarray(np.asarray(lights, np.float64))
        rmap = jax.tree_util.tree_map(
            lambda x: x.astype(jnp.float64) if isinstance(x, jax.Array) else x, rmap
        )
        n = jnp.asarray(np.asarray(n, np.float64))
        return np.asarray(jax.vmap(lambda light: rmap(light, n))(lights))


def _assert_valid_witness(w, rmap, lights, *, normalized):
    lights_np = np.asarray(lights, np.float64)
    assert np.min(lights_np @ w.n1) > 0 and np.min(lights_np @ w.n2) > 0  # both in A
    assert w.n1[2] > 0 and w.n2[2] > 0
    assert w.separation_deg >= 2.0
    assert w.beta > 0
    if normalized:
        assert w.beta == 1.0
    r1, r2 = _r64(rmap, lights, w.n1), _r64(rmap, lights, w.n2)
    np.testing.assert_allclose(r2, w.beta * r1, rtol=1e-12, atol=1e-13)


# ------------------------------------------------------------------------------------------
# The Jacobian of eq. (44)
# ------------------------------------------------------------------------------------------


def test_jacobian_lambertian_is_det_l_sin_theta(dtype, rng):
    for _ in range(3):
        zen = rng.uniform(10, 70, 3)
        azi = rng.uniform(-180, 180, 3)
        lights = from_angles(zen, azi)
        theta = jnp.asarray(rng.uniform(0.0, 0.4, (4, 5)), dtype)
        phi = jnp.asarray(rng.uniform(-np.pi, np.pi, (4, 5)), dtype)
        j = u.jacobian_det(rf.Lambertian(), lights, theta, phi)
        assert j.shape == (4, 5) and j.dtype == dtype
        expected = jnp.linalg.det(lights) * jnp.sin(theta)
        tol = 1e-5 if dtype == jnp.float32 else 1e-12
        np.testing.assert_allclose(j, expected, rtol=tol, atol=tol)


def test_pole_free_relation_and_pole(eq12, paper_rig, dtype):
    theta = jnp.asarray(np.deg2rad([0.0, 1e-3, 10.0, 30.0, 50.0]), dtype)
    phi = jnp.asarray(np.deg2rad([0.0, 40.0, -100.0, 170.0, 10.0]), dtype)
    lights = from_angles(25.0, PAPER_AZ)
    assert lights.dtype == dtype
    j = u.jacobian_det(eq12, lights, theta, phi)
    jt = u.jacobian_det_pole_free(eq12, lights, unit_from_angles(theta, phi))
    tol = 2e-5 if dtype == jnp.float32 else 1e-11
    np.testing.assert_allclose(j, jnp.sin(theta) * jt, rtol=tol, atol=tol)
    assert float(j[0]) == 0.0  # the chart's zero at the pole ...
    assert abs(float(jt[0])) > 1.0  # ... is not a zero of the pole-free determinant
    # Lambertian: J̃ = det L everywhere, including the pole.
    jl = u.jacobian_det_pole_free(rf.Lambertian(), lights, unit_from_angles(theta, phi))
    np.testing.assert_allclose(jl, jnp.linalg.det(lights) * jnp.ones(5), rtol=tol)


def test_normalised_quantities_are_scale_free(eq12, paper_rig):
    n = unit_from_angles(jnp.deg2rad(jnp.array([10.0, 35.0])), jnp.deg2rad(jnp.array([5.0, 60.0])))
    scaled = rf.MLobedMap(
        (rf.TorranceSparrowLobe(3.0, 2.578), rf.NormalLobe(1.5)), 0.0
    )  # eq. (12) times 3
    np.testing.assert_allclose(
        u.normalized_jacobian(scaled, paper_rig, n), u.normalized_jacobian(eq12, paper_rig, n),
        rtol=1e-4,
    )
    np.testing.assert_allclose(
        u.local_conditioning(scaled, paper_rig, n), u.local_conditioning(eq12, paper_rig, n),
        rtol=1e-4,
    )
    # For K = 3, |Ĵ| = σ1 σ2 >= s² of the same 3×2 matrix (σ_max >= σ_min).
    jh = np.abs(np.asarray(u.normalized_jacobian(eq12, paper_rig, n)))
    s = np.asarray(u.local_conditioning(eq12, paper_rig, n))
    assert np.all(jh >= s**2 * (1 - 1e-4))


def test_jacobian_matrix_shape_and_validation(eq12, paper_rig):
    m = u.jacobian_matrix(eq12, ring(5, 30.0), jnp.array([0.2, 0.3]), 0.1)
    assert m.shape == (2, 5, 3)
    with pytest.raises(ValueError, match="three lights"):
        u.jacobian_det(eq12, ring(4, 30.0), 0.2, 0.1)
    r = u.intensity_vector(eq12, paper_rig, jnp.deg2rad(50.0), 0.0)
    np.testing.assert_allclose(r, [0.51117, 0.21174, 0.21174], atol=1e-5)


# ------------------------------------------------------------------------------------------
# Theorem 6.1: the paper's case (SPEC §6)
# ------------------------------------------------------------------------------------------


def test_paper_rig_is_not_unique(paper_report, eq12, paper_rig):
    rep = paper_report
    assert not rep.unique and rep.proven
    assert rep.sign_changes and rep.min_J < 0 < rep.max_J
    assert rep.sign_change_cells.any() and len(rep.sign_change_points) > 100
    # The J = 0 curve lies in the ring of zenith ≈ 28°–45° (Fig. 16).
    zen = np.degrees(rep.sign_change_points[:, 0])
    assert 25 < zen.min() and zen.max() < 48
    assert rep.normalized.proven  # the theorem's hypothesis holds (Theorem 5.2a/b)
    _assert_valid_witness(rep.witness, eq12, paper_rig, normalized=False)
    assert "NOT unique" in str(rep)


def test_paper_witness_on_azimuth_zero(eq12, paper_rig):
    n1 = unit_from_angles(jnp.deg2rad(50.0), 0.0)
    w = u.find_witness(eq12, paper_rig, n1=n1, azimuth=0.0)
    z2, a2 = w.n2_zenith_azimuth_deg
    assert abs(z2 - 20.840) < 5e-4 and abs(a2) < 1e-6
    assert abs(w.beta - 2.67487) < 1e-5
    assert w.residual < 1e-13
    np.testing.assert_allclose(w.R1, [0.51117, 0.21174, 0.21174], atol=1e-5)
    _assert_valid_witness(w, eq12, paper_rig, normalized=False)
    # The paper's rounded pair: 20.83° gives its printed vector and β ≈ 2.6757.
    r2 = np.asarray(u.intensity_vector(eq12, paper_rig, jnp.deg2rad(20.83), 0.0))
    np.testing.assert_allclose(r2, [1.36762, 0.56662, 0.56662], atol=2e-5)
    assert abs(r2[0] / w.R1[0] - 2.6757) < 1e-3


def test_plane_search_finds_a_point_of_the_family(eq12, paper_rig):
    # Along azimuth 0 the parallel pairs form a curve (t1, t2); the search returns one point
    # of it, both normals in the plane, and fixing n1 to its first normal gives back n2.
    w = u.find_witness(eq12, paper_rig, azimuth=0.0)
    _assert_valid_witness(w, eq12, paper_rig, normalized=False)
    for n in (w.n1, w.n2):
        assert abs(n[1]) < 1e-12
    w2 = u.find_witness(eq12, paper_rig, n1=w.n1, azimuth=0.0)
    np.testing.assert_allclose(w2.n2, w.n2, atol=1e-9)
    assert abs(w2.beta - w.beta) < 1e-9


def test_lambertian_any_three_independent_lights_unique(rng):
    lam = rf.Lambertian()
    for _ in range(3):
        lights = from_angles(rng.uniform(5, 75, 3), rng.uniform(-180, 180, 3))
        assert abs(float(jnp.linalg.det(lights))) > 1e-3
        rep = u.theorem61(lam, lights, resolution=30)
        assert rep.unique and rep.proven and not rep.sign_changes
        assert rep.witness is None
        assert rep.normalized.theorem51  # m = 2: H_1 = L invertible
        sin_t = np.sin(rep.theta)[:, None]
        det = float(np.linalg.det(np.asarray(lights, np.float64)))
        np.testing.assert_allclose(rep.J[rep.lit], (det * sin_t * np.ones_like(rep.J))[rep.lit],
                                   rtol=1e-4)


def test_more_than_three_lights_is_evidence_only():
    rep = u.theorem61(rf.Lambertian(), ring(4, 40.0), resolution=30)
    assert rep.k == 4 and rep.unique and not rep.proven
    assert rep.min_sigma > 0.1 and np.isnan(rep.min_J)
    assert "no theorem" in rep.basis and rep.search is not None and not rep.search.found


def test_float32_and_float64_agree(eq12):
    with jax.enable_x64(False):
        r32 = u.theorem61(eq12, from_angles(25.0, PAPER_AZ), resolution=45)
    with jax.enable_x64(True):
        r64 = u.theorem61(eq12, from_angles(25.0, PAPER_AZ), resolution=45)
    assert r32.unique == r64.unique is False
    assert r32.sign_changes and r64.sign_changes
    np.testing.assert_array_equal(r32.lit, r64.lit)
    np.testing.assert_allclose(
        [r32.min_J, r32.max_J, r32.min_sigma], [r64.min_J, r64.max_J, r64.min_sigma], rtol=2e-3,
        atol=1e-5,
    )
    assert np.mean(r32.sign_change_cells != r64.sign_change_cells) < 1e-3
    # Witnesses are refined in float64 either way.
    assert r32.witness.residual < 1e-12 and r64.witness.residual < 1e-12


# ------------------------------------------------------------------------------------------
# The normalized equation (§V)
# ------------------------------------------------------------------------------------------


def test_principal_triplets_and_standard_rig(eq12, paper_rig):
    h = u.principal_triplets(eq12, paper_rig)
    assert h.shape == (2, 3, 3)
    np.testing.assert_allclose(h[1], np.asarray(paper_rig), atol=1e-6)  # p_l2 = i_l
    np.testing.assert_allclose(np.degrees(np.arccos(h[0][:, 2])), 12.5, atol=1e-4)
    hl = u.principal_triplets(rf.Lambertian(), paper_rig)
    np.testing.assert_allclose(hl[0], np.asarray(paper_rig), atol=1e-7)
    # Rotated, permuted standard rig.
    std = u.standard_rig(from_angles(30.0, [100.0, 30.0, 170.0]))
    assert std.is_standard and abs(std.phi_deg - 70.0) < 1e-3 and std.first == 0
    assert not u.standard_rig(from_angles([30.0, 31.0, 30.0], PAPER_AZ)).is_standard
    assert not u.standard_rig(from_angles(30.0, [0.0, 50.0, -120.0])).is_standard
    with pytest.raises(ValueError, match="m-lobed"):
        u.principal_triplets(rf.PhongMirror(), paper_rig)


def test_normalized_paper_rig_proven(eq12, paper_rig):
    rep = u.normalized_uniqueness(eq12, paper_rig, search=False)
    assert rep.unique and rep.proven
    assert rep.lemma51 and rep.lemma52 and rep.theorem52a and rep.theorem52b
    assert rep.theorem51 is None and rep.theorem53 is None  # m = 3
    assert rep.lemma53_cone_empty and rep.cone_depth < 0
    assert min(abs(d) for d in rep.h_det) > 0.01
    assert abs(rep.eq30_bound_deg - 61.6129) < 1e-3 and abs(rep.paper_bound_deg - 60.0) < 1e-6


def test_eq30_is_the_exact_reach_of_lemma53(eq12):
    # The LP cone test of Lemma 5.3 changes verdict exactly at the bound (30).
    bound = np.degrees(np.arccos(np.tan(np.deg2rad(12.5)) / np.tan(np.deg2rad(25.0))))
    for phi, empty in [(bound - 0.01, False), (bound + 0.01, True), (60.0, False)]:
        with jax.enable_x64(True):
            h = u.principal_triplets(eq12, from_angles(25.0, [0.0, phi, -phi]))
        assert u.lemma53_cone(h[0], h[-1])[0] is empty


def test_lemma53_degenerate_cases(eq12, paper_rig):
    s, c = np.sin(np.deg2rad([20.0, 40.0, 30.0])), np.cos(np.deg2rad([20.0, 40.0, 30.0]))
    coplanar = np.array([[s[0], 0, c[0]], [s[1], 0, c[1]], [-s[2], 0, c[2]]])
    # m = 2 (Lambertian): C is the null space of H_1 = L; coplanar lights leave (0, 1, 0).
    empty, _, x = u.lemma53_cone(coplanar, coplanar)
    assert not empty and abs(abs(x[1]) - 1) < 1e-12
    assert u.lemma53_cone(np.asarray(paper_rig), np.asarray(paper_rig))[0]
    # m = 3: lights in one vertical plane admit the horizontal x = (0, 1, 0) in every row.
    h = u.principal_triplets(eq12, coplanar.astype(np.float32))
    assert not u.lemma53_cone(h[0], h[-1])[0]


def test_normalized_sweep_settles_60_degrees(eq12):
    sw = u.normalized_uniqueness_sweep(eq12, 25.0, [20.0, 45.0, 60.0, 61.0, 62.0, 95.0, 150.0])
    assert abs(sw.eq30_bound_deg - 61.6129) < 1e-3
    assert abs(sw.cone_threshold_deg - sw.eq30_bound_deg) < 1e-3
    assert abs(sw.paper_bound_deg - 60.0) < 1e-5
    np.testing.assert_array_equal(sw.theorem52b, [False, False, False, False, True, True, True])
    np.testing.assert_array_equal(sw.theorem52a, [False] * 5 + [True, True])
    # Numerically unique everywhere, including at 60° where no theorem applies.
    assert sw.numerical_unique.all() and sw.numerical_threshold_deg == 20.0
    assert all(w is None for w in sw.witnesses)
    assert "61.61" in str(sw)


def test_normalized_witness_for_mirror_symmetric_rig(eq12):
    # Lights in one vertical plane (exact zeros): a normal and its mirror image have equal
    # intensities, so the normalized equation is not unique; no theorem applies.
    s, c = np.sin(np.deg2rad([20.0, 40.0, 30.0])), np.cos(np.deg2rad([20.0, 40.0, 30.0]))
    lights = np.array([[s[0], 0, c[0]], [s[1], 0, c[1]], [-s[2], 0, c[2]]], np.float32)
    rep = u.normalized_uniqueness(eq12, lights)
    assert not rep.unique and not rep.proven
    assert not rep.standard.is_standard and rep.theorem52a is None
    _assert_valid_witness(rep.witness, eq12, lights, normalized=True)
    np.testing.assert_allclose(rep.witness.n1 * [1, -1, 1], rep.witness.n2, atol=1e-8)
    # and then the unnormalized equation is not unique either (β = 1).
    assert not u.theorem61(eq12, lights, resolution=30).unique


def test_normalized_comparator_not_applicable(paper_rig):
    rep = u.normalized_uniqueness(rf.PhongMirror(), paper_rig, n_starts=32)
    assert not rep.is_m_lobed and rep.m is None
    assert rep.theorem52a is None and rep.lemma53_cone_empty is None
    assert any("not applicable" in n for n in rep.notes)
    assert rep.search is not None  # the numerical check still ran
    assert not rep.proven


# ------------------------------------------------------------------------------------------
# Completeness (§VII)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5])
def test_theorem71_ring_of_2k_lights(k):
    for zen in (10.0, 45.0, 80.0):
        rep = u.completeness(u.optimal_rig(k, zen, 13.0), resolution=30)
        assert rep.min_count == k and rep.k_illuminated(k)
        t = rep.theorem71
        assert t.conditions_hold and t.uniform and t.k_theorem == k and t.k_half_circle == k


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5])
def test_theorem71_2k_minus_1_lights_not_enough(k, rng):
    n = 2 * k - 1
    rigs = [ring(n, 35.0)] + [from_angles(35.0, rng.uniform(-180, 180, n)) for _ in range(3)]
    for lights in rigs:
        rep = u.completeness(lights, resolution=30)
        assert rep.min_count <= k - 1 and not rep.k_illuminated(k)
        assert rep.theorem71.k_half_circle == rep.min_count
        # The worst normals really are lit by min_count lights only.
        counts = u.illumination_count(lights, rep.worst_normals, tol=1e-9)
        np.testing.assert_array_equal(counts, rep.min_count)
        assert np.all(rep.worst_normals[:, 2] > 0)


def test_lemma72_gap_and_lemma71_lowering(rng):
    rep = u.completeness(from_angles(40.0, [0.0, 60.0, 120.0, 170.0]), resolution=30)
    assert rep.min_count == 0 and not rep.theorem71.gaps_ok  # a gap of 190° > 180°
    # Lemma 7.1: lowering all lights to the smallest zenith keeps every illumination.
    zen, azi = rng.uniform(20, 70, 6), rng.uniform(-180, 180, 6)
    lights, lowered = from_angles(zen, azi), from_angles(zen.min(), azi)
    t = rng.uniform(0, np.pi / 2, 2000)
    p = rng.uniform(-np.pi, np.pi, 2000)
    n = np.asarray(unit_from_angles(t, p))
    lit = np.asarray(n @ np.asarray(lights).T > 0)
    lit_low = np.asarray(n @ np.asarray(lowered).T > 0)
    assert np.all(lit_low | ~lit)
    assert not u.theorem71_conditions(lights).same_zenith


# ------------------------------------------------------------------------------------------
# Optimised rigs and the picture
# ------------------------------------------------------------------------------------------


def test_margin_is_differentiable(eq12):
    # Directional derivative in the common zenith of the paper's rig, against a central
    # difference (reverse mode is exercised by the optimiser test).
    def margin(zen):
        az = jnp.deg2rad(jnp.array(PAPER_AZ))
        return u.uniqueness_margin(eq12, unit_from_angles(zen * jnp.ones(3), az), resolution=16)

    z0 = jnp.deg2rad(30.0)
    m, dm = jax.jvp(margin, (z0,), (jnp.ones(()),))
    h = 0.01
    fd = (margin(z0 + h) - margin(z0 - h)) / (2 * h)
    assert bool(jnp.isfinite(dm)) and float(dm) > 0  # raising the lights helps (cf. 42.6°)
    np.testing.assert_allclose(float(dm), float(fd), rtol=0.1)
    assert float(m) < 0  # J changes sign at 30°
    assert float(u.uniqueness_margin(rf.Lambertian(), from_angles(25.0, PAPER_AZ),
                                     resolution=16)) > 0


def test_optimiser_makes_paper_rig_unique(eq12, paper_rig):
    res = u.minimal_unique_rig(eq12, paper_rig, steps=150)
    assert res.unique and res.report.proven and len(res.lights) == 3  # fewest possible
    assert res.report.min_J > 0 or res.report.max_J < 0
    assert res.margin > 0 and 0.3 < res.coverage < 0.7
    assert res.history[-1] < res.history[0]
    np.testing.assert_allclose(np.linalg.norm(res.lights, axis=1), 1.0, atol=1e-6)


def test_plot_jacobian(paper_report, eq12):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    fig = u.plot_jacobian(report=paper_report)
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("J = 0" in t for t in labels) and any("shadow" in t for t in labels)
    assert any("witness" in t for t in labels)
    plt.close(fig)
    fig = u.plot_jacobian(rf.Lambertian(), ring(4, 40.0), quantity="sigma", resolution=20)
    assert isinstance(fig, Figure)
    plt.close(fig)
    with pytest.raises(ValueError, match="quantity"):
        u.plot_jacobian(report=paper_report, quantity="nope")


def test_public_api_importable_standalone():
    import importlib

    mod = importlib.import_module("jaxps.uniqueness")
    for name in ("theorem61", "jacobian_det", "find_witness", "normalized_uniqueness",
                 "normalized_uniqueness_sweep", "completeness", "optimal_rig", "optimize_rig",
                 "uniqueness_margin", "plot_jacobian"):
        assert callable(getattr(mod, name))
    assert jaxps.lights is not None
