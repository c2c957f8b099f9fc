"""`jaxps.fit._family`: the three forescatter families of ``auto_map`` as one map type."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxps
import jaxps.solver._core as core_module
from jaxps import reflectance as rf
from jaxps.fit._family import (
    ForescatterFamilyLobe,
    as_family_map,
    shared_family_map,
)
from jaxps.fit._params import Packer
from jaxps.solver import _exported

FAMILY_MAPS = {
    "torrance-sparrow": lambda: rf.three_lobed(rf.TorranceSparrowLobe(0.8, 3.1), 0.4, 0.02),
    "trowbridge-reitz": lambda: rf.three_lobed(rf.TrowbridgeReitzLobe(0.7, 0.45), 0.5, 0.0),
    "phong": lambda: rf.three_lobed(rf.PhongLobe(0.9, 12.0), 0.3, 0.01),
}


def _normals_and_tangent(dtype):
    rng = np.random.default_rng(3)
    g = rng.normal(0.0, 0.6, (2, 500))
    n = np.stack([-g[0], -g[1], np.ones(500)]) / np.sqrt(1.0 + (g**2).sum(0))
    t = np.stack([np.ones(500), np.zeros(500), g[0]])  # any field: the map is linear in it
    return jnp.asarray(n, dtype), jnp.asarray(t, dtype)


@pytest.mark.parametrize("name", sorted(FAMILY_MAPS))
def test_shared_map_equals_its_family(name, dtype):
    rmap = FAMILY_MAPS[name]()
    shared = shared_family_map(rmap)
    assert isinstance(shared.lobes[0], ForescatterFamilyLobe)
    lights = jnp.asarray(jaxps.lights.dome(24, max_zenith_deg=60), dtype)
    n, t = _normals_and_tangent(dtype)
    v0, (d0,) = rmap.shading(lights, n, (t,))
    v1, (d1,) = shared.shading(lights, n, (t,))
    assert v1.dtype == dtype
    np.testing.assert_allclose(np.asarray(v1), np.asarray(v0), rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(d1), np.asarray(d0), rtol=0, atol=0)
    # and the gradient with respect to the shape parameter (the fit's Jacobian)
    field = "exponent" if name == "phong" else "roughness"

    g0 = jax.grad(lambda c: jnp.sum(rf.three_lobed(
        type(rmap.lobes[0])(**{"albedo": rmap.lobes[0].albedo, field: c}),
        rmap.lobes[1].albedo, rmap.b).shading(lights, n, ())[0]))(jnp.asarray(
            getattr(rmap.lobes[0], field), dtype))
    g1 = jax.grad(lambda c: jnp.sum(rf.MLobedMap(
        (ForescatterFamilyLobe(shared.lobes[0].albedo, c, shared.lobes[0].family),
         shared.lobes[1]), shared.b).shading(lights, n, ())[0]))(jnp.asarray(
            shared.lobes[0].shape, dtype))
    np.testing.assert_allclose(float(g1), float(g0), rtol=1e-6 if dtype == jnp.float64 else 1e-5)
    # and back: the family's own class with the same values
    back = as_family_map(shared)
    assert type(back.lobes[0]) is type(rmap.lobes[0])
    assert float(getattr(back.lobes[0], field)) == float(getattr(rmap.lobes[0], field))
    assert float(back.lobes[0].albedo) == float(rmap.lobes[0].albedo)


def test_other_maps_are_not_shared():
    assert shared_family_map(rf.Lambertian()) is None
    assert shared_family_map(rf.MLobedMap((rf.NormalLobe(1.0),), 0.0)) is None
    assert as_family_map(rf.tagare_eq12()) == rf.tagare_eq12()


def test_family_lobe_refuses_bad_values():
    with pytest.raises(ValueError, match="family must be 0, 1 or 2"):
        ForescatterFamilyLobe(1.0, 2.0, 3)
    with pytest.raises(ValueError, match="shape must be < 1"):
        ForescatterFamilyLobe(1.0, 2.0, 1)  # Trowbridge-Reitz: 0 < c < 1
    with pytest.raises(ValueError, match="shape must be > 0"):
        ForescatterFamilyLobe(1.0, 0.0, 0)


def test_each_family_keeps_its_transform():
    kinds = {}
    for name, make in FAMILY_MAPS.items():
        p = Packer(shared_family_map(make()))
        kinds[name] = p.kinds[p.names.index("lobe_terms[0].shape")]
        assert "lobe_terms[0].family" not in p.names  # an integer: never fitted
    assert kinds == {"torrance-sparrow": "log", "trowbridge-reitz": "sigmoid", "phong": "log"}
    # ... and their outer Jacobians, taken in the natural values, share one compilation.
    packers = [Packer({"rmap": shared_family_map(make())}) for make in FAMILY_MAPS.values()]
    assert len({p.natural_spec() for p in packers}) == 1
    assert len({p.static_spec() for p in packers}) == 2  # the sigmoid's differs


def test_auto_map_compiles_one_solver_for_the_three_families():
    """The three families' robust inner solves trace the solver core once (before: three
    times), and the results carry each family's own map and parameter names."""
    if _exported._cache_dir() is not None:
        pytest.skip("a stored solver may be loaded without tracing it")
    lights = np.asarray(jaxps.lights.dome(12, max_zenith_deg=45))
    s = jaxps.surfaces.sphere(20)
    truth = rf.three_lobed(rf.TorranceSparrowLobe(1.0, 3.0), 0.5, 0.0)
    images = np.asarray(jaxps.render(s.normals, lights, truth, imax=1.0, mask=s.mask))
    jax.clear_caches()
    before = core_module.TRACE_COUNT
    am = jaxps.fit.auto_map(images, lights, mask=s.mask, n_pixels=120)
    assert core_module.TRACE_COUNT - before == 1
    assert am.name == "torrance-sparrow"
    assert float(am.rmap.lobes[0].roughness) == pytest.approx(3.0, rel=0.02)
    for name, cls, field in (("torrance-sparrow", rf.TorranceSparrowLobe, "roughness"),
                             ("trowbridge-reitz", rf.TrowbridgeReitzLobe, "roughness"),
                             ("phong", rf.PhongLobe, "exponent")):
        fit = am.comparison.fits[name]
        assert type(fit.rmap.lobes[0]) is cls
        assert f"rmap.lobe_terms[0].{field}" in fit.report.params
        assert not any("shape" in k for k in fit.report.params)
        assert not any("shape" in k for st in fit.report.extra["starts"] for k in st["params"])
        assert f"lobe_terms[0].{field}" in str(fit.report)


