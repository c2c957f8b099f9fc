"""benchmarks/bench_diligent.py on tiny DiLiGenT folders written by jaxps.io.write_diligent, and
the stress scene of benchmarks/bench_robust.py written as such a folder."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("scipy")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_diligent as bd  # noqa: E402
import robust_baselines as rb  # noqa: E402

import jaxps  # noqa: E402


def sphere_object(directory: Path, size: int = 20, k: int = 12, outlier: bool = True):
    """A Lambertian sphere folder with a few bright outliers, ground truth as .mat."""
    sph = jaxps.surfaces.sphere(size)
    normals = np.asarray(sph.normals, dtype=np.float64)
    mask = np.asarray(sph.mask)
    lights = np.asarray(jaxps.lights.dome(k, 45.0), dtype=np.float64)
    images = 0.6 * np.clip(np.einsum("kc,hwc->khw", lights, normals), 0, None) * mask
    if outlier:
        rng = np.random.default_rng(0)
        images = np.where(rng.random(images.shape) < 0.05, np.minimum(images + 0.3, 1.0), images)
    jaxps.io.write_diligent(directory, images, lights, mask=mask, normals_gt=normals,
                            normals_mat=True)
    return normals, mask


def test_finds_scores_and_prints_published(tmp_path, capsys):
    sphere_object(tmp_path / "data" / "ballPNG")
    sphere_object(tmp_path / "data" / "nested" / "fooPNG", outlier=False)
    (tmp_path / "data" / "notanobject").mkdir()
    (tmp_path / "data" / "notanobject" / "filenames.txt").write_text("001.png\n")
    found = bd.find_objects(tmp_path)
    assert [bd.object_name(f) for f in found] == ["ball", "foo"]

    assert bd.main([str(tmp_path), "--methods", "LS", "L1-IRLS"]) == 0
    out = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in out.splitlines() if line.startswith("|")}
    # ball: the published LS / WG10 / ST14 / IA14 columns; foo: blank published columns
    assert "| 4.10 | 2.06 | 1.74 | 3.34 |" in rows["ball"]
    assert rows["foo"].rstrip().endswith("|  |  |  |  |")
    assert "15.39" in rows["average (2 objects)"]

    res = bd.score(found[1], ["LS", "L1-IRLS"], {})
    # noise-free Lambertian (16-bit): LS on all observations is biased only by the attached
    # shadows at the rim; L1 on the lit ones is near exact
    assert res["methods"]["L1-IRLS"]["median"] < 0.1
    assert res["methods"]["LS"]["unsolved"] == 0
    res = bd.score(found[0], ["LS", "L1-IRLS"], {})
    assert res["methods"]["L1-IRLS"]["median"] < 0.2 < res["methods"]["LS"]["median"]


def test_unsolved_pixels_count_as_90_degrees():
    gt = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    est = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 1.0]])
    np.testing.assert_allclose(rb.angular_errors(est, gt), [0.0, 90.0, 90.0])


def test_jaxps_method_and_no_objects(tmp_path, capsys):
    sphere_object(tmp_path / "potPNG", size=16, k=8, outlier=False)
    res = bd.score(tmp_path / "potPNG", ["jaxps:lambertian"], {})
    assert res["methods"]["jaxps:lambertian"]["median"] < 0.5
    assert bd.main([str(tmp_path / "nothing_here")]) == 1
    assert "no DiLiGenT object folder" in capsys.readouterr().err


def test_stress_scene_round_trip(tmp_path, capsys):
    """bench_robust --write produces a folder that bench_diligent scores like the in-memory
    run (16-bit PNGs are the rendered 16-bit levels)."""
    import bench_robust as br

    br.main(["--size", "32", "--lights", "12", "--methods", "LS", "trimmed LS",
             "--write", str(tmp_path / "stressPNG")])
    out = capsys.readouterr().out
    table = [line for line in out.splitlines() if line.startswith("| trimmed LS")]
    mean_in_memory = float(table[0].split("|")[2])
    res = bd.score(tmp_path / "stressPNG", ["trimmed LS"], {})
    assert res["methods"]["trimmed LS"]["mean"] == pytest.approx(mean_in_memory, abs=0.02)
    assert res["methods"]["trimmed LS"]["mean"] < 2.0


def test_miscalibrated_lights_have_the_asked_error():
    """bench_robust's calibration errors: unit directions whose angles to the true ones have
    the asked RMS, gains of the asked spread, and none for zero errors."""
    import bench_robust as br

    lights = np.asarray(br.stress_lights(400), np.float64)
    turned, gains, deg = br.miscalibrated(lights, 0.5, 0.02, seed=3)
    assert np.allclose(np.linalg.norm(turned, axis=1), 1.0)
    angles = np.rad2deg(np.arccos(np.clip(np.sum(turned * lights, axis=1), -1, 1)))
    assert np.allclose(angles, deg, atol=1e-6)
    assert np.sqrt(np.mean(deg**2)) == pytest.approx(0.5, rel=0.1)
    assert np.std(gains) == pytest.approx(0.02, rel=0.15)
    same, ones, zero = br.miscalibrated(lights, 0.0, 0.0)
    assert np.allclose(same, lights) and np.all(ones == 1.0) and np.all(zero < 1e-6)
