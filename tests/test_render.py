"""jaxps.render and jaxps.cast_shadows: shapes, mask, I_max, cast shadows, sensor effects,
errors, transforms and dtypes."""

import re
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_grad_matches_fd, light_rigs, ravel_params, unit_normals
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.flatten_util import ravel_pytree

import jaxps
import jaxps.reflectance as rf
from jaxps import lights as jl

pytestmark = pytest.mark.usefixtures("strict_promotion")

RIG = jl.from_angles(30.0, [0.0, 90.0, 180.0, 270.0])
UP = jnp.array([0.0, 0.0, 1.0])


def _sphere(size: int = 9):
    """Normals of a hemisphere filling a size×size image, with its mask (y up)."""
    c = (np.arange(size) - (size - 1) / 2) / ((size - 1) / 2 + 0.5)
    x = c[None, :]
    y = -c[:, None]
    r2 = x**2 + y**2
    mask = r2 < 1.0
    z = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    n = np.stack(np.broadcast_arrays(x, y, z), axis=-1)
    n = np.where(mask[..., None], n, 0.0)  # background normals are zero vectors
    return n, mask


# ---------------------------------------------------------------------------------------------
# Shapes, values, I_max, mask
# ---------------------------------------------------------------------------------------------


def test_shapes():
    rmap = rf.Lambertian()
    assert jaxps.render(UP, RIG, rmap).shape == (4,)
    assert jaxps.render(jnp.tile(UP, (6, 1)), RIG, rmap).shape == (4, 6)
    assert jaxps.render(jnp.tile(UP, (5, 7, 1)), RIG, rmap).shape == (4, 5, 7)
    assert jaxps.render(UP, RIG[:1], rmap).shape == (1,)


def test_values_are_imax_times_the_map():
    rmap = rf.tagare_eq12()
    n, mask = _sphere()
    img = jaxps.render(n, RIG, rmap, 2.5, mask=mask)
    expected = 2.5 * np.asarray(rmap.image(RIG, jnp.asarray(n))) * mask
    np.testing.assert_allclose(img, expected, rtol=1e-6, atol=1e-7)
    assert np.all(np.asarray(img)[:, ~mask] == 0.0)


def test_imax_map():
    n, mask = _sphere()
    imax = np.linspace(0.5, 2.0, n.shape[0] * n.shape[1]).reshape(n.shape[:2])
    rmap = rf.tagare_eq12()
    img = jaxps.render(n, RIG, rmap, imax, mask=mask)
    np.testing.assert_allclose(
        img, imax * np.asarray(jaxps.render(n, RIG, rmap, mask=mask)), rtol=1e-6
    )


@settings(max_examples=20, deadline=None)
@given(rig=light_rigs(3, 3), normal=unit_normals(85.0), scale=st.floats(0.0, 100.0))
def test_render_linear_in_imax(rig, normal, scale):
    rmap = rf.tagare_eq12()
    normals = jnp.asarray(np.stack([normal, [0.0, 0.0, 1.0]]), jnp.float32)
    rig = jnp.asarray(rig, jnp.float32)
    base = _render_jit(normals, rig, rmap, jnp.float32(1.0))
    scaled = _render_jit(normals, rig, rmap, jnp.float32(scale))
    np.testing.assert_allclose(scaled, np.float32(scale) * base, rtol=2e-6, atol=1e-6)


@eqx.filter_jit
def _render_jit(normals, lights_, rmap, imax):
    return jaxps.render(normals, lights_, rmap, imax)


def test_mask_allows_invalid_background_normals():
    n, mask = _sphere()
    n = np.where(mask[..., None], n, np.nan)
    img = jaxps.render(n, RIG, rf.Lambertian(), mask=mask)
    assert np.all(np.isfinite(img)) and np.all(np.asarray(img)[:, ~mask] == 0.0)


# ---------------------------------------------------------------------------------------------
# Cast shadows (analytic cases; heights in pixel units, pixel_size = 1)
# ---------------------------------------------------------------------------------------------