@pytest.mark.parametrize("kwargs, shared", [({}, True), ({"fixed": ["b"]}, False),
                                            ({"transforms": {"b": "log"}}, False)])
def test_auto_map_shares_only_without_named_parameters(monkeypatch, kwargs, shared):
    """``fixed`` / ``transforms`` / ``starts`` name the families' own fields, so with them the
    families are fitted as their own classes."""
    import jaxps.fit._auto as auto_module

    seen = {}

    class Stop(Exception):
        pass

    def capture(images, lights, maps, **kw):
        seen.update(maps)
        raise Stop

    monkeypatch.setattr(auto_module, "compare_models", capture)
    lights = np.asarray(jaxps.lights.dome(6, max_zenith_deg=40))
    with pytest.raises(Stop):
        jaxps.fit.auto_map(np.ones((6, 4, 4), np.float32), lights, **kwargs)
    assert sorted(seen) == sorted(jaxps.fit.AUTO_FAMILIES)
    assert all(isinstance(m.lobes[0], ForescatterFamilyLobe) == shared for m in seen.values())


def test_auto_map_leaves_the_saturated_observations_out():
    """Clipped highlights whose light intensities a loader has divided out are at no common
    level (``saturation="auto"`` cannot find them); given as ``saturation=``, they are left
    out of the fit, which then recovers the family and its roughness. (Measured without the
    argument: the fit picks the Phong family on these images.)"""
    lights = np.asarray(jaxps.lights.dome(12, max_zenith_deg=45))
    s = jaxps.surfaces.sphere(20)
    truth = rf.three_lobed(rf.TorranceSparrowLobe(1.0, 3.0), 0.5, 0.0)
    images = np.asarray(jaxps.render(s.normals, lights, truth, imax=1.0, mask=s.mask))
    gain = np.random.default_rng(0).uniform(0.7, 1.3, len(lights)).astype(np.float32)
    raw = images * gain[:, None, None]
    ceiling = 0.8 * images.max()
    saturated = raw >= ceiling
    assert 0.02 < saturated.mean() < 0.04
    loaded = np.minimum(raw, ceiling) / gain[:, None, None]  # as a loader returns them
    am = jaxps.fit.auto_map(loaded, lights, mask=s.mask, n_pixels=120, saturation=saturated)
    assert am.name == "torrance-sparrow"
    assert float(am.rmap.lobes[0].roughness) == pytest.approx(3.0, rel=0.02)


