"""The per-pixel solver: round trips, the paper's sphere experiment, flags, gradients, scale."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxps
from jaxps import reflectance as rf
from jaxps.geometry import angular_error_deg, unit_from_angles
from jaxps import _xla
from jaxps.solver import _core as core_module
from jaxps.solver import _dispatch, _evaluate, _multistart, _problem, _start

N_PIX = 2000


def random_normals(n, max_zenith_deg=60.0, seed=0):
    key = jax.random.key(seed)
    k1, k2, k3 = jax.random.split(key, 3)
    cos_max = np.cos(np.deg2rad(max_zenith_deg))
    zen = jnp.arccos(1.0 - jax.random.uniform(k1, (n,)) * (1.0 - cos_max))
    azi = jax.random.uniform(k2, (n,)) * 2.0 * jnp.pi
    imax = jax.random.uniform(k3, (n,), minval=0.5, maxval=2.0)
    return unit_from_angles(zen, azi), imax


GENERAL_MAP = rf.MLobedMap(
    (
        rf.PhongLobe(0.6, 10.0),
        rf.TrowbridgeReitzLobe(0.4, 0.5, rf.ScaledZenithDirection(0.75)),
        rf.NormalLobe(0.5),
    ),
    0.05,
)

MAPS = {
    "tagare-eq12": rf.tagare_eq12(),
    "lambertian": rf.Lambertian(),
    "phong": rf.phong_three_lobed(),
    "trowbridge-reitz": rf.trowbridge_reitz_three_lobed(),
    "general-m-lobed": GENERAL_MAP,
}


@pytest.fixture(scope="module")
def rig8():
    return jaxps.lights.ring(8, 40.0)


@pytest.fixture(scope="module")
def scene():
    return random_normals(N_PIX)


@pytest.mark.parametrize("name", list(MAPS))
def test_round_trip_unnormalized_float32(name, rig8, scene):
    """Noise-free eq. (16): median < 0.01° and ≥ 99.9 % of pixels < 0.1° (issue numbers)."""
    normals, imax = scene
    rmap = MAPS[name]
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    res = jaxps.solve(images, rig8, rmap)
    assert res.normals.dtype == jnp.float32
    err = np.asarray(angular_error_deg(res.normals, normals))
    assert np.median(err) < 0.01
    assert np.mean(err < 0.1) >= 0.999
    rel = np.abs(np.asarray(res.imax) / np.asarray(imax) - 1.0)
    assert np.median(rel) < 1e-4
    assert np.mean(np.asarray(res.ok)) > 0.99
    assert np.all(np.isfinite(np.asarray(res.normals)))


def test_round_trip_normalized_and_float64(rig8, scene):
    normals, imax = scene
    rmap = rf.tagare_eq12()
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    res = jaxps.solve(images, rig8, rmap, imax=imax)
    err = np.asarray(angular_error_deg(res.normals, normals))
    assert np.median(err) < 0.01 and np.mean(err < 0.1) >= 0.999
    np.testing.assert_allclose(np.asarray(res.imax), np.asarray(imax), rtol=1e-6)
    with jax.enable_x64(True):
        n64 = jnp.asarray(normals[:256], jnp.float64)
        n64 = n64 / jnp.linalg.norm(n64, axis=-1, keepdims=True)
        l64 = jnp.asarray(rig8, jnp.float64)
        im64 = jaxps.render(n64, l64, rmap, imax=jnp.asarray(imax[:256], jnp.float64))
        r64 = jaxps.solve(im64, l64, rmap, multistart=False)
        assert r64.normals.dtype == jnp.float64
        e64 = np.asarray(angular_error_deg(r64.normals, n64))
        assert np.max(e64[np.asarray(r64.ok)]) < 1e-6
        assert np.mean(np.asarray(r64.ok)) > 0.99


def test_image_layout_and_mask(rig8):
    sph = jaxps.surfaces.sphere(24)
    rmap = rf.tagare_eq12()
    images = jaxps.render(sph.normals, rig8, rmap, imax=1.3, mask=sph.mask)
    res = jaxps.solve(images, rig8, rmap, mask=sph.mask)
    assert res.normals.shape == (24, 24, 3) and res.status.shape == (24, 24)
    mask = np.asarray(sph.mask)
    status = np.asarray(res.status)
    assert np.all(status[~mask] == jaxps.Status.MASKED)
    assert np.all(np.asarray(res.normals)[~mask] == 0)
    ok = np.asarray(res.ok)
    err = np.asarray(angular_error_deg(res.normals, sph.normals))
    assert np.median(err[ok]) < 0.01
    # Only grazing rim pixels (too few lit lights) may be unsolved inside the mask.
    nz = np.asarray(sph.normals)[..., 2]
    assert np.all(ok[mask & (nz > 0.5)])


def test_paper_sphere_experiment():
    """SPEC §6 on synthetic data: the 25° three-light rig with the eq. (12) sphere."""
    sph = jaxps.surfaces.sphere(48)
    lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    rmap = rf.tagare_eq12()
    images = jaxps.render(sph.normals, lights, rmap, imax=1.0, mask=sph.mask)
    mask = np.asarray(sph.mask)

    def rms(res):
        solved = mask & (np.asarray(res.status) != jaxps.Status.TOO_FEW_LIGHTS)
        err = np.asarray(angular_error_deg(res.normals, sph.normals))[solved]
        return float(np.sqrt(np.mean(err**2)))

    lam = jaxps.solve(images, lights, rf.Lambertian(), imax=1.0, mask=sph.mask)
    eq12 = jaxps.solve(images, lights, rmap, imax=1.0, mask=sph.mask)
    rms_lam, rms_eq12 = rms(lam), rms(eq12)
    # Paper (real data): 19.46° vs 1.82°. Synthetic, noise-free: ~21° vs ~1e-5°.
    assert rms_lam > 10.0
    assert rms_eq12 < 1e-3
    assert rms_lam > 1000 * rms_eq12

    # Unknown I_max: Theorem 6.1 says this rig is ambiguous; the solver must flag it.
    un = jaxps.solve(images, lights, rmap, mask=sph.mask)
    status = np.asarray(un.status)
    amb = status == jaxps.Status.AMBIGUOUS
    assert amb.sum() > 0.1 * mask.sum()
    err = np.asarray(angular_error_deg(un.normals, sph.normals))
    # Pixels reported trustworthy are (almost all) right; the wrong ones are flagged.
    ok = np.asarray(un.ok)
    assert np.mean(err[ok] < 0.1) > 0.995
    assert np.sqrt(np.mean(err[amb] ** 2)) > 1.0


def test_paper_witness_is_flagged_ambiguous():
    """The paper's witness pair (zenith 50° and 20.84°, azimuth 0) gives proportional
    intensity vectors: with unknown I_max both pixels must be flagged AMBIGUOUS."""
    lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    rmap = rf.tagare_eq12()
    normals = unit_from_angles(jnp.deg2rad(jnp.array([50.0, 20.84])), jnp.zeros(2))
    images = jaxps.render(normals, lights, rmap, imax=jnp.array([2.67487, 1.0]))
    np.testing.assert_allclose(images[:, 0], images[:, 1], rtol=2e-4)
    res = jaxps.solve(images, lights, rmap)
    assert np.all(np.asarray(res.status) == jaxps.Status.AMBIGUOUS)
    # With I_max known (normalized eq. 17) the same data are unique.
    res_n = jaxps.solve(images, lights, rmap, imax=jnp.array([2.67487, 1.0]))
    assert np.all(np.asarray(res_n.ok))
    assert np.max(np.asarray(angular_error_deg(res_n.normals, normals))) < 0.05


def test_eight_light_rig_not_ambiguous(rig8, scene):
    normals, imax = scene
    rmap = rf.tagare_eq12()
    res = jaxps.solve(jaxps.render(normals, rig8, rmap, imax=imax), rig8, rmap)
    assert np.sum(np.asarray(res.status) == jaxps.Status.AMBIGUOUS) <= 0.005 * N_PIX


def test_bad_pixels_are_flagged_never_nan(rig8):
    rmap = rf.tagare_eq12()
    normals = unit_from_angles(jnp.deg2rad(jnp.full(6, 30.0)), jnp.linspace(0, 3, 6))
    images = np.array(jaxps.render(normals, rig8, rmap, imax=1.0))
    images[0, 0] = np.nan  # non-finite
    images[1, 1] = -0.2  # negative
    images[:, 2] = 0.0  # all in shadow
    images[:6, 3] = 5.0  # saturated in 6 of 8 lights
    images[:, 4] = 0.0
    images[:2, 4] = 0.5  # only two lit lights
    res = jaxps.solve(images, rig8, rmap, saturation=4.0)
    st = np.asarray(res.status)
    assert st[0] == jaxps.Status.INVALID_INPUT
    assert st[1] == jaxps.Status.INVALID_INPUT
    assert st[2] == jaxps.Status.TOO_FEW_LIGHTS
    assert st[3] == jaxps.Status.SATURATED
    assert st[4] == jaxps.Status.TOO_FEW_LIGHTS
    assert st[5] == jaxps.Status.CONVERGED
    assert np.all(np.isfinite(np.asarray(res.normals)))
    assert np.all(np.asarray(res.normals)[:5] == 0)
    assert not np.any(np.asarray(res.ok)[:5])
    assert np.asarray(res.n_used)[4] == 2
    for code in st:
        assert jaxps.Status(int(code)).message


def test_bad_calls_raise_clear_errors(rig8):
    rmap = rf.tagare_eq12()
    images = jnp.ones((8, 4, 4))
    with pytest.raises(ValueError, match="at least 3"):
        jaxps.solve(images[:2], rig8[:2], rmap)
    flat = jnp.array([[0.6, 0.0, 0.8], [-0.6, 0.0, 0.8], [0.3, 0.0, np.sqrt(1 - 0.09)]])
    with pytest.raises(ValueError, match="coplanar"):
        jaxps.solve(jnp.ones((3, 5)), flat, rmap)
    with pytest.raises(ValueError, match="shape"):
        jaxps.solve(jnp.ones((7, 4, 4)), rig8, rmap)
    with pytest.raises(ValueError, match="mask shape"):
        jaxps.solve(images, rig8, rmap, mask=jnp.ones((3, 3), bool))
    with pytest.raises(ValueError, match="imax"):
        jaxps.solve(images, rig8, rmap, imax=-1.0)
    with pytest.raises(ValueError, match="backend"):
        jaxps.solve(images, rig8, rmap, backend="scipy")
    with pytest.raises(TypeError, match="reflectance map"):
        jaxps.solve(images, rig8, lambda l, n: 1.0)
    with pytest.raises(ValueError, match="unit"):
        jaxps.solve(images, rig8 * 2.0, rmap)


@pytest.mark.parametrize("backend", ["optimistix", "jaxopt"])
def test_library_backends_agree(backend, rig8):
    normals, imax = random_normals(64, seed=3)
    rmap = rf.tagare_eq12()
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    res = jaxps.solve(images, rig8, rmap, backend=backend, multistart=False)
    err = np.asarray(angular_error_deg(res.normals, normals))
    assert res.backend == backend
    assert np.median(err) < 0.01
    assert np.mean(err < 0.1) > 0.95


def test_jaxopt_backend_without_jaxopt_says_how_to_install(monkeypatch, rig8):
    """jaxopt is an extra (``jaxps[jaxopt]``): asking for it without it is a clear error."""
    monkeypatch.setitem(sys.modules, "jaxopt", None)  # what `import jaxopt` sees when absent
    images = jnp.ones((8, 4, 4))
    with pytest.raises(ImportError, match=r"pip install 'jaxps\[jaxopt\]'"):
        jaxps.solve(images, rig8, rf.tagare_eq12(), backend="jaxopt")


def test_chunks_reuse_one_compilation(rig8):
    normals, imax = random_normals(700, seed=4)
    rmap = rf.tagare_eq12()
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    calls = []
    jaxps.solve(images[:, :300], rig8, rmap, chunk_size=256, multistart=False)
    before = core_module.TRACE_COUNT
    res = jaxps.solve(
        images, rig8, rmap, chunk_size=256, multistart=False, progress=lambda d, t: calls.append((d, t))
    )
    assert core_module.TRACE_COUNT == before  # 3 chunks, no new compilation
    assert calls == [(256, 700), (512, 700), (700, 700)]
    ref = jaxps.solve(images, rig8, rmap, chunk_size=1024, multistart=False)
    np.testing.assert_allclose(np.asarray(res.normals), np.asarray(ref.normals), atol=1e-5)


def test_stored_chunk_function_is_loaded_without_tracing(rig8, tmp_path, monkeypatch):
    """With the persistent cache enabled the chunk function is stored (jax.export) and a
    process that has not traced it loads it instead: the same outputs, no tracing. Off
    without the cache and for maps that are not all jaxps' own classes."""
    from jax._src import compilation_cache

    from jaxps.solver import _exported

    normals, imax = random_normals(300, seed=5)
    rmap = rf.tagare_eq12()
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    monkeypatch.delenv("JAXPS_NO_COMPILATION_CACHE", raising=False)
    old = jax.config.jax_compilation_cache_dir
    try:
        jaxps.enable_compilation_cache(tmp_path)
        first = jaxps.solve(images, rig8, rmap, chunk_size=512, multistart=False)
        stored = list((tmp_path / "jaxps-exported").glob("chunk-*.bin"))
        assert len(stored) == 1
        monkeypatch.setattr(_exported, "_LOADED", {})  # as a fresh process
        before = core_module.TRACE_COUNT
        again = jaxps.solve(images, rig8, rmap, chunk_size=512, multistart=False)
        assert core_module.TRACE_COUNT == before
        for name in ("normals", "imax", "status", "residual", "iterations"):
            np.testing.assert_array_equal(np.asarray(getattr(again, name)),
                                          np.asarray(getattr(first, name)))
        # A damaged file is ignored (traced and stored again), never an error.
        stored[0].write_bytes(b"not an export")
        monkeypatch.setattr(_exported, "_LOADED", {})
        third = jaxps.solve(images, rig8, rmap, chunk_size=512, multistart=False)
        np.testing.assert_array_equal(np.asarray(third.normals), np.asarray(first.normals))
        assert stored[0].read_bytes() != b"not an export"
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
        compilation_cache.reset_cache()
    assert jax.config.jax_compilation_cache_dir == old