def _shadowed(lit):
    return {tuple(int(i) for i in ij) for ij in np.argwhere(~np.asarray(lit))}


def test_pillar_shadow_towards_minus_x():
    """Light from +x (azimuth 0) at zenith 45°: a 5-high pillar at (10, 10) shades the four
    pixels to its left in its row (the ray rises one unit per pixel)."""
    h = np.zeros((21, 21))
    h[10, 10] = 5.0
    lit = jaxps.cast_shadows(h, jl.from_angles(45.0, 0.0))
    assert lit.shape == (1, 21, 21) and lit.dtype == jnp.bool_
    assert _shadowed(lit[0]) == {(10, c) for c in (6, 7, 8, 9)}


def test_pillar_shadow_respects_y_up():
    """Light towards +y (azimuth 90°) is towards the *top* rows: the shadow falls below."""
    h = np.zeros((21, 21))
    h[10, 10] = 5.0
    lit = jaxps.cast_shadows(h, jl.from_angles(45.0, 90.0))
    assert _shadowed(lit[0]) == {(r, 10) for r in (11, 12, 13, 14)}


def test_step_shadow_length():
    """A wall of height 3 at column 10 facing -x, light from +x at zenith 60°: shadow length
    3·tan(60°) = 5.2 pixels (columns 5-9); lit from -x or from above there is none."""
    h = np.zeros((8, 21))
    h[:, 10:] = 3.0
    lit = jaxps.cast_shadows(h, jl.from_angles([60.0, 60.0, 0.0], [0.0, 180.0, 0.0]))
    assert _shadowed(lit[0]) == {(r, c) for r in range(8) for c in range(5, 10)}
    assert _shadowed(lit[1]) == set()
    assert _shadowed(lit[2]) == set()


def test_pixel_size_scales_the_shadow():
    h = np.zeros((4, 21))
    h[:, 10:] = 3.0
    # 1 height unit per pixel: 3 > t only for t = 1, 2; with 0.5 units per pixel the ray rises
    # half as fast, 3 > 0.5 t for t = 1..5
    lit = jaxps.cast_shadows(h, jl.from_angles(45.0, 0.0))
    assert _shadowed(lit[0]) == {(r, c) for r in range(4) for c in (8, 9)}
    lit = jaxps.cast_shadows(h, jl.from_angles(45.0, 0.0), pixel_size=0.5)
    assert _shadowed(lit[0]) == {(r, c) for r in range(4) for c in range(5, 10)}


def test_render_applies_cast_shadows():
    h = np.zeros((21, 21))
    h[10, 10] = 5.0
    normals = jnp.tile(UP, (21, 21, 1))
    rig = jl.from_angles(45.0, [0.0, 90.0])
    img = jaxps.render(normals, rig, rf.Lambertian(), heights=h)
    plain = jaxps.render(normals, rig, rf.Lambertian())
    lit = np.asarray(jaxps.cast_shadows(h, rig))
    np.testing.assert_allclose(img, np.asarray(plain) * lit)
    assert float(img[0, 10, 8]) == 0.0 and float(img[1, 12, 10]) == 0.0
    np.testing.assert_allclose(img[0, 10, 5], np.cos(np.deg2rad(45.0)), rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Sensor effects
# ---------------------------------------------------------------------------------------------

FLAT = jnp.tile(UP, (128, 128, 1))
HALF = rf.Lambertian(0.5)  # R = 0.5 for a flat surface under a zenith light


def test_noise_reproducible_and_right_std(getkey):
    k1 = getkey()
    a = jaxps.render(FLAT, UP, HALF, noise_std=0.01, key=k1)
    b = jaxps.render(FLAT, UP, HALF, noise_std=0.01, key=k1)
    c = jaxps.render(FLAT, UP, HALF, noise_std=0.01, key=getkey())
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    resid = np.asarray(a, float) - 0.5
    assert abs(resid.std() - 0.01) < 0.0005  # 16384 samples: std error ~0.6 %
    assert abs(resid.mean()) < 0.0005


def test_noise_clips_at_zero(getkey):
    img = jaxps.render(FLAT, UP, rf.Lambertian(0.01), noise_std=0.05, key=getkey())
    assert float(img.min()) == 0.0


def test_saturation_clips():
    img = jaxps.render(FLAT[:4, :4], UP, rf.Lambertian(1.0), 2.0, saturation=1.5)
    np.testing.assert_array_equal(img, 1.5)
    n, mask = _sphere()
    img = np.asarray(jaxps.render(n, RIG, rf.tagare_eq12(), 2.0, mask=mask, saturation=1.0))
    assert img.max() == 1.0 and img.min() == 0.0


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("full", [None, 2.0])
def test_quantisation_levels(bits, full):
    n, mask = _sphere()
    imax = np.linspace(0.5, 1.8, mask.size).reshape(mask.shape)  # many distinct values
    img = jaxps.render(n, RIG, rf.tagare_eq12(), imax, mask=mask, saturation=full, bit_depth=bits)
    levels = (2**bits - 1) / (1.0 if full is None else full)
    counts = np.asarray(img, float) * levels
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-3 * (2**bits / 256))
    assert counts.max() <= 2**bits - 1 + 1e-3
    # the levels are really used (not everything clipped)
    assert len(np.unique(np.round(counts))) > 100


