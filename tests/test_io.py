"""Tests of jaxps.io: loaders, PNG exactness, the DiLiGenT layout, linearisation, writers."""

from __future__ import annotations

import io
import json
import os
import struct
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from png_writer import write_png

import jaxps.io as jio
from jaxps.io import DataError
from jaxps.io._images import decode_png
from jaxps.io._writers import encode_png

# ----------------------------------------------------------------------------------- helpers


def _raises_naming(fn, name: str, *, match: str | None = None) -> DataError:
    """Call ``fn``; it must raise a one-line DataError whose message names ``name``."""
    with pytest.raises(DataError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert name in msg, msg
    if match is not None:
        assert match in msg, msg
    return info.value


def _pillow():
    return pytest.importorskip("PIL.Image")


def _save_pillow(path: Path, array: np.ndarray) -> None:
    Image = _pillow()
    Image.fromarray(array).save(path)


def _sphere(h=8, w=10):
    """Unit normals of a sphere (SPEC frame: x right, y up) and its mask."""
    rr, cc = np.mgrid[0:h, 0:w].astype(float)
    x = (cc - (w - 1) / 2) / (0.5 * min(h, w))
    y = -(rr - (h - 1) / 2) / (0.5 * min(h, w))  # y up: upper rows have y > 0
    r2 = x**2 + y**2
    mask = r2 < 0.95
    z = np.sqrt(np.clip(1 - r2, 0, None))
    n = np.stack([x, y, z], -1)
    n = np.where(mask[..., None], n / np.linalg.norm(n, axis=-1, keepdims=True), 0.0)
    return n, mask


def _lights():
    zen = np.radians([20.0, 30.0, 25.0, 35.0, 15.0])
    azi = np.radians([0.0, 72.0, 144.0, 216.0, 288.0])
    return np.stack([np.sin(zen) * np.cos(azi), np.sin(zen) * np.sin(azi), np.cos(zen)], -1)


def _render(normals, mask, lights, albedo_rgb, intensities):
    shading = np.clip(np.einsum("kc,hwc->khw", lights, normals), 0, None) * mask
    return shading[..., None] * albedo_rgb * intensities[:, None, None, :]


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


# ------------------------------------------------------------------------------ PNG


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [1, 2, 3, 4])
@pytest.mark.parametrize("filters", [0, 1, 2, 3, 4, [0, 1, 2, 3, 4]])
@pytest.mark.parametrize("interlace", [False, True], ids=["plain", "adam7"])
def test_png_from_another_writer_decodes_exactly(rng, dtype, channels, filters, interlace):
    """Every colour type, bit depth, row filter and Adam7, written by tests/png_writer.py."""
    a = rng.integers(0, np.iinfo(dtype).max + 1, size=(13, 11, channels)).astype(dtype)
    if channels == 1:
        a = a[..., 0]
    out = decode_png(write_png(a, filters=filters, interlace=interlace))
    assert out.dtype == dtype
    np.testing.assert_array_equal(out, a)


def test_png_16bit_rgb_exact(tmp_path, rng):
    """DiLiGenT's format, from another writer, through `read_image`: all 16 bits kept."""
    a = rng.integers(0, 65536, (16, 20, 3)).astype(np.uint16)
    (tmp_path / "rgb16.png").write_bytes(write_png(a, filters=[1, 2, 3, 4]))
    out = jio.read_image(tmp_path / "rgb16.png")
    assert out.shape == (16, 20, 3)
    np.testing.assert_array_equal(out, (a / 65535).astype(np.float32))
    # More than 8 bits of information: more distinct levels than 8 bits can hold, and the
    # values are not 8-bit levels stretched to 16 bits (multiples of 257).
    q = np.round(out.astype(np.float64) * 65535).astype(np.int64)
    assert len(np.unique(q)) > 256
    assert np.any(q % 257 != 0)


def test_png_16bit_rgba_interlaced_drops_alpha(tmp_path, rng):
    a = rng.integers(0, 65536, (9, 10, 4)).astype(np.uint16)
    (tmp_path / "rgba.png").write_bytes(write_png(a, filters=[1, 2, 3, 4], interlace=True))
    out = jio.read_image(tmp_path / "rgba.png", dtype=np.float64)
    np.testing.assert_array_equal(out, a[..., :3] / 65535)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_write_png_round_trip(tmp_path, rng, dtype, channels):
    a = rng.integers(0, np.iinfo(dtype).max + 1, size=(7, 9, channels)).astype(dtype)
    with jio.OutputDir(tmp_path / "out") as out:
        out.write_png("a.png", a)
    np.testing.assert_array_equal(decode_png((tmp_path / "out" / "a.png").read_bytes()),
                                  a[..., 0] if channels == 1 else a)
    full = np.iinfo(dtype).max
    expect = a[..., : 1 if channels <= 2 else 3] / full  # alpha dropped
    got = jio.read_image(tmp_path / "out" / "a.png", dtype=np.float64)
    np.testing.assert_array_equal(got, expect[..., 0] if channels <= 2 else expect)


def test_encode_png_refuses_other_types():
    with pytest.raises(ValueError, match="uint8 or uint16"):
        encode_png(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="shape"):
        encode_png(np.zeros((4, 4, 5), np.uint8))