def test_auto_map_chooses_the_family_that_explains_the_most_observations(monkeypatch):
    """Step 3 chooses by the consensus score, not by the BIC table's order: with the
    table's rows reversed (a robust fit's BIC counts each family's own inliers), the
    Torrance–Sparrow map of the render is still chosen, as the one whose solution leaves
    the fewest observations unexplained."""
    import jaxps.fit._auto as auto_module

    real = auto_module.compare_models

    def reversed_rows(*args, **kwargs):
        cmp = real(*args, **kwargs)
        return dataclasses.replace(cmp, rows=cmp.rows[::-1])

    monkeypatch.setattr(auto_module, "compare_models", reversed_rows)
    lights = np.asarray(jaxps.lights.dome(12, max_zenith_deg=45))
    s = jaxps.surfaces.sphere(20)
    truth = rf.three_lobed(rf.TorranceSparrowLobe(1.0, 3.0), 0.5, 0.0)
    images = np.asarray(jaxps.render(s.normals, lights, truth, imax=1.0, mask=s.mask))
    am = jaxps.fit.auto_map(images, lights, mask=s.mask, n_pixels=120)
    assert am.comparison.rows[0]["name"] != "torrance-sparrow"
    assert am.name == "torrance-sparrow" == min(am.consensus, key=am.consensus.get)
    assert sorted(am.consensus) == sorted(jaxps.fit.AUTO_FAMILIES)
    assert all(v >= 0 for v in am.consensus.values())
    assert am.consensus["torrance-sparrow"] < 0.5 * min(
        v for k, v in am.consensus.items() if k != "torrance-sparrow")


@pytest.mark.parametrize("bad", [np.zeros((6, 4, 4)), np.zeros((6, 4), bool)])
def test_auto_map_refuses_a_saturation_mask_of_another_shape_or_type(bad):
    lights = np.asarray(jaxps.lights.dome(6, max_zenith_deg=40))
    with pytest.raises(ValueError, match="saturation must be a bool array of the images' shape"):
        jaxps.fit.auto_map(np.ones((6, 4, 4), np.float32), lights, saturation=bad)


def test_auto_map_finds_a_surface_matte_in_places(monkeypatch):
    """Shiny on the left half, matte on the right: the first fit's diffuse part explains
    the matte pixels clearly better, so the map is refitted on the others and its diffuse
    part is offered per pixel (`jaxps.solve_models`); on the single-material sphere of
    the test above nothing is offered. The refit's inner solves have the first fit's chunk
    (one compilation; a chunk of the masked count cost ~10 s cold)."""
    import jaxps.fit._joint as joint_module

    chunks = set()
    solve = joint_module.solve

    def spy(*args, **kwargs):
        chunks.add(kwargs.get("chunk_size"))
        return solve(*args, **kwargs)

    monkeypatch.setattr(joint_module, "solve", spy)
    lights = np.asarray(jaxps.lights.dome(12, max_zenith_deg=45))
    s = jaxps.surfaces.sphere(20)
    truth = rf.three_lobed(rf.TorranceSparrowLobe(1.0, 3.0), 0.5, 0.0)
    left = np.arange(20)[None, :] * np.ones((20, 1)) < 10
    images = np.where(
        left[None], np.asarray(jaxps.render(s.normals, lights, truth, imax=1.0, mask=s.mask)),
        np.asarray(jaxps.render(s.normals, lights, truth.diffuse_part(), imax=1.0,
                                mask=s.mask)))
    am = jaxps.fit.auto_map(images, lights, mask=s.mask, n_pixels=120)
    assert am.diffuse_fraction > jaxps.fit._auto.MIXED_FRACTION
    assert len(am.alternatives) == 1
    assert am.fit_mask is not None and 0.2 < am.fit_mask.mean() < 0.8  # refitted on a part
    assert chunks == {128}
    assert float(am.alternatives[0].lobes[0].albedo) == 0.0
    res = jaxps.solve_models(images, lights, (am.rmap, *am.alternatives), mask=s.mask,
                             robust=True)
    err = np.asarray(jaxps.geometry.angular_error_deg(res.normals, s.normals))[s.mask]
    alone = jaxps.solve(images, lights, am.rmap, mask=s.mask, robust=True)
    err_alone = np.asarray(jaxps.geometry.angular_error_deg(alone.normals, s.normals))[s.mask]
    assert np.mean(err) < 0.2 * np.mean(err_alone)
    assert np.max(err) < 0.5
    single = np.asarray(jaxps.render(s.normals, lights, truth, imax=1.0, mask=s.mask))
    am1 = jaxps.fit.auto_map(single, lights, mask=s.mask, n_pixels=120)
    assert am1.alternatives == () and am1.diffuse_fraction < jaxps.fit._auto.MIXED_FRACTION
