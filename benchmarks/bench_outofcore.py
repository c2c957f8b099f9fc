"""Out-of-core ``jaxps solve``: a 5000×5000 stack of 8 16-bit PNGs within 2 GB.

    python benchmarks/bench_outofcore.py [--size 5000] [--lights 8] [--dir DIR]
                                         [--band-rows 256] [--in-memory] [--keep]

1. **make** (once per ``--dir``, in a subprocess): a bumpy hemisphere (a disc mask,
   ripples on it, an albedo texture) rendered with the eq. (12) map under a ring of lights,
   1 % noise, quantised to 16-bit grey PNGs, with ``mask.png``, ``lights.json`` and the
   true normals — all written band by band (``jaxps.io._bandwrite``), so making the data
   needs no more memory than solving it;
2. **solve**: ``jaxps solve DIR --map tagare-eq12 --out OUT`` under ``/usr/bin/time -v``
   (the banded path: ``--max-memory 2G``, or ``--band-rows N``; ``--in-memory``: the
   whole-image path, for comparison), reporting the peak RSS of the child, its wall time,
   the per-stage peaks the CLI prints, and the angular error of the normals against the
   truth (read band by band).

The machine this was measured on (two shared cores) makes wall times approximate.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def surface_rows(r0: int, r1: int, size: int):
    """Normals ``(rows, W, 3)``, mask and I_max of the bumpy hemisphere, rows ``r0:r1``."""
    c = (size - 1) / 2
    rad = 0.47 * size
    y = (c - np.arange(r0, r1, dtype=np.float64))[:, None] / rad
    x = (np.arange(size, dtype=np.float64) - c)[None, :] / rad
    r2 = x * x + y * y
    mask = r2 < 0.95**2
    zs = np.sqrt(np.clip(1.0 - r2, 1e-6, None))
    # z = sqrt(1 - r²) + a sin(f x) sin(f y): gradient of the sphere plus the ripples
    a, f = 0.01, 40.0
    p = -x / zs + a * f * np.cos(f * x) * np.sin(f * y)
    q = -y / zs + a * f * np.sin(f * x) * np.cos(f * y)
    n = np.stack(np.broadcast_arrays(-p, -q, np.ones_like(p)), axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    imax = 0.55 + 0.15 * np.sin(7.0 * x + 3.0 * y) * np.cos(5.0 * y)
    return n.astype(np.float32), mask, imax.astype(np.float32)


def make(directory: Path, size: int, k: int, band: int = 128, noise: float = 0.01) -> None:
    import jax.numpy as jnp

    import jaxps
    from jaxps.io._bandwrite import NpyRows, PngRows

    lights = np.asarray(jaxps.lights.ring(k, 35.0), np.float64)
    rmap = jaxps.reflectance.tagare_eq12()
    directory.mkdir(parents=True)
    (directory / "lights.json").write_text(json.dumps({"directions": lights.tolist()}))
    pngs = [PngRows(directory / f"img{i + 1:02d}.png", size, size, 1, np.uint16)
            for i in range(k)]
    mask_png = PngRows(directory / "mask.png", size, size, 1, np.uint8)
    truth = NpyRows(directory.parent / f"{directory.name}-normals.npy", (size, size, 3),
                    np.float32)
    for r0 in range(0, size, band):
        r1 = min(size, r0 + band)
        n, m, imax = surface_rows(r0, r1, size)
        img = np.asarray(jaxps.render(jnp.asarray(n), lights, rmap, jnp.asarray(imax),
                                      mask=jnp.asarray(m)))
        rng = np.random.default_rng([7, r0])
        img = img + noise * 0.6 * rng.standard_normal(img.shape, dtype=np.float32)
        q = np.round(np.clip(img, 0.0, 1.0) * 65535).astype(np.uint16)
        for i in range(k):
            pngs[i].write(q[i])
        mask_png.write(m.astype(np.uint8) * 255)
        truth.write(r0, np.where(m[..., None], n, 0.0))
    for p in pngs + [mask_png]:
        p.close()
    truth.close()


def peak_rss_and_wall(stderr: str) -> tuple[float, str]:
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", stderr)
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", stderr)
    return (int(rss.group(1)) / 1024**2 if rss else float("nan")), (wall.group(1) if wall else "?")


def angular_error(out: Path, truth: Path, band: int = 500) -> dict:
    from jaxps.io._bandwrite import npy_bands, read_npy_rows

    errs = []
    for r0, n in npy_bands(out / "normals.npy", band):
        g = read_npy_rows(truth, r0, r0 + len(n)).astype(np.float64)
        ok = np.all(np.isfinite(n), axis=-1) & (np.linalg.norm(g, axis=-1) > 0)
        cos = np.clip(np.sum(n[ok] * g[ok], axis=-1), -1.0, 1.0)
        errs.append(np.degrees(np.arccos(cos)).astype(np.float32))
    e = np.concatenate(errs)
    return {"pixels": int(e.size), "median_deg": float(np.median(e)),
            "p90_deg": float(np.percentile(e, 90))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=5000)
    ap.add_argument("--lights", type=int, default=8)
    ap.add_argument("--dir", default=None, help="data folder (default /tmp/jaxps-ooc-SIZE)")
    ap.add_argument("--max-memory", default="2G")
    ap.add_argument("--band-rows", type=int, default=None)
    ap.add_argument("--in-memory", action="store_true", help="the whole-image path instead")
    ap.add_argument("--integrate", default="auto")
    ap.add_argument("--keep", action="store_true", help="keep the output folder")
    ap.add_argument("--make-only", action="store_true")
    a = ap.parse_args()
    d = Path(a.dir or f"/tmp/jaxps-ooc-{a.size}")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if not d.exists():
        t0 = time.perf_counter()
        code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
                "from bench_outofcore import make; from pathlib import Path; "
                f"make(Path({str(d)!r}), {a.size}, {a.lights})")
        subprocess.run([sys.executable, "-c", code], check=True, env=env)
        print(f"made {d} ({a.lights} x {a.size}² 16-bit PNG) in {time.perf_counter() - t0:.0f} s")
    if a.make_only:
        return
    out = d.parent / f"{d.name}-out"
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "jaxps.cli", "solve", str(d), "--map", "tagare-eq12",
           "--out", str(out), "--integrate", a.integrate]
    if a.in_memory:
        cmd += ["--max-memory", "1000G"]
    elif a.band_rows:
        cmd += ["--band-rows", str(a.band_rows)]
    else:
        cmd += ["--max-memory", a.max_memory]
    print("$ /usr/bin/time -v " + " ".join(cmd), flush=True)
    r = subprocess.run(["/usr/bin/time", "-v"] + cmd, env=env, capture_output=True, text=True)
    print(r.stdout)
    rss, wall = peak_rss_and_wall(r.stderr)
    if r.returncode != 0:
        print(r.stderr[-3000:])
        raise SystemExit(r.returncode)
    err = angular_error(out, d.parent / f"{d.name}-normals.npy")
    print(f"peak RSS {rss:.2f} GiB, wall {wall}; normals vs truth: {err}")
    if not a.keep:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