def test_new_image_sizes_and_rigs_reuse_the_compilation():
    """Images up to a bucket of 16 384 pixels share one compiled chunk: a second solve on
    another size, mask or rig of the same K traces nothing new."""
    rmap = rf.tagare_eq12()
    normals, imax = random_normals(5000, seed=8)
    rig = jaxps.lights.dome(12, 50.0)
    images = jaxps.render(normals, rig, rmap, imax=imax)
    first = jaxps.solve(images[:, :3000], rig, rmap)
    before = core_module.TRACE_COUNT
    other = jaxps.solve(images.reshape(12, 50, 100), rig, rmap)  # another size and shape
    rig2 = jaxps.lights.dome(12, 40.0)
    again = jaxps.solve(jaxps.render(normals[:4000], rig2, rmap, imax=imax[:4000]), rig2, rmap,
                        mask=np.arange(4000) % 3 > 0)
    assert core_module.TRACE_COUNT == before
    assert other.normals.shape == (50, 100, 3) and again.normals.shape == (4000, 3)
    err = np.asarray(angular_error_deg(other.normals.reshape(-1, 3), normals))
    assert np.median(err) < 0.01
    np.testing.assert_allclose(np.asarray(first.normals), np.asarray(other.normals).reshape(-1, 3)[:3000],
                               atol=1e-5)
    assert np.all(np.asarray(again.status)[np.arange(4000) % 3 == 0] == int(jaxps.Status.MASKED))


