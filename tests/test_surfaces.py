"""Tests of jaxps.surfaces: the analytic sphere, the thesis' spectral surfaces, roughness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxps.surfaces as S

KEY = jax.random.key(0)
SPECTRA = {
    "fractal": (S.fractal, {}),
    "mulvanney": (S.mulvanney, {"omega_c": 0.05}),
    "ogilvy": (S.ogilvy, {"u_c": 0.02, "v_c": 0.1}),
    "sand_ripple": (S.sand_ripple, {"omega_c": 0.05, "omega_d": 0.1}),
}


def _formula(name, u, v, params, k=1.0):
    """The thesis formulas (eqs. 3.21-3.24), symmetrised as documented for the sand ripple."""
    om = np.hypot(u, v)
    if name == "fractal":
        return k / np.maximum(om, 1e-12) ** 3
    if name == "mulvanney":
        return k * (om**2 / params["omega_c"] ** 2 + 1) ** -1.5
    if name == "ogilvy":
        return k / ((params["u_c"] ** 2 + u**2) * (params["v_c"] ** 2 + v**2))
    wc, wd = params["omega_c"], params["omega_d"]
    d1 = np.hypot(u - wc, v - wd)
    d2 = np.hypot(u + wc, v + wd)
    return 0.5 * k * (1 / d1**3 + 1 / d2**3)


def _freqs(h, w):
    u = np.broadcast_to(np.fft.fftfreq(w)[None, :], (h, w))
    v = np.broadcast_to(-np.fft.fftfreq(h)[:, None], (h, w))  # y points up
    return u, v


def _kept_bins(h, w):
    keep = np.ones((h, w), bool)
    keep[0, 0] = False
    if h % 2 == 0:
        keep[h // 2] = False
    if w % 2 == 0:
        keep[:, w // 2] = False
    return keep


# ------------------------------------------------------------------------------------- sphere


def test_sphere_geometry():
    s = S.sphere(64)
    r = 31.0  # default radius: min/2 - 1 pixels
    x, y = S.pixel_grid(64)
    x, y = np.asarray(x), np.asarray(y)
    inside = x**2 + y**2 < r**2
    np.testing.assert_array_equal(np.asarray(s.mask), inside)
    assert s.depth.dtype == jnp.float32 and s.mask.dtype == jnp.bool_
    n = np.asarray(s.normals)
    np.testing.assert_allclose(np.linalg.norm(n[inside], axis=-1), 1.0, atol=1e-6)
    # Outside the mask: zeros everywhere, normals the zero vector.
    assert np.all(n[~inside] == 0) and np.all(np.asarray(s.depth)[~inside] == 0)
    assert np.all(np.asarray(s.p)[~inside] == 0) and np.all(np.asarray(s.q)[~inside] == 0)
    z = np.sqrt(np.maximum(r**2 - x**2 - y**2, 0))
    np.testing.assert_allclose(np.asarray(s.depth)[inside], z[inside], rtol=1e-5)
    # Normals point along (x, y, z)/R and agree with the gradients.
    np.testing.assert_allclose(n[inside], np.stack([x, y, z], -1)[inside] / r, atol=1e-6)
    nz = n[..., 2]
    np.testing.assert_allclose(np.asarray(s.p)[inside], -n[..., 0][inside] / nz[inside], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(s.q)[inside], -n[..., 1][inside] / nz[inside], rtol=1e-5)
    assert s.height is s.depth


def test_sphere_gradient_signs_and_finite_differences():
    s = S.sphere(64)
    d, p, q = (np.asarray(a, float) for a in (s.depth, s.p, s.q))
    # Top rows have y > 0 and the dome falls off upwards: q < 0 there; right half: p < 0.
    assert q[10, 32] < -0.5 and q[53, 32] > 0.5
    assert p[32, 53] < -0.5 and p[32, 10] > 0.5
    # Central differences: p = dz/dcol, q = -dz/drow (y up).
    fd_p = (d[:, 2:] - d[:, :-2]) / 2
    fd_q = -(d[2:, :] - d[:-2, :]) / 2
    ok = np.asarray(s.normals[..., 2]) > 0.5
    okp = ok[:, 1:-1] & ok[:, 2:] & ok[:, :-2]
    okq = ok[1:-1, :] & ok[2:, :] & ok[:-2, :]
    assert np.max(np.abs(fd_p - p[:, 1:-1])[okp]) < 1.5e-2
    assert np.max(np.abs(fd_q - q[1:-1, :])[okq]) < 1.5e-2


def test_sphere_options_and_float64():
    s = S.sphere((20, 30), radius=6.0, pixel_size=0.5)
    assert s.depth.shape == (20, 30) and s.normals.shape == (20, 30, 3)
    assert float(s.depth.max()) <= 6.0
    # Same geometry in pixels as radius 12 with unit pixels: slopes equal, depth scaled.
    t = S.sphere((20, 30), radius=12.0)
    np.testing.assert_array_equal(np.asarray(s.mask), np.asarray(t.mask))
    np.testing.assert_allclose(np.asarray(s.p), np.asarray(t.p), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(2 * np.asarray(s.depth), np.asarray(t.depth), rtol=1e-6)
    with jax.enable_x64(True):
        s64 = S.sphere(32)
        assert s64.depth.dtype == jnp.float64
        n = np.asarray(s64.normals)[np.asarray(s64.mask)]
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-14)


def test_sphere_jit_and_grad_finite():
    f = jax.jit(lambda r: S.sphere(16, r).depth)
    np.testing.assert_allclose(np.asarray(f(6.0)), np.asarray(S.sphere(16, 6.0).depth))
    g = jax.grad(lambda r: jnp.sum(S.sphere(16, r).depth))(6.0)
    assert np.isfinite(float(g)) and float(g) > 0


# ---------------------------------------------------------------------------- spectral surfaces


@pytest.mark.parametrize("name", list(SPECTRA))
def test_spectrum_follows_formula(name):
    fn, params = SPECTRA[name]
    h, w = 48, 64
    s = fn(KEY, (h, w), k=2.0, **params)
    z = np.asarray(s.depth, float)
    assert np.all(np.asarray(s.mask))
    assert abs(z.mean()) < 1e-5 * z.std()
    period = np.abs(np.fft.fft2(z)) ** 2 / (h * w)
    u, v = _freqs(h, w)
    keep = _kept_bins(h, w)
    ref = _formula(name, u, v, params, k=2.0)
    if name == "sand_ripple":  # singular bins are clamped to one bin spacing: compare elsewhere
        keep &= np.minimum(np.hypot(u - 0.05, v - 0.1), np.hypot(u + 0.05, v + 0.1)) > 1 / 48
    ratio = period[keep] / ref[keep]
    np.testing.assert_allclose(ratio, 1.0, rtol=2e-3)
    # The dropped bins (DC, Nyquist) carry no power.
    assert np.all(period[~_kept_bins(h, w)] < 1e-8 * period[keep].max())


@pytest.mark.parametrize("name", list(SPECTRA))
def test_random_amplitude_spectrum_on_average(name):
    fn, params = SPECTRA[name]
    s = fn(KEY, 128, random_amplitude=True, **params)
    z = np.asarray(s.depth, float)
    period = np.abs(np.fft.fft2(z)) ** 2 / z.size
    u, v = _freqs(128, 128)
    keep = _kept_bins(128, 128) & (np.hypot(u, v) > 0.01)
    if name == "sand_ripple":
        keep &= np.minimum(np.hypot(u - 0.05, v - 0.1), np.hypot(u + 0.05, v + 0.1)) > 1 / 128
    ratio = period[keep] / _formula(name, u, v, params)[keep]
    # Exponential(1) ratios: mean 1 within a few standard errors (n ~ 16000).
    assert abs(ratio.mean() - 1) < 0.05
    assert 0.5 < np.median(ratio) / np.log(2) < 1.5


def _radial_slope(z):
    n = z.shape[0]
    period = np.abs(np.fft.fft2(z)) ** 2
    u, v = _freqs(n, n)
    om = np.hypot(u, v)
    edges = np.geomspace(2.0 / n, 0.45, 16)
    centres, power = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (om >= lo) & (om < hi) & _kept_bins(n, n)
        if sel.any():
            centres.append(np.sqrt(lo * hi))
            power.append(period[sel].mean())
    return np.polyfit(np.log(centres), np.log(power), 1)[0]


@pytest.mark.parametrize("random_amplitude", [False, True])
def test_fractal_slope_is_minus_three(random_amplitude):
    s = S.fractal(jax.random.key(7), 256, random_amplitude=random_amplitude)
    slope = _radial_slope(np.asarray(s.depth, float))
    assert abs(slope + 3.0) < 0.3, slope


@pytest.mark.parametrize("name", list(SPECTRA))
def test_spectral_gradients_and_rms(name):
    fn, params = SPECTRA[name]
    s = fn(KEY, (48, 64), rms=0.7, pixel_size=0.5, **params)
    z = np.asarray(s.depth, float)
    np.testing.assert_allclose(np.sqrt(np.mean(z**2)), 0.7, rtol=1e-5)
    # Exact spectral derivatives: compare with the DFT derivative computed in numpy.
    h, w = z.shape
    u, v = _freqs(h, w)
    zf = np.fft.fft2(z)
    p_ref = np.real(np.fft.ifft2(2j * np.pi * u * zf)) / 0.5
    q_ref = np.real(np.fft.ifft2(2j * np.pi * v * zf)) / 0.5
    scale = np.abs(p_ref).max() + np.abs(q_ref).max()
    assert np.abs(np.asarray(s.p) - p_ref).max() < 1e-5 * scale
    assert np.abs(np.asarray(s.q) - q_ref).max() < 1e-5 * scale
    n = np.asarray(s.normals)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(-n[..., 0] / n[..., 2], np.asarray(s.p), rtol=1e-4, atol=1e-6)


def test_spectral_gradients_match_finite_differences():
    # A smooth (band-limited) periodic surface, so central differences are accurate; this
    # pins the signs: p along +col, q against the row index.
    s = S.from_spectrum(KEY, (48, 64), lambda u, v: jnp.exp(-(u * u + v * v) / 0.03**2), rms=1.0)
    z = np.asarray(s.depth, float)
    fd_p = (np.roll(z, -1, axis=1) - np.roll(z, 1, axis=1)) / 2
    fd_q = -(np.roll(z, -1, axis=0) - np.roll(z, 1, axis=0)) / 2
    p, q = np.asarray(s.p, float), np.asarray(s.q, float)
    assert np.sqrt(np.mean((fd_p - p) ** 2)) < 0.02 * np.sqrt(np.mean(p**2))
    assert np.sqrt(np.mean((fd_q - q) ** 2)) < 0.02 * np.sqrt(np.mean(q**2))


def test_reproducible_and_key_dependent():
    a = S.mulvanney(jax.random.key(3), (48, 64))
    b = S.mulvanney(jax.random.key(3), (48, 64))
    c = S.mulvanney(jax.random.key(4), (48, 64))
    np.testing.assert_array_equal(np.asarray(a.depth), np.asarray(b.depth))
    assert np.abs(np.asarray(a.depth) - np.asarray(c.depth)).max() > 0.1 * float(a.depth.std())
    # Works under jit with a traced key and gives the same result.
    f = jax.jit(lambda key: S.fractal(key, (48, 64)).depth)
    np.testing.assert_allclose(
        np.asarray(f(jax.random.key(3))), np.asarray(S.fractal(jax.random.key(3), (48, 64)).depth),
        rtol=1e-5, atol=1e-5,
    )


def test_float64():
    with jax.enable_x64(True):
        s = S.ogilvy(KEY, (32, 33), k=3.0)
        assert s.depth.dtype == jnp.float64 and s.p.dtype == jnp.float64
        z = np.asarray(s.depth)
        period = np.abs(np.fft.fft2(z)) ** 2 / z.size
        u, v = _freqs(32, 33)
        keep = _kept_bins(32, 33)
        ref = _formula("ogilvy", u, v, {"u_c": 0.02, "v_c": 0.1}, k=3.0)
        np.testing.assert_allclose(period[keep] / ref[keep], 1.0, rtol=1e-10)


def test_odd_sizes_keep_every_nonzero_bin():
    s = S.fractal(KEY, (33, 35))
    z = np.asarray(s.depth, float)
    period = np.abs(np.fft.fft2(z)) ** 2 / z.size
    keep = _kept_bins(33, 35)
    assert keep.sum() == 33 * 35 - 1
    u, v = _freqs(33, 35)
    np.testing.assert_allclose(period[keep] / _formula("fractal", u, v, {})[keep], 1, rtol=2e-3)


# ---------------------------------------------------------------------------------- roughness


def _np_roughness(s, p, q, m):
    s, p, q = s[m], p[m], q[m]
    ds = s - s.mean()
    return (np.sqrt(np.mean(ds**2)), np.mean(np.abs(ds)), np.std(p), np.std(q))


def test_roughness_against_numpy():
    surf = S.sand_ripple(KEY, (48, 64), rms=2.0)
    got = S.roughness(surf)
    m = np.ones((48, 64), bool)
    ref = _np_roughness(*(np.asarray(a, float) for a in (surf.depth, surf.p, surf.q)), m)
    np.testing.assert_allclose(np.array(got), ref, rtol=1e-5)
    assert abs(float(got.sigma_s) - 2.0) < 1e-5
    # Masked (the sphere's own mask) and an extra mask.
    sp = S.sphere(40)
    d, p, q, m = (np.asarray(a) for a in (sp.depth, sp.p, sp.q, sp.mask))
    extra = np.asarray(sp.normals[..., 2]) > 0.3
    got = S.roughness(sp, mask=extra)
    ref = _np_roughness(d.astype(float), p.astype(float), q.astype(float), m & extra)
    np.testing.assert_allclose(np.array(got), ref, rtol=1e-4)


def test_roughness_of_height_array():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(20, 30)) + 5.0
    got = S.roughness(z, dx=2.0, dy=0.5)
    g_row, g_col = np.gradient(z)
    ref = _np_roughness(z, g_col / 2.0, -g_row / 0.5, np.ones(z.shape, bool))
    np.testing.assert_allclose(np.array(got), ref, rtol=1e-5)
    # R_cla is measured about the mean line, so the offset 5 does not enter.
    np.testing.assert_allclose(float(got.r_cla), np.mean(np.abs(z - z.mean())), rtol=1e-5)
    with jax.enable_x64(True):
        got64 = S.roughness(z)
        assert got64.sigma_s.dtype == jnp.float64
        np.testing.assert_allclose(float(got64.sigma_s), np.std(z), rtol=1e-12)


# --------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: S.sphere(1), "at least 2"),
        (lambda: S.sphere((4,)), "size must be"),
        (lambda: S.sphere(2.5), "size must be"),
        (lambda: S.sphere(8, radius=-1.0), "radius"),
        (lambda: S.sphere(8, pixel_size=0.0), "pixel_size"),
        (lambda: S.fractal(KEY, 1), "at least 2"),
        (lambda: S.fractal(KEY, (8, 1)), "at least 2"),
        (lambda: S.fractal(KEY, 8, k=0.0), "k must be"),
        (lambda: S.fractal(KEY, 8, k=-1.0), "k must be"),
        (lambda: S.fractal(KEY, 8, rms=0.0), "rms"),
        (lambda: S.mulvanney(KEY, 8, omega_c=0.0), "omega_c"),
        (lambda: S.mulvanney(KEY, 8, k=float("nan")), "k must be"),
        (lambda: S.ogilvy(KEY, 8, u_c=-0.1), "u_c"),
        (lambda: S.ogilvy(KEY, 8, v_c=0.0), "v_c"),
        (lambda: S.sand_ripple(KEY, 8, omega_c=0.7), r"\[-0.5, 0.5\]"),
        (lambda: S.sand_ripple(KEY, 8, omega_c=0.0, omega_d=0.0), "both 0"),
        (lambda: S.sand_ripple(KEY, 8, k=0.0), "k must be"),
        (lambda: S.fractal(KEY, 8, dtype=jnp.int32), "floating"),
        (lambda: S.roughness(np.zeros(5)), "2-D"),
    ],
)
def test_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()