def test_quantisation_passes_gradient_straight_through():
    n, mask = _sphere()

    def total(imax, bits):
        return jnp.sum(jaxps.render(n, RIG, rf.tagare_eq12(), imax, mask=mask, bit_depth=bits))

    g8 = jax.grad(total)(0.8, 8)
    g = jax.grad(total)(0.8, None)
    np.testing.assert_allclose(g8, g, rtol=1e-6)


def test_saturated_pixels_have_zero_gradient():
    def f(imax):
        return jnp.sum(jaxps.render(FLAT[:2, :2], UP, rf.Lambertian(1.0), imax, saturation=1.0))

    assert float(jax.grad(f)(2.0)) == 0.0
    assert float(jax.grad(f)(0.5)) == 4.0


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"normals": jnp.zeros((4, 2))}, r"normals must have shape \(\.\.\., 3\)"),
        ({"normals": jnp.array([[0.0, 0.0, np.nan]])}, r"contain NaN/inf; pass mask="),
        ({"normals": jnp.zeros((2, 2, 3))}, r"not unit vectors.*mask="),
        ({"normals": jnp.array([[0.0, 0.0, 1.1]])}, "not unit vectors"),
        ({"lights": jnp.zeros((3, 2))}, r"lights must have shape \(K, 3\)"),
        ({"lights": jnp.array([[0.0, 0.0, 2.0]])}, "not unit vectors"),
        ({"lights": jnp.array([[1.0, 0.0, 0.0]])}, "zenith >= 90"),
        ({"lights": jnp.zeros((0, 3))}, "at least 1"),
        ({"imax": jnp.ones(3)}, "imax must be a scalar or have the pixel shape"),
        ({"imax": -1.0}, "imax must be finite and non-negative"),
        ({"imax": np.nan}, "imax must be finite"),
        ({"mask": np.ones(3, bool)}, "mask shape"),
        ({"noise_std": 0.01}, "needs a PRNG key"),
        ({"bit_depth": 12}, "bit_depth must be 8 or 16"),
        ({"heights": np.zeros((3, 3))}, "heights must have the image shape"),
    ],
)
def test_errors(kwargs, match):
    args = {"normals": jnp.tile(UP, (2, 1)), "lights": RIG, "rmap": rf.Lambertian()}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jaxps.render(**args)


# ---------------------------------------------------------------------------------------------
# Transforms and dtypes
# ---------------------------------------------------------------------------------------------


