"""`jaxps.solve_models`: the per-pixel choice among maps, and `MLobedMap.diffuse_part`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxps
from jaxps import reflectance as rf

LIGHTS = np.asarray(jaxps.lights.dome(12, max_zenith_deg=45))
SHINY = rf.three_lobed(rf.TorranceSparrowLobe(1.0, 3.0), 0.5, 0.0)


def _two_materials():
    """A 20² sphere, shiny (`SHINY`) on its left half and matte (its diffuse part) on the
    right, noise-free."""
    s = jaxps.surfaces.sphere(20)
    left = np.arange(20)[None, :] * np.ones((20, 1)) < 10
    images = np.where(
        left[None], np.asarray(jaxps.render(s.normals, LIGHTS, SHINY, imax=1.0, mask=s.mask)),
        np.asarray(jaxps.render(s.normals, LIGHTS, SHINY.diffuse_part(), imax=1.0, mask=s.mask)))
    return s, left, images


def test_diffuse_part_is_the_normal_lobe_alone_with_the_same_structure():
    rmap = rf.three_lobed(rf.PhongLobe(0.8, 20.0), 0.4, 0.05)
    d = rmap.diffuse_part()
    assert jax.tree_util.tree_structure(d) == jax.tree_util.tree_structure(rmap)
    n = jnp.asarray(jaxps.surfaces.sphere(16).normals).reshape(-1, 3).T
    lights = jnp.asarray(LIGHTS)
    np.testing.assert_allclose(np.asarray(d.shading(lights, n)[0]),
                               0.4 * np.asarray(rf.Lambertian().shading(lights, n)[0]),
                               rtol=1e-6, atol=1e-7)
    assert float(rmap.lobes[0].albedo) == pytest.approx(0.8)  # the original is unchanged


@pytest.mark.parametrize("robust", [False, True])
def test_solve_models_keeps_per_pixel_the_map_that_explains_it(robust):
    """On the shiny half the map's solution is kept (its diffuse part cannot explain the
    highlights), on the matte half the diffuse part's (the map's lobe bends the normal):
    measured, the map alone is more than 0.1° wrong at ~100 pixels (up to 28°)."""
    s, left, images = _two_materials()
    m = s.mask
    alone = jaxps.solve(images, LIGHTS, SHINY, mask=m, robust=robust)
    err_alone = np.asarray(jaxps.geometry.angular_error_deg(alone.normals, s.normals))
    assert (err_alone[m] > 0.1).sum() > 50
    res = jaxps.solve_models(images, LIGHTS, (SHINY, SHINY.diffuse_part()), mask=m,
                             robust=robust)
    err = np.asarray(jaxps.geometry.angular_error_deg(res.normals, s.normals))
    model = np.asarray(res.model)
    assert model.dtype == np.int8
    assert np.all(model[m & left] == 0)
    assert np.mean(model[m & ~left] == 1) > 0.75
    assert err[m].max() < 0.1
    assert err[m & np.asarray(res.ok)].max() < 0.01
    # every field is the chosen map's
    pick = model == 1
    diffuse = jaxps.solve(images, LIGHTS, SHINY.diffuse_part(), mask=m, robust=robust)
    np.testing.assert_array_equal(np.asarray(res.status),
                                  np.where(pick, diffuse.status, alone.status))
    np.testing.assert_array_equal(np.asarray(res.normals),
                                  np.where(pick[..., None], diffuse.normals, alone.normals))
    if robust:
        np.testing.assert_array_equal(np.asarray(res.inliers),
                                      np.where(pick[None], diffuse.inliers, alone.inliers))


def test_solve_models_with_one_map_is_solve():
    s, _, images = _two_materials()
    res = jaxps.solve_models(images, LIGHTS, [SHINY], mask=s.mask)
    ref = jaxps.solve(images, LIGHTS, SHINY, mask=s.mask)
    np.testing.assert_array_equal(np.asarray(res.normals), np.asarray(ref.normals))
    assert np.all(np.asarray(res.model) == 0)


def test_solve_models_reports_one_progress_over_all_solves():
    s, _, images = _two_materials()
    seen = []
    jaxps.solve_models(images, LIGHTS, (SHINY, SHINY.diffuse_part()), mask=s.mask,
                       progress=lambda done, total: seen.append((done, total)))
    totals = {t for _, t in seen}
    assert len(totals) == 1 and seen[-1][0] == seen[-1][1]
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)


@pytest.mark.parametrize("maps, kwargs, error, match", [
    ((), {}, TypeError, "non-empty sequence"),
    ((SHINY, "lambertian"), {}, TypeError, "non-empty sequence"),
    ((SHINY,), {"margin": -1.0}, ValueError, "margin must be a finite number"),
    ((SHINY,), {"distributed": True}, ValueError, "distributed= is not supported"),
])
def test_solve_models_refuses_bad_input(maps, kwargs, error, match):
    with pytest.raises(error, match=match):
        jaxps.solve_models(np.ones((12, 4, 4), np.float32), LIGHTS, maps, **kwargs)
