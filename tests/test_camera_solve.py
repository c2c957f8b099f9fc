"""Per-pixel view vectors in the map evaluation, the renderer and the solver (issue 15,
items 1-2): ``shading(..., views=)``, ``render(..., camera=)``, ``solve(..., camera=)``."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxps
import jaxps.reflectance as rf
from jaxps import Camera
from jaxps.geometry import angular_error_deg
from jaxps.reflectance._directions import view_rotation
from jaxps.solver._problem import Problem

#: A 64×64 crop whose principal point lies outside it (column -30, row 100): the view
#: vectors of the sphere's pixels are 5-10° off the optical axis.
SIZE = 64
K_CROP = np.array([[700.0, 0.0, -30.0], [0.0, 700.0, 100.0], [0.0, 0.0, 1.0]])

MAPS = {
    "tagare-eq12": rf.tagare_eq12(),
    "trowbridge-reitz": rf.trowbridge_reitz_three_lobed(),
    "blinn-phong": rf.BlinnPhong(),
    "cook-torrance": rf.CookTorrance(),
    "lambertian": rf.Lambertian(),
    "scaled-zenith": rf.MLobedMap(
        (rf.PhongLobe(1.0, 10.0, rf.ScaledZenithDirection(0.5)), rf.NormalLobe(0.5)), 0.05
    ),
}


@pytest.fixture(scope="module")
def camera():
    return Camera.perspective(K_CROP)


@pytest.fixture(scope="module")
def rig():
    return jaxps.lights.ring(8, 40.0)


@pytest.fixture(scope="module")
def scene():
    sph = jaxps.surfaces.sphere(SIZE)
    return np.asarray(sph.normals), np.asarray(sph.mask)


@eqx.filter_jit
def _shade(rmap, lights, n, t, views=None):
    """``rmap.shading`` with one tangent field, compiled (eager dispatch is slow)."""
    v, (d,) = rmap.shading(lights, n, (t,), views)
    return v, d


def _batch(n_pix=200, seed=0):
    """Random visible normals, tangents and tilted views ``(3, N)``, and 3 lights."""
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(3, n_pix))
    n[2] = np.abs(n[2]) + 0.3
    n /= np.linalg.norm(n, axis=0)
    t = rng.normal(size=(3, n_pix))
    v = np.array([0.06, -0.1, 1.0])[:, None] + 0.04 * rng.normal(size=(3, n_pix))
    v /= np.linalg.norm(v, axis=0)
    lights = np.array([[0.3, 0.2, 0.9], [-0.4, 0.1, 0.8], [0.0, -0.5, 0.8]])
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    f = jnp.float32
    return jnp.asarray(lights, f), jnp.asarray(n, f), jnp.asarray(t, f), jnp.asarray(v, f)


# ------------------------------------------------------------------------------ the map


@pytest.mark.parametrize("name", list(MAPS))
def test_shading_default_view_equals_axis_views(name):
    rmap = MAPS[name]
    lights, n, t, _ = _batch()
    axis = jnp.zeros_like(n).at[2].set(1.0)
    v0, d0 = _shade(rmap, lights, n, t)
    v1, d1 = _shade(rmap, lights, n, t, axis)
    # float32 rounding of the half-way vector, amplified by a sharp lobe's slope (~40 for
    # Trowbridge-Reitz c = 0.3 at its peak)
    np.testing.assert_allclose(np.asarray(v1), np.asarray(v0), rtol=1e-5, atol=1e-5)
    scale = float(jnp.max(jnp.abs(d0))) + 1.0
    np.testing.assert_allclose(np.asarray(d1), np.asarray(d0), rtol=1e-4, atol=1e-5 * scale)


@pytest.mark.parametrize("name", list(MAPS))
def test_shading_with_views_matches_the_pointwise_map(name):
    """The batched (closed-form for m-lobed maps) values and derivatives with per-pixel
    views equal ``rmap(light, n, view)`` and its JVP."""
    rmap = MAPS[name]
    lights, n, t, views = _batch()
    vals, ders = _shade(rmap, lights, n, t, views)

    @eqx.filter_jit
    def pointwise(rmap, lights, n, views, t):
        def point(light, nn, vv, tt):
            return jax.jvp(lambda x: rmap(light, x, vv), (nn,), (tt,))

        return jax.vmap(lambda lt: jax.vmap(
            lambda nn, vv, tt: point(lt, nn, vv, tt), in_axes=(1, 1, 1))(n, views, t))(lights)

    ref, dref = pointwise(rmap, lights, n, views, t)
    np.testing.assert_allclose(np.asarray(vals), np.asarray(ref), rtol=1e-5, atol=1e-5)
    scale = float(jnp.max(jnp.abs(dref))) + 1.0
    np.testing.assert_allclose(np.asarray(ders), np.asarray(dref), rtol=1e-4, atol=1e-5 * scale)
    if name != "lambertian":  # the view matters for every other map here
        assert float(jnp.max(jnp.abs(vals - _shade(rmap, lights, n, t)[0]))) > 1e-3


@pytest.mark.parametrize("name", ["tagare-eq12", "trowbridge-reitz", "cook-torrance"])
def test_gradients_with_views_are_finite(name):
    rmap = MAPS[name]
    lights, n, t, views = _batch()
    # include the axis view and n = n_s exactly (the lobe's peak)
    ns = (lights[0] + views[:, 0]) / jnp.linalg.norm(lights[0] + views[:, 0])
    n = n.at[:, 0].set(ns)
    views = views.at[:, 1].set(jnp.array([0.0, 0.0, 1.0]))

    def loss(m, nn, vv):
        v, (d,) = m.shading(lights, nn, (t,), vv)
        return jnp.sum(v * v) + jnp.sum(d)

    g_map, g_n, g_v = eqx.filter_jit(jax.grad(loss, argnums=(0, 1, 2)))(rmap, n, views)
    for leaf in jax.tree_util.tree_leaves((g_map, g_n, g_v)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(jnp.max(jnp.abs(g_v))) > 0


def test_direction_rules_in_the_view_frame():
    light = jnp.asarray([0.3, 0.2, 0.9]) / jnp.linalg.norm(jnp.asarray([0.3, 0.2, 0.9]))
    view = jnp.asarray([0.05, -0.08, 1.0]) / jnp.linalg.norm(jnp.asarray([0.05, -0.08, 1.0]))
    z = jnp.asarray([0.0, 0.0, 1.0])
    np.testing.assert_allclose(view_rotation(z, view), view, atol=1e-6)
    np.testing.assert_allclose(view_rotation(view_rotation(light, view, True), view), light,
                               atol=1e-6)
    np.testing.assert_allclose(view_rotation(light, z), light, atol=0)
    # half the light's angle from the view is the half-way vector, for any view
    np.testing.assert_allclose(rf.ScaledZenithDirection(0.5)(light, view),
                               rf.SpecularDirection()(light, view), atol=1e-6)
    np.testing.assert_allclose(rf.LightDirection()(light, view), light)
    # a zenith function rule evaluated in the view's frame keeps its angle from the view
    rule = rf.ZenithFunctionDirection(lambda t, p: 0.3 * t, isotropic=True)
    p = rule(light, view)
    ang = lambda a, b: float(jnp.arccos(jnp.clip(jnp.dot(a, b), -1, 1)))  # noqa: E731
    assert abs(ang(p, view) - 0.3 * ang(light, view)) < 1e-5


def test_problem_carries_and_gathers_views():
    lights = jnp.asarray(jaxps.lights.ring(8, 40.0), jnp.float32)
    n = 10
    views = jnp.stack([jnp.linspace(-0.1, 0.1, n), jnp.zeros(n), jnp.ones(n)])
    prob = Problem.build(rf.tagare_eq12(), lights, jnp.ones((8, n)), jnp.ones((8, n)),
                         views=views)
    assert prob.views.shape == (3, n)
    idx = jnp.asarray([7, 2, 5])
    np.testing.assert_array_equal(prob.take(idx).views, views[:, idx])
    assert prob.with_weights(prob.sw).views is prob.views
    assert Problem.build(rf.tagare_eq12(), lights, jnp.ones((8, n)), jnp.ones((8, n))).views \
        is None


# ------------------------------------------------------------------------------- render


def test_render_orthographic_camera_is_exact(scene, rig, camera):
    normals, mask = scene
    rmap = MAPS["tagare-eq12"]
    plain = jaxps.render(normals, rig, rmap, mask=mask)
    for cam in (Camera.orthographic(), Camera.orthographic(0.5, 2.0, (3.0, 4.0))):
        same = jaxps.render(normals, rig, rmap, mask=mask, camera=cam)
        np.testing.assert_array_equal(np.asarray(same), np.asarray(plain))
    persp = jaxps.render(normals, rig, rmap, mask=mask, camera=camera)
    assert float(jnp.max(jnp.abs(persp - plain))) > 0.05
    # per pixel, the map with that pixel's view vector
    views = np.asarray(camera.view_vectors((SIZE, SIZE)))
    r, c = 20, 41
    ref = jax.vmap(lambda lt: rmap(lt, jnp.asarray(normals[r, c]), jnp.asarray(views[r, c])))(
        jnp.asarray(rig, jnp.float32))
    np.testing.assert_allclose(np.asarray(persp[:, r, c]), np.asarray(ref), rtol=1e-6)


def test_camera_argument_checks(scene, rig, camera):
    normals, mask = scene
    rmap = MAPS["tagare-eq12"]
    with pytest.raises(TypeError, match="camera must be a jaxps.Camera"):
        jaxps.render(normals, rig, rmap, mask=mask, camera=K_CROP)
    with pytest.raises(ValueError, match="needs normals of shape"):
        jaxps.render(normals.reshape(-1, 3), rig, rmap, mask=mask.reshape(-1), camera=camera)
    images = np.ones((8, 16), np.float32)
    with pytest.raises(TypeError, match="camera must be a jaxps.Camera"):
        jaxps.solve(images, rig, rmap, camera="perspective")
    with pytest.raises(ValueError, match="needs images of shape"):
        jaxps.solve(images, rig, rmap, camera=camera)


# -------------------------------------------------------------------------------- solve


@pytest.fixture(scope="module")
def perspective_images(scene, rig, camera):
    normals, mask = scene
    return np.asarray(jaxps.render(normals, rig, MAPS["tagare-eq12"], mask=mask, camera=camera))


@pytest.fixture(scope="module")
def perspective_solve(scene, rig, camera, perspective_images):
    normals, mask = scene
    # chunk_size 1024: the masked pixels run in three chunks (views gathered per chunk)
    res = jaxps.solve(perspective_images, rig, MAPS["tagare-eq12"], mask=mask, camera=camera,
                      chunk_size=1024)
    return res, np.asarray(angular_error_deg(res.normals, normals))


def test_view_vectors_of_the_crop_are_several_degrees_off(scene, camera):
    _, mask = scene
    vz = np.asarray(camera.view_vectors((SIZE, SIZE)))[..., 2]
    off = np.degrees(np.arccos(np.clip(vz[mask], -1.0, 1.0)))
    assert off.min() > 4.0 and off.max() < 11.0


def test_perspective_round_trip(scene, perspective_solve):
    _, mask = scene
    res, err = perspective_solve
    ok = np.asarray(res.ok)
    assert np.median(err[mask]) < 0.01
    assert np.mean(ok[mask]) > 0.99
    assert np.all(err[ok] < 0.1)


def test_orthographic_solve_of_perspective_images_is_worse(scene, rig, perspective_images,
                                                           perspective_solve):
    normals, mask = scene
    res = jaxps.solve(perspective_images, rig, MAPS["tagare-eq12"], mask=mask)
    err = np.asarray(angular_error_deg(res.normals, normals))[mask]
    right = np.median(perspective_solve[1][mask])
    print(f"\nperspective images, eq. (12), 64x64 crop: with the camera median {right:.2e} deg; "
          f"orthographic default median {np.median(err):.3f} deg, max {err.max():.2f} deg, "
          f"ok {np.mean(np.asarray(res.ok)[mask]):.1%}")
    assert np.median(err) > 0.1 and np.median(err) > 1000 * right


def _off_centre_scene(size):
    """An eq. (12) sphere of ``size``² under the 8-light ring, rendered by a perspective
    camera whose principal point is off the image centre."""
    cam = jaxps.Camera.perspective(np.array([[300.0, 0, -40.0], [0, 300.0, 80.0], [0, 0, 1]]))
    s = jaxps.surfaces.sphere(size)
    lights = np.asarray(jaxps.lights.ring(8, 40.0))
    rmap = rf.tagare_eq12()
    images = np.asarray(jaxps.render(s.normals, lights, rmap, imax=1.0, mask=s.mask,
                                     camera=cam))
    return cam, s, lights, rmap, images


def test_views_argument_and_joint_fit_under_a_perspective_camera():
    """``views=`` for pixels given as (K, N) (a subsample of an image), and fit.joint with
    views: the roughness of eq. (12) is recovered exactly only with the right views."""
    import equinox as eqx

    cam, s, lights, rmap, images = _off_centre_scene(32)
    views = np.asarray(cam.view_vectors((32, 32)))
    idx = np.flatnonzero(s.mask)
    flat = images.reshape(8, -1)[:, idx]
    res = jaxps.solve(flat, lights, rmap, views=views.reshape(-1, 3)[idx])
    err = np.asarray(jaxps.geometry.angular_error_deg(
        res.normals, np.asarray(s.normals).reshape(-1, 3)[idx]))
    assert np.median(err) < 0.01
    with pytest.raises(ValueError, match="camera= or views="):
        jaxps.solve(images, lights, rmap, camera=cam, views=views)
    start = eqx.tree_at(lambda m: m.lobes[0].roughness, rmap, jnp.float32(1.8))
    fit = jaxps.fit.joint(flat, lights, start, views=views.reshape(-1, 3)[idx], max_steps=15,
                          n_starts=1)
    assert float(fit.rmap.lobes[0].roughness) == pytest.approx(2.578, rel=1e-3)


def test_calibrate_with_views_recovers_the_roughness():
    cam, s, lights, rmap, images = _off_centre_scene(24)
    start = eqx.tree_at(lambda m: m.lobes[0].roughness, rmap, jnp.float32(1.8))
    views = np.asarray(cam.view_vectors((24, 24)))
    fit = jaxps.fit.calibrate(images, lights, s.normals, start, imax=1.0, views=views)
    assert float(fit.rmap.lobes[0].roughness) == pytest.approx(2.578, rel=1e-3)
    ortho = jaxps.fit.calibrate(images, lights, s.normals, start, imax=1.0)
    assert abs(float(ortho.rmap.lobes[0].roughness) - 2.578) > 3e-3
