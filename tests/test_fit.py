"""jaxps.fit: calibration, joint (bilevel) fit, light calibration, model selection, and the
ill-posedness verdict (paper §IX). Small spheres so that the file runs in about a minute."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxps
import jaxps.fit as fit
import jaxps.surfaces
from jaxps import reflectance as rf
from jaxps.fit._joint import _make_eval, _prepare
from jaxps.fit._params import Packer

TRUE = dict(rho_fsc=1.0, rho_norm=0.5, c=2.578)
WRONG_START = dict(rho_fsc=0.6, rho_norm=0.8, c=1.5, rho_bsc=0.05)


def _scene(size, k=8, zenith=40.0, noise=0.01, seed=0):
    sph = jaxps.surfaces.sphere(size)
    lights = jaxps.lights.ring(k, zenith)
    img = jaxps.render(sph.normals, lights, rf.tagare_eq12(), 1.0, mask=sph.mask,
                       noise_std=noise, key=jax.random.key(seed))
    return sph, lights, img


def _three_lobed_params(rmap):
    return dict(rho_fsc=float(rmap.lobe_terms[0].albedo), rho_norm=float(rmap.lobe_terms[1].albedo),
                c=float(rmap.lobe_terms[0].roughness), b=float(rmap.b))


def _rel_err(est, true):
    return {k: abs(est[k] - true[k]) / true[k] for k in true}


@pytest.fixture(scope="module")
def scene32():
    return _scene(32)


# ------------------------------------------------------------------------- reparametrisation


def test_packer_roundtrip_and_ranges():
    rmap = rf.MLobedMap((rf.TrowbridgeReitzLobe(0.7, 0.3), rf.NormalLobe(0.4)), 0.02)
    pk = Packer(rmap, fixed=["b"])
    assert pk.names == ["lobe_terms[0].albedo", "lobe_terms[0].roughness", "lobe_terms[1].albedo"]
    assert pk.kinds == ["softplus", "sigmoid", "softplus"]
    assert pk.fixed_names == ["b"]
    back = pk.build(jnp.asarray(pk.u0, jnp.float32))
    np.testing.assert_allclose(_three_lobed_params(back)["c"], 0.3, rtol=1e-5)
    # Any unconstrained vector gives a valid map: c in (0, 1), albedos > 0.
    wild = pk.build(jnp.asarray([-30.0, 30.0, 5.0]))
    assert 0 < float(wild.lobe_terms[0].roughness) <= 1.0
    assert float(wild.lobe_terms[0].albedo) >= 0.0
    np.testing.assert_allclose(pk.to_u(back), pk.u0, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------ calibration


def test_calibrate_recovers_eq12_from_wrong_start(scene32):
    """Known normals, known I_max = 1: rho_fsc, rho_norm, c within 2 % (8 lights, 1 % noise)."""
    sph, lights, img = scene32
    res = fit.calibrate(img, lights, sph.normals, rf.tagare_eq12(**WRONG_START), imax=1.0)
    est = _three_lobed_params(res.rmap)
    err = _rel_err(est, TRUE)
    assert max(err.values()) < 0.02, err
    assert abs(est["b"]) < 0.01
    rep = res.report
    assert rep.well_posed, rep.message
    assert rep.loss_history[-1] < 0.01 * rep.loss_history[0]
    assert np.all(np.diff(rep.loss_history) <= 0)
    # 1 % noise: the residual is the noise level and the uncertainties are small but > 0.
    assert 0.008 < rep.rms_residual < 0.012
    p = rep.params["rmap.lobe_terms[0].roughness"]
    assert 0 < p.std < 0.05 and abs(p.value - TRUE["c"]) < 5 * p.std + 1e-3
    assert rep.params["imax"].fixed
    assert "well posed" in str(res)


def test_calibrate_unknown_imax_uses_gauge(scene32):
    """Global I_max fitted: the first albedo is the gauge; ratios and c are recovered."""
    sph, lights, img = scene32
    res = fit.calibrate(img, lights, sph.normals, rf.tagare_eq12(**WRONG_START))
    est = _three_lobed_params(res.rmap)
    assert est["rho_fsc"] == pytest.approx(WRONG_START["rho_fsc"])  # held (gauge)
    assert res.report.params["rmap.lobe_terms[0].albedo"].fixed
    assert "gauge" not in res.report.gauge or "lobe_terms[0].albedo" in res.report.gauge
    assert est["rho_norm"] / est["rho_fsc"] == pytest.approx(0.5, rel=0.02)
    assert est["c"] == pytest.approx(TRUE["c"], rel=0.02)
    assert res.imax * est["rho_fsc"] == pytest.approx(1.0, rel=0.02)
    assert res.report.well_posed


def test_calibrate_scale_degeneracy_is_reported(scene32):
    """Fitting I_max and all albedos (no gauge) is a flat direction: reported, not hidden."""
    sph, lights, img = scene32
    res = fit.calibrate(img, lights, sph.normals, rf.tagare_eq12(**WRONG_START), fixed=[])
    rep = res.report
    assert not rep.well_posed
    assert rep.condition_number > 1e6
    flat = rep.flat_direction
    assert abs(flat["imax"]) > 0.3 and abs(flat["rmap.lobe_terms[0].albedo"]) > 0.3


def test_calibration_loss_gradient_matches_finite_differences(x64):
    sph, lights, img = _scene(12, noise=0.0)
    img = img.astype(jnp.float64) * 1.01  # not at the optimum: non-zero gradient
    normals = sph.normals.astype(jnp.float64)
    pk = Packer(rf.tagare_eq12(0.9, 0.6, 0.02, 2.2))

    def loss(u):
        return fit.calibration_loss(pk.build(u), img, lights, normals, imax=1.0,
                                    shadow_threshold=1e-6)

    u0 = jnp.asarray(pk.u0)
    g = jax.grad(loss)(u0)
    h = 1e-6
    fd = np.array([(loss(u0 + h * e) - loss(u0 - h * e)) / (2 * h) for e in np.eye(pk.size)])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6, atol=1e-9)


# ------------------------------------------------------------------------------ joint / bilevel


@pytest.mark.parametrize("imax", [None, 1.0], ids=["eq16-per-pixel-imax", "eq17-known-imax"])
def test_bilevel_gradient_through_solver_matches_finite_differences(x64, imax, monkeypatch):
    """jax.grad of the bilevel loss (implicit differentiation of jaxps.solve) = central FD,
    and = the joint fit's implicit-function-theorem Jacobian, J^T e.

    Pixels lit by every light only (normal zenith < 45°): where a solved normal sits on a
    light's self-shadow terminator, eq. (14) jumps (the forescatter term and b do not vanish
    at i·n = 0) and the loss has a kink there, so no derivative to compare with."""
    sph = jaxps.surfaces.sphere(12, dtype=jnp.float64)
    lights = jaxps.lights.ring(8, 40.0).astype(jnp.float64)
    mask = sph.mask & (sph.normals[..., 2] > np.cos(np.radians(45.0)))
    img = jaxps.render(sph.normals, lights, rf.tagare_eq12(), 1.0, mask=mask)
    rmap0 = rf.tagare_eq12(1.0, 0.62, 0.01, 2.2)
    pk = Packer({"rmap": rmap0}, fixed=["lobe_terms[0].albedo"] if imax is None else None)
    clean, lt, m, imf, thr, _ = _prepare(img, lights, imax, mask, None)

    def loss(u):
        return fit.bilevel_loss(pk.build(u)["rmap"], clean, lt, imax=imf, mask=m,
                                shadow_threshold=thr, max_steps=40)

    u0 = jnp.asarray(pk.u0)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    value, g = value_and_grad(u0)
    g = np.asarray(g)

    def lj(u):
        return float(value_and_grad(u)[0])

    h = 1e-5
    fd = np.array([(lj(u0 + h * d) - lj(u0 - h * d)) / (2 * h) for d in np.eye(pk.size)])
    np.testing.assert_allclose(g, fd, rtol=2e-4, atol=1e-7)
    if imax is None:
        # The joint fit's compiled evaluation: same loss, and its implicit-function-theorem
        # Jacobian gives the same gradient J^T e.
        evaluate = _make_eval(pk, lt, clean, m, imf, thr, {"multistart": False, "max_steps": 40})
        e, jac = evaluate(pk.u0)
        assert 0.5 * e @ e == pytest.approx(float(value), rel=1e-10)
        np.testing.assert_allclose(jac.T @ e, g, rtol=1e-5, atol=1e-8)
        # A map with a leaf that cannot be a static argument: the per-fit compiled outer
        # evaluation, the same numbers.
        monkeypatch.setattr(pk, "static_spec", lambda: None)
        e2, jac2 = _make_eval(pk, lt, clean, m, imf, thr,
                              {"multistart": False, "max_steps": 40})(pk.u0)
        np.testing.assert_allclose(e2, e, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(jac2, jac, rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def joint32(scene32):
    sph, lights, img = scene32
    return fit.joint(img, lights, rf.tagare_eq12(**WRONG_START), imax=1.0, mask=sph.mask)


def test_joint_recovers_eq12_within_5_percent(joint32):
    est = _three_lobed_params(joint32.rmap)
    err = _rel_err(est, TRUE)
    assert max(err.values()) < 0.05, err
    rep = joint32.report
    assert rep.well_posed, rep.message
    assert rep.condition_number < 1e4
    assert len(rep.extra["starts"]) == 2
    assert np.all(np.diff(rep.loss_history) <= 0)
    assert rep.extra["ambiguous_fraction"] < 0.05


def test_joint_holds_what_it_is_told_to_and_fits_the_rest(scene32):
    """``hold``: the constant b stays exactly at its start (0, its true value) and is
    reported fixed, beside the automatic gauge; the other parameters are fitted (from the
    wrong start, within 5 % as in the unheld fit). `jaxps.fit.auto_map` holds b so."""
    sph, lights, img = scene32
    start = {**WRONG_START, "rho_bsc": 0.0}
    res = fit.joint(img, lights, rf.tagare_eq12(**start), imax=1.0, mask=sph.mask,
                    hold=("rmap.b",), n_starts=1)
    est = _three_lobed_params(res.rmap)
    assert est["b"] == 0.0
    assert res.report.params["rmap.b"].fixed
    assert not res.report.params["rmap.lobe_terms[0].roughness"].fixed
    assert "rmap.b" in res.report.gauge
    err = _rel_err(est, TRUE)
    assert max(err.values()) < 0.05, err
    assert fit.AUTO_HOLD == ("rmap.b",)


def test_joint_normals_as_accurate_as_with_true_map(scene32, joint32):
    sph, lights, img = scene32
    # The joint fit's final solve (eq. 17, I_max = 1, with the restart safeguard) against
    # the same solve with the true map.
    sph, lights, img = scene32
    fit_sol = joint32.solve_result
    true_sol = jaxps.solve(img, lights, rf.tagare_eq12(), imax=1.0, mask=sph.mask,
                           shadow_threshold=1e-3 * float(jnp.max(img)))
    sel = np.asarray(true_sol.ok & fit_sol.ok)
    assert sel.sum() > 0.9 * np.asarray(sph.mask).sum()
    e_true = np.asarray(true_sol.angular_error_deg(sph.normals))[sel]
    e_fit = np.asarray(fit_sol.angular_error_deg(sph.normals))[sel]
    # 32² sphere, 8 lights at 40°, 1 % noise: both about 0.6° mean.
    assert np.mean(e_fit) < np.mean(e_true) + 0.1
    assert np.mean(e_fit) < 1.5


def test_three_light_25deg_rig_unknown_imax_is_ill_posed():
    """SPEC §6: the paper's 25° three-light rig with unknown I_max must not give a confident
    unique fit (no redundancy; two starts reach the same ~0 loss with different maps)."""
    sph = jaxps.surfaces.sphere(20)
    lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    img = jaxps.render(sph.normals, lights, rf.tagare_eq12(), 1.0, mask=sph.mask,
                       noise_std=0.01, key=jax.random.key(1))
    res = fit.joint(img, lights, rf.tagare_eq12(1.0, 0.8, 0.0, 1.5), mask=sph.mask)
    rep = res.report
    assert not rep.well_posed
    assert "redundancy" in rep.message
    assert "not unique" in rep.message
    # (The fraction of AMBIGUOUS pixels depends on the fitted map: reported in
    # rep.extra["ambiguous_fraction"], not required here.)
    # No confident numbers: the uncertainties are undefined.
    assert all(np.isnan(p.std) for p in rep.params.values() if not p.fixed)


# ------------------------------------------------------------------------- lights, selection


def test_calibrate_lights_refines_directions_and_intensities():
    sph, lights, _ = _scene(24, noise=0.0)
    gains = jnp.asarray([1.0, 1.1, 0.9, 1.05, 0.95, 1.0, 1.2, 0.8])
    img = jaxps.render(sph.normals, lights, rf.tagare_eq12(), 1.0, mask=sph.mask, noise_std=0.01,
                       key=jax.random.key(2)) * gains[:, None, None]
    zen, azi = jaxps.lights.to_angles(lights)
    rng = np.random.default_rng(0)
    l0 = jaxps.lights.from_angles(np.asarray(zen) + rng.uniform(-3, 3, 8),
                                  np.asarray(azi) + rng.uniform(-4, 4, 8))
    res = fit.calibrate_lights(img, l0, sph.normals, rf.tagare_eq12(), imax=1.0)

    def ang(a, b):
        return np.degrees(np.arccos(np.clip(np.sum(np.asarray(a) * np.asarray(b), 1), -1, 1)))

    assert np.max(ang(res.lights, lights)) < 0.5 < np.max(ang(l0, lights))
    np.testing.assert_allclose(np.asarray(res.intensities), np.asarray(gains), rtol=0.01)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(res.lights), axis=1), 1.0, rtol=1e-6)
    assert res.report.well_posed


def test_compare_models_table():
    sph, lights, img = _scene(20)
    maps = {"lambertian": rf.Lambertian(0.8), "torrance-sparrow": rf.tagare_eq12(**WRONG_START)}
    cmp = fit.compare_models(img, lights, maps, normals=sph.normals, imax=1.0)
    assert [r["name"] for r in cmp.rows] == ["torrance-sparrow", "lambertian"]  # by BIC
    ts, lam = cmp.rows
    assert ts["rms"] < 0.015 < lam["rms"]
    assert ts["mean_deg"] < 2.0 < lam["mean_deg"]
    assert ts["n_params"] == 4 and lam["n_params"] == 1
    assert "BIC" in cmp.table and "lambertian" in str(cmp)


# ------------------------------------------------------------------------- the issue scenario


@pytest.mark.slow
def test_issue_scenario_64():
    """64² sphere, 8 lights at 40°, 1 % noise, deliberately wrong start (benchmarks/bench_fit)."""
    sph, lights, img = _scene(64)
    r0 = rf.tagare_eq12(**WRONG_START)
    cal = fit.calibrate(img, lights, sph.normals, r0, imax=1.0)
    assert max(_rel_err(_three_lobed_params(cal.rmap), TRUE).values()) < 0.02
    jt = fit.joint(img, lights, r0, imax=1.0, mask=sph.mask)
    assert max(_rel_err(_three_lobed_params(jt.rmap), TRUE).values()) < 0.05
    assert jt.report.extra["time_total_s"] < 60
    # Per-pixel I_max (eq. 16): ratios and c.
    jt16 = fit.joint(img, lights, r0, mask=sph.mask)
    est = _three_lobed_params(jt16.rmap)
    assert est["rho_norm"] / est["rho_fsc"] == pytest.approx(0.5, rel=0.05)
    assert est["c"] == pytest.approx(TRUE["c"], rel=0.05)