def test_png_decoder_reads_pillow_adaptive_filters(tmp_path, rng):
    """Pillow's encoder picks filters per row (Sub, Paeth, ...): a third encoder."""
    Image = _pillow()
    yy, xx = np.mgrid[0:24, 0:30]
    img = np.stack([xx * 7, yy * 9, (xx + yy) * 4], -1) % 256
    img = (img + rng.integers(0, 4, img.shape)).astype(np.uint8)
    bio = io.BytesIO()
    Image.fromarray(img).save(bio, format="PNG")
    data = bio.getvalue()
    i = data.index(b"IDAT")
    (n,) = struct.unpack(">I", data[i - 4 : i])
    filters = set(np.frombuffer(zlib.decompress(data[i + 4 : i + 4 + n]), np.uint8)[::91])
    assert len(filters) > 1  # the file really mixes filter types
    np.testing.assert_array_equal(decode_png(data), img)


def test_png_palette_and_low_bit_depths(tmp_path, rng):
    """Palettes become RGB (RGBA with a transparency entry, alpha then dropped); 1-bit grey
    is stretched to 8 bits (white 255, so 1.0 after scaling)."""
    Image = _pillow()
    rgb = rng.integers(0, 256, (8, 10, 3)).astype(np.uint8)
    pal = Image.fromarray(rgb).quantize(16)
    pal.save(tmp_path / "p.png")
    pal.save(tmp_path / "pt.png", transparency=0)
    expect = np.asarray(pal.convert("RGB")) / 255
    np.testing.assert_array_equal(jio.read_image(tmp_path / "p.png", dtype=np.float64), expect)
    np.testing.assert_array_equal(jio.read_image(tmp_path / "pt.png", dtype=np.float64), expect)
    bits = rng.integers(0, 2, (8, 10)).astype(bool)
    Image.fromarray(bits).save(tmp_path / "b.png")
    np.testing.assert_array_equal(jio.read_image(tmp_path / "b.png"), bits.astype(np.float32))


def test_png_encoder_is_read_by_pillow(tmp_path, rng):
    Image = _pillow()
    a8 = rng.integers(0, 256, (6, 8, 3)).astype(np.uint8)
    g16 = rng.integers(0, 65536, (6, 8)).astype(np.uint16)
    for a in (a8, g16):
        with Image.open(io.BytesIO(encode_png(a))) as im:
            np.testing.assert_array_equal(np.asarray(im), a)


def test_png_8bit_grey_and_rgb_exact(tmp_path, rng):
    g = rng.integers(0, 256, (8, 10)).astype(np.uint8)
    c = rng.integers(0, 256, (8, 10, 3)).astype(np.uint8)
    _save_pillow(tmp_path / "g.png", g)
    _save_pillow(tmp_path / "c.png", c)
    out_g = jio.read_image(tmp_path / "g.png")
    out_c = jio.read_image(tmp_path / "c.png")
    assert out_g.dtype == np.float32 and out_g.shape == (8, 10)
    np.testing.assert_array_equal(out_g, (g / 255).astype(np.float32))
    np.testing.assert_array_equal(out_c, (c / 255).astype(np.float32))
    np.testing.assert_array_equal(np.round(out_c * 255).astype(np.uint8), c)


def test_png_16bit_grey_from_pillow_exact(tmp_path, rng):
    Image = _pillow()
    g = rng.integers(0, 65536, (8, 10)).astype(np.uint16)
    Image.fromarray(g).save(tmp_path / "g16.png")
    out = jio.read_image(tmp_path / "g16.png", dtype=np.float64)
    np.testing.assert_array_equal(np.round(out * 65535).astype(np.uint16), g)
    np.testing.assert_array_equal(out, g / 65535)


def test_pillow_alone_reduces_16bit_rgb(tmp_path, rng):
    """Why jaxps does not read PNGs with Pillow: it drops the low byte of 16-bit RGB (the
    DiLiGenT format). If this fails, Pillow has learnt 16-bit RGB."""
    Image = _pillow()
    a = rng.integers(0, 65536, (8, 10, 3)).astype(np.uint16)
    (tmp_path / "rgb16.png").write_bytes(write_png(a))
    with Image.open(tmp_path / "rgb16.png") as im:
        reduced = np.asarray(im)
    assert reduced.dtype == np.uint8
    np.testing.assert_array_equal(reduced, (a >> 8).astype(np.uint8))


def test_png_and_tiff_read_without_pillow(tmp_path, rng, monkeypatch):
    """The default install has no Pillow: nothing in jaxps.io may need it."""
    tifffile = pytest.importorskip("tifffile")
    monkeypatch.setitem(sys.modules, "PIL", None)
    monkeypatch.setitem(sys.modules, "PIL.Image", None)
    g = rng.integers(0, 65536, (3, 8, 10)).astype(np.uint16)
    (tmp_path / "1.png").write_bytes(write_png(g[0], interlace=True))
    (tmp_path / "2.png").write_bytes(write_png(g[1], filters=4))
    tifffile.imwrite(tmp_path / "3.tif", g[2], photometric="minisblack")
    out = jio.load_images(tmp_path, dtype=np.float64)
    expect = g / 65535
    np.testing.assert_array_equal(out, np.stack(expect))


def test_tiff_stacks(tmp_path, rng):
    tifffile = pytest.importorskip("tifffile")
    g = rng.integers(0, 65536, (4, 8, 10)).astype(np.uint16)
    tifffile.imwrite(tmp_path / "g.tif", g, photometric="minisblack")
    np.testing.assert_array_equal(jio.load_images(tmp_path / "g.tif"), (g / 65535).astype("f4"))
    c = rng.integers(0, 256, (3, 8, 10, 3)).astype(np.uint8)
    tifffile.imwrite(tmp_path / "c.tiff", c, photometric="rgb")
    np.testing.assert_array_equal(jio.load_images(tmp_path / "c.tiff"), (c / 255).astype("f4"))
    f = (rng.standard_normal((2, 8, 10)) * 3).astype(np.float32)  # float: kept as is
    tifffile.imwrite(tmp_path / "f.tif", f, photometric="minisblack")
    np.testing.assert_array_equal(jio.load_images(tmp_path / "f.tif"), f)
    for k in range(2):  # one file per image
        tifffile.imwrite(tmp_path / f"img{k}.tif", g[k], photometric="minisblack")
    out = jio.load_images([tmp_path / "img0.tif", tmp_path / "img1.tif"])
    np.testing.assert_array_equal(out, (g[:2] / 65535).astype(np.float32))