def _count_equations(jaxpr) -> int:
    """Equations of a jaxpr, those of every sub-jaxpr (loops, conditionals, calls) included."""
    from jax.extend import core as jex_core

    def subs(v):
        if isinstance(v, jex_core.ClosedJaxpr):
            yield v.jaxpr
        elif isinstance(v, jex_core.Jaxpr):
            yield v
        elif isinstance(v, (list, tuple)):
            for x in v:
                yield from subs(x)

    total = len(jaxpr.eqns)
    for eqn in jaxpr.eqns:
        for v in eqn.params.values():
            total += sum(_count_equations(j) for j in subs(v))
    return total


def test_traced_solver_size_does_not_grow_with_the_lights():
    """The compiled chunk is the same program for any number of lights: its jaxpr (all
    sub-jaxprs counted) is identical for K = 16, 96 and 200 (blocks of 8 lights in a loop),
    and K = 3 or 8 (one block, unrolled sums over up to 8 rows; K ≤ 4 also takes the
    every-pixel second start) differ from it by a constant, not a factor (the lights
    unrolled in Python made it grow ~30× from K = 3 to 96)."""
    from jaxps.solver._options import SolverOptions

    rmap = rf.tagare_eq12()
    opts = SolverOptions.resolve(f64=False)

    def count(k):
        lights = jnp.asarray(jaxps.lights.dome(k, 50.0))
        images = jnp.ones((k, 256), jnp.float32)
        jaxpr = jax.make_jaxpr(
            lambda im: _dispatch._chunk(rmap, lights, im, jnp.ones(256, bool), None,
                                        jnp.float32(1e-3), jnp.float32(jnp.inf),
                                        jnp.float32(jnp.inf), jnp.float32(0.0), jnp.int32(12),
                                        jnp.int32(36), opts, 3)
        )(images)
        return _count_equations(jaxpr.jaxpr)

    c3, c8, c16, c96, c200 = (count(k) for k in (3, 8, 16, 96, 200))
    assert c16 == c96 == c200
    assert abs(c96 - c8) < 0.1 * c96 and abs(c96 - c3) < 0.3 * c96, (c3, c8, c96)


