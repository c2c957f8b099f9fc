"""One map per colour channel, one normal per pixel (`jaxps.colour.solve_channels`)."""

from __future__ import annotations

import numpy as np
import pytest

import jaxps
import jaxps.reflectance as rf
from jaxps import Status
from jaxps.colour import solve_channels

#: Diffuse weights per channel under a white highlight (a dielectric: rho_norm coloured,
#: rho_fsc the same in every channel).
DIFFUSE = (0.5, 0.3, 0.12)


@pytest.fixture(scope="module")
def colour_scene():
    s = jaxps.surfaces.sphere(24)
    lights = np.asarray(jaxps.lights.ring(8, 40.0))
    maps = [rf.tagare_eq12(rho_norm=d) for d in DIFFUSE]
    imax = 0.8
    images = np.stack([np.asarray(jaxps.render(s.normals, lights, m, imax=imax, mask=s.mask))
                       for m in maps], axis=-1)  # (K, H, W, 3)
    return s, lights, maps, images


def _errors(normals, truth, where):
    err = np.asarray(jaxps.geometry.angular_error_deg(np.asarray(normals), truth))
    return err[where]


def test_per_channel_maps_recover_the_normals(colour_scene):
    s, lights, maps, images = colour_scene
    res = solve_channels(images, lights, maps, mask=s.mask)
    assert res.normals.shape == s.normals.shape and res.imax.shape == s.mask.shape + (3,)
    ok = res.ok & s.mask
    assert ok.sum() >= 0.95 * s.mask.sum()
    assert np.max(_errors(res.normals, s.normals, ok)) < 0.01
    # Every channel's I_max is the render's (the maps carry the colour).
    np.testing.assert_allclose(res.imax[ok], 0.8, rtol=1e-3)
    # The grey recipe with one map cannot explain the three channels: its normals are off
    # (the blend of the channels is not any one channel's map).
    grey = jaxps.solve(jaxps.io.to_grey(images), lights, maps[0], mask=s.mask)
    grey_err = _errors(grey.normals, s.normals, s.mask & (np.linalg.norm(
        np.asarray(grey.normals), axis=-1) > 0))
    assert np.mean(grey_err) > 20 * np.mean(_errors(res.normals, s.normals, ok))
    assert res.summary().get("CONVERGED", 0) == int(res.ok.sum())


def test_a_saturation_mask_gives_each_channel_its_slice(colour_scene):
    s, lights, maps, images = colour_scene
    gain = np.linspace(0.8, 1.2, len(lights))[:, None, None, None]
    level = 0.7 * float(images[..., 0].max())  # the red channel clipped, then divided
    clipped = images.copy()
    clipped[..., 0] = np.minimum(images[..., 0] * gain[..., 0], level) / gain[..., 0]
    flagged = np.zeros(images.shape, bool)
    flagged[..., 0] = images[..., 0] * gain[..., 0] >= level
    plain = solve_channels(clipped, lights, maps, mask=s.mask)
    res = solve_channels(clipped, lights, maps, mask=s.mask, saturation=flagged)
    red, red_plain = res.channels[0], plain.channels[0]
    n_used = np.asarray(red.n_used)
    assert int(np.asarray(red.ok).sum()) == int(np.sum(s.mask & (n_used >= 4))) > \
        int(np.asarray(red_plain.ok).sum())
    assert np.max(_errors(red.normals, s.normals, np.asarray(red.ok))) < 0.01
    for j in (1, 2):  # the other channels are not touched
        assert np.array_equal(np.asarray(res.channels[j].status),
                              np.asarray(plain.channels[j].status))


def test_a_single_map_is_used_for_every_channel(colour_scene):
    s, lights, maps, images = colour_scene
    same = np.repeat(images[..., :1], 3, axis=-1)
    res = solve_channels(same, lights, maps[0], mask=s.mask)
    ok = res.ok & s.mask
    assert ok.sum() >= 0.95 * s.mask.sum()
    assert np.max(_errors(res.normals, s.normals, ok)) < 0.01
    assert np.nanmax(res.channel_angle_deg[ok]) < 1e-3