def test_npy_stacks_and_lists(tmp_path, rng):
    f = rng.random((3, 8, 10, 3)).astype(np.float32) * 2
    np.save(tmp_path / "f.npy", f)
    np.testing.assert_array_equal(jio.load_images(tmp_path / "f.npy"), f)
    u = rng.integers(0, 65536, (3, 8, 10, 1)).astype(np.uint16)
    np.save(tmp_path / "u.npy", u)
    out = jio.load_images(tmp_path / "u.npy", dtype=np.float64)
    assert out.shape == (3, 8, 10)
    np.testing.assert_array_equal(out, u[..., 0] / 65535)
    for k in range(3):
        np.save(tmp_path / f"i{k}.npy", f[k])
    np.testing.assert_array_equal(jio.load_images([tmp_path / f"i{k}.npy" for k in range(3)]), f)


def test_directory_natural_order_skips_companions(tmp_path, rng):
    imgs = rng.integers(0, 256, (3, 8, 10)).astype(np.uint8)
    for name, img in zip(["2.png", "10.png", "1.png"], imgs[[1, 2, 0]]):
        _save_pillow(tmp_path / name, img)
    _save_pillow(tmp_path / "mask.png", np.full((4, 4), 255, np.uint8))  # other size: skipped
    (tmp_path / "notes.txt").write_text("not an image")
    np.testing.assert_array_equal(jio.load_images(tmp_path), (imgs / 255).astype(np.float32))


def test_to_grey_and_channel_albedo():
    n, mask = _sphere()
    lights = _lights()
    albedo = np.array([0.9, 0.5, 0.2])
    imgs = _render(n, mask, lights, albedo, np.ones((5, 3)))
    grey = jio.to_grey(imgs)
    assert grey.shape == imgs.shape[:3]
    np.testing.assert_allclose(grey, imgs.mean(-1))
    np.testing.assert_allclose(jio.to_grey(imgs, weights="rec709"), imgs @ [0.2126, 0.7152, 0.0722])
    np.testing.assert_allclose(jio.to_grey(imgs, weights=[1, 0, 0]), imgs[..., 0])
    shading = np.clip(np.einsum("kc,hwc->khw", lights, n), 0, None)
    rho = jio.channel_albedo(imgs, shading, mask=mask)
    lit = mask & (shading.sum(0) > 0)
    np.testing.assert_allclose(rho[lit], np.broadcast_to(albedo, rho[lit].shape), atol=1e-12)
    assert np.all(rho[~mask] == 0)


@pytest.mark.parametrize("k", [3, 8, 11])
def test_channel_albedo_is_the_least_squares_scale_for_any_light_count(k, rng):
    """The sums run over blocks of lights (`_ALBEDO_BLOCK`): the same least-squares scale
    as the float64 formula for any K, float32 images included."""
    imgs = rng.random((k, 6, 7, 3)).astype(np.float32)
    shading = rng.random((k, 6, 7)).astype(np.float32)
    shading[:, 0, 0] = 0.0  # unlit: albedo 0
    mask = rng.random((6, 7)) < 0.7
    mask[0, 0] = True
    rho = jio.channel_albedo(imgs, shading, mask=mask)
    s64, i64 = shading.astype(np.float64), imgs.astype(np.float64)
    want = np.einsum("khw,khwc->hwc", s64, i64) / np.maximum(
        np.einsum("khw,khw->hw", s64, s64), 1e-300)[..., None]
    inside = mask.copy()
    inside[0, 0] = False
    np.testing.assert_allclose(rho[inside], want[inside], rtol=1e-6)
    assert np.all(rho[~mask] == 0) and np.all(rho[0, 0] == 0)


def test_any_over_channels_is_any_of_the_last_axis(rng):
    from jaxps.io._images import any_over_channels

    for c in (1, 3, 4):
        flags = rng.random((5, 4, 3, c)) < 0.2
        np.testing.assert_array_equal(any_over_channels(flags), flags.any(axis=-1))


# --------------------------------------------------------------------- linearise / divide


