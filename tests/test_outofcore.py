"""Out-of-core ``jaxps solve``: the banded run equals the in-memory run, file by file.

The banded stack reader (`jaxps.io.open_stack`) against `load_images` for every source
kind, the band writers (`jaxps.io._bandwrite`) against the whole-image writers byte for
byte, the in-place masked Poisson against JAX's, and the command line twice on the same data
(in memory, and with ``--band-rows`` of a few rows): every ``.npy`` and picture equal, the
summary equal but for ``settings.bands``. The 5000² run is ``benchmarks/bench_outofcore.py``.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxps
import jaxps.io as jio
from jaxps import _outofcore, cli
from jaxps.integrate import masked_poisson, write_mesh
from jaxps.integrate._inplace import masked_poisson_inplace
from jaxps.io._bands import stack_shape
from jaxps.io._bandwrite import NpyRows, PngRows, read_npy_rows, write_mesh_rows
from imagecodecs import png_decode as decode_png

from jaxps.io._writers import encode_png
from jaxps.surfaces import sphere

SIZE = 160  # 20 000 pixels in the mask: two chunks of the default 16 384 (test_cli's size)
IMAX = 0.6


def _lights12():  # the rig of test_cli: the solver's compilation is shared with it
    return np.concatenate(
        [np.asarray(jaxps.lights.ring(6, 20.0)), np.asarray(jaxps.lights.ring(6, 40.0, 30.0))]
    )


def _run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    old = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = out, err
    try:
        rc = cli.main(argv)
    finally:
        sys.stdout, sys.stderr = old
    return rc, out.getvalue(), err.getvalue()


def _assert_same_outputs(a: Path, b: Path) -> None:
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for name in names:
        if name.endswith(".npy"):
            x, y = np.load(a / name), np.load(b / name)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=True), name
        elif name == "summary.json":
            x, y = (json.loads((d / name).read_text()) for d in (a, b))
            assert "bands" not in x["settings"] and "bands" in y["settings"]
            y["settings"].pop("bands")
            assert x == y
        elif name.endswith(".png"):  # the same pixels (libpng's filters differ per band)
            x, y = (decode_png((d / name).read_bytes()) for d in (a, b))
            assert x.dtype == y.dtype and np.array_equal(x, y), name
        else:  # mesh, marker
            assert (a / name).read_bytes() == (b / name).read_bytes(), name


# ---------------------------------------------------------------------------------------------
# the banded reader against load_images


def _sources(tmp_path: Path):
    """(name, source, make) for every kind of source `load_images` takes."""
    rng = np.random.default_rng(0)
    g16 = rng.integers(0, 65536, (3, 19, 23), dtype=np.uint16)
    c8 = rng.integers(0, 256, (3, 19, 23, 3), dtype=np.uint8)
    f32 = rng.random((3, 19, 23), dtype=np.float32)
    out = []
    d = tmp_path / "png16"
    d.mkdir()
    for k in range(3):
        (d / f"{k}.png").write_bytes(encode_png(g16[k]))
    out.append(("png16 folder", d))
    d = tmp_path / "pngrgba"
    d.mkdir()
    for k in range(3):
        rgba = np.concatenate([c8[k], np.full(c8[k].shape[:2] + (1,), 255, np.uint8)], -1)
        (d / f"{k}.png").write_bytes(encode_png(rgba))
    out.append(("png rgba folder (alpha dropped)", d))
    d = tmp_path / "npy"
    d.mkdir()
    for k in range(3):
        np.save(d / f"{k}.npy", f32[k][..., None])  # (H, W, 1): squeezed
    out.append(("npy folder", d))
    np.save(tmp_path / "stack.npy", g16)
    out.append(("npy uint16 stack", tmp_path / "stack.npy"))
    np.save(tmp_path / "fstack.npy", np.asfortranarray(c8))
    out.append(("npy fortran colour stack", tmp_path / "fstack.npy"))
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(tmp_path / "stack.tif", g16, photometric="minisblack")
    out.append(("tiff stack, contiguous", tmp_path / "stack.tif"))
    tifffile.imwrite(tmp_path / "rgb.tif", c8, photometric="rgb", compression="zlib")
    out.append(("tiff colour stack, compressed", tmp_path / "rgb.tif"))
    tifffile.imwrite(tmp_path / "be.tif", g16, byteorder=">", photometric="minisblack")
    out.append(("tiff big-endian", tmp_path / "be.tif"))
    return out


def test_open_stack_reads_what_load_images_loads(tmp_path):
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    for name, src in _sources(tmp_path):
        whole = jio.load_images(src)
        stack = jio.open_stack(src, scratch)
        assert stack.shape == whole.shape, name
        assert stack_shape(src) == whole.shape, name
        for r0, r1 in ((0, 19), (0, 1), (5, 12), (18, 19)):
            assert np.array_equal(stack.rows(r0, r1), whole[:, r0:r1]), name
        rows = np.array([0, 1, 2, 2, 3, 7, 8, 9, 18])
        assert np.array_equal(stack.frame_rows(1, rows), whole[1][rows]), name
        if whole.ndim == 4:
            grey = stack.grey()
            assert np.array_equal(grey.rows(3, 9), jio.to_grey(whole)[:, 3:9]), name


def test_open_stack_errors_and_transforms(tmp_path):
    a = tmp_path / "mixed"
    a.mkdir()
    np.save(a / "1.npy", np.zeros((4, 5), np.float32))
    np.save(a / "2.npy", np.zeros((4, 6), np.float32))
    with pytest.raises(jio.DataError, match="size"):
        jio.open_stack(a, tmp_path)
    b = tmp_path / "fmt"
    b.mkdir()
    (b / "1.png").write_bytes(encode_png(np.full((4, 5), 200, np.uint8)))
    (b / "2.png").write_bytes(encode_png(np.full((4, 5), 60000, np.uint16)))
    with pytest.warns(jio.MixedFormatWarning):
        s = jio.open_stack(b, tmp_path)
    e = np.array([2.0, 4.0])
    t = s.map(lambda x, i: jio.linearize(x, gamma=2.2)).map(
        lambda x, i: jio.divide_intensities(x, e[i]))
    with pytest.warns(jio.MixedFormatWarning):
        whole = jio.divide_intensities(jio.linearize(jio.load_images(b), gamma=2.2), e)
    assert np.array_equal(t.rows(0, 4), whole)
    assert np.array_equal(t.frame_rows(1, np.arange(4)), whole[1])


def test_saturation_bands_equal_the_in_memory_marks(tmp_path):
    """`_outofcore.saturation_bands` on a clipped colour stack with per-light intensities
    gives the grey stack, level and threshold of `raw_saturation` + `mark_saturated` in
    memory, bit for bit; a plain grey plateau (which ``saturation="auto"`` finds) and an
    unclipped stack give ``None``."""
    from jaxps.solver._observations import mark_saturated, raw_saturation

    rng = np.random.default_rng(5)
    raw = np.minimum(rng.uniform(0, 1.2, (6, 11, 9, 3)), 1.0).astype(np.float32)
    e = rng.uniform(0.5, 2.0, (6, 3))
    d = tmp_path / "clip"
    d.mkdir()
    for k, img in enumerate(raw):
        np.save(d / f"{k}.npy", img)
    stack = jio.open_stack(d, tmp_path)
    grey = stack.map(lambda a, i: jio.divide_intensities(a, e[i])).grey()
    marked, kw, n = _outofcore.saturation_bands(stack, grey, 4)
    sat = raw_saturation(jio.load_images(d), 6).any(axis=-1)
    whole = jio.to_grey(jio.divide_intensities(jio.load_images(d), e))
    ref, thr, level = mark_saturated(whole, sat.reshape(6, -1), None, np.float32)
    assert n == int(sat.sum()) > 0
    assert kw == dict(saturation=level, shadow_threshold=thr)
    assert np.array_equal(marked.rows(0, 11), ref.reshape(whole.shape))

    g = tmp_path / "grey"
    g.mkdir()
    for k, img in enumerate(raw[..., 0]):
        np.save(g / f"{k}.npy", img)
    plain = jio.open_stack(g, tmp_path)
    assert raw_saturation(raw[..., 0], 6) is not None
    assert _outofcore.saturation_bands(plain, plain, 3) is None  # "auto" finds them
    u = tmp_path / "unclipped"
    u.mkdir()
    for k, img in enumerate(rng.uniform(0, 0.9, (6, 11, 9, 3)).astype(np.float32)):
        np.save(u / f"{k}.npy", img)
    clean = jio.open_stack(u, tmp_path)
    assert _outofcore.saturation_bands(clean, clean.grey(), 4) is None


# ---------------------------------------------------------------------------------------------
# the band writers against the whole-image writers


def test_npy_and_png_rows(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.random((37, 11, 3)).astype(np.float32)
    with NpyRows(tmp_path / "a.npy", a.shape, a.dtype) as f:
        for r0 in (30, 0, 10, 20):  # any order
            f.write(r0, a[r0:r0 + 10])
    buf = io.BytesIO()
    np.save(buf, a)
    assert (tmp_path / "a.npy").read_bytes() == buf.getvalue()
    assert np.array_equal(read_npy_rows(tmp_path / "a.npy", 5, 9), a[5:9])
    for img in (rng.integers(0, 256, (37, 11, 3), dtype=np.uint8),
                rng.integers(0, 65536, (37, 11), dtype=np.uint16)):
        png = PngRows(tmp_path / "p.png", 37, 11, 1 if img.ndim == 2 else 3, img.dtype)
        for r0 in range(0, 37, 8):
            png.write(img[r0:r0 + 8])
        png.close()
        data = (tmp_path / "p.png").read_bytes()
        assert np.array_equal(decode_png(data), img)
        (tmp_path / "p.png").unlink()


@pytest.mark.parametrize("colours", [False, True])
def test_mesh_rows_are_write_mesh_bytes(tmp_path, colours):
    rng = np.random.default_rng(2)
    depth = rng.random((23, 17))
    mask = rng.random((23, 17)) > 0.2  # holes: blocks with three corners
    depth[3, 4] = np.nan
    col = rng.random((23, 17, 3))
    write_mesh(tmp_path / "a.ply", depth, mask, dx=0.5, dy=2.0,
               colors=col if colours else None)
    valid = np.isfinite(depth) & mask
    rgb = np.round(255.0 * col).astype(np.uint8)
    write_mesh_rows(tmp_path / "b.ply", lambda r0, r1: (depth[r0:r1], valid[r0:r1]),
                    depth.shape, dx=0.5, dy=2.0, band_rows=4,
                    colors=(lambda r0, r1: rgb[r0:r1]) if colours else None)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_inplace_masked_poisson_equals_jax_to_tolerance():
    h, w = 32, 32  # the shape of test_cli's depth: JAX's solver is compiled once
    y, x = np.mgrid[0:h, 0:w]
    m = ((x - w / 2) ** 2 / (0.4 * w) ** 2 + (y - h / 2) ** 2 / (0.45 * h) ** 2) < 1
    m &= ~((x > w * 0.6) & (y < h * 0.3))
    rng = np.random.default_rng(3)
    p = (np.cos(x / 7.0) + 0.05 * rng.standard_normal((h, w))).astype(np.float32)
    q = (0.5 * np.sin(y / 5.0) + 0.05 * rng.standard_normal((h, w))).astype(np.float32)
    p[~m] = np.nan
    ref = np.asarray(masked_poisson(p, q, m, dx=0.5, dy=2.0))

    def rows(r0, r1):
        return p[r0:r1], q[r0:r1], m[r0:r1] & np.isfinite(p[r0:r1]) & np.isfinite(q[r0:r1])

    z, info = masked_poisson_inplace(rows, (h, w), dx=0.5, dy=2.0, band_rows=7)
    assert info["converged"] and info["rel_residual"] < 3e-5
    assert np.array_equal(z[~m], ref[~m])
    np.testing.assert_allclose(z[m], ref[m], atol=2e-5 * np.ptp(ref[m]))


# ---------------------------------------------------------------------------------------------
# the command line: banded == in memory


@pytest.fixture(scope="module")
def png_folder(tmp_path_factory):
    """A plain folder of 16-bit grey PNGs with mask.png and lights.json: noisy, clipped."""
    s = sphere(SIZE)
    lights = _lights12()
    images = np.asarray(jaxps.render(s.normals, lights, jaxps.reflectance.tagare_eq12(), IMAX,
                                     mask=s.mask))
    rng = np.random.default_rng(4)
    images = np.clip(images + 0.004 * rng.standard_normal(images.shape), 0, 0.62)
    d = tmp_path_factory.mktemp("bands") / "folder"
    d.mkdir()
    for k, img in enumerate(images):
        (d / f"img{k + 1:02d}.png").write_bytes(
            encode_png(np.round(img / 0.62 * 65535).astype(np.uint16)))
    (d / "mask.png").write_bytes(encode_png(np.asarray(s.mask).astype(np.uint8) * 255))
    (d / "lights.json").write_text(json.dumps({"directions": lights.tolist()}))
    return d


def test_banded_cli_equals_in_memory(tmp_path, png_folder):
    """Two chunks over bands of 7 rows: chunks straddle bands, and the image-level
    statistics (the saturation plateau of the clipped stack, the noise) are global."""
    common = ["solve", str(png_folder), "--map", "tagare-eq12", "-q"]
    rc, out_a, err = _run(common + ["--out", str(tmp_path / "a")])
    assert rc == 0, err
    rc, out_b, err = _run(common + ["--out", str(tmp_path / "b"), "--band-rows", "7"])
    assert rc == 0, err
    _assert_same_outputs(tmp_path / "a", tmp_path / "b")
    banded = [ln for ln in out_b.splitlines() if not ln.startswith("out of core")]
    assert [ln.split(" in ")[0].replace("/a/", "/b/") for ln in out_a.splitlines()] == \
        [ln.split(" in ")[0] for ln in banded]
    assert "out of core: --band-rows 7" in out_b and "by stage" in out_b
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]  # no scratch left


def test_image_levels_of_a_source_equal_the_array(tmp_path, png_folder):
    """Peak, shadow threshold, saturation plateau and noise: band by band == whole image."""
    from jaxps.solver._dispatch import image_levels
    from jaxps.solver._options import SolverOptions

    whole = jio.load_images(png_folder)
    k, h, w = whole.shape
    mask = jio.read_image(png_folder / "mask.png") > 0
    source = _outofcore.StackPixels(jio.open_stack(png_folder, tmp_path), 5)
    for thr, sat in ((None, "auto"), (0.01, None)):
        a = image_levels(whole.reshape(k, -1), (h, w), mask.ravel(), thr, sat,
                         SolverOptions(), np.float32)
        b = image_levels(source, (h, w), mask.ravel(), thr, sat, SolverOptions(), np.float32)
        assert [float(x) for x in a] == [float(x) for x in b]
    assert np.isfinite(float(a[1])) or sat is None
    a = image_levels(whole.reshape(k, -1), (h, w), None, None, "auto", SolverOptions(),
                     np.float32)
    assert np.isfinite(float(a[1])) and float(a[1]) == whole.max()  # the clipped plateau


def test_banded_colour_robust_equals_in_memory(tmp_path):
    """Colour .npy frames (solved on grey, per-channel albedo, mesh colours), gamma,
    per-light intensities and the robust solve (outlier fractions, inlier counts). (32² and
    the robust Lambertian solve of test_cli: the compilations are shared with it.) The red
    channel clips: the saturated observations are found in the frames as read, before the
    intensities are divided out and the channels averaged, and dropped as in memory."""
    s = sphere(32)
    lights = _lights12()
    grey = np.asarray(jaxps.render(s.normals, lights, jaxps.reflectance.tagare_eq12(), IMAX,
                                   mask=s.mask))
    e = np.linspace(0.8, 1.2, len(lights))
    rgb = (grey[..., None] * np.array([0.9, 0.6, 0.3]) * e[:, None, None, None]) ** (1 / 2.2)
    clip = np.float32(0.85 * rgb[..., 0].max())
    rgb = np.minimum(rgb.astype(np.float32), clip)
    n_sat = int(np.count_nonzero((rgb >= clip).any(axis=-1)))
    assert 100 < n_sat < 0.05 * rgb[..., 0].size
    d = tmp_path / "colour"
    d.mkdir()
    for k, img in enumerate(rgb):
        np.save(d / f"img{k + 1}.npy", img)
    (d / "lights.json").write_text(json.dumps({"directions": lights.tolist(),
                                               "intensities": e.tolist()}))
    common = ["solve", str(d), "--map", "lambertian", "-q", "--robust", "on", "--gamma", "2.2"]
    rc, out_a, err = _run(common + ["--out", str(tmp_path / "a")])
    assert rc == 0, err
    rc, out, err = _run(common + ["--out", str(tmp_path / "b"), "--band-rows", "8"])
    assert rc == 0, err
    assert "albedo.npy" in out and "outlier_fraction.png" in out
    dropped = f"{n_sat} saturated observations dropped"
    assert dropped in out_a and dropped in out
    _assert_same_outputs(tmp_path / "a", tmp_path / "b")


def test_banded_inplace_depth(tmp_path, png_folder, monkeypatch):
    """When the JAX integrator does not fit the budget: the in-place masked Poisson, equal to
    it to the CG tolerance; everything else unchanged."""
    common = ["solve", str(png_folder), "--map", "tagare-eq12", "-q"]
    rc, _, err = _run(common + ["--out", str(tmp_path / "a")])
    assert rc == 0, err
    monkeypatch.setattr(_outofcore, "JAX_INTEGRATE_BYTES_PER_PIXEL", 10**9)
    rc, out, err = _run(common + ["--out", str(tmp_path / "b"), "--band-rows", "5",
                                  "--max-memory", "2G"])
    assert rc == 0, err
    assert "masked Poisson in place" in out
    za, zb = np.load(tmp_path / "a" / "depth.npy"), np.load(tmp_path / "b" / "depth.npy")
    fin = np.isfinite(za)
    assert np.array_equal(fin, np.isfinite(zb))
    np.testing.assert_allclose(zb[fin], za[fin], atol=1e-4 * np.ptp(za[fin]))
    for name in ("normals.npy", "status.npy", "imax.npy"):
        assert np.array_equal(np.load(tmp_path / "a" / name), np.load(tmp_path / "b" / name),
                              equal_nan=True)
    # the depth is skipped, with a message, when nothing fits
    monkeypatch.setattr(_outofcore, "INPLACE_INTEGRATE_BYTES_PER_PIXEL", 10**9)
    rc, out, err = _run(common + ["--out", str(tmp_path / "c"), "--band-rows", "5",
                                  "--max-memory", "2G"])
    assert rc == 0, err
    assert "depth: not integrated" in out
    assert not (tmp_path / "c" / "depth.npy").exists()
    assert not (tmp_path / "c" / "mesh.ply").exists()


def _args(**kw):
    base = dict(data=None, max_memory=None, band_rows=None, robust="auto", map="lambertian")
    base.update(kw)
    return argparse.Namespace(**base)


def test_plan_bands_from_headers(tmp_path, png_folder):
    assert _outofcore.plan_bands(_args(data=str(png_folder), max_memory="64G")) is None
    plan = _outofcore.plan_bands(_args(data=str(png_folder), max_memory="1M"))
    assert plan is not None and plan.shape == (12, SIZE, SIZE)
    assert "more than --max-memory" in plan.reason and 8 <= plan.band_rows <= SIZE
    plan = _outofcore.plan_bands(_args(data=str(png_folder), band_rows=4))
    assert plan.band_rows == 4 and plan.budget is None
    # a 5000² stack of 8 images does not fit 2 GB in memory
    assert _outofcore.in_memory_bytes(8, 5000, 5000) > 2 * 2**30
    assert _outofcore.parse_size("1.5G") == int(1.5 * 2**30)
    with pytest.raises(ValueError):
        _outofcore.parse_size("lots")


def test_banded_failure_leaves_nothing(tmp_path, png_folder):
    d = tmp_path / "broken"
    d.mkdir()
    for f in png_folder.iterdir():
        (d / f.name).write_bytes(f.read_bytes())
    (d / "img05.png").write_bytes((d / "img05.png").read_bytes()[:200])
    rc, _, err = _run(["solve", str(d), "--map", "tagare-eq12", "-q", "--band-rows", "7",
                       "--out", str(tmp_path / "out")])
    assert rc == cli.EXIT_DATA and "img05.png" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]
    rc, _, err = _run(["solve", str(d), "--map", "tagare-eq12", "--band-rows", "0",
                       "--out", str(tmp_path / "out")])
    assert rc == cli.EXIT_USAGE


@pytest.mark.slow  # ~1 min: makes and solves a 2000² stack of 8 PNGs in subprocesses
def test_banded_peak_memory_2000(tmp_path):
    """The memory bound, at a size CI can afford (``benchmarks/bench_outofcore.py`` runs
    5000²: 1.43 GB): 2000² in memory peaks at ~1.9 GB, banded within 1 GB at ~0.8."""
    import os
    import resource
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    root = str(bench.parent)
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    d = tmp_path / "d2000"
    subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(bench)!r}); "
                    f"from bench_outofcore import make; from pathlib import Path; "
                    f"make(Path({str(d)!r}), 2000, 8)"], check=True, env=env)
    r = subprocess.run([sys.executable, "-m", "jaxps.cli", "solve", str(d), "--map",
                        "tagare-eq12", "-q", "--out", str(tmp_path / "out"), "--max-memory",
                        "1G"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # the largest child so far: the solve (making the data peaks at ~0.3 GB)
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # kB on Linux
    assert "out of core" in r.stdout and "masked Poisson in place" in r.stdout
    assert peak < 2**30, f"peak RSS {peak / 2**30:.2f} GB"
    st = np.load(tmp_path / "out" / "status.npy")
    assert np.mean(st[st != int(jaxps.Status.MASKED)] == 0) > 0.99
