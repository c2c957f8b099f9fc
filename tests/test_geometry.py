"""jaxps.geometry: the SPEC §1 conventions, round trips, and finite gradients at the pole."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_grad_matches_fd_batched, unit_normals
from hypothesis import given, settings

from jaxps import geometry as g

pytestmark = pytest.mark.usefixtures("strict_promotion")


def test_unit_from_angles_values_and_shapes(dtype):
    v = g.unit_from_angles(jnp.asarray(np.pi / 2, dtype), np.pi / 2)
    np.testing.assert_allclose(v, [0.0, 1.0, 0.0], atol=1e-7)
    assert v.dtype == dtype
    assert g.unit_from_angles(0.0, 0.0).shape == (3,)
    # theta and phi broadcast: (4, 1) x (5,) -> (4, 5, 3)
    u = g.unit_from_angles(jnp.zeros((4, 1)), jnp.zeros(5))
    assert u.shape == (4, 5, 3)
    np.testing.assert_allclose(u[..., 2], 1.0)


@settings(max_examples=50, deadline=None)
@given(unit_normals(max_zenith_deg=89.0))
def test_angles_round_trip(n):
    with jax.enable_x64(True):
        theta, phi = g.angles_from_unit(jnp.asarray(n))
        np.testing.assert_allclose(g.unit_from_angles(theta, phi), n, atol=1e-12)
        # angles_from_unit accepts non-unit vectors
        theta2, phi2 = g.angles_from_unit(3.0 * jnp.asarray(n))
        np.testing.assert_allclose([theta2, phi2], [theta, phi], atol=1e-12)


def test_angles_at_pole_are_zero_with_finite_gradient(x64):
    theta, phi = g.angles_from_unit(jnp.array([0.0, 0.0, 1.0]))
    assert float(theta) == 0.0 and float(phi) == 0.0
    for i in range(2):
        grad = jax.grad(lambda v, i=i: g.angles_from_unit(v)[i])(jnp.array([0.0, 0.0, 1.0]))
        assert np.all(np.isfinite(grad))


def test_y_points_up_against_rows():
    # A surface rising towards the top of the image (z = y, so q = 1) tilts its normal to -y.
    n = g.normal_from_gradient(0.0, 1.0)
    np.testing.assert_allclose(n, [0.0, -1 / np.sqrt(2), 1 / np.sqrt(2)], atol=1e-7)
    n = g.normal_from_gradient(1.0, 0.0)  # rising to the right (with the column index)
    np.testing.assert_allclose(n, [-1 / np.sqrt(2), 0.0, 1 / np.sqrt(2)], atol=1e-7)


def test_gradient_normal_round_trip(x64, rng):
    p, q = rng.normal(size=(2, 7, 5))
    n = g.normal_from_gradient(p, q)
    assert n.shape == (7, 5, 3)
    np.testing.assert_allclose(jnp.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
    p2, q2 = g.gradient_from_normal(n)
    np.testing.assert_allclose(p2, p, atol=1e-12)
    np.testing.assert_allclose(q2, q, atol=1e-12)
    # grazing normals give large but finite slopes
    p3, q3 = g.gradient_from_normal(jnp.array([1.0, 0.0, 0.0]))
    assert np.isfinite(p3) and float(p3) == -1e3 and float(q3) == 0.0


@pytest.mark.parametrize("zen_deg,azi_deg", [(0.0, 0.0), (25.0, 0.0), (50.0, 120.0), (80.0, -45.0)])
def test_specular_direction_halves_the_zenith(x64, zen_deg, azi_deg):
    light = g.unit_from_angles(np.deg2rad(zen_deg), np.deg2rad(azi_deg))
    ns = g.specular_direction(light)
    theta, phi = g.angles_from_unit(ns)
    np.testing.assert_allclose(np.degrees(theta), zen_deg / 2, atol=1e-10)
    if zen_deg > 0:
        np.testing.assert_allclose(np.degrees(phi), azi_deg, atol=1e-10)
    np.testing.assert_allclose(jnp.linalg.norm(ns), 1.0, atol=1e-12)


def test_principal_plane_normal(x64):
    lights = g.unit_from_angles(
        np.deg2rad(jnp.array([10.0, 40.0, 70.0])), jnp.array([0.3, 2.0, -1.0])
    )
    m = g.principal_plane_normal(lights)
    np.testing.assert_allclose(jnp.sum(m * lights, -1), 0.0, atol=1e-12)
    np.testing.assert_allclose(m[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(jnp.linalg.norm(m, axis=-1), 1.0, atol=1e-12)
    # n_s lies in the principal plane
    np.testing.assert_allclose(jnp.sum(m * g.specular_direction(lights), -1), 0.0, atol=1e-12)
    # undefined on the view axis: zero vector, finite gradient
    pole = jnp.array([0.0, 0.0, 1.0])
    np.testing.assert_array_equal(g.principal_plane_normal(pole), 0.0)
    assert np.all(np.isfinite(jax.jit(jax.jacfwd(g.principal_plane_normal))(pole)))


def test_angular_error_is_accurate_for_tiny_angles(x64):
    a = jnp.array([0.0, 0.0, 1.0])
    b = g.unit_from_angles(1e-9, 0.3)
    np.testing.assert_allclose(g.angular_error_deg(a, b), np.degrees(1e-9), rtol=1e-6)
    np.testing.assert_allclose(g.angular_error_deg(a, -a), 180.0)
    np.testing.assert_allclose(
        g.angular_error_deg(jnp.stack([a, a]), b), np.degrees(1e-9), rtol=1e-6
    )


def test_safe_norm_gradient_at_zero():
    grad = jax.grad(g.safe_norm)(jnp.zeros(3))
    np.testing.assert_array_equal(grad, 0.0)
    np.testing.assert_allclose(g.safe_norm(jnp.array([3.0, 4.0])), 5.0)


_specular_jacobian = jax.jit(jax.jacfwd(g.specular_direction))
_specular_batch = jax.jit(jax.vmap(g.specular_direction))


@pytest.mark.parametrize("v", [[0.0, 0.0, 1.0], [0.3, -0.2, 0.9]])
def test_specular_direction_gradient_matches_fd(x64, v):
    v = jnp.asarray(v)
    jac = _specular_jacobian(v)
    for k in range(3):
        assert_grad_matches_fd_batched(lambda x, k=k: _specular_batch(x)[:, k], jac[k], v)


def test_under_jit_and_vmap(dtype):
    f = jax.jit(jax.vmap(lambda t, p: g.angles_from_unit(g.unit_from_angles(t, p))))
    theta = jnp.linspace(0.0, 1.5, 6, dtype=dtype)
    t2, _ = f(theta, jnp.full(6, 0.5, dtype))
    assert t2.dtype == dtype
    np.testing.assert_allclose(t2, theta, atol=1e-6)