def test_linearize_gamma_and_response(tmp_path, rng):
    v = rng.random((2, 8, 10, 3))
    np.testing.assert_allclose(jio.linearize(v, gamma=2.2), v**2.2)
    grid = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(jio.linearize(v, response=grid), v, atol=1e-15)
    np.testing.assert_allclose(jio.linearize(v, response=grid**2), v**2, atol=1e-6)
    curves = np.stack([grid, grid**2, grid**3])
    out = jio.linearize(v, response=curves)
    for c in range(3):
        np.testing.assert_allclose(out[..., c], v[..., c] ** (c + 1), atol=1e-5)
    np.savetxt(tmp_path / "resp.txt", grid**2)
    np.testing.assert_allclose(jio.linearize(v, response=tmp_path / "resp.txt"), v**2, atol=1e-6)
    assert jio.linearize(v.astype(np.float32), gamma=2.0).dtype == np.float32
    with pytest.raises(ValueError, match="exactly one"):
        jio.linearize(v)
    with pytest.raises(ValueError, match="exactly one"):
        jio.linearize(v, gamma=2.0, response=grid)
    with pytest.raises(ValueError, match="positive"):
        jio.linearize(v, gamma=-1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        jio.linearize(v, response=grid[::-1])
    (tmp_path / "bad.txt").write_text("0\n0.5\nabc\n")
    bad = tmp_path / "bad.txt"
    _raises_naming(lambda: jio.linearize(v, response=bad), "bad.txt", match="line 3")


def test_divide_intensities():
    imgs = np.ones((2, 3, 4, 3))
    e = np.array([[1.0, 2.0, 4.0], [0.5, 0.5, 0.5]])
    out = jio.divide_intensities(imgs, e)
    np.testing.assert_allclose(out[0, 0, 0], [1, 0.5, 0.25])
    np.testing.assert_allclose(out[1], 2.0)
    np.testing.assert_allclose(jio.divide_intensities(imgs, [2.0, 4.0])[:, 0, 0, 0], [0.5, 0.25])
    np.testing.assert_allclose(jio.divide_intensities(imgs[..., 0], e)[:, 0, 0], [3 / 7, 2.0])
    with pytest.raises(ValueError):
        jio.divide_intensities(imgs, [1.0])
    with pytest.raises(ValueError):
        jio.divide_intensities(imgs, [1.0, 0.0])


# ------------------------------------------------------------------------------ lights


def test_load_lights_json(tmp_path):
    L = _lights()
    raw = L * np.array([2.0, 2.0, 2.0, 0.5, 3.0])[:, None]  # un-normalised rows
    (tmp_path / "a.json").write_text(
        json.dumps({"directions": raw.tolist(), "intensities": [1, 2, 3, 4, 5], "comment": "x"})
    )
    lf = jio.load_lights(tmp_path / "a.json")
    np.testing.assert_allclose(lf.directions, L, atol=1e-12)
    np.testing.assert_array_equal(lf.intensities, [1, 2, 3, 4, 5])
    rgb = {"directions": L.tolist(), "intensities": [[1, 2, 3]] * 5}
    (tmp_path / "b.json").write_text(json.dumps(rgb))
    assert jio.load_lights(tmp_path / "b.json").intensities.shape == (5, 3)
    (tmp_path / "c.json").write_text(json.dumps(L.tolist()))
    lf = jio.load_lights(tmp_path / "c.json")
    assert lf.intensities is None and lf.directions.shape == (5, 3)


def test_load_lights_csv_and_txt(tmp_path):
    L = _lights()
    rows = "\n".join(",".join(f"{v:.12g}" for v in r) + f",{k + 1}" for k, r in enumerate(L))
    (tmp_path / "h.csv").write_text("x,y,z,intensity\n" + rows + "\n")
    lf = jio.load_lights(tmp_path / "h.csv")
    np.testing.assert_allclose(lf.directions, L, atol=1e-11)
    np.testing.assert_array_equal(lf.intensities, [1, 2, 3, 4, 5])
    rgb = "\n".join(", ".join(f"{v:.12g}" for v in r) + ", 1, 2, 3" for r in L)
    (tmp_path / "n.csv").write_text("# a comment\n" + rgb + "\n\n")
    lf = jio.load_lights(tmp_path / "n.csv")
    assert lf.intensities.shape == (5, 3)
    (tmp_path / "d.csv").write_text("\n".join(",".join(map(str, r)) for r in L))
    assert jio.load_lights(tmp_path / "d.csv").intensities is None
    d = tmp_path / "dil"
    d.mkdir()
    np.savetxt(d / "light_directions.txt", L)
    np.savetxt(d / "light_intensities.txt", np.tile([1.0, 2.0, 3.0], (5, 1)))
    for src in (d, d / "light_directions.txt"):
        lf = jio.load_lights(src)
        np.testing.assert_allclose(lf.directions, L, atol=1e-12)
        assert lf.intensities.shape == (5, 3)


@pytest.mark.parametrize(
    "content, match",
    [
        ("0 0 1\n0 0 0\n0.1 0 1\n", "zero"),
        ("0 0 1\nnan 0 1\n0.1 0 1\n", "NaN"),
        ("0 0 1\n0.5 0 -1\n0.1 0 1\n", "hemisphere"),
        ("0 0 1\n0.5 0\n0.1 0 1\n", "line 2"),
        ("0 0 1\n0.5 zero 1\n", "not a number"),
        ("", "no numeric rows"),
    ],
)
def test_load_lights_errors(tmp_path, content, match):
    (tmp_path / "lights.txt").write_text(content)
    _raises_naming(lambda: jio.load_lights(tmp_path / "lights.txt"), "lights.txt", match=match)


def test_load_lights_json_and_file_errors(tmp_path):
    _raises_naming(lambda: jio.load_lights(tmp_path / "none.json"), "none.json", match="not found")
    (tmp_path / "s.json").write_text('{"directions": [[0, 0, 1],]}')
    _raises_naming(lambda: jio.load_lights(tmp_path / "s.json"), "s.json", match="invalid JSON")
    (tmp_path / "k.json").write_text('{"directions": [[0, 0, 1]], "intensity": [1]}')
    _raises_naming(lambda: jio.load_lights(tmp_path / "k.json"), "k.json", match="intensity")
    (tmp_path / "r.json").write_text('{"directions": [[0, 0, 1], [0, 1]]}')
    _raises_naming(lambda: jio.load_lights(tmp_path / "r.json"), "r.json", match="rectangular")
    (tmp_path / "i.json").write_text('{"directions": [[0, 0, 1], [0, 0.1, 1]], "intensities": [1]}')
    _raises_naming(lambda: jio.load_lights(tmp_path / "i.json"), "i.json", match="intensity rows")
    (tmp_path / "neg.csv").write_text("0,0,1,1\n0,0.1,1,-2\n")
    _raises_naming(lambda: jio.load_lights(tmp_path / "neg.csv"), "neg.csv", match="positive")
    (tmp_path / "l.yaml").write_text("")
    _raises_naming(lambda: jio.load_lights(tmp_path / "l.yaml"), "l.yaml", match="unknown")


# ------------------------------------------------------------------------------ DiLiGenT


def _write_object(path, *, bit_depth=16, colour=True, **kw):
    n, mask = _sphere()
    lights = _lights()
    inten = np.array(
        [[1.0, 0.9, 0.8], [0.7, 1.0, 0.9], [1.0, 1.0, 1.0], [0.8, 0.8, 0.6], [0.9, 0.7, 1.0]]
    )
    imgs = _render(n, mask, lights, np.array([0.8, 0.6, 0.4]), inten)
    if not colour:
        imgs, inten = imgs.mean(-1), inten[:, 0]
    jio.write_diligent(path, imgs, lights, intensities=inten, mask=mask, normals_gt=n,
                       bit_depth=bit_depth, **kw)
    return imgs, lights, inten, mask, n


@pytest.mark.parametrize("bit_depth", [8, 16])
def test_diligent_round_trip(tmp_path, bit_depth):
    d = tmp_path / "obj"
    imgs, lights, inten, mask, n = _write_object(d, bit_depth=bit_depth)
    assert (d / "001.png").exists() and (d / "filenames.txt").read_text().split() == [
        f"{k:03d}.png" for k in range(1, 6)
    ]
    m = 2**bit_depth - 1
    quant = np.round(imgs * m) / m
    raw = jio.load_diligent(d, divide_intensities=False)
    assert raw.images.shape == (5, 8, 10, 3) and raw.images.dtype == np.float32
    np.testing.assert_array_equal(raw.images, quant.astype(np.float32))
    np.testing.assert_allclose(raw.lights, lights, atol=1e-8)
    np.testing.assert_allclose(raw.intensities, inten)
    np.testing.assert_array_equal(raw.mask, mask)
    assert raw.names == [f"{k:03d}.png" for k in range(1, 6)]
    div = jio.load_diligent(d)
    np.testing.assert_allclose(div.images, quant / inten[:, None, None, :], rtol=1e-6)
    grey = jio.load_diligent(d, grey=True)
    np.testing.assert_allclose(grey.images, div.images.mean(-1), rtol=1e-6)
    # Ground-truth normals: quantisation error only, and y up survives the PNG round trip.
    err = np.degrees(np.arccos(np.clip(np.sum(div.normals_gt * n, -1), -1, 1)))[mask]
    assert err.max() < (0.5 if bit_depth == 8 else 0.01)
    assert np.all(div.normals_gt[~mask] == 0)
    top = mask & (np.arange(8)[:, None] < 3)
    bottom = mask & (np.arange(8)[:, None] > 4)
    assert np.all(div.normals_gt[top, 1] > 0) and np.all(div.normals_gt[bottom, 1] < 0)


def test_diligent_grey_16bit_and_mat_normals(tmp_path):
    pytest.importorskip("scipy.io")
    d = tmp_path / "obj"
    imgs, lights, inten, mask, n = _write_object(d, colour=False, normals_mat=True)
    ds = jio.load_diligent(d, divide_intensities=False)
    assert ds.images.shape == (5, 8, 10)
    np.testing.assert_array_equal(ds.images, (np.round(imgs * 65535) / 65535).astype(np.float32))
    np.testing.assert_allclose(ds.normals_gt, n, atol=1e-15)  # the .mat is exact
    np.testing.assert_allclose(ds.intensities, np.repeat(inten[:, None], 3, 1))
    lin = jio.load_diligent(d, linearize=2.0, divide_intensities=False)
    np.testing.assert_allclose(lin.images, ds.images**2, rtol=1e-6)


def test_diligent_optional_files_absent(tmp_path, rng):
    d = tmp_path / "obj"
    jio.write_diligent(d, rng.random((3, 8, 10)), _lights()[:3])
    (d / "light_intensities.txt").unlink()
    ds = jio.load_diligent(d)
    assert ds.mask is None and ds.normals_gt is None
    np.testing.assert_array_equal(ds.intensities, np.ones(3))


def test_diligent_error_paths(tmp_path, rng):
    d = tmp_path / "obj"
    _write_object(d)
    _raises_naming(lambda: jio.load_diligent(tmp_path / "nope"), "nope")
    # filenames.txt count != light rows
    lines = (d / "light_directions.txt").read_text().splitlines()
    (d / "light_directions.txt").write_text("\n".join(lines[:-1]) + "\n")
    e = _raises_naming(lambda: jio.load_diligent(d), "light_directions.txt", match="filenames.txt")
    assert "4 light rows" in str(e) and "5 images" in str(e)
    (d / "light_directions.txt").write_text("\n".join(lines) + "\n")
    # intensity rows
    il = (d / "light_intensities.txt").read_text().splitlines()
    (d / "light_intensities.txt").write_text("\n".join(il[:3]) + "\n")
    _raises_naming(
        lambda: jio.load_diligent(d), "light_intensities.txt", match="3 light intensity rows"
    )
    (d / "light_intensities.txt").write_text("\n".join(il) + "\n")
    # an image of another size
    good = (d / "003.png").read_bytes()
    (d / "003.png").write_bytes(encode_png(np.zeros((8, 9, 3), np.uint16)))
    _raises_naming(lambda: jio.load_diligent(d), "003.png", match="differs from 001.png")
    # a corrupt image (flipped byte inside the image data: CRC mismatch)
    bad = bytearray(good)
    bad[good.index(b"IDAT") + 10] ^= 0xFF
    (d / "003.png").write_bytes(bytes(bad))
    _raises_naming(lambda: jio.load_diligent(d), "003.png", match="corrupt")
    (d / "003.png").write_bytes(good[: len(good) // 2])
    _raises_naming(lambda: jio.load_diligent(d), "003.png", match="truncated")
    (d / "003.png").unlink()
    _raises_naming(lambda: jio.load_diligent(d), "003.png", match="not found")
    (d / "003.png").write_bytes(good)
    # mask of another size
    mask_png = (d / "mask.png").read_bytes()
    (d / "mask.png").write_bytes(encode_png(np.zeros((4, 4), np.uint8)))
    _raises_naming(lambda: jio.load_diligent(d), "mask.png", match="differs")
    (d / "mask.png").write_bytes(mask_png)
    # a NaN light row
    (d / "light_directions.txt").write_text("\n".join(lines[:2] + ["nan 0 1"] + lines[3:]) + "\n")
    _raises_naming(lambda: jio.load_diligent(d), "light_directions.txt", match="NaN")
    (d / "light_directions.txt").write_text("\n".join(lines) + "\n")
    (d / "filenames.txt").unlink()
    _raises_naming(lambda: jio.load_diligent(d), "filenames.txt", match="not found")


def test_image_error_paths(tmp_path, rng):
    _raises_naming(lambda: jio.load_images([tmp_path / "missing.png"]), "missing.png")
    _raises_naming(lambda: jio.load_images(tmp_path / "nothing"), "nothing")
    (tmp_path / "junk.png").write_bytes(b"this is not a png at all")
    _raises_naming(lambda: jio.read_image(tmp_path / "junk.png"), "junk.png", match="not a PNG")
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    _raises_naming(lambda: jio.read_image(tmp_path / "junk.npy"), "junk.npy", match="cannot read")
    (tmp_path / "junk.tif").write_bytes(b"II*\x00garbage")
    junk_tif = tmp_path / "junk.tif"
    _raises_naming(lambda: jio.read_image(junk_tif), "junk.tif", match="cannot read TIFF")
    (tmp_path / "x.jpg").write_bytes(b"")
    _raises_naming(lambda: jio.read_image(tmp_path / "x.jpg"), "x.jpg", match="unsupported")
    nan = np.zeros((8, 10), np.float32)
    nan[2, 3] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    _raises_naming(lambda: jio.read_image(tmp_path / "nan.npy"), "nan.npy", match="NaN")
    np.save(tmp_path / "int.npy", np.zeros((8, 10), np.int32))
    _raises_naming(lambda: jio.read_image(tmp_path / "int.npy"), "int.npy", match="int32")
    # damaged PNGs: one-line errors that say what happened
    _save_pillow(tmp_path / "g8.png", rng.integers(0, 256, (8, 10)).astype(np.uint8))
    data = (tmp_path / "g8.png").read_bytes()
    (tmp_path / "g8.png").write_bytes(data[: len(data) - 30])
    _raises_naming(lambda: jio.read_image(tmp_path / "g8.png"), "g8.png", match="truncated")
    rgb = write_png(rng.integers(0, 65536, (8, 10, 3)).astype(np.uint16))
    for cut in (40, len(rgb) // 2, len(rgb) - 13):  # in IDAT's header, its data, its CRC
        (tmp_path / "cut.png").write_bytes(rgb[:cut])
        _raises_naming(lambda: jio.read_image(tmp_path / "cut.png"), "cut.png",
                       match="PNG file is truncated")
    crc_at = rgb.index(b"IEND") - 8  # the last 4 bytes of the IDAT chunk: its CRC
    bad = bytearray(rgb)
    bad[crc_at] ^= 0xFF
    (tmp_path / "crc.png").write_bytes(bytes(bad))
    e = _raises_naming(lambda: jio.read_image(tmp_path / "crc.png"), "crc.png",
                       match="PNG file is corrupt")
    assert "export it again" in str(e)
    bad = bytearray(rgb)
    bad[rgb.index(b"IDAT") + 10] ^= 0xFF  # inside the compressed data
    (tmp_path / "zlib.png").write_bytes(bytes(bad))
    _raises_naming(lambda: jio.read_image(tmp_path / "zlib.png"), "zlib.png", match="corrupt")
    (tmp_path / "empty.png").write_bytes(b"")
    _raises_naming(lambda: jio.read_image(tmp_path / "empty.png"), "empty.png",
                   match="not a PNG")
    # images of different channel counts
    (tmp_path / "a.png").write_bytes(encode_png(np.zeros((8, 10), np.uint16)))
    (tmp_path / "b.png").write_bytes(encode_png(np.zeros((8, 10, 3), np.uint16)))
    _raises_naming(
        lambda: jio.load_images([tmp_path / "a.png", tmp_path / "b.png"]), "b.png", match="channels"
    )


def test_data_error_is_value_error_and_pickles():
    import pickle

    e = DataError("some/file.txt", "is wrong\nreally", "fix it")
    assert isinstance(e, ValueError)
    assert str(e) == "some/file.txt: is wrong really; fix it"
    assert str(pickle.loads(pickle.dumps(e))) == str(e)


# ------------------------------------------------------------------------------ writers


def _results():
    n, mask = _sphere()
    est = n.copy()
    est[mask] = est[mask] + np.array([0.02, -0.01, 0.0])
    est[mask] /= np.linalg.norm(est[mask], axis=-1, keepdims=True)
    est[2, 4] = np.nan  # a failed pixel
    return n, est, mask


def test_write_results_files_and_summary(tmp_path):
    n, est, mask = _results()
    depth = np.where(mask, np.sqrt(np.clip(1 - n[..., 0] ** 2 - n[..., 1] ** 2, 0, None)), 0.0)
    status = np.where(mask, 0, 2)
    status[2, 4] = 1
    out = tmp_path / "res"
    summary = jio.write_results(
        out, est, mask=mask, imax=np.ones((8, 10)), albedo=np.ones((8, 10, 3)) * 0.5,
        depth=depth, status=status, status_names={0: "ok", 1: "failed", 2: "background"},
        normals_gt=n, settings={"map": "lambertian", "lights": 5, "tol": np.float32(1e-6)},
        mesh=None,
    )
    names = {p.name for p in out.iterdir()}
    assert {"normals.npy", "normals.png", "imax.npy", "albedo.npy", "depth.npy", "depth.png",
            "status.npy", "error_deg.npy", "summary.json"} <= names
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left
    np.testing.assert_array_equal(np.load(out / "normals.npy"), est.astype(np.float32))
    png = decode_png((out / "normals.png").read_bytes())
    assert png.dtype == np.uint8 and np.all(png[~mask] == 0) and np.all(png[2, 4] == 0)
    np.testing.assert_array_equal(png[mask & np.isfinite(est[..., 0])],
                                  np.round((est[mask & np.isfinite(est[..., 0])] + 1) / 2 * 255))
    dpng = decode_png((out / "depth.png").read_bytes())
    assert dpng.dtype == np.uint16 and dpng[mask].max() == 65535 and dpng[mask].min() == 0
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary
    assert on_disk["settings"] == {"map": "lambertian", "lights": 5, "tol": pytest.approx(1e-6)}
    st = on_disk["statistics"]
    ok = mask & np.isfinite(est[..., 0])
    ref = np.degrees(np.arctan2(np.linalg.norm(np.cross(est[ok], n[ok]), axis=-1),
                                np.sum(est[ok] * n[ok], -1)))
    ae = st["angular_error_deg"]
    assert ae["count"] == ok.sum() and ae["failed"] == 1
    assert ae["mean"] == pytest.approx(ref.mean(), rel=1e-4)
    assert ae["median"] == pytest.approx(np.median(ref), rel=1e-4)
    assert ae["p90"] == pytest.approx(np.percentile(ref, 90), rel=1e-4)
    assert ae["p99"] == pytest.approx(np.percentile(ref, 99), rel=1e-4)
    assert st["status_counts"] == {"ok": int(mask.sum()) - 1, "failed": 1}
    assert st["pixels_in_mask"] == mask.sum() and on_disk["shape"] == [8, 10]
    err = np.load(out / "error_deg.npy")
    assert np.isnan(err[~ok]).all() and np.isfinite(err[ok]).all()
    assert sorted(on_disk["files"]) == sorted(n for n in names if not n.startswith("."))


def test_writers_refuse_overwrite_and_force(tmp_path):
    n, est, mask = _results()
    out = tmp_path / "res"
    jio.write_results(out, est, mask=mask)
    e = _raises_naming(lambda: jio.write_results(out, est), "res", match="--force")
    assert "not empty" in str(e)
    jio.write_results(out, est, mask=None, overwrite=True)  # replaces the whole old output
    assert (out / "normals.npy").exists()
    # a file the user put into an earlier output is never deleted: refused, named
    (out / "extra.txt").write_text("mine")
    e = _raises_naming(lambda: jio.write_results(out, est, overwrite=True), "res",
                       match="extra.txt")
    assert isinstance(e, jio.OutputRefusedError)
    assert (out / "extra.txt").read_text() == "mine" and (out / "normals.npy").exists()
    (out / "extra.txt").unlink()
    (out / "notes").mkdir()  # a sub-folder too
    _raises_naming(lambda: jio.write_results(out, est, overwrite=True), "res", match="notes")
    (out / "notes").rmdir()
    # a non-empty directory that jaxps did not write is never deleted, even with --force
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    _raises_naming(
        lambda: jio.write_results(mine, est, overwrite=True), "mine", match="not written by jaxps"
    )
    assert (mine / "thesis.tex").read_text() == "precious"
    # an existing empty directory is fine; a file in the way is not
    (tmp_path / "empty").mkdir()
    jio.write_results(tmp_path / "empty", est)
    (tmp_path / "afile").write_text("")
    _raises_naming(lambda: jio.write_results(tmp_path / "afile", est, overwrite=True), "afile")
    # write_diligent follows the same rule
    _raises_naming(lambda: jio.write_diligent(out, np.zeros((3, 8, 10)), _lights()[:3]), "res",
                   match="--force")


def test_force_never_replaces_a_dataset_or_the_other_kind(tmp_path):
    """A folder written by `write_diligent` is input data: no results writer replaces it, and
    `write_diligent` does not replace results (the marker records the kind and the files)."""
    n, est, mask = _results()
    data = tmp_path / "data"
    imgs = np.full((3, 3, 3), 0.5)
    jio.write_diligent(data, imgs, _lights()[:3])
    before = {p.name: p.read_bytes() for p in data.iterdir()}
    marker = json.loads((data / ".jaxps-output").read_text())
    assert marker["kind"] == "dataset" and "001.png" in marker["files"]
    e = _raises_naming(lambda: jio.write_results(data, est, overwrite=True), "data",
                       match="dataset")
    assert isinstance(e, jio.OutputRefusedError)
    assert {p.name: p.read_bytes() for p in data.iterdir()} == before
    with pytest.raises(jio.OutputRefusedError, match="dataset"):
        jio.check_output_dir(data, overwrite=True)
    # a dataset may replace its own kind, holding only its own files
    jio.write_diligent(data, imgs * 0.5, _lights()[:3], overwrite=True)
    assert (data / "001.png").read_bytes() != before["001.png"]
    res = tmp_path / "res"
    jio.write_results(res, est)
    _raises_naming(lambda: jio.write_diligent(res, imgs, _lights()[:3], overwrite=True), "res",
                   match="results")
    assert (res / "normals.npy").exists()


def test_marker_of_earlier_versions_and_broken_markers(tmp_path):
    n, est, mask = _results()
    # the plain-text marker of earlier versions: replaceable while it holds only result files
    old = tmp_path / "old"
    old.mkdir()
    (old / ".jaxps-output").write_text("written by jaxps; replaceable with --force\n")
    (old / "normals.npy").write_bytes(b"x")
    jio.write_results(old, est, overwrite=True)
    assert np.load(old / "normals.npy").shape == est.shape
    # ... but not an old-marker folder with input data in it (what write_diligent used to write)
    olddata = tmp_path / "olddata"
    olddata.mkdir()
    (olddata / ".jaxps-output").write_text("written by jaxps; replaceable with --force\n")
    for f in ("001.png", "filenames.txt", "light_directions.txt"):
        (olddata / f).write_text("data")
    _raises_naming(lambda: jio.write_results(olddata, est, overwrite=True), "olddata",
                   match="001.png")
    assert (olddata / "001.png").read_text() == "data"
    # a damaged marker is never taken as permission
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / ".jaxps-output").write_text("{not json")
    (bad / "normals.npy").write_bytes(b"x")
    _raises_naming(lambda: jio.write_results(bad, est, overwrite=True), "bad", match="marker")
    assert (bad / "normals.npy").read_bytes() == b"x"


def test_check_not_input(tmp_path):
    data = tmp_path / "a" / "data"
    data.mkdir(parents=True)
    for out in (data, tmp_path / "a", tmp_path, data / ".." / "data"):
        with pytest.raises(jio.OutputRefusedError, match="input"):
            jio.check_not_input(out, [data])
    (tmp_path / "link").symlink_to(data)
    with pytest.raises(jio.OutputRefusedError, match="input"):
        jio.check_not_input(tmp_path / "link", [data])
    jio.check_not_input(data / "results", [data])  # inside the input: deletes nothing of it
    jio.check_not_input(tmp_path / "b", [data])


def test_failed_write_leaves_nothing(tmp_path):
    n, est, mask = _results()
    with pytest.raises(ValueError, match="albedo"):  # fails after normals were written
        jio.write_results(tmp_path / "res", est, albedo=np.ones((3, 3)))
    assert list(tmp_path.iterdir()) == []
    jio.write_results(tmp_path / "res", est)
    before = {p.name: p.read_bytes() for p in (tmp_path / "res").iterdir()}
    with pytest.raises(RuntimeError, match="boom"):
        with jio.OutputDir(tmp_path / "res", overwrite=True) as od:
            od.write_text("summary.json", "{}")
            raise RuntimeError("boom")
    assert {p.name: p.read_bytes() for p in (tmp_path / "res").iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["res"]


def test_atomic_write_bytes(tmp_path, monkeypatch):
    f = tmp_path / "a.bin"
    jio.atomic_write_bytes(f, b"old")
    jio.atomic_write_bytes(f, b"new")
    assert f.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["a.bin"]

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        jio.atomic_write_bytes(f, b"newer")
    assert f.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_output_dir_file_names(tmp_path):
    with pytest.raises(ValueError, match="plain file name"):
        with jio.OutputDir(tmp_path / "o") as od:
            od.write_text("../escape.txt", "x")
    assert not (tmp_path / "escape.txt").exists() and not (tmp_path / "o").exists()


def test_write_results_mesh(tmp_path):
    integrate = pytest.importorskip("jaxps.integrate", reason="jaxps.integrate not there yet")
    if not hasattr(integrate, "write_mesh"):
        pytest.skip("jaxps.integrate.write_mesh is not implemented yet")
    n, est, mask = _results()
    depth = np.where(mask, 1.0 - n[..., 0] ** 2, 0.0)
    jio.write_results(tmp_path / "res", n, mask=mask, depth=depth, mesh="ply", dx=0.5, dy=0.5)
    assert (tmp_path / "res" / "mesh.ply").read_bytes().startswith(b"ply")


def test_threaded_load_keeps_order_and_names_the_bad_file(tmp_path, monkeypatch):
    """Frames decoded by several threads land in their order; the first bad file in the
    stack's order is the one named (not whichever thread failed first)."""
    import jaxps.io._images as images_mod
    from jaxps.io._writers import encode_png

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 65536, (11, 9, 7, 3), dtype=np.uint16)
    for k, f in enumerate(frames):
        (tmp_path / f"{k:02d}.png").write_bytes(encode_png(f))
    threaded = jio.load_images(tmp_path)
    monkeypatch.setattr(images_mod, "LOAD_THREADS", 1)
    serial = jio.load_images(tmp_path)
    monkeypatch.undo()
    assert np.array_equal(threaded, serial)
    np.testing.assert_array_equal(threaded, (frames / 65535.0).astype(np.float32))
    for k in (4, 9):
        (tmp_path / f"{k:02d}.png").write_bytes(b"not a png at all")
    with pytest.raises(jio.DataError, match="04.png"):
        jio.load_images(tmp_path)
