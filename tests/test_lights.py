"""jaxps.lights: constructors and the validation rule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import light_rigs
from hypothesis import given, settings

from jaxps import lights

pytestmark = pytest.mark.usefixtures("strict_promotion")


def test_from_angles_values(x64):
    got = lights.from_angles([0.0, 90.0 - 1e-9, 45.0], [123.0, 0.0, 90.0])
    np.testing.assert_allclose(got[0], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(got[1], [1.0, 0.0, 0.0], atol=1e-10)
    np.testing.assert_allclose(got[2], [0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)
    np.testing.assert_allclose(jnp.linalg.norm(got, axis=-1), 1.0, atol=1e-15)


def test_from_angles_broadcasting():
    assert lights.from_angles(25.0, 0.0).shape == (1, 3)
    assert lights.from_angles(25.0, [0.0, 120.0, -120.0]).shape == (3, 3)
    assert lights.from_angles([10.0, 20.0, 30.0], 0.0).shape == (3, 3)
    # (2, 1) x (3,) -> 6 lights, row-major: zenith outer, azimuth inner
    got = lights.from_angles([[10.0], [20.0]], [0.0, 90.0, 180.0])
    zen, azi = lights.to_angles(got)
    np.testing.assert_allclose(zen, [10, 10, 10, 20, 20, 20], atol=1e-4)
    d_azi = (np.asarray(azi) - [0, 90, 180, 0, 90, 180] + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(d_azi, 0.0, atol=1e-4)


@pytest.mark.parametrize(
    "zen,azi,match",
    [
        (90.0, 0.0, r"zenith must lie in \[0, 90\)"),
        (120.0, 0.0, "zenith must lie"),
        (-5.0, 0.0, "zenith must lie"),
        (float("nan"), 0.0, "finite"),
        (30.0, float("inf"), "finite"),
        ([10.0, 20.0], [0.0, 1.0, 2.0], "do not broadcast"),
    ],
)
def test_from_angles_errors(zen, azi, match):
    with pytest.raises(ValueError, match=match):
        lights.from_angles(zen, azi)


@pytest.mark.parametrize("k", [1, 3, 4, 8])
def test_ring_spacing(x64, k):
    rig = np.asarray(lights.ring(k, 30.0, azimuth0_deg=15.0))
    assert rig.shape == (k, 3)
    zen = np.degrees(np.arccos(rig[:, 2]))
    azi = np.degrees(np.arctan2(rig[:, 1], rig[:, 0]))
    np.testing.assert_allclose(zen, 30.0, atol=1e-10)
    expected = (15.0 + 360.0 * np.arange(k) / k + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(np.cos(np.deg2rad(azi - expected)), 1.0, atol=1e-12)
    if k > 1:
        # equal angular gaps between neighbours
        gaps = np.diff(np.unwrap(np.deg2rad(np.asarray(azi))))
        np.testing.assert_allclose(np.degrees(gaps), 360.0 / k, atol=1e-9)


@pytest.mark.parametrize("k", [0, -1, 2.5])
def test_ring_bad_k(k):
    with pytest.raises(ValueError, match="positive integer"):
        lights.ring(k, 30.0)


@pytest.mark.parametrize("k", [1, 12, 96])
def test_dome_covers_the_cap_evenly(x64, k):
    rig = np.asarray(lights.dome(k, 50.0))
    assert rig.shape == (k, 3)
    np.testing.assert_allclose(np.linalg.norm(rig, axis=1), 1.0, atol=1e-12)
    zen = np.degrees(np.arccos(rig[:, 2]))
    assert zen.max() < 50.0 and zen.min() >= 0.0
    # equal cap area per light: cos θ falls in equal steps of (1 - cos 50°)/k
    step = (1.0 - np.cos(np.deg2rad(50.0))) / k
    np.testing.assert_allclose(-np.diff(rig[:, 2]), step, atol=1e-12)
    if k >= 12:  # spread in azimuth: the mean direction is near the axis
        assert np.linalg.norm(rig[:, :2].mean(axis=0)) < 0.05
    with pytest.raises(ValueError, match="max_zenith_deg"):
        lights.dome(k, 95.0)


def test_validate_passes_and_renormalises(x64):
    rig = lights.from_angles(25.0, [0.0, 120.0, -120.0])
    out = lights.validate(rig)
    np.testing.assert_allclose(out, rig, atol=1e-15)
    # within tolerance: re-normalised exactly
    out = lights.validate(rig * (1 + 5e-4))
    np.testing.assert_allclose(jnp.linalg.norm(out, axis=-1), 1.0, atol=1e-15)
    # a single light (3,) is K = 1
    assert lights.validate(jnp.array([0.0, 0.0, 1.0])).shape == (1, 3)
    # integer input becomes float
    assert jnp.issubdtype(lights.validate(np.array([[0, 0, 1]])).dtype, jnp.floating)


def test_validate_keeps_float32_by_default():
    out = lights.validate(np.array([[0.0, 0.0, 1.0]], dtype=np.float32))
    assert out.dtype == jnp.float32


@pytest.mark.parametrize(
    "bad,kwargs,match",
    [
        (np.zeros((3, 2)), {}, r"shape \(K, 3\)"),
        (np.zeros((2, 3, 3)), {}, r"shape \(K, 3\)"),
        (np.zeros((0, 3)), {}, r"at least 1 light\(s\), got K=0"),
        (np.array([[0.0, 0.0, 1.0]] * 2), {"min_lights": 3}, "three lights"),
        (np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]]), {}, r"rows \[1\] contain NaN"),
        (
            np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]),
            {},
            r"rows \[1\] are not unit.*normalize=True",
        ),
        (np.array([[1.0, 0.0, 0.0]]), {}, r"zenith >= 90 degrees"),
        (np.array([[0.0, 0.0, -1.0]]), {}, r"zenith >= 90"),
        (np.array([[0.0, 0.0, 0.0]]), {"normalize": True}, "zero vectors"),
    ],
)
def test_validate_errors(bad, kwargs, match):
    with pytest.raises(ValueError, match=match):
        lights.validate(bad, **kwargs)


def test_validate_error_uses_name():
    with pytest.raises(ValueError, match="^rig: "):
        lights.validate(np.zeros((1, 3)) + [0, 0, 3], name="rig")


def test_validate_normalize(x64):
    out = lights.validate(np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 1.0]]), normalize=True)
    np.testing.assert_allclose(out, [[0, 0, 1], [np.sqrt(0.5), 0, np.sqrt(0.5)]], atol=1e-15)
    # normalize does not lift the hemisphere rule
    with pytest.raises(ValueError, match="zenith >= 90"):
        lights.validate(np.array([[3.0, 0.0, -0.1]]), normalize=True)


def test_validate_under_jit_checks_shape_only():
    rig = lights.ring(3, 30.0)
    out = jax.jit(lights.validate)(rig)
    np.testing.assert_allclose(out, rig, atol=1e-7)
    with pytest.raises(ValueError, match="shape"):
        jax.jit(lights.validate)(jnp.zeros((3, 2)))


@settings(max_examples=30, deadline=None)
@given(light_rigs(4, 4))
def test_to_angles_round_trip(rig):
    zen, azi = lights.to_angles(jnp.asarray(rig, jnp.float32))
    back = lights.from_angles(np.asarray(zen, float), np.asarray(azi, float))
    np.testing.assert_allclose(back, rig, atol=1e-5)