def test_gradients_match_finite_differences_float64(x64):
    """Implicit-function-theorem gradients w.r.t. map parameters, images and lights."""
    lights = jaxps.lights.ring(6, 35.0)
    normals, imax = random_normals(12, seed=5)
    normals = jnp.asarray(normals, jnp.float64)
    imax = jnp.asarray(imax, jnp.float64)
    base = rf.tagare_eq12()
    images = jaxps.render(normals, lights, base, imax=imax)
    w = jnp.linspace(0.5, 1.5, 12)

    def loss(c, rho_norm, images, t):
        # t perturbs light 1 along x (renormalised): the light-direction gradient.
        l2 = lights.at[1, 0].add(t)
        l2 = l2 / jnp.linalg.norm(l2, axis=1, keepdims=True)
        rmap = rf.tagare_eq12(c=c, rho_norm=rho_norm)
        res = jaxps.solve(images, l2, rmap, multistart=False)
        return jnp.sum(w * res.normals[:, 0]) + jnp.sum(w * res.normals[:, 1] ** 2) + jnp.sum(res.imax)

    args = (jnp.float64(2.3), jnp.float64(0.45), images, jnp.float64(0.0))
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
    h = 1e-6
    for i, name in [(0, "c"), (1, "rho_norm"), (3, "light")]:
        up = list(args)
        dn = list(args)
        up[i] = args[i] + h
        dn[i] = args[i] - h
        fd = (loss(*up) - loss(*dn)) / (2 * h)
        # The forward solve stops at a relative cost decrease of 1e-10 (float64 ftol;
        # costs cannot locate a minimum with a non-zero residual, as here with c != 2.578,
        # much better), so the solution and its finite difference carry a start-dependent
        # error of ~1e-5 relative (measured: FD 2.830613 from the Lambertian start,
        # 2.830671 from the table start, stable in h; implicit 2.830639 from both).
        np.testing.assert_allclose(grads[i], fd, rtol=3e-5, err_msg=name)
    e = jnp.zeros_like(images).at[2, 3].set(h)
    fd = (loss(args[0], args[1], images + e, args[3]) - loss(args[0], args[1], images - e, args[3])) / (2 * h)
    np.testing.assert_allclose(grads[2][2, 3], fd, rtol=1e-5)


def test_gradient_normalized_wrt_imax_float64(x64):
    lights = jaxps.lights.ring(5, 45.0)
    normals, _ = random_normals(5, seed=6)
    normals = jnp.asarray(normals, jnp.float64)
    rmap = rf.tagare_eq12()
    images = jaxps.render(normals, lights, rmap, imax=1.0)  # solved with a wrong imax below

    def f(m):
        return jnp.sum(jaxps.solve(images, lights, rmap, imax=m, multistart=False).normals[:, 2])

    g = jax.grad(f)(jnp.float64(1.2))
    fd = (f(1.2 + 1e-6) - f(1.2 - 1e-6)) / 2e-6
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_uncertainty_matches_monte_carlo(rig8):
    """The Gauss–Newton angular std is the spread of the normal under the given noise."""
    sigma = 0.005
    n_true = unit_from_angles(jnp.full(1500, np.deg2rad(35.0)), jnp.full(1500, 0.7))
    rmap = rf.tagare_eq12()
    clean = jaxps.render(n_true, rig8, rmap, imax=1.0)
    noisy = clean + sigma * jax.random.normal(jax.random.key(7), clean.shape)
    res = jaxps.solve(noisy, rig8, rmap, noise_std=sigma, multistart=False)
    err = np.asarray(angular_error_deg(res.normals, n_true))
    empirical = np.sqrt(np.mean(err**2))
    predicted = float(np.median(np.asarray(res.normal_std_deg)))
    assert 0.8 < predicted / empirical < 1.25
    # Estimated from the residual instead of the given noise level: same order.
    res2 = jaxps.solve(noisy, rig8, rmap, multistart=False)
    assert 0.5 < float(np.median(np.asarray(res2.normal_std_deg))) / empirical < 2.0


def test_robust_loss_resists_specular_outliers(rig8):
    normals, imax = random_normals(400, max_zenith_deg=50.0, seed=8)
    rmap = rf.Lambertian()
    images = np.array(jaxps.render(normals, rig8, rmap, imax=imax))
    images[np.arange(400) % 8, np.arange(400)] += 0.8  # one highlight per pixel
    l2 = jaxps.solve(images, rig8, rmap, multistart=False)
    rob = jaxps.solve(images, rig8, rmap, multistart=False, loss="cauchy", robust_scale=0.02)
    e_l2 = np.median(np.asarray(angular_error_deg(l2.normals, normals)))
    e_rob = np.median(np.asarray(angular_error_deg(rob.normals, normals)))
    assert e_rob < 0.2 * e_l2
    assert e_rob < 1.0


