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


def test_consensus_scores_share_one_compilation_across_sizes_and_chunks(monkeypatch):
    """Images smaller than a scoring chunk are padded to a bucket (1024 · 4ʲ pixels), so
    sizes within one bucket trace the scoring once; chunking and padding leave every score
    as it was."""
    from jaxps.solver import _choose

    assert [_choose._score_size(n) for n in (1, 1024, 1025, 4097, 16384, 10**6)] == \
        [1024, 1024, 4096, 16384, 16384, 16384]
    traced = []

    def profile(x):  # runs when the scoring is traced, not when a compiled call runs
        traced.append(1)
        return jnp.maximum(x, 0.0) ** 8

    rmap = rf.MLobedMap((rf.CustomLobe(1.0, profile), rf.NormalLobe(0.5)), 0.0)
    s = jaxps.surfaces.sphere(30)
    images = np.asarray(jaxps.render(s.normals, LIGHTS, rmap, imax=1.0, mask=s.mask))
    res = jaxps.solve(images, LIGHTS, rmap, mask=s.mask, multistart=False)
    flat = images.reshape(len(LIGHTS), -1)

    def scores(n):
        part = jax.tree_util.tree_map(lambda a: np.asarray(a).reshape(-1, *a.shape[2:])[:n]
                                      if a.ndim >= 2 and a.shape[:2] == (30, 30) else a, res)
        return _choose.consensus_scores(flat[:, :n], LIGHTS, rmap, part, threshold=1e-3,
                                        level=np.inf, sigma=1e-3)

    full = scores(900)
    traced.clear()
    np.testing.assert_array_equal(scores(700), full[:700])
    assert not traced  # 700 and 900 pixels: one bucket, no new trace
    monkeypatch.setattr(_choose, "_SCORE_CHUNK", 256)  # 900 px in four chunks, the last padded
    np.testing.assert_allclose(scores(900), full, rtol=1e-6, atol=1e-7)
    solved = np.isfinite(full)
    assert solved.sum() == s.mask.sum() and np.all(full[solved] < 0.5)