def test_jit_matches_eager_and_vmap_over_rigs(dtype):
    n, mask = _sphere()
    n = jnp.asarray(n, dtype)
    rmap = rf.tagare_eq12()
    f = jax.jit(
        lambda normals, lights_, imax: jaxps.render(normals, lights_, rmap, imax, mask=mask)
    )
    eager = jaxps.render(n, RIG, rmap, 1.3, mask=mask)
    jitted = f(n, RIG, 1.3)
    assert eager.dtype == jitted.dtype == dtype
    np.testing.assert_allclose(jitted, eager, rtol=1e-6, atol=1e-7)
    rigs = jnp.stack([RIG, jl.from_angles(20.0, [10.0, 100.0, 190.0, 280.0])])
    batched = jax.vmap(f, in_axes=(None, 0, None))(n, rigs, 1.3)
    assert batched.shape == (2, 4) + n.shape[:2] and batched.dtype == dtype
    np.testing.assert_allclose(batched[0], eager, rtol=1e-6, atol=1e-7)


def test_grad_everything_finite_and_matches_fd(x64):
    n, mask = _sphere(7)
    normals = jnp.asarray(n)
    rmap = rf.tagare_eq12()
    theta, rebuild = ravel_params(rmap)
    assert theta.dtype == jnp.float64

    @jax.jit
    def loss(normals_, lights_, imax, theta_):
        img = jaxps.render(normals_, lights_, rebuild(theta_), imax, mask=mask)
        return jnp.sum(jnp.sin(3.0 * img))

    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(normals, RIG.astype(jnp.float64), 1.2, theta)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.asarray(grads[0])[~mask] == 0.0)
    rig64 = RIG.astype(jnp.float64)
    tol = {"rtol": 1e-6, "atol": 1e-6}  # the loss sums ~100 pixels: FD rounding ~1e-8
    assert_grad_matches_fd(lambda t: loss(normals, rig64, 1.2, t), lambda t: grads[3], theta, **tol)
    assert_grad_matches_fd(
        lambda v: loss(normals, rig64, v[0], theta),
        lambda v: grads[2][None],
        jnp.array([1.2]),
        **tol,
    )
    assert_grad_matches_fd(
        lambda v: loss(normals, v.reshape(4, 3), 1.2, theta),
        lambda v: grads[1].ravel(),
        rig64.ravel(),
        **tol,
    )

    # the normal of one pixel: (3, 3), the pole
    def at_pole(v):
        return loss(normals.at[3, 3].set(v), rig64, 1.2, theta)

    assert_grad_matches_fd(at_pole, lambda v: grads[0][3, 3], normals[3, 3], **tol)


def test_grad_with_respect_to_map_module():
    rmap = rf.tagare_eq12()
    g = eqx.filter_grad(lambda m: jnp.sum(jaxps.render(jnp.tile(UP, (3, 1)), RIG, m)))(rmap)
    flat, _ = ravel_pytree(eqx.filter(g, eqx.is_inexact_array))
    assert np.all(np.isfinite(flat)) and np.any(flat != 0)


def test_output_dtype(dtype):
    n, mask = _sphere()
    img = jaxps.render(
        jnp.asarray(n, dtype), RIG, rf.tagare_eq12(), mask=mask, bit_depth=8, saturation=1.0
    )
    assert img.dtype == dtype
    assert jaxps.cast_shadows(jnp.zeros((3, 3), dtype), RIG).dtype == jnp.bool_


def test_output_dtype_follows_normals_not_map_parameters(x64):
    rmap64 = rf.tagare_eq12()  # float64 parameters
    assert rmap64.lobes[0].albedo.dtype == jnp.float64
    img = jaxps.render(jnp.tile(UP, (2, 1)).astype(jnp.float32), RIG, rmap64)
    assert img.dtype == jnp.float32


# ---------------------------------------------------------------------------------------------
# The README's foundation snippet runs
# ---------------------------------------------------------------------------------------------


def test_readme_foundation_snippet_runs():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## API tour: the foundation", 1)
    assert len(section) == 2, "README lost its '## API tour: the foundation' section"
    blocks = re.findall(r"```python\n(.*?)```", section[1].split("\n## ", 1)[0], flags=re.S)
    assert blocks, "no python block in the foundation tour"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})