def _fake(normals, std, status, imax=1.0):
    n = np.asarray(normals, np.float32)
    shape = n.shape[:-1]
    status = np.broadcast_to(np.asarray(status, np.int8), shape)
    return jaxps.SolveResult(
        normals=n, imax=np.full(shape, imax, np.float32), ok=status == int(Status.CONVERGED),
        status=status, residual=np.zeros(shape, np.float32), n_used=np.full(shape, 8),
        iterations=np.ones(shape, np.int32),
        normal_std_deg=np.broadcast_to(np.asarray(std, np.float32), shape),
        imax_std=np.zeros(shape, np.float32), identifiability=np.ones(shape, np.float32),
        restarted=np.zeros(shape, bool))


def _tilted(deg):
    t = np.radians(deg)
    return np.array([np.sin(t), 0.0, np.cos(t)])


def test_combination_rule(monkeypatch):
    """Inverse-variance weights; disagreeing ok channels make POOR_FIT; no ok channel: the
    brightest channel's status and normal."""
    import jaxps.colour as colour

    pixels = {  # per channel: (normal, std_deg, status, imax) of 4 pixels
        0: [(_tilted(10.0), 0.1, 0, 1.0), (_tilted(10.0), 0.1, 0, 1.0),
            (_tilted(10.0), 0.1, 8, 1.0), (_tilted(10.0), 0.1, 8, 0.2)],
        1: [(_tilted(10.1), 0.2, 0, 1.0), (_tilted(12.0), 0.1, 0, 1.0),
            (_tilted(30.0), 0.1, 8, 2.0), (_tilted(30.0), 0.1, 1, 2.0)],
    }
    results = []
    for c in (0, 1):
        rows = pixels[c]
        results.append(_fake(np.stack([r[0] for r in rows]), [r[1] for r in rows],
                             [r[2] for r in rows], imax=1.0))
        results[-1] = results[-1].__class__(**{**{f: getattr(results[-1], f) for f in (
            "normals", "ok", "status", "residual", "n_used", "iterations", "normal_std_deg",
            "imax_std", "identifiability", "restarted")},
            "imax": np.array([r[3] for r in rows], np.float32)})
    it = iter(results)
    monkeypatch.setattr(colour, "solve", lambda *a, **k: next(it))
    res = solve_channels(np.ones((3, 4, 2), np.float32), np.eye(3), rf.Lambertian())
    # pixel 0: weights 1/0.1² : 1/0.2² = 4 : 1 -> 10.02°, agreeing: ok
    zen = np.degrees(np.arctan2(res.normals[:, 0], res.normals[:, 2]))
    assert res.status[0] == Status.CONVERGED and abs(zen[0] - 10.02) < 1e-3
    assert abs(res.normal_std_deg[0] - 1 / np.sqrt(100 + 25)) < 1e-5
    # pixel 1: two ok channels 2° apart with std 0.1°: POOR_FIT, normal the weighted mean
    assert res.status[1] == Status.POOR_FIT and abs(zen[1] - 11.0) < 1e-3
    # pixels 2, 3: no ok channel: the brightest channel (1) decides
    assert res.status[2] == Status.POOR_FIT and abs(zen[2] - 30.0) < 1e-3
    assert res.status[3] == Status.MAX_STEPS and abs(zen[3] - 30.0) < 1e-3
    np.testing.assert_allclose(res.imax[3], [0.2, 2.0])


@pytest.mark.parametrize("images, maps, match", [
    (np.ones((3, 4)), rf.Lambertian(), "channels last"),
    (np.ones((3, 4, 4, 3)), [rf.Lambertian()] * 2, "2 maps for 3 channels"),
])
def test_bad_input(images, maps, match):
    with pytest.raises(ValueError, match=match):
        solve_channels(images, np.eye(3), maps)