def test_lambertian_ls_exact_and_shadow_weighting(rig8):
    normals, imax = random_normals(300, max_zenith_deg=70.0, seed=9)
    images = jaxps.render(normals, rig8, rf.Lambertian(), imax=imax)
    plain = jaxps.lambertian_ls(images, rig8)
    err_plain = np.asarray(angular_error_deg(plain.normals, normals))
    lit_all = np.all(np.asarray(images) > 0, axis=0)
    assert np.max(err_plain[lit_all]) < 1e-3
    np.testing.assert_allclose(np.asarray(plain.albedo)[lit_all], np.asarray(imax)[lit_all], rtol=1e-5)
    # With shadows the plain pseudo-inverse is biased; dropping or down-weighting helps.
    dropped = jaxps.lambertian_ls(images, rig8, shadow_threshold=1e-6)
    weighted = jaxps.lambertian_ls(images, rig8, weighting="intensity")
    shadowed = ~lit_all
    assert shadowed.sum() > 10
    e_drop = np.asarray(angular_error_deg(dropped.normals, normals))[shadowed]
    e_w = np.asarray(angular_error_deg(weighted.normals, normals))[shadowed]
    assert np.max(e_drop) < 1e-3
    assert np.median(e_w) < np.median(err_plain[shadowed])


