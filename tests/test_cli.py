"""The ``jaxps`` command line: round trip through a DiLiGenT folder, errors, exit codes.

Most tests call `jaxps.cli.main` in-process (the JAX compilations are shared between them);
``--help`` and one error path also run through the installed console script.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import matplotlib
import numpy as np
import pytest

import jaxps
import jaxps.io as jio
from jaxps import cli
from jaxps.surfaces import sphere

matplotlib.use("Agg")

SIZE = 32
IMAX = 0.6


def _lights12():
    return np.concatenate(
        [np.asarray(jaxps.lights.ring(6, 20.0)), np.asarray(jaxps.lights.ring(6, 40.0, 30.0))]
    )


@pytest.fixture(scope="module")
def scene():
    s = sphere(SIZE)
    lights = _lights12()
    images = np.asarray(
        jaxps.render(s.normals, lights, jaxps.reflectance.tagare_eq12(), IMAX, mask=s.mask)
    )
    return images, lights, np.asarray(s.mask), np.asarray(s.normals, dtype=np.float64)


@pytest.fixture(scope="module")
def diligent_dir(tmp_path_factory, scene):
    images, lights, mask, normals = scene
    d = tmp_path_factory.mktemp("data") / "sphereEq12"
    jio.write_diligent(d, images, lights, mask=mask, normals_gt=normals, bit_depth=16)
    return d


@pytest.fixture(scope="module")
def solved(tmp_path_factory, diligent_dir):
    """One ``jaxps solve`` run on the DiLiGenT folder, shared by the tests that read it."""
    out = tmp_path_factory.mktemp("solve") / "out"
    buf = io.StringIO()
    err = io.StringIO()
    old = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = buf, err
    try:
        rc = cli.main(["solve", str(diligent_dir), "--map", "tagare-eq12", "--out", str(out)])
    finally:
        sys.stdout, sys.stderr = old
    return rc, out, buf.getvalue(), err.getvalue()


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _leftovers(parent: Path, name: str) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.lstrip(".").startswith(name))


# ---------------------------------------------------------------------------------------------
# help and exit codes


def _console_script() -> Path:
    return Path(sys.executable).with_name("jaxps")


def test_help_via_console_script():
    exe = _console_script()
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "jaxps.cli"]
    r = subprocess.run(cmd + ["--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    for word in ("demo", "solve", "uniqueness", "exit codes", "data error"):
        assert word in r.stdout
    r = subprocess.run(cmd + ["solve", "/nonexistent/jaxps-data", "--map", "lambertian",
                              "--out", "/nonexistent/jaxps-out"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == cli.EXIT_DATA
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxps: error: "), r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "command, words",
    [
        ("demo", ["--out", "--size", "--noise", "--force", "exit codes"]),
        ("solve", ["--map", "--out", "--imax", "--gamma", "--force", "--integrate", "--grey",
                   "tagare-eq12", "auto", "DiLiGenT", "exit codes"]),
        ("uniqueness", ["--map", "--zenith", "--azimuths", "--resolution", "--plot",
                        "Theorem 6.1", "exit codes"]),
    ],
)
def test_help_each_subcommand(capsys, command, words):
    assert cli.main([command, "--help"]) == 0
    text = capsys.readouterr().out
    for w in words:
        assert w in text, w


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["nonsense"],
        ["solve", "x", "--map", "bogus", "--out", "y"],
        ["solve", "x", "--map", "lambertian"],
        ["solve", "x", "--map", "lambertian", "--model-tolerance", "1.5", "--out", "y"],
        ["uniqueness", "--map", "tagare-eq12", "--zenith", "25", "--azimuths", "0", "120"],
        ["uniqueness", "--map", "tagare-eq12", "--zenith", "95", "--azimuths", "0", "120", "240"],
        ["uniqueness", "--map", "lambertian", "--zenith", "20", "30", "--azimuths", "0", "1", "2"],
        ["demo", "--size", "3"],
    ],
)
def test_usage_errors(capsys, argv, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written anywhere
    assert cli.main(argv) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "error" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# the DiLiGenT round trip


def test_solve_roundtrip(solved, scene):
    rc, out, stdout, stderr = solved
    assert rc == 0, stderr
    _, _, mask, normals = scene
    n = np.load(out / "normals.npy")
    assert n.shape == (SIZE, SIZE, 3) and n.dtype == np.float32
    err, stats = jio.angular_error_stats(n, normals, mask)
    assert stats["failed"] == 0 and stats["count"] == int(mask.sum())
    # Only the 16-bit quantisation separates the data from the model: measured median
    # 0.001°, max 0.002° (the ground-truth PNG itself is 16-bit, ~0.001°).
    assert stats["median"] < 0.01
    assert stats["max"] < 0.05
    # I_max is per pixel (eq. 16): the rendered value comes back.
    imax = np.load(out / "imax.npy")
    np.testing.assert_allclose(imax[mask], IMAX, rtol=2e-3)
    summary = json.loads((out / "summary.json").read_text())
    counts = summary["statistics"]["status_counts"]  # over the mask
    # A pixel or two may end MAX_STEPS (float32 LM at its xtol; varies from run to run) with
    # an accurate normal all the same (checked above for every pixel).
    assert set(counts) <= {"CONVERGED", "MAX_STEPS"}
    assert counts["CONVERGED"] >= 0.99 * mask.sum()
    assert summary["settings"]["map"] == "tagare-eq12"
    k = len(json.loads((out / "summary.json").read_text())["settings"]["lights"])
    assert summary["settings"]["model_tolerance"] == cli.default_model_tolerance(k)
    # the map with its values (eq. 12: c = 2.578), not only the arrays' shapes
    assert "roughness=Array(2.578" in summary["settings"]["map_repr"]
    for f in ("depth.npy", "mesh.ply", "status.npy", "error_deg.npy", "normals.png"):
        assert (out / f).exists(), f
    depth = np.load(out / "depth.npy")
    assert np.all(np.isfinite(depth[mask])) and np.all(np.isnan(depth[~mask]))
    assert "angular error vs ground truth" in stdout and "CONVERGED" in stdout
    assert "solving:" in stderr and "100.0%" in stderr  # the progress bar


def test_solve_refuses_existing_output_then_force(solved, diligent_dir, capsys):
    rc, out, _, _ = solved
    assert rc == 0
    before = (out / "normals.npy").read_bytes()
    argv = ["solve", str(diligent_dir), "--map", "tagare-eq12", "--out", str(out)]
    assert cli.main(argv) == cli.EXIT_OUTPUT_EXISTS
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--force" in err[0]
    assert (out / "normals.npy").read_bytes() == before
    # An earlier jaxps output is replaced with --force (no dct/none leftovers of the old one).
    assert cli.main(argv + ["--force", "--integrate", "none", "-q"]) == 0
    assert not (out / "depth.npy").exists()
    np.testing.assert_array_equal(np.load(out / "normals.npy"), np.load(io.BytesIO(before)))


def test_force_never_replaces_foreign_directory(tmp_path, diligent_dir, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    argv = ["solve", str(diligent_dir), "--map", "lambertian", "--out", str(out), "--force"]
    assert cli.main(argv) == cli.EXIT_OUTPUT_EXISTS
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert (out / "thesis.tex").read_text() == "precious"


def test_force_never_deletes_input_data(tmp_path, scene, capsys):
    """The data-loss cases: ``--out`` on the data folder itself, on a folder above it, on a
    jaxps-rendered dataset, on an earlier output the user added files to. Each is refused with
    exit code 4 and one line, and every input byte stays."""
    images, lights, mask, normals = scene
    data = tmp_path / "sets" / "ball"
    jio.write_diligent(data, images[:, :8, :8], lights, mask=mask[:8, :8], bit_depth=16)
    before = {p.name: p.read_bytes() for p in data.iterdir()}
    other = tmp_path / "other"
    jio.write_diligent(other, images[:, :8, :8], lights, bit_depth=8)
    for out, why in ((data, "input"), (data.parent, "input"), (other, "dataset")):
        argv = ["solve", str(data), "--map", "lambertian", "--out", str(out), "--force", "-q"]
        assert cli.main(argv) == cli.EXIT_OUTPUT_EXISTS
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], err
    assert {p.name: p.read_bytes() for p in data.iterdir()} == before
    assert (other / "001.png").exists()
    # an earlier output with a file of the user's in it: refused, the file named and kept
    res = tmp_path / "res"
    argv = ["solve", str(data), "--map", "lambertian", "--out", str(res), "-q",
            "--integrate", "none"]
    assert cli.main(argv) == 0
    (res / "figure.pdf").write_text("mine")
    assert cli.main(argv + ["--force"]) == cli.EXIT_OUTPUT_EXISTS
    assert "figure.pdf" in capsys.readouterr().err
    assert (res / "figure.pdf").read_text() == "mine"
    (res / "figure.pdf").unlink()
    assert cli.main(argv + ["--force"]) == 0  # only its own files: replaced


def test_output_appearing_during_the_run_exits_4(tmp_path, diligent_dir, monkeypatch, capsys):
    """The loser of two runs on one ``--out`` exits 4 (the output exists), not 3."""
    out = tmp_path / "race"
    real = jio.write_results

    def racing(path, *a, **k):
        real(path, np.zeros((2, 2, 3)), mesh=None)  # the other run wins
        return real(path, *a, **k)

    monkeypatch.setattr(jio, "write_results", racing)
    argv = ["solve", str(diligent_dir), "--map", "lambertian", "--out", str(out), "-q",
            "--integrate", "none"]
    assert cli.main(argv) == cli.EXIT_OUTPUT_EXISTS
    assert "not empty" in capsys.readouterr().err


def test_persistent_compilation_cache(tmp_path, diligent_dir, monkeypatch):
    """The command line stores its compilations in the persistent cache by default (a
    directory of ours here; ``JAXPS_CACHE_DIR`` or ``--cache-dir``), and not with
    ``--no-cache`` or ``JAXPS_NO_COMPILATION_CACHE=1``."""
    import os

    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "JAXPS_NO_COMPILATION_CACHE"}
    env["JAXPS_CACHE_DIR"] = str(cache)
    exe = _console_script()
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "jaxps.cli"]
    r = subprocess.run(cmd + ["solve", str(diligent_dir), "--map", "lambertian", "--out",
                              str(tmp_path / "o1"), "-q", "--integrate", "none"],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    entries = [p for p in cache.rglob("*") if p.is_file()]
    assert len(entries) >= 1
    # The solver's chunk function is stored too (`jaxps.solver._exported`); a second
    # process loads it instead of tracing, with the same result.
    assert list((cache / "jaxps-exported").glob("chunk-*.bin"))
    r = subprocess.run(cmd + ["solve", str(diligent_dir), "--map", "lambertian", "--out",
                              str(tmp_path / "o2"), "-q", "--integrate", "none"],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "o2" / "normals.npy"),
                                  np.load(tmp_path / "o1" / "normals.npy"))
    # In-process: which directory is enabled, and none with --no-cache or the variable.
    calls = []
    monkeypatch.setattr(jaxps.solver, "enable_compilation_cache", lambda p=None: calls.append(p))
    argv = ["solve", str(tmp_path / "missing"), "--map", "lambertian", "--out", str(tmp_path / "o")]
    assert cli.main(argv + ["--cache-dir", str(cache)]) == cli.EXIT_DATA
    assert cli.main(argv + ["--no-cache"]) == cli.EXIT_DATA
    assert calls == [str(cache)]
    monkeypatch.undo()
    monkeypatch.setenv("JAXPS_NO_COMPILATION_CACHE", "1")
    assert jaxps.enable_compilation_cache(tmp_path / "other") is None
    assert not (tmp_path / "other").exists()


def _truncate_png(d: Path):
    f = d / "003.png"
    f.write_bytes(f.read_bytes()[:200])


def _drop_filename(d: Path):
    lines = (d / "filenames.txt").read_text().splitlines()
    (d / "filenames.txt").write_text("\n".join(lines[:-1]) + "\n")


def _remove_lights(d: Path):
    (d / "light_directions.txt").unlink()


def _bad_light_row(d: Path):
    lines = (d / "light_directions.txt").read_text().splitlines()
    lines[4] = "0.1 nan 0.9"
    (d / "light_directions.txt").write_text("\n".join(lines) + "\n")


def _small_mask(d: Path):
    from jaxps.io._writers import encode_png

    (d / "mask.png").write_bytes(encode_png(np.full((8, 8), 255, np.uint8)))


def _missing_image(d: Path):
    (d / "007.png").unlink()


@pytest.mark.parametrize(
    "corrupt, words",
    [
        (_truncate_png, ["003.png"]),
        (_drop_filename, ["light_directions.txt", "11"]),
        (_remove_lights, ["light_directions.txt", "not found"]),
        (_bad_light_row, ["light_directions.txt"]),
        (_small_mask, ["mask.png"]),
        (_missing_image, ["007.png"]),
    ],
    ids=["truncated-png", "count-mismatch", "missing-lights", "nan-light", "mask-size",
         "missing-image"],
)
def test_corrupt_inputs_one_line_nothing_written(
    tmp_path, diligent_dir, capsys, corrupt, words
):
    data = _copy(diligent_dir, tmp_path / "data")
    corrupt(data)
    out = tmp_path / "out"
    rc = cli.main(["solve", str(data), "--map", "lambertian", "--out", str(out)])
    assert rc == cli.EXIT_DATA
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("jaxps: error: ")
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert _leftovers(tmp_path, "out") == []  # neither OUT nor a hidden staging directory


def test_plain_image_folder_colour(tmp_path, capsys, scene):
    """A folder of colour .npy images with a lights.json: solved on grey, per-channel albedo.

    Same lights, sphere and map as the round trip, so the solver's compilation is reused."""
    grey, lights, mask, normals = scene
    rgb_albedo = np.array([0.9, 0.6, 0.3])
    d = tmp_path / "folder"
    d.mkdir()
    for k, img in enumerate(grey):
        np.save(d / f"img{k + 1}.npy", (img[..., None] * rgb_albedo).astype(np.float32))
    (d / "lights.json").write_text(json.dumps({"directions": lights.tolist()}))
    from jaxps.io._writers import encode_png

    (d / "mask.png").write_bytes(encode_png(mask.astype(np.uint8) * 255))
    out = tmp_path / "out"
    rc = cli.main(["solve", str(d), "--map", "tagare-eq12", "--out", str(out), "-q"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "colour (solved on grey)" in captured.out
    _, stats = jio.angular_error_stats(np.load(out / "normals.npy"), normals, mask)
    assert stats["median"] < 0.01
    # grey = channel mean, so I_max = IMAX * mean(albedo); each channel's albedo is the
    # least-squares scale of that channel against the fitted shading R(i_l, n).
    np.testing.assert_allclose(np.median(np.load(out / "imax.npy")[mask]),
                               IMAX * rgb_albedo.mean(), rtol=1e-3)
    albedo = np.load(out / "albedo.npy")
    assert albedo.shape == (SIZE, SIZE, 3)
    np.testing.assert_allclose(np.median(albedo[mask], axis=0), IMAX * rgb_albedo, rtol=1e-3)
    # --per-channel: every channel solved with its map (here the same one), the normals
    # combined; the albedo is each channel's own I_max.
    out_pc = tmp_path / "out_pc"
    rc = cli.main(["solve", str(d), "--map", "tagare-eq12", "--out", str(out_pc), "-q",
                   "--per-channel"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "colour (one map per channel)" in captured.out
    _, stats = jio.angular_error_stats(np.load(out_pc / "normals.npy"), normals, mask)
    assert stats["median"] < 0.01 and stats["failed"] == 0
    np.testing.assert_allclose(np.median(np.load(out_pc / "albedo.npy")[mask], axis=0),
                               IMAX * rgb_albedo, rtol=1e-3)
    summary = json.loads((out_pc / "summary.json").read_text())
    assert len(summary["settings"]["per_channel_maps"]) == 3
    # Without a light file: one data-error line naming the fix.
    (d / "lights.json").unlink()
    assert cli.main(["solve", str(d), "--map", "lambertian", "--out", str(tmp_path / "o2")]) \
        == cli.EXIT_DATA
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--lights" in err[0]
    assert not (tmp_path / "o2").exists()


@pytest.mark.slow  # the bilevel joint fit compiles for ~1 min on two shared cores
def test_map_auto(tmp_path, capsys):
    import jaxps.fit

    if not hasattr(jaxps.fit, "joint"):
        pytest.skip("jaxps.fit.joint is not available yet (fitting issue)")
    s = sphere(16)
    lights = _lights12()
    images = np.asarray(jaxps.render(s.normals, lights, jaxps.reflectance.tagare_eq12(), 0.6,
                                     mask=s.mask))
    out, captured, stats = _solve_map_auto(tmp_path, s, lights, images, capsys)
    assert "--map auto" in captured.out and "well posed" in captured.out
    assert stats["median"] < 1.0


def _solve_map_auto(tmp_path, s, lights, images, capsys, *more):
    """``jaxps solve --map auto`` (and the options ``more``) on ``images`` of the sphere
    ``s`` written as a DiLiGenT folder: ``(out, captured, error stats)``, the exit code
    checked."""
    d = tmp_path / "data"
    jio.write_diligent(d, images, lights, mask=np.asarray(s.mask),
                       normals_gt=np.asarray(s.normals), bit_depth=16)
    out = tmp_path / "out"
    rc = cli.main(["solve", str(d), "--map", "auto", "--out", str(out), "-q",
                   "--integrate", "none", *more])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    _, stats = jio.angular_error_stats(np.load(out / "normals.npy"), np.asarray(s.normals),
                                       np.asarray(s.mask))
    return out, captured, stats


@pytest.mark.slow  # the joint fits compile for ~1 min on two shared cores
def test_map_auto_solves_a_surface_of_two_materials_per_pixel(tmp_path, capsys):
    """Shiny on the left half, matte on the right: ``--map auto`` offers the fitted map's
    diffuse part, solves every pixel with the map that explains it, and records the split
    in ``summary.json``."""
    import json

    s = sphere(20)
    lights = _lights12()
    shiny = jaxps.reflectance.three_lobed(jaxps.reflectance.TorranceSparrowLobe(1.0, 3.0), 0.5)
    left = np.arange(20)[None, :] * np.ones((20, 1)) < 10
    images = np.where(
        left[None], np.asarray(jaxps.render(s.normals, lights, shiny, 0.6, mask=s.mask)),
        np.asarray(jaxps.render(s.normals, lights, shiny.diffuse_part(), 0.6, mask=s.mask)))
    out, captured, stats = _solve_map_auto(tmp_path, s, lights, images, capsys)
    assert "materials: the map's diffuse part explains" in captured.out
    frac = json.loads((out / "summary.json").read_text())["settings"]["materials"][
        "pixel_fraction"]
    assert 0.2 < frac[1] < 0.6 and sum(frac) == pytest.approx(1.0)
    assert stats["mean"] < 0.3


@pytest.mark.slow  # the joint fits compile for ~1 min on two shared cores
def test_map_auto_per_channel_refits_every_channel_from_the_grey_map(tmp_path, capsys):
    """``--map auto --per-channel`` on a white highlight over a coloured diffuse part: the
    family from the grey fit, each channel's map refitted from it (its ratio of diffuse
    part to highlight recorded in ``summary.json``), the normals combined."""
    import json

    s = sphere(20)
    lights = _lights12()
    diffuse = (0.5, 0.35, 0.2)
    images = np.stack([np.asarray(jaxps.render(
        s.normals, lights, jaxps.reflectance.three_lobed(
            jaxps.reflectance.TorranceSparrowLobe(1.0, 3.0), d), 0.6, mask=s.mask))
        for d in diffuse], axis=-1)
    out, captured, stats = _solve_map_auto(tmp_path, s, lights, images, capsys,
                                           "--per-channel")
    assert "every channel refitted from the grey map" in captured.out
    settings = json.loads((out / "summary.json").read_text())["settings"]
    assert len(settings["per_channel_fits"]) == 3 and len(settings["per_channel_maps"]) == 3
    assert stats["mean"] < 0.1


# ---------------------------------------------------------------------------------------------
# uniqueness and demo


def test_uniqueness_paper_rig(tmp_path, capsys):
    plot = tmp_path / "J.png"
    argv = ["uniqueness", "--map", "tagare-eq12", "--zenith", "25", "--azimuths", "0", "120",
            "-120", "--resolution", "30", "--plot", str(plot), "--strict"]
    # --strict: exit code 5 for the paper's rig, which is not unique (Fig. 16).
    assert cli.main(argv) == cli.EXIT_NOT_UNIQUE
    out = capsys.readouterr().out
    assert "NOT unique" in out and "witness" in out  # J changes sign; a witness pair
    assert "normalized equation (17): UNIQUE" in out
    assert "completeness" in out
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The picture is not overwritten without --force (checked before the analysis).
    before = plot.read_bytes()
    assert cli.main(argv) == cli.EXIT_OUTPUT_EXISTS
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert plot.read_bytes() == before


def test_demo_writes_outputs_and_table(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--size", "32", "-q"]) == 0
    text = capsys.readouterr().out
    assert "lambertian" in text and "tagare-eq12" in text and "AMBIGUOUS" in text
    for f in ("normals.npy", "depth.npy", "summary.json", "table.txt", "fig_normals.png",
              "fig_errors.png", "fig_needles.png", "fig_depth.png", "fig_unnormalized.png"):
        assert (out / f).exists(), f
    errs = json.loads((out / "summary.json").read_text())["settings"]["errors_deg"]
    # The Lambertian map must be far worse than the true map (paper: 19.46° vs 1.82°).
    assert errs["lambertian"]["rms"] > 10.0
    assert errs["tagare-eq12"]["median"] < 2.0
    assert errs["lambertian"]["median"] > 10 * errs["tagare-eq12"]["median"]
    # Second run: refused without --force.
    assert cli.main(["demo", "--out", str(out), "--size", "32", "-q"]) == \
        cli.EXIT_OUTPUT_EXISTS


# ---------------------------------------------------------------------------------------------
# the progress bar


def test_progress_bar_log_and_tty():
    log = io.StringIO()
    bar = cli.ProgressBar("solving", stream=log)
    bar.begin(100)
    bar(50, 100)
    bar(100, 100)
    lines = log.getvalue().splitlines()
    assert len(lines) == 3 and "50.0%" in lines[1] and "100/100 px" in lines[2]
    assert "\r" not in log.getvalue() and "compiling" in lines[0]  # CI logs: plain lines

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    bar = cli.ProgressBar("solving", stream=tty)
    bar(10, 100)
    bar(100, 100)
    assert tty.getvalue().count("\r") == 2 and tty.getvalue().endswith("\n")
    # drawn although this "terminal" reports no size (tqdm alone would draw nothing)
    assert "100.0%" in tty.getvalue().rsplit("\r", 1)[-1]
    quiet = io.StringIO()
    off = cli.ProgressBar(stream=quiet, enabled=False)
    off.begin(5)
    off(5, 5)
    assert quiet.getvalue() == ""


@pytest.mark.parametrize(
    "exc, code, words",
    [
        (RuntimeError("boom"), cli.EXIT_UNEXPECTED, ["unexpected RuntimeError: boom", "--debug"]),
        (KeyboardInterrupt(), cli.EXIT_INTERRUPTED, ["interrupted"]),
        (jio.DataError("x.png", "is broken", "fix it"), cli.EXIT_DATA, ["x.png: is broken"]),
    ],
)
def test_exception_to_exit_code(monkeypatch, capsys, exc, code, words):
    def fail(args):
        raise exc

    monkeypatch.setattr(cli, "_cmd_demo", fail)
    assert cli.main(["demo"]) == code
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxps: error: ")
    for w in words:
        assert w in lines[0]
    # --debug (before or after the subcommand) adds the traceback.
    for argv in (["--debug", "demo"], ["demo", "--debug"]):
        assert cli.main(argv) == code
        err = capsys.readouterr().err
        assert "Traceback" in err and err.strip().splitlines()[-1].startswith("jaxps: error: ")


def test_unwritable_out_is_refused_before_solving(tmp_path, diligent_dir, monkeypatch, capsys):
    """An --out whose parent is a file (or not writable) is found before the images are
    loaded, with exit code 4 and one line (it used to surface after the solve as a bug)."""
    blocker = tmp_path / "file"
    blocker.write_text("x")

    def no_solve(*a, **k):  # pragma: no cover - must not be reached
        raise AssertionError("solve ran")

    monkeypatch.setattr(jaxps, "solve", no_solve)
    argv = ["solve", str(diligent_dir), "--map", "lambertian", "--out",
            str(blocker / "out"), "-q"]
    assert cli.main(argv) == cli.EXIT_OUTPUT_EXISTS
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a directory" in err[0], err


def test_robust_solve_records_inliers(tmp_path, diligent_dir, capsys):
    out = tmp_path / "rob"
    argv = ["solve", str(diligent_dir), "--map", "lambertian", "--robust", "on", "--out",
            str(out), "-q", "--integrate", "none"]
    assert cli.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    inl = summary["settings"]["inliers"]
    assert inl["observations_inliers"] <= inl["observations_usable"]
    assert 0.5 < inl["inlier_fraction"] <= 1.0
    assert (out / "outlier_fraction.png").exists()
    frac = np.load(out / "outlier_fraction.npy")
    assert frac.shape == np.load(out / "normals.npy").shape[:2]
    assert "outliers" in summary["statistics"]


@pytest.mark.parametrize("per_channel", [False, True])
def test_colour_channel_clipped_under_light_intensities_is_dropped(tmp_path, scene, capsys,
                                                                   per_channel):
    """DiLiGenT's case: the red channel clipped at the highlights, per-light and per-channel
    intensities divided out by the loader (so the clipped values form no plateau any more,
    in colour or in grey): the observations are dropped, not fitted."""
    images, lights, mask, normals = scene
    k = len(lights)
    inten = np.random.default_rng(3).uniform(0.8, 1.2, (k, 3))
    gain = np.array([1.0 / 0.7, 0.6, 0.3]) / images.max()  # red clips above 70 % of its peak
    raw = np.minimum(images[..., None] * gain * inten[:, None, None, :], 1.0)
    data = tmp_path / "clipped"
    jio.write_diligent(data, raw.astype(np.float32), lights, intensities=inten, mask=mask,
                       normals_gt=normals, bit_depth=16)
    out = tmp_path / "out"
    argv = ["solve", str(data), "--map", "tagare-eq12", "--out", str(out), "-q",
            "--integrate", "none"] + (["--per-channel"] if per_channel else [])
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    n_clipped = int(np.sum((raw >= 1.0).any(axis=-1) & mask))
    assert n_clipped > 0 and f"{int(np.sum((raw >= 1.0).any(axis=-1)))} saturated " \
        "observations dropped" in printed
    status = np.load(out / "status.npy")
    ok = mask & (status == int(jaxps.Status.CONVERGED))
    assert ok.sum() >= 0.95 * mask.sum()
    err, _ = jio.angular_error_stats(np.load(out / "normals.npy"), normals, ok)
    assert np.nanmax(err) < 0.05


def test_solve_with_intrinsics_integrates_perspective_depth(tmp_path, scene):
    """A folder with K.txt: perspective integration (depth along the optical axis, mean 1),
    a mesh in camera coordinates, the camera in summary.json; --integrate dct is refused."""
    images, lights, mask, normals = scene
    cam = jaxps.Camera.perspective(np.array([[400.0, 0, 16.0], [0, 400.0, 16.0], [0, 0, 1]]))
    data = tmp_path / "persp"
    jio.write_diligent(data, images, lights, mask=mask, bit_depth=16, camera=cam)
    out = tmp_path / "out"
    argv = ["solve", str(data), "--map", "tagare-eq12", "--out", str(out), "-q"]
    assert cli.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["camera"]["perspective"] is True
    depth = np.load(out / "depth.npy")
    np.testing.assert_allclose(np.nanmean(depth[mask]), 1.0, rtol=1e-3)
    head = (out / "mesh.ply").read_bytes()[:400]
    assert b"element vertex" in head
    assert cli.main(argv[:-1] + ["--integrate", "dct", "--force", "-q"]) == cli.EXIT_USAGE