def test_bad_option():
    with pytest.raises(ValueError, match="agree_sigmas must be a positive"):
        solve_channels(np.ones((3, 4, 3)), np.eye(3), rf.Lambertian(), agree_sigmas=0)


def test_auto_map_channels_refits_every_channel_from_the_grey_map():
    """A white Torrance–Sparrow highlight over a coloured diffuse part: the grey fit finds
    the family, and every channel's fit, started from the grey map, recovers that channel's
    diffuse-to-highlight ratio and the roughness, with no new compilation of the solver."""
    from jaxps.solver import _core as core_module

    lights = np.asarray(jaxps.lights.dome(12, max_zenith_deg=45))
    s = jaxps.surfaces.sphere(20)
    # (Weaker diffuse parts leave some of the 12-light normals non-unique under this sharp
    # lobe: at 0.12 the inner solves miss some at the true map itself, and the fit stops at
    # 0.13 from any start.)
    diffuse = (0.5, 0.35, 0.2)
    maps = [rf.three_lobed(rf.TorranceSparrowLobe(1.0, 3.0), d, 0.0) for d in diffuse]
    images = np.stack([np.asarray(jaxps.render(s.normals, lights, m, imax=1.0, mask=s.mask))
                       for m in maps], axis=-1)
    traced = core_module.TRACE_COUNT
    cm = jaxps.fit.auto_map_channels(images, lights, mask=s.mask, n_pixels=120)
    # At most the grey fit's one trace of the solver (none if an earlier test compiled it):
    # the channels' fits reuse it (as their own families' maps they would trace again).
    assert core_module.TRACE_COUNT - traced <= 1
    assert cm.grey.name == "torrance-sparrow" and cm.alternatives == ((), (), ())
    for m, d in zip(cm.rmaps, diffuse):
        assert type(m.lobes[0]) is rf.TorranceSparrowLobe
        assert float(m.lobes[0].roughness) == pytest.approx(3.0, rel=0.02)
        assert float(m.lobes[1].albedo) / float(m.lobes[0].albedo) == pytest.approx(d, rel=0.02)
    res = solve_channels(images, lights, list(cm.rmaps), mask=s.mask, robust=True,
                         alternatives=cm.alternatives)
    ok = res.ok & s.mask
    assert ok.sum() >= 0.95 * s.mask.sum()
    assert np.max(_errors(res.normals, s.normals, ok)) < 0.05


def test_solve_channels_chooses_among_a_channels_alternatives(colour_scene):
    """``alternatives``: a channel solved with `jaxps.solve_models` (here a wrong first map
    and the true one offered: the pixels the wrong map cannot explain take the true one)."""
    s, lights, maps, images = colour_scene
    wrong = rf.Lambertian()
    res = solve_channels(images, lights, [wrong] * 3, mask=s.mask,
                         alternatives=[(m,) for m in maps])
    for r in res.channels:
        assert np.mean(np.asarray(r.model)[s.mask & np.asarray(r.ok)] == 1) > 0.8
    ok = res.ok & s.mask
    assert ok.sum() >= 0.9 * s.mask.sum()
    err = _errors(res.normals, s.normals, ok)
    assert np.mean(err) < 0.02 and np.max(err) < 0.2  # (a few pixels keep the Lambertian: 0.11°)
    alone = solve_channels(images, lights, [wrong] * 3, mask=s.mask)
    assert np.mean(_errors(alone.normals, s.normals, s.mask)) > 10 * np.mean(
        _errors(res.normals, s.normals, s.mask))
    with pytest.raises(ValueError, match="alternatives for 2 channels"):
        solve_channels(images, lights, maps, alternatives=[(), ()])
    with pytest.raises(ValueError, match="channels last"):
        jaxps.fit.auto_map_channels(images[:, 0, :, 0], lights)  # (K, N): no channels
