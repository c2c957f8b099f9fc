"""Load time of a DiLiGenT-size image folder: 96 16-bit RGB PNGs of 612×512.

    python benchmarks/bench_load.py [--frames 96] [--repeat 3] [--baseline DIR] [--keep DIR]

Renders a sphere under a dome of lights with `jaxps.render` (the m-lobed map of eq. 12,
coloured albedo, a little noise so that all 16 bits carry information), writes it with
`jaxps.io.write_diligent` (libpng with its adaptive row filters, mostly Paeth, as in
DiLiGenT's own files; the table shows the filter counts), then times
`jaxps.io.load_images` on the frames, in a fresh process per run, median over ``--repeat``
runs.

``--baseline DIR``: also time the ``jaxps`` package found in ``DIR`` (e.g. a checkout of an
older commit: ``git worktree add /tmp/old <commit>``), alternating its runs with those of this
tree so that load on a shared machine hits both alike, and check that both loaded the same
samples (a checksum). If ``DIR`` has no importable ``jaxps``, only this tree is timed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
import zlib
from collections import Counter
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent.parent  # this tree's root


def make_folder(d: Path, frames: int, shape=(512, 612)) -> list[Path]:
    import jaxps
    import jaxps.io as jio

    s = jaxps.surfaces.sphere(shape, radius=0.45 * min(shape))
    lights = jaxps.lights.dome(frames, 50.0)
    grey = np.asarray(jaxps.render(s.normals, lights, jaxps.reflectance.tagare_eq12(),
                                   imax=0.8, mask=s.mask))  # (K, H, W)
    rng = np.random.default_rng(0)
    albedo = np.array([0.95, 0.7, 0.45], np.float32)
    images = grey[..., None] * albedo + rng.normal(0, 2e-4, grey.shape + (3,))
    jio.write_diligent(d, np.clip(images, 0, 1).astype(np.float32), np.asarray(lights),
                       mask=np.asarray(s.mask), bit_depth=16)
    return [d / n for n in (d / "filenames.txt").read_text().split()]


def filter_counts(png: Path) -> Counter:
    """Row filter types of a non-interlaced PNG (0 None, 1 Sub, 2 Up, 3 Average, 4 Paeth)."""
    data = png.read_bytes()
    pos, idat, hdr = 8, [], None
    while pos < len(data):
        n = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        if kind == b"IHDR":
            hdr = data[pos + 8 : pos + 8 + n]
        elif kind == b"IDAT":
            idat.append(data[pos + 8 : pos + 8 + n])
        pos += 12 + n
    w, h = int.from_bytes(hdr[:4], "big"), int.from_bytes(hdr[4:8], "big")
    bpp = {0: 1, 2: 3, 4: 2, 6: 4}[hdr[9]] * hdr[8] // 8
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8)
    return Counter(raw.reshape(h, 1 + w * bpp)[:, 0].tolist())


def child(files: list[str], repeat: int) -> None:
    """Runs in the timed process: import, load ``repeat`` times, print JSON."""
    import jaxps.io as jio

    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        imgs = jio.load_images(files)
        times.append(time.perf_counter() - t0)
    print(json.dumps({"file": jio.__file__, "times": times, "shape": list(imgs.shape),
                      "sha1": hashlib.sha1(imgs.tobytes()).hexdigest()}))


def run(root: Path, files_arg: str, repeat: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, __file__, "--child", files_arg, "--repeat", str(repeat)],
                       env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(r.stderr.strip().splitlines()[-1] if r.stderr else "failed")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    if not Path(out["file"]).resolve().is_relative_to(root.resolve()):
        raise RuntimeError(f"imported {out['file']}, not the jaxps of {root}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per tree")
    ap.add_argument("--baseline", type=Path, help="a directory holding an older jaxps package")
    ap.add_argument("--keep", type=Path, help="write the folder here (kept) instead of a temp")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(Path(args.child).read_text().split("\n"), args.repeat)

    sys.path.insert(0, str(HERE))  # the folder is written by this tree's jaxps
    with tempfile.TemporaryDirectory() as tmp:
        d = args.keep if args.keep is not None else Path(tmp) / "obj"
        t0 = time.perf_counter()
        files = make_folder(d, args.frames)
        t_write = time.perf_counter() - t0
        listing = Path(tmp) / "files.txt"
        listing.write_text("\n".join(str(f) for f in files))
        mb = sum(f.stat().st_size for f in files) / 2**20
        filters = filter_counts(files[0])
        print(f"{len(files)} frames 612×512 16-bit RGB, {mb:.0f} MiB, written in {t_write:.1f} s;"
              f" row filters of {files[0].name} (type: rows): {dict(sorted(filters.items()))}")
        trees = [("this tree", HERE)]
        if args.baseline is not None:
            trees.insert(0, ("baseline", args.baseline))
        results = {name: [] for name, _ in trees}
        sha = {}
        for _ in range(args.repeat):  # one process per run, the trees alternating
            for name, root in list(trees):
                try:
                    out = run(root, str(listing), 1)
                except RuntimeError as e:
                    print(f"{name} ({root}): not timed ({e})")
                    trees.remove((name, root))
                    del results[name]
                    continue
                results[name] += out["times"]
                sha[name] = out["sha1"]
        print(f"\n| jaxps | load {len(files)} frames (median of {args.repeat}) | per frame |")
        print("|---|---|---|")
        for name, root in trees:
            t = float(np.median(results[name]))
            print(f"| {name} ({root}) | {t:.2f} s | {1e3 * t / len(files):.1f} ms |")
        if len(results) == 2:
            (a, ta), (b, tb) = ((k, float(np.median(v))) for k, v in results.items())
            same = "identical samples" if sha[a] == sha[b] else "DIFFERENT samples"
            print(f"\nspeed-up {ta / tb:.1f}× ({same})")


if __name__ == "__main__":
    main()
