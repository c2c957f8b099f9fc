"""`jaxps.plotting`: every picture draws, returns its Figure and shows the right thing."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import jaxps  # noqa: E402
from jaxps import plotting as pl  # noqa: E402
from jaxps.surfaces import sphere  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def ball():
    s = sphere(24)
    return np.asarray(s.normals), np.asarray(s.mask), np.asarray(s.depth)


def test_normal_map_colours(ball):
    n, m, _ = ball
    fig = pl.normal_map(n, m)
    assert isinstance(fig, Figure)
    rgb = fig.axes[0].images[0].get_array()
    assert rgb.shape == (24, 24, 3)
    np.testing.assert_allclose(rgb[m], (n[m] + 1) / 2, atol=1e-6)
    assert np.all(rgb[~m] == 1.0)  # background
    # NaN normals are background too, not garbage colours.
    n2 = n.copy()
    n2[12, 12] = np.nan
    rgb2 = pl.normal_map(n2, m).axes[0].images[0].get_array()
    assert np.all(rgb2[12, 12] == 1.0)


def test_error_map_has_colorbar_and_stats():
    err = np.linspace(0.0, 10.0, 100).reshape(10, 10)
    err[0, 0] = np.nan
    fig = pl.error_map(err, vmax=5.0)
    assert len(fig.axes) == 2  # the image and its colour bar
    assert "angular error" in fig.axes[1].get_ylabel()
    im = fig.axes[0].images[0]
    assert im.get_clim() == (0.0, 5.0)
    assert "rms" in fig.axes[0].get_title()
    with pytest.raises(ValueError):
        pl.error_map(np.zeros((3, 3, 3)))


def test_needle_directions():
    """A normal leaning right and up is drawn towards larger columns and smaller rows."""
    n = np.zeros((8, 8, 3))
    n[..., 0] = 0.6  # x right
    n[..., 1] = 0.0
    n[..., 2] = 0.8
    n[4:, :, 1] = 0.6  # lower half also leans up (y up)
    n[4:, :, 0] = 0.0
    fig = pl.needle_diagram(n, step=2)
    segs = fig.axes[0].collections[0].get_segments()
    assert len(segs) == 16
    for s in segs:
        (c0, r0), (c1, r1) = s
        if r0 < 4:
            assert c1 - c0 == pytest.approx(0.6 * 1.8) and r1 == pytest.approx(r0)
        else:
            assert r0 - r1 == pytest.approx(0.6 * 1.8) and c1 == pytest.approx(c0)
    ax = fig.axes[0]
    assert ax.get_ylim()[0] > ax.get_ylim()[1]  # row 0 at the top


def test_needle_diagram_skips_masked_and_invalid(ball):
    n, m, _ = ball
    n = n.copy()
    n[10:14, 10:14] = np.nan
    fig = pl.needle_diagram(n, m, step=1)
    segs = fig.axes[0].collections[0].get_segments()
    assert len(segs) == int(m.sum()) - 16
    with pytest.raises(ValueError):
        pl.needle_diagram(n, m, step=0)


def test_depth_relief(ball):
    _, m, z = ball
    z = np.where(m, z, np.nan)
    fig = pl.depth_relief(z, m)
    rgba = fig.axes[0].images[0].get_array()
    assert rgba.shape == (24, 24, 4)
    assert np.all(rgba[~m, 3] == 0) and np.all(rgba[m, 3] == 1)
    assert np.all(np.isfinite(rgba))
    assert len(fig.axes) == 2
    pl.depth_relief(np.zeros((5, 5)))  # flat: no division by zero


def test_intensity_profile_sums_lobes():
    rmap = jaxps.reflectance.tagare_eq12()
    lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    fig = pl.intensity_profile(rmap, lights, num=181)
    lines = fig.axes[0].get_lines()
    total, fsc, norm = (ln.get_ydata() for ln in lines[:3])
    np.testing.assert_allclose(total, fsc + norm, atol=1e-5)
    t = lines[0].get_xdata()
    # Peak of the eq. (12) profile between the specular direction (12.5°) and the light (25°),
    # value ~1.49 (forescatter 1 + normal lobe 0.5 cos(small)).
    assert 10.0 < t[np.argmax(total)] < 25.0 and 1.4 < total.max() < 1.5
    assert np.all(total[t < -66] == 0)  # self-shadow beyond 90° from the light
    fig = pl.intensity_profile(jaxps.reflectance.Lambertian(), lights, light=1, lobes=False,
                               all_lights=True)
    assert len(fig.axes[0].get_lines()) >= 3
    with pytest.raises(ValueError):
        pl.intensity_profile(rmap, lights, light=3)


def test_jacobian_disc_and_png():
    lights = jaxps.lights.from_angles(30.0, [0.0, 120.0, -120.0])
    fig = pl.jacobian_disc(jaxps.reflectance.Lambertian(), lights, resolution=16)
    assert isinstance(fig, Figure)
    assert "unique" in fig.axes[0].get_title()
    data = pl.figure_png(fig)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"


def test_draw_into_existing_axes(ball):
    n, m, z = ball
    fig, axs = plt.subplots(1, 3)
    assert pl.normal_map(n, m, ax=axs[0]) is fig
    assert pl.needle_diagram(n, m, ax=axs[1]) is fig
    assert pl.depth_relief(z, m, ax=axs[2], colorbar=False) is fig


def test_matplotlib_is_imported_lazily():
    import subprocess
    import sys

    code = ("import sys, jaxps, jaxps.plotting, jaxps.cli; "
            "print('matplotlib' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
