"""What ``ok`` means, and hostile input: the corpus of the reliability issue.

Every case gives a clear error or a per-pixel status, never a crash, a NaN or a wrong ``ok``.
The setup of the reproducers: ``s = sphere(24); L = ring(8, 40°); m = eq. (12);
I = render(...)``. All solves here share a handful of compilations (the default options in
float32, eq. 12; the normalized equation; the robust path).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import jaxps
import jaxps.reflectance as rf
from jaxps import Status


@pytest.fixture(scope="module")
def scene():
    s = jaxps.surfaces.sphere(24)
    lights = np.asarray(jaxps.lights.ring(8, 40.0))
    rmap = rf.tagare_eq12()
    images = np.asarray(jaxps.render(s.normals, lights, rmap, imax=1.0, mask=s.mask))
    return s, lights, rmap, images


def _worst_ok_error(res, normals):
    err = np.asarray(jaxps.geometry.angular_error_deg(res.normals, normals))
    ok = np.asarray(res.ok)
    return float(np.max(np.where(ok, err, 0.0))), int(ok.sum())


# --- clear errors for bad options and inputs (no compilation needed) -------------------------

BAD_OPTIONS = [
    (dict(chunk_size=0), "chunk_size must be >= 1"),
    (dict(chunk_size=2.5), "chunk_size must be an integer"),
    (dict(devices="gpu"), "devices must be None, 'all' or a list"),
    (dict(devices=[]), "non-empty list of JAX devices"),
    (dict(max_steps=0), "max_steps must be >= 1"),
    (dict(refine_steps=-1), "refine_steps must be >= 0"),
    (dict(min_lights=2), "min_lights must be >= 3"),
    (dict(min_lights=3.5), "min_lights must be an integer"),
    (dict(shadow_threshold=float("nan")), "shadow_threshold must be a finite number"),
    (dict(shadow_threshold=-1.0), "shadow_threshold must be a finite number"),
    (dict(saturation=-1.0), "saturation must be a finite number"),
    (dict(saturation=0.0), "saturation must be > 0"),
    (dict(saturation="high"), "saturation must be a number, 'auto' or None"),
    (dict(max_rotation=0.0), "max_rotation must be > 0"),
    (dict(xtol=0.0), "xtol must be > 0"),
    (dict(noise_std=0.0), "noise_std must be > 0"),
    (dict(noise_std=float("inf")), "noise_std must be finite"),
    (dict(robust_scale=-1.0), "robust_scale must be > 0"),
    (dict(ambiguity_angle_deg=-1.0), "ambiguity_angle_deg must be >= 0"),
    (dict(robust="yes"), "robust must be True or False"),
    (dict(robust_threshold=0.5), "robust_threshold"),
    (dict(robust_passes=0), "robust_passes must be an integer >= 1"),
    (dict(robust_scale_from="all"), "robust_scale_from must be 'inliers' or 'usable'"),
    (dict(backend="gpu"), "backend must be one of"),
    (dict(loss="l1"), "loss must be"),
]


@pytest.mark.parametrize("kwargs, message", BAD_OPTIONS, ids=[str(k) for k, _ in BAD_OPTIONS])
def test_bad_options_raise_clear_errors(scene, kwargs, message):
    s, lights, rmap, images = scene
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        jaxps.solve(images, lights, rmap, mask=s.mask, **kwargs)


@pytest.mark.parametrize("mask_of", [
    lambda m: np.where(m, 1.0, np.nan),
    lambda m: m.astype(np.float32),
    lambda m: np.where(m, "a", ""),
    lambda m: m.astype(np.int32) * 2,
], ids=["float-nan", "float", "str", "int-2"])
def test_masks_must_be_boolean(scene, mask_of):
    s, lights, rmap, images = scene
    with pytest.raises(ValueError, match="mask must be boolean|integer mask must hold only 0"):
        jaxps.solve(images, lights, rmap, mask=mask_of(s.mask))


def test_integer_01_mask_is_accepted(scene):
    s, lights, rmap, images = scene
    a = jaxps.solve(images, lights, rmap, mask=s.mask.astype(np.uint8))
    assert int(np.sum(np.asarray(a.status) == int(Status.MASKED))) == int((~s.mask).sum())


def test_string_images_are_refused(scene):
    _, lights, rmap, _ = scene
    with pytest.raises(ValueError, match="numeric array"):
        jaxps.solve(np.full((8, 4), "x"), lights, rmap)


def test_empty_pixel_axis_gives_an_empty_result(scene):
    _, lights, rmap, _ = scene
    res = jaxps.solve(np.zeros((8, 0), np.float32), lights, rmap)
    assert res.normals.shape == (0, 3) and res.status.shape == (0,)


def _plane_rig(offset):
    t = np.deg2rad(np.linspace(-50.0, 50.0, 8))
    lights = np.stack([np.sin(t), np.zeros(8), np.cos(t)], axis=1)
    lights[3, 1] = offset
    return lights / np.linalg.norm(lights, axis=1, keepdims=True)


@pytest.mark.parametrize("offset, kind", [(0.0, "coplanar"), (0.02, "nearly coplanar")])
def test_coplanar_rigs_are_refused_naming_the_rows(scene, offset, kind):
    lights = _plane_rig(offset)
    images = np.ones((8, 10), np.float32)
    with pytest.raises(ValueError, match=kind) as info:
        jaxps.solve(images, lights, rf.tagare_eq12())
    if offset:
        assert "row 3" in str(info.value)


@pytest.mark.parametrize("fn", ["calibrate", "joint"])
def test_fit_refuses_a_map_name(scene, fn):
    s, lights, _, images = scene
    args = (images, lights, s.normals) if fn == "calibrate" else (images, lights)
    with pytest.raises(TypeError, match=r"by_name\('eq12'\)"):
        getattr(jaxps.fit, fn)(*args, rmap0="eq12")


# --- ok means right ------------------------------------------------------------------------


def test_clean_data_all_ok(scene):
    s, lights, rmap, images = scene
    res = jaxps.solve(images, lights, rmap, mask=s.mask)
    worst, n_ok = _worst_ok_error(res, s.normals)
    assert n_ok == int(s.mask.sum()) and worst < 0.01


def _wrong_light(lights):
    out = lights.copy()
    out[0] = np.asarray(jaxps.lights.from_angles(40.0, [60.0]))[0]
    return out


CORRUPTIONS = {
    "clipped at 0.3": lambda I, L: (np.minimum(I, 0.3), L, {}),
    "wrong light row": lambda I, L: (I, _wrong_light(L), {}),
    "wrong imax": lambda I, L: (I, L, {"imax": 2.0}),
    "uint8 with imax=1": lambda I, L: (
        np.round(np.clip(I, 0, 1) * 255).astype(np.uint8), L, {"imax": 1.0}),
    "one image scaled x3": lambda I, L: (I * np.array([3.0] + [1.0] * 7)[:, None, None], L, {}),
}


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_no_wrong_pixel_is_ok(scene, case):
    """Data the map cannot explain: wrong pixels are POOR_FIT (or another non-ok status),
    never ok."""
    s, lights, rmap, images = scene
    I, L, kw = CORRUPTIONS[case](images, lights)
    res = jaxps.solve(I, L, rmap, mask=s.mask, **kw)
    worst, _ = _worst_ok_error(res, s.normals)
    assert worst < 1.0, (case, worst, res.summary())
    assert np.all(np.isfinite(np.asarray(res.normals)))


@pytest.mark.parametrize("robust", [False, True], ids=["plain", "robust"])
def test_noisy_rim_pixels_are_ok_only_where_right(scene, robust):
    """1 % noise, 4 noise draws: at the sphere's rim most of the ring's lights are shadowed,
    and a wrong normal that puts dark observations in the light (with a lower I_max) fits
    the lit ones within the noise. The safeguard's consensus over the dark observations
    finds the right one (before: 1 % (plain) and 5.6 % (robust) of the ok pixels were more
    than 10° wrong, the worst 51°)."""
    s, lights, rmap, images = scene
    errors = []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        noisy = np.maximum(images + 0.01 * rng.standard_normal(images.shape) * s.mask, 0.0)
        res = jaxps.solve(noisy.astype(np.float32), lights, rmap, mask=s.mask, robust=robust)
        err = np.asarray(jaxps.geometry.angular_error_deg(res.normals, s.normals))
        errors.append(err[np.asarray(res.ok)])
    errors = np.concatenate(errors)
    assert errors.size > 0.97 * 4 * s.mask.sum()
    assert np.mean(errors > 10.0) < 3e-3, np.sort(errors)[-8:]
    assert errors.max() < 25.0


def test_clipped_images_are_detected_as_saturated(scene):
    s, lights, rmap, images = scene
    res = jaxps.solve(np.minimum(images, 0.3), lights, rmap, mask=s.mask)
    counts = res.summary()
    assert counts.get("SATURATED", 0) > 0
    worst, n_ok = _worst_ok_error(res, s.normals)
    n_used = np.asarray(res.n_used)
    # every pixel left with at least 4 unclipped observations is ok and right; those left
    # with exactly 3 (no redundancy, K = 8) are AMBIGUOUS, never ok
    assert worst < 0.01 and n_ok == int(np.sum(s.mask & (n_used >= 4))) > 0
    three = s.mask & (n_used == 3)
    assert np.all(np.asarray(res.status)[three] == int(Status.AMBIGUOUS))


def test_a_saturation_mask_drops_clipped_values_that_form_no_plateau(scene):
    # Clipped values divided by per-light intensities (as DiLiGenT's loader does) differ
    # per light, so the plateau rule cannot see them; the mask names them.
    s, lights, rmap, images = scene
    gain = np.linspace(0.8, 1.2, len(lights))[:, None, None].astype(np.float32)
    clipped = np.minimum(images * gain, 0.3) / gain
    flagged = images * gain >= 0.3
    plain = jaxps.solve(clipped, lights, rmap, mask=s.mask)
    res = jaxps.solve(clipped, lights, rmap, mask=s.mask, saturation=flagged)
    ref = jaxps.solve(np.where(flagged, 0.0, images), lights, rmap, mask=s.mask)
    worst, n_ok = _worst_ok_error(res, s.normals)
    worst_plain, n_ok_plain = _worst_ok_error(plain, s.normals)
    # the mask: every pixel left with redundant unclipped observations is ok and right; the
    # clipped values count as lit (SATURATED, not TOO_FEW_LIGHTS, where too few remain), and
    # not as dark ones (zeroed, they contradict the model: most pixels then fail)
    n_used = np.asarray(res.n_used)
    assert worst < 0.01 and n_ok == int(np.sum(s.mask & (n_used >= 4))) > n_ok_plain
    assert n_ok > 10 * int(np.asarray(ref.ok).sum())
    assert res.summary().get("SATURATED", 0) > 0 and "SATURATED" not in plain.summary()
    assert np.array_equal(n_used, np.asarray(ref.n_used))
    assert worst_plain > 0.01 or n_ok_plain < n_ok
    with pytest.raises(ValueError, match="saturation mask must have the images' shape"):
        jaxps.solve(clipped, lights, rmap, saturation=flagged[:, :3])
    with pytest.raises(ValueError, match="bool array"):
        jaxps.solve(clipped, lights, rmap, saturation=flagged.astype(np.float32))


def test_load_diligent_finds_saturation_before_dividing_the_intensities(tmp_path):
    import jaxps.io as jio

    rng = np.random.default_rng(0)
    k = 6
    raw = rng.uniform(0.05, 0.9, (k, 5, 7, 3)).astype(np.float32)
    raw[:, :2, :, 0] = 1.0  # the red channel clipped at full scale in two rows
    inten = rng.uniform(0.5, 2.0, (k, 3))
    lights = np.asarray(jaxps.lights.ring(k, 30.0))
    jio.write_diligent(tmp_path, raw, lights, intensities=inten, bit_depth=16)
    ds = jio.load_diligent(tmp_path)
    assert ds.saturated.shape == raw.shape
    assert np.array_equal(ds.saturated, raw >= 1.0)
    # after the division the clipped values differ per light: no plateau left to find
    assert len(np.unique(ds.images[ds.saturated])) == k
    grey = jio.load_diligent(tmp_path, grey=True)
    assert np.array_equal(grey.saturated, (raw >= 1.0).any(axis=-1))
    clean = rng.uniform(0.05, 0.9, raw.shape).astype(np.float32)  # nothing clipped
    jio.write_diligent(tmp_path / "clean", clean, lights, intensities=inten, bit_depth=16)
    assert jio.load_diligent(tmp_path / "clean").saturated is None


def test_poor_fit_has_a_message():
    assert "residual is far above" in Status.POOR_FIT.message


@pytest.mark.parametrize("bad", ["nan", "inf", "negative"])
def test_invalid_observations_are_flagged(scene, bad):
    s, lights, rmap, images = scene
    I = images.copy()
    r, c = np.argwhere(s.mask)[5]
    I[2, r, c] = {"nan": np.nan, "inf": np.inf, "negative": -0.5}[bad]
    res = jaxps.solve(I, lights, rmap, mask=s.mask)
    assert int(res.status[r, c]) == int(Status.INVALID_INPUT)
    assert int(res.summary()["INVALID_INPUT"]) == 1


@pytest.mark.parametrize("scale", [1e-30, 1e-20, 1e-10, 1e10, 1e20, 1e30])
def test_any_intensity_scale_gives_the_same_normals(scene, scale):
    s, lights, rmap, images = scene
    ref = jaxps.solve(images, lights, rmap, mask=s.mask)
    res = jaxps.solve((images.astype(np.float64) * scale).astype(np.float32), lights, rmap,
                      mask=s.mask)
    assert np.array_equal(np.asarray(res.status), np.asarray(ref.status))
    err = np.asarray(jaxps.geometry.angular_error_deg(res.normals, ref.normals))[s.mask]
    assert np.max(err) < 1e-3
    rel = np.asarray(res.imax)[s.mask] / (scale * np.asarray(ref.imax)[s.mask])
    np.testing.assert_allclose(rel, 1.0, rtol=1e-4)
    assert np.all(np.isfinite(np.asarray(res.residual)))


def test_largest_float32_intensities_never_give_nan(scene):
    s, lights, rmap, images = scene
    with np.errstate(over="ignore"):
        big = (images.astype(np.float64) * 3e38).astype(np.float32)  # some overflow to inf
    res = jaxps.solve(big, lights, rmap, mask=s.mask)
    assert np.all(np.isfinite(np.asarray(res.normals)))
    inf_px = s.mask & ~np.all(np.isfinite(big), axis=0)
    assert np.all(np.asarray(res.status)[inf_px] == int(Status.INVALID_INPUT))
    worst, n_ok = _worst_ok_error(res, s.normals)
    assert n_ok == int((s.mask & ~inf_px).sum()) and worst < 0.01


# --- the property: random rigs, noise-free, no ok pixel more than 1° wrong ------------------

PROPERTY_MAPS = {
    "eq12": rf.tagare_eq12,
    "lambertian": rf.Lambertian,
    "trowbridge-reitz": lambda: rf.MLobedMap(
        (rf.TrowbridgeReitzLobe(1.0, 0.3), rf.NormalLobe(0.5)), 0.02),
}


def _random_rig_check(name, k_range, seeds, n_normals=1500):
    rmap = PROPERTY_MAPS[name]()
    flagged = total = 0
    for seed in seeds:
        rng = np.random.default_rng(1000 + seed)
        k = int(rng.integers(*k_range))
        lights = np.asarray(jaxps.lights.from_angles(rng.uniform(20, 60, k),
                                                     rng.uniform(0, 360, k)))
        zen = np.degrees(np.arccos(rng.uniform(np.cos(np.radians(60.0)), 1.0, n_normals)))
        normals = np.asarray(jaxps.lights.from_angles(zen, rng.uniform(0, 360, n_normals)))
        imax = rng.uniform(0.2, 5.0, n_normals)
        images = (np.asarray(jaxps.render(normals, lights, rmap)) * imax).astype(np.float32)
        res = jaxps.solve(images, lights, rmap)
        worst, n_ok = _worst_ok_error(res, normals)
        assert worst < 1.0, (name, seed, k, worst, res.summary())
        solvable = np.asarray(res.status) != int(Status.TOO_FEW_LIGHTS)
        flagged += int(np.sum(solvable & ~np.asarray(res.ok)))
        total += int(solvable.sum())
    assert flagged < 0.01 * total, (name, flagged, total)


@pytest.mark.parametrize("name", list(PROPERTY_MAPS))
def test_random_rigs_no_ok_pixel_more_than_1_degree_wrong(name):
    """K = 8–12 (one compilation per map); the slow variant adds K = 6, 7."""
    _random_rig_check(name, (8, 13), range(6))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PROPERTY_MAPS))
def test_random_rigs_6_to_12_lights(name):
    _random_rig_check(name, (6, 13), range(12), n_normals=4000)


# --- the robust path keeps good observations --------------------------------------------------


def test_robust_keeps_clean_observations(scene):
    s, lights, rmap, images = scene
    res = jaxps.solve(images, lights, rmap, mask=s.mask, robust=True)
    inl = np.asarray(res.inliers)
    assert inl.shape == (8,) + s.mask.shape
    used = int(np.asarray(res.n_used)[s.mask].sum())
    assert inl[:, s.mask].sum() >= 0.99 * used
    worst, n_ok = _worst_ok_error(res, s.normals)
    assert n_ok == int(s.mask.sum()) and worst < 0.01
    np.testing.assert_array_equal(np.asarray(res.n_inliers), inl.sum(axis=0))


def test_robust_reclassified_pixels_report_their_inliers_fit(scene):
    """The reclassification pass keeps a pixel whose inliers changed at its solution when the
    next Gauss-Newton step is negligible: its residual is then that of the new inliers (the
    cost evaluated under the new weights), with 1 % noise as well."""
    s, lights, rmap, images = scene
    rng = np.random.default_rng(11)
    noisy = np.maximum(images + 0.01 * rng.standard_normal(images.shape) * s.mask, 0.0)
    for data in (images, noisy.astype(np.float32)):
        res = jaxps.solve(data, lights, rmap, mask=s.mask, robust=True)
        inl = np.asarray(res.inliers)
        n = np.asarray(res.normals)
        model = np.asarray(jaxps.render(n, lights, rmap, mask=s.mask))
        e = np.asarray(res.imax) * model - data
        ok = np.asarray(res.ok)
        own = np.sqrt(np.sum(np.where(inl, e * e, 0.0), axis=0) / np.maximum(inl.sum(0), 1))
        np.testing.assert_allclose(np.asarray(res.residual)[ok], own[ok], rtol=2e-2,
                                   atol=1e-6)
        assert ok.sum() >= 0.97 * s.mask.sum()
    worst, n_ok = _worst_ok_error(jaxps.solve(images, lights, rmap, mask=s.mask, robust=True),
                                  s.normals)
    assert n_ok == s.mask.sum() and worst < 0.01


def _corrupted_lambertian_sphere():
    """Lambertian sphere, 20 lights, cast-shadow-like dark and highlight-like bright outliers
    on 15 % of the lit observations: ``(surface, lights, map, images, corrupted (K, H, W))``."""
    s = jaxps.surfaces.sphere(32)
    lights = np.asarray(jaxps.lights.from_angles(np.tile([20.0, 35.0, 50.0, 30.0], 5),
                                                 np.linspace(0, 360, 20, endpoint=False)))
    rmap = rf.Lambertian()
    clean = np.asarray(jaxps.render(s.normals, lights, rmap, imax=1.0, mask=s.mask))
    rng = np.random.default_rng(3)
    lit = clean > 0.05
    hit = lit & (rng.random(clean.shape) < 0.15)
    dark = hit & (rng.random(clean.shape) < 0.5)
    images = np.where(dark, 0.1 * clean, np.where(hit, clean + 0.5, clean)).astype(np.float32)
    return s, lights, rmap, images, hit


def test_robust_rejects_shadows_and_highlights():
    """Lambertian sphere, 20 lights, with cast-shadow-like dark and highlight-like bright
    outliers on 15 % of the observations: the robust path recovers the normals and marks
    the corrupted observations as outliers."""
    s, lights, rmap, images, hit = _corrupted_lambertian_sphere()
    plain = jaxps.solve(images, lights, rmap, mask=s.mask)
    robust = jaxps.solve(images, lights, rmap, mask=s.mask, robust=True)
    e_plain = np.asarray(jaxps.geometry.angular_error_deg(plain.normals, s.normals))[s.mask]
    e_rob = np.asarray(jaxps.geometry.angular_error_deg(robust.normals, s.normals))[s.mask]
    assert np.mean(e_plain) > 2.0
    assert np.median(e_rob) < 0.01 and np.mean(e_rob) < 0.5
    inl = np.asarray(robust.inliers)
    caught = np.sum(~inl & hit & s.mask) / np.sum(hit & s.mask)
    assert caught > 0.95
    worst, _ = _worst_ok_error(robust, s.normals)
    assert worst < 1.0


def test_robust_scale_from_the_inliers_trims_a_broad_highlight():
    """A Lambertian map on a sphere with a broad Cook-Torrance highlight (m = 0.15, F0 =
    0.5, k_s = 2; 11 % of the observations above the diffuse part): the reclassification's
    robust scale comes from the current inliers, so the highlight no longer inflates it
    and is trimmed away over the passes (measured: mean error 0.79°, a third of the
    highlight observations kept; with the MAD over every usable observation and two
    passes, 1.19° and 43 %). The ok pixels stay exact."""
    s = jaxps.surfaces.sphere(40)
    lights = np.asarray(jaxps.lights.from_angles(np.tile([10.0, 20.0, 30.0, 40.0, 50.0], 8),
                                                 np.linspace(0, 360, 40, endpoint=False)))
    ct = rf.CookTorrance(k_d=1.0, k_s=2.0, roughness=0.15, f0=0.5)
    images = np.asarray(jaxps.render(s.normals, lights, ct, imax=0.5, mask=s.mask),
                        np.float32)
    res = jaxps.solve(images, lights, rf.Lambertian(), mask=s.mask, robust=True)
    err = np.asarray(jaxps.geometry.angular_error_deg(res.normals, s.normals))[s.mask]
    diffuse = np.asarray(jaxps.render(s.normals, lights, rf.Lambertian(), imax=0.5,
                                      mask=s.mask))
    highlight = (images - diffuse)[:, s.mask] > 0.01
    kept = np.asarray(res.inliers)[:, s.mask] & highlight
    assert err.mean() < 1.0
    assert kept.sum() < 0.38 * highlight.sum()
    ok = np.asarray(res.ok)[s.mask]
    assert ok.mean() > 0.4 and err[ok].max() < 0.05


def test_robust_inliers_are_the_rule_at_the_returned_solution():
    """The reclassification repeats until the inliers settle (at most ``robust_passes``
    times): the MAD rule (its scale from the returned inliers) applied to the residuals at
    the returned normal and I_max gives back the returned inliers at ≥ 99 % of the pixels
    noise-free and ≥ 98 % with 1 % noise (measured: 2 and 13 of the 716 pixels differ, those
    the last pass solved on the inliers that moved; with one pass, the old default: 2 and
    32, with the MAD over every usable observation)."""
    from jaxps.solver._robust import RELATIVE_FLOOR, classify

    s, lights, rmap, images, _ = _corrupted_lambertian_sphere()
    rng = np.random.default_rng(5)
    noisy = np.maximum(images + 0.01 * rng.standard_normal(images.shape) * s.mask, 0.0)
    m = s.mask
    for data, need in ((images, 0.99), (noisy.astype(np.float32), 0.98)):
        res = jaxps.solve(data, lights, rmap, mask=m, robust=True)
        obs = data[:, m]
        usable = obs > 1e-3 * data.max()  # the default shadow threshold; nothing saturates
        np.testing.assert_array_equal(usable.sum(axis=0), np.asarray(res.n_used)[m])
        model = np.asarray(jaxps.render(res.normals, lights, rmap, mask=m))[:, m]
        peak = np.where(usable, obs, 0.0).max(axis=0)  # the problem's units: peak 1
        e = (np.asarray(res.imax)[m] * model - obs) / peak
        inl = np.asarray(res.inliers)[:, m]
        rule = np.asarray(classify(jnp.asarray(e), jnp.asarray(usable), 3.0,
                                   jnp.full(e.shape[1], RELATIVE_FLOOR, e.dtype), 4,
                                   scale_from=jnp.asarray(inl)))
        same = np.all(rule == inl, axis=0)
        assert same.mean() >= need, (same.mean(), int((~same).sum()))


def test_model_tolerance_accepts_the_misfit_of_a_calibration_not_a_wrong_map():
    """A 48-light dome whose directions are known to ~0.5° and intensities to 2 % (as real
    calibrations are), eq. (12), 0.3 % noise: with the default ``model_tolerance=0`` the
    residual the calibration leaves fails the noise-only test at about a third of the
    pixels (measured: 72 % ok, the worst ok 1.15°), with 0.01 every pixel is ok and none
    worse; a wrong map (Lambertian, or c = 2 for 2.578) still fails it at most pixels
    (measured 28 % and 25 % ok). A new tolerance does not recompile (a traced value)."""
    from jaxps.solver import _core

    rng = np.random.default_rng(0)
    s = jaxps.surfaces.sphere(32)
    lights = np.asarray(jaxps.lights.dome(48, 50.0))
    rmap = rf.tagare_eq12()
    images = np.asarray(jaxps.render(s.normals, lights, rmap, imax=1.0, mask=s.mask))
    images = np.maximum(images + 0.003 * rng.standard_normal(images.shape), 0.0)
    off = rng.standard_normal(lights.shape) * np.deg2rad(0.35)
    given = lights + off - np.sum(off * lights, 1, keepdims=True) * lights
    given /= np.linalg.norm(given, axis=1, keepdims=True)
    images = (images * (1.0 + 0.02 * rng.standard_normal(len(lights)))[:, None, None])
    images = images.astype(np.float32)

    def ok_and_worst(m, tol):
        res = jaxps.solve(images, given, m, mask=s.mask, model_tolerance=tol)
        ok = np.asarray(res.ok)[s.mask]
        n = np.asarray(res.normals)[s.mask]
        err = np.degrees(np.arccos(np.clip(np.sum(n * s.normals[s.mask], -1), -1, 1)))
        return ok.mean(), err[ok].max()

    ok0, worst0 = ok_and_worst(rmap, 0.0)
    traces = _core.TRACE_COUNT
    ok1, worst1 = ok_and_worst(rmap, 0.01)
    assert _core.TRACE_COUNT == traces
    assert ok0 < 0.85 and ok1 > 0.99, (ok0, ok1)
    assert worst1 < 1.5 and worst1 <= worst0 + 0.2, (worst0, worst1)
    assert ok_and_worst(rf.Lambertian(), 0.01)[0] < 0.5
    assert ok_and_worst(rf.tagare_eq12(c=2.0), 0.01)[0] < 0.5
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="model_tolerance"):
            jaxps.solve(images, given, rmap, mask=s.mask, model_tolerance=bad)


def test_sharp_lobes_under_a_dome_no_ok_pixel_off_by_more_than_0_1_degree():
    """Eq. (12)-style maps with roughness c = 10, 25, 50 under a 96-light dome, noise-free:
    the local minima near the highlights are not reported ok (one compilation: the
    roughness is a traced parameter)."""
    import equinox as eqx
    import jax.numpy as jnp

    lights = np.asarray(jaxps.lights.dome(96, max_zenith_deg=50))
    s = jaxps.surfaces.sphere(48)
    for c in (10.0, 25.0, 50.0):
        rmap = eqx.tree_at(lambda m: m.lobes[0].roughness, rf.tagare_eq12(), jnp.float32(c))
        images = np.asarray(jaxps.render(s.normals, lights, rmap, imax=1.0, mask=s.mask))
        res = jaxps.solve(images.astype(np.float32), lights, rmap, mask=s.mask)
        worst, n_ok = _worst_ok_error(res, s.normals)
        assert worst < 0.1, (c, worst, res.summary())
        assert n_ok > 0.99 * s.mask.sum(), (c, res.summary())


# --- integration and meshes --------------------------------------------------------------------


def test_poisson_dct_refuses_non_finite_gradients():
    p = np.zeros((8, 8), np.float32)
    p[3, 4] = np.nan
    with pytest.raises(ValueError, match="row 3, column 4"):
        jaxps.integrate.poisson_dct(p, np.zeros_like(p))


def test_write_mesh_refuses_an_empty_mesh(tmp_path):
    with pytest.raises(ValueError, match="no valid pixel"):
        jaxps.integrate.write_mesh(tmp_path / "m.ply", np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="no valid pixel"):
        jaxps.integrate.write_mesh(tmp_path / "m.ply", np.zeros((4, 4)), np.zeros((4, 4), bool))
    assert not (tmp_path / "m.ply").exists()


def test_mixed_bit_depths_in_one_folder_warn(tmp_path):
    import jaxps.io as jio

    jio.write_diligent(tmp_path / "a", np.full((3, 6, 6), 0.5, np.float32),
                       np.asarray(jaxps.lights.ring(3, 30.0)), bit_depth=16)
    from jaxps.io._writers import encode_png

    (tmp_path / "a" / "002.png").write_bytes(encode_png(np.full((6, 6), 128, np.uint8)))
    with pytest.warns(jio.MixedFormatWarning, match="mixes sample formats"):
        jio.load_images(sorted((tmp_path / "a").glob("00*.png")))


def test_integrate_refuses_back_facing_normals():
    s = jaxps.surfaces.sphere(16)
    n = np.asarray(s.normals).copy()
    r, c = np.argwhere(s.mask)[10]
    n[r, c, 2] = -0.5
    with pytest.raises(ValueError, match=f"row {r}, column {c}"):
        jaxps.integrate.integrate(n, s.mask)
    n[r, c] = 0.0  # an unsolved pixel: allowed
    z = np.asarray(jaxps.integrate.integrate(n, s.mask))
    assert np.all(np.isfinite(z)) and np.abs(z).max() < 100