def test_sharding_over_two_host_devices():
    code = textwrap.dedent(
        """
        import jax, numpy as np, jaxps
        from jaxps import reflectance as rf
        assert len(jax.devices()) == 2, jax.devices()
        lights = jaxps.lights.ring(8, 40.0)
        n = jaxps.geometry.unit_from_angles(np.deg2rad(np.linspace(0, 55, 600)), np.linspace(0, 6, 600))
        im = jaxps.render(n, lights, rf.tagare_eq12(), imax=1.0)
        a = jaxps.solve(im, lights, rf.tagare_eq12(), devices="all", chunk_size=512, multistart=False)
        b = jaxps.solve(im, lights, rf.tagare_eq12(), chunk_size=512, multistart=False)
        assert np.allclose(np.asarray(a.normals), np.asarray(b.normals), atol=1e-5)
        print("sharded-ok")
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "sharded-ok" in out.stdout


def test_solve_under_jit_and_vmap_free_grad(rig8):
    """``solve`` works on traced inputs (one call, all pixels) and stays finite."""
    normals, imax = random_normals(32, seed=10)
    rmap = rf.tagare_eq12()
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    f = eqx.filter_jit(lambda im, m: jaxps.solve(im, rig8, m, multistart=False).normals)
    out = f(images, rmap)
    assert np.max(np.asarray(angular_error_deg(out, normals))) < 0.05


def test_noisy_three_light_normalized_sphere_converges():
    """3 lights, I_max known, 0.5 % noise (the demo's setting): with one degree of freedom
    the residual says nothing about the noise, so the statistical step test must not stop
    pixels early (it did once: rms 5.5° instead of 1.2°)."""
    surf = jaxps.surfaces.sphere(64)
    lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    rmap = rf.tagare_eq12()
    images = jaxps.render(
        surf.normals, lights, rmap, 1.0, mask=surf.mask, noise_std=0.005,
        key=jax.random.key(0), saturation=2.0, bit_depth=16,
    )
    res = jaxps.solve(images, lights, rmap, imax=1.0, mask=surf.mask, multistart=False)
    solvable = np.asarray(res.n_used) >= 3
    err = np.asarray(angular_error_deg(res.normals, surf.normals))[solvable]
    assert np.sqrt(np.mean(err**2)) < 1.5
    assert np.percentile(err, 90) < 1.6


def test_alternative_starts_match_the_angle_formula():
    """The atan-free alternative starts equal the zenith ± δ (clipped to [0°, 75°]) at the
    same azimuth, computed here with trigonometry in float64."""
    rng = np.random.default_rng(3)
    zen = np.concatenate([rng.uniform(0.0, np.deg2rad(80.0), 200), [0.0, np.deg2rad(74.0)]])
    azi = np.concatenate([rng.uniform(-np.pi, np.pi, 200), [0.0, 1.0]])
    p, q = -np.tan(zen) * np.cos(azi), -np.tan(zen) * np.sin(azi)
    cp_all, cq_all = _multistart.alternative_starts(jnp.asarray(p, jnp.float32),
                                                    jnp.asarray(q, jnp.float32))
    assert cp_all.shape == cq_all.shape == (11, p.size)
    cands = list(zip(cp_all, cq_all))
    for (cp, cq), off in zip(cands[:6], (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0)):
        t = np.tan(np.clip(zen + np.deg2rad(off), 0.0, np.deg2rad(75.0)))
        az = np.where(zen > 0, azi, 0.0)
        np.testing.assert_allclose(np.asarray(cp), -t * np.cos(az), rtol=2e-5, atol=2e-6)
        np.testing.assert_allclose(np.asarray(cq), -t * np.sin(az), rtol=2e-5, atol=2e-6)
    tf = np.tan(np.deg2rad(45.0))
    for (cp, cq), az in zip(cands[6:10], (0.0, 90.0, 180.0, 270.0)):
        np.testing.assert_allclose(np.asarray(cp), -tf * np.cos(np.deg2rad(az)), atol=1e-6)
        np.testing.assert_allclose(np.asarray(cq), -tf * np.sin(np.deg2rad(az)), atol=1e-6)
    assert np.all(np.asarray(cands[10][0]) == 0) and np.all(np.asarray(cands[10][1]) == 0)


def test_inverse_lambertian_table_start(rig8):
    """The table start undoes most of the forescatter lobe's distortion of the Lambertian
    estimate (eq. 12, 8 lights at 40°: median 7.5° → < 0.5°, worst 23° → < 6°), never has a
    higher cost than the Lambertian start, and is the Lambertian start for Lambertian maps."""
    normals, imax = random_normals(4000, seed=11)
    rmap = rf.tagare_eq12()
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    sw = (images > 0).astype(images.dtype)

    def err(pq):
        n = jnp.stack(_problem.normal_from_gradient(*pq), axis=-1)
        return np.asarray(angular_error_deg(n, normals))

    problem = _problem.Problem.build(rmap, rig8, images, sw)
    lam = _start.lambertian_start(problem)
    _, _, pt, qt = _start.starting_gradients(problem, "table")

    def cost_at(pq):  # the exact reduced cost: a pass for the scale, one at that scale
        s, _, _ = _evaluate.evaluate(problem, *pq, jnp.zeros_like(pq[0]))
        return _evaluate.evaluate(problem, *pq, s)[1]

    # The LM starts from the cheaper of the two (its forced trial): the table start's error.
    take = cost_at((pt, qt)) <= cost_at(lam)
    tab = (jnp.where(take, pt, lam[0]), jnp.where(take, qt, lam[1]))
    e_lam, e_tab = err(lam), err(tab)
    assert np.median(e_lam) > 5.0 and np.max(e_lam) > 20.0
    assert np.median(e_tab) < 0.5 and np.max(e_tab) < 6.0
    c_lam, c_tab = cost_at(lam), cost_at(tab)
    assert np.all(np.asarray(c_tab) <= np.asarray(c_lam))
    assert np.mean(np.asarray(take)) > 0.5  # the table start is the better one mostly
    # Table rows: the gradient of a normal within the sampled zenith range, its Lambertian
    # estimate (a point of the bin, up to the fill from neighbours), NaN if empty.
    table = np.asarray(_start.inverse_lambertian_table(rmap, rig8, jnp.float32))
    bins = _start.TABLE_BINS
    assert table.shape == (bins**2, 4)
    filled = np.isfinite(table[:, 0].real)
    assert filled.mean() > 0.5
    assert np.all(np.abs(table[filled, 0]) <= np.tan(np.deg2rad(_start.TABLE_MAX_ZENITH_DEG)) + 1e-4)
    u = table[filled, 1]
    b = np.nonzero(filled)[0]
    centre = ((b // bins + 0.5) / bins * 2 - 1) + 1j * ((b % bins + 0.5) / bins * 2 - 1)
    assert np.median(np.abs(u - centre)) < 1.0 / bins and np.max(np.abs(u - centre)) < 5.0 * 2.0 / bins
    # The host-built table (NumPy, once per solve) is the same table: binning differs only
    # for samples on a bin edge (float64 vs float32 estimates).
    host = _start.host_table(rmap, rig8, jnp.float32)
    both = filled & np.isfinite(host[:, 0].real)
    assert np.mean(filled == np.isfinite(host[:, 0].real)) > 0.99
    same = np.all(np.abs(host[both] - table[both]) < 1e-3, axis=1)
    assert same.mean() > 0.95
    # Lambertian maps: the Lambertian start is exact and "auto" keeps it.
    lamb_images = jaxps.render(normals, rig8, rf.Lambertian(), imax=imax)
    lamb_problem = _problem.Problem.build(rf.Lambertian(), rig8, lamb_images, sw)
    auto = _start.starting_gradients(lamb_problem, "auto")
    assert auto[2] is None  # no table candidate
    exact = _start.lambertian_start(lamb_problem)
    np.testing.assert_array_equal(np.asarray(auto[0]), np.asarray(exact[0]))
    with pytest.raises(ValueError, match="init must be"):
        jaxps.solve(images, rig8, rmap, init="best")


@pytest.mark.parametrize("n", [1, 7, 2048, 65539])
def test_float_reductions_match_numpy(n):
    """The reductions written as float32 ones (they compile faster) are exact: counts, any,
    and the bit-pattern bisection of nth_smallest (float32 and float64 inputs, its upper
    bound from a float max)."""
    rng = np.random.default_rng(n)
    for frac in (0.0, 0.3, 1.0):
        x = rng.uniform(size=n) < frac
        assert int(jax.jit(_xla.count_true)(jnp.asarray(x))) == x.sum()
        assert bool(jax.jit(_xla.any_true)(jnp.asarray(x))) == x.any()
    for dtype in (np.float32, np.float64):
        v = rng.exponential(size=n).astype(dtype)
        w = rng.uniform(size=n) < 0.5
        w[0] = True
        rank = max(1, int(w.sum()) // 3)
        got = float(_xla.nth_smallest(jnp.asarray(v), jnp.asarray(w), rank))
        want = float(np.sort(v[w])[rank - 1])
        assert got == (want if dtype == np.float32 or jax.config.jax_enable_x64
                       else float(np.float32(want))), (dtype, got, want)
        assert np.isinf(float(_xla.nth_smallest(jnp.asarray(v), jnp.asarray(w), n + 1)))


@pytest.mark.parametrize("n", [1, 2, 257, 65536])
def test_subsampled_median_matches_nanmedian(n):
    """The subsampled median (one sort, the middle entries by count) is NumPy's nanmedian of
    the same subsample, row by row, NaN where nothing is selected."""
    rng = np.random.default_rng(n)
    v = rng.normal(size=(4, n)).astype(np.float32)
    w = rng.uniform(size=(4, n)) < np.array([0.0, 0.02, 0.5, 1.0])[:, None]
    got = np.asarray(jax.jit(_xla.subsampled_nanmedian)(jnp.asarray(v), jnp.asarray(w)))
    stride = max(1, n // 256)
    sub = np.where(w[:, ::stride], v[:, ::stride], np.nan)
    want = np.array([np.nanmedian(r) if np.any(~np.isnan(r)) else np.nan for r in sub])
    np.testing.assert_array_equal(got, want.astype(np.float32))
    np.testing.assert_array_equal(
        float(_xla.subsampled_nanmedian(jnp.asarray(v[2]), jnp.asarray(w[2]))), got[2])


@pytest.mark.parametrize("n", [1, 31, 32, 33, 1000, 4096])
def test_compact_indices_match_nonzero(n):
    """The fast compaction (block prefix counts by small matrix products) gives the indices
    of jnp.nonzero, padded with N."""
    rng = np.random.default_rng(n)
    for frac in (0.0, 0.3, 1.0):
        sel = jnp.asarray(rng.uniform(size=n) < frac)
        size = n + 7
        got = np.asarray(jax.jit(_xla.compact_indices, static_argnums=1)(sel, size))
        want = np.asarray(jnp.nonzero(sel, size=size, fill_value=n)[0])
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(
            np.asarray(_xla.prefix_count(sel)), np.cumsum(np.asarray(sel))
        )


@pytest.mark.parametrize("k", [3, 8, 9, 50])
def test_order_statistic_bounds_the_rank_th_smallest(k):
    """The bisection order statistic (per column of a (K, N) array, counts in blocks of 8
    rows): at least ``rank`` valid entries are <= the result, and it is within
    ``max * 2^-iters`` above the exact rank-th smallest (all valid entries where fewer)."""
    rng = np.random.default_rng(k)
    n = 300
    v = rng.exponential(size=(k, n)).astype(np.float32)
    w = rng.uniform(size=(k, n)) < 0.7
    w[:, :5] = False  # columns with no valid entry
    w[0, 5] = True
    w[1:, 5] = False  # one valid entry
    nv = w.sum(axis=0)
    rank = rng.integers(1, k + 2, size=n)
    got = np.asarray(jax.jit(_xla.order_statistic)(jnp.asarray(v), jnp.asarray(w),
                                                   jnp.asarray(rank, jnp.int32)))
    x = np.where(w, v, np.inf)
    top = np.where(w, v, 0.0).max(axis=0)
    want = np.sort(x, axis=0)[np.clip(np.minimum(rank, nv) - 1, 0, k - 1), np.arange(n)]
    want = np.where(nv > 0, want, 0.0)
    count = np.sum(w & (v <= got[None, :]), axis=0)
    assert np.all(count >= np.minimum(rank, nv))
    assert np.all(got >= want) and np.all(got - want <= top * 2.0**-20 * 1.0001 + 1e-30)


def test_wide_vectors_only_for_jaxps_maps_in_float32():
    """512-bit compilation (XLA:CPU's vector atan crashed there) is limited to float32 and
    maps built from jaxps' own classes."""
    def safe(rmap, dtype):
        return _dispatch._compiled_chunk(rmap, dtype)[0] is not _dispatch._chunk_default

    assert safe(rf.tagare_eq12(), jnp.float32)
    assert safe(GENERAL_MAP, jnp.float32)
    assert safe(rf.Lambertian(), jnp.float32)
    assert not safe(rf.tagare_eq12(), jnp.float64)
    custom = rf.MLobedMap((rf.CustomLobe(1.0, lambda x: jnp.maximum(x, 0.0) ** 3), rf.NormalLobe(0.5)), 0.0)
    assert not safe(custom, jnp.float32)

    class UserMap(rf.Lambertian):
        pass

    assert not safe(UserMap(), jnp.float32)


def test_additive_noise_alone_selects_no_second_start(monkeypatch):
    """The safeguard's high-cost test is relative to each pixel's brightness; with additive
    noise and I_max from 0.5 to 2 it picked the dimmest pixels of a 96-light dome (1.5 %,
    none of whose second starts won, ~35 % of the solve), so a high cost must also be a
    residual above the noise. With 1 % noise, (almost) no pixel gets a second start, and
    the pixels stay accurate."""
    counts = []
    orig = core_module.solve_phases

    def spy(*args, **kwargs):
        out = orig(*args, **kwargs)
        jax.debug.callback(lambda n: counts.append(int(n)), jnp.sum(out[2]))
        return out

    lights = jnp.asarray(jaxps.lights.dome(96, 50.0))
    normals, imax = random_normals(4000, seed=9)
    rmap = rf.tagare_eq12()
    clean = np.asarray(jaxps.render(normals, lights, rmap, imax=imax))
    sigma = 0.01 * clean.mean()
    noisy = np.maximum(clean + sigma * np.random.default_rng(1).normal(size=clean.shape), 0.0)
    monkeypatch.setattr(core_module, "solve_phases", spy)
    jax.clear_caches()  # trace with the spy
    try:
        res = jaxps.solve(noisy.astype(np.float32), lights, rmap)
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert counts and max(counts) <= 0.002 * 4000, counts
    err = np.asarray(angular_error_deg(res.normals, normals))
    ok = np.asarray(res.ok)
    assert ok.mean() > 0.99 and np.percentile(err[ok], 99) < 1.0


def test_shadow_test_from_the_safeguard_matches_the_final_check(rig8):
    """Pixels with at most one observation more than unknowns are POOR_FIT when their
    solution lights a shadowed observation. In a plain solve the safeguard has compared
    both solutions of every such pixel, and `compare` returns the test of the one it kept:
    the same flags as the separate final check (`_core._contradicts_shadows`) at the kept
    solution. Solutions: the truth and normals tilted by ~25°, K = 8, 1 % noise."""
    from jaxps.solver import _consensus, _options
    from jaxps.solver._lm import LMState
    from jaxps.solver._observations import observations

    rng = np.random.default_rng(5)
    normals, imax = random_normals(2000, seed=12)
    rmap = rf.tagare_eq12()
    images = np.asarray(jaxps.render(normals, rig8, rmap, imax=imax))
    images = np.maximum(images + 0.01 * rng.normal(size=images.shape), 0.0).astype(np.float32)
    clean, sw, _, active, _ = observations(jnp.asarray(images), jnp.ones(2000, bool),
                                           jnp.float32(1e-3), jnp.float32(jnp.inf), 3)
    problem = _problem.Problem.build(rmap, jnp.asarray(rig8), clean, sw)

    def state(tilt):
        n = np.asarray(normals) + tilt * rng.normal(size=(2000, 3))
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        n[:, 2] = np.maximum(n[:, 2], 0.2)
        p, q = jnp.asarray(-n[:, 0] / n[:, 2]), jnp.asarray(-n[:, 1] / n[:, 2])
        s, cost, sums = _evaluate.evaluate(problem, p, q, jnp.asarray(imax, jnp.float32))
        st = LMState.start(problem, p, q, s, cost, sums)
        return eqx.tree_at(lambda x: x.done, st, jnp.ones(2000, bool))

    truth, tilted = state(0.0), state(0.45)
    judge = _consensus.Judge(problem, active, jnp.zeros(2000, jnp.int32), jnp.float32(0.01))
    opts = _options.SolverOptions()
    flagged = core_module._contradicts_shadows(problem, (tilted.p, tilted.q, tilted.s), active)
    assert np.sum(flagged) > 10  # tilted solutions that light shadowed observations
    for first, alt in ((truth, tilted), (tilted, truth)):
        sigma = _consensus.noise_scale(problem, first, judge)
        kept, _, _, shadowed = _multistart.compare(problem, first, alt, active, opts, judge,
                                                   sigma, alt.s)
        ref = core_module._contradicts_shadows(problem, (kept.p, kept.q, kept.s), active)
        np.testing.assert_array_equal(np.asarray(shadowed), np.asarray(ref))
    assert np.mean(np.asarray(kept.p) == np.asarray(truth.p)) > 0.5  # the second one won


def test_contradiction_prefilter_is_exact(rig8):
    """`may_be_contradicted` (an observation used at weight 1 has |e| <= sqrt(2C)) keeps every
    pixel that `contradicted` finds, and spares the map's evaluation at most of the pixels
    that see every light: K = 8, 1 % noise, cast-shadow outliers and wrong solutions."""
    from jaxps.solver import _consensus
    from jaxps.solver._lm import LMState
    from jaxps.solver._observations import observations

    rng = np.random.default_rng(3)
    normals, imax = random_normals(3000, seed=11)
    rmap = rf.tagare_eq12()
    images = np.asarray(jaxps.render(normals, rig8, rmap, imax=imax))
    images = images + 0.01 * rng.normal(size=images.shape)
    shadow = rng.uniform(size=images.shape) < 0.03  # cast shadows on lit observations
    images = np.maximum(np.where(shadow, 0.2 * images, images), 0.0).astype(np.float32)
    clean, sw, _, active, _ = observations(jnp.asarray(images), jnp.ones(3000, bool),
                                           jnp.float32(1e-3), jnp.float32(jnp.inf), 3)
    problem = _problem.Problem.build(rmap, jnp.asarray(rig8), clean, sw)
    # Solutions: the truth, and for a third of the pixels a normal tilted by ~15°.
    n = np.asarray(normals)
    tilt = rng.uniform(size=3000) < 1 / 3
    n = np.where(tilt[:, None], n + 0.27 * rng.normal(size=n.shape), n)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    n[:, 2] = np.maximum(n[:, 2], 0.2)
    p, q = jnp.asarray(-n[:, 0] / n[:, 2]), jnp.asarray(-n[:, 1] / n[:, 2])
    s, cost, sums = _evaluate.evaluate(problem, p, q, jnp.asarray(imax, jnp.float32))
    first = LMState.start(problem, p, q, s, cost, sums)
    first = eqx.tree_at(lambda st: st.done, first, jnp.ones(3000, bool))
    judge = _consensus.Judge(problem, active, jnp.zeros(3000, jnp.int32), jnp.float32(0.01))
    sigma = _consensus.noise_scale(problem, first, judge)
    found = np.asarray(_consensus.contradicted(problem, first, active, judge, sigma))
    kept = np.asarray(_consensus.may_be_contradicted(problem, first, judge, sigma))
    assert found.sum() > 100
    assert not np.any(found & ~kept)
    all_lit = np.asarray(jnp.all(problem.rows(problem.sw) > 0, axis=0))
    assert np.mean(~kept[all_lit & ~found]) > 0.5


def test_second_starts_in_blocks_and_cascade(rig8):
    """Phong with 8 lights: suspicious pixels get second starts in compacted blocks and the
    stragglers go through the compaction cascade (this path once crashed XLA:CPU); the
    result matches a solve without early stopping or compaction (``refine_steps=0``)."""
    normals, imax = random_normals(3000, seed=4)
    rmap = rf.phong_three_lobed()
    images = jaxps.render(normals, rig8, rmap, imax=imax)
    res = jaxps.solve(images, rig8, rmap)
    err = np.asarray(angular_error_deg(res.normals, normals))
    assert np.median(err) < 0.01 and np.mean(err < 0.1) >= 0.999
    ref = jaxps.solve(images, rig8, rmap, refine_steps=0, max_steps=48)
    ok = np.asarray(res.ok & ref.ok)
    assert ok.mean() > 0.99
    d = np.asarray(angular_error_deg(res.normals, ref.normals))[ok]
    assert np.percentile(d, 99.9) < 0.01
