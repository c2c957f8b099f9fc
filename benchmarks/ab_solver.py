"""Paired A/B timing of ``jaxps.solve`` between two versions of jaxps, in one process.

The VM this project is measured on drifts by 1.5-2x within minutes (a neighbour's load,
not visible as steal time), so the run times of two separate processes cannot resolve a
10 % change. Here both versions run in the same process, on the same data, their calls
alternating (new, base, base, new, ...), and the change is reported as the median of the
per-pair ratios new/base: drift that lasts longer than one pair cancels. An A/A run (both
sides the same commit) measured the method's spread at ±2-3 % on this VM (K = 8 at 256²
and K = 96 at 128², 10 pairs).

The base version is exported from git (``git archive REV jaxps``) into a temporary folder
and imported as the package ``jaxps_base``; the working tree's ``jaxps`` is the new one.
Each side builds its map from its own ``reflectance`` module (the solver checks the map's
classes). First-call times (compile) are printed too, but they are one sample each, not
paired.

    python benchmarks/ab_solver.py --base HEAD --case 8:256 --noise 0 0.01
    python benchmarks/ab_solver.py --base HEAD~3 --case 96:128 --pairs 20
    python benchmarks/ab_solver.py --base HEAD --case 8:256 --kwargs "multistart=False"
    python benchmarks/ab_solver.py --base HEAD --case 8:256 --cold --pairs 4

With ``--cold`` every timed call starts from empty compilation caches
(``jax.clear_caches()``, jaxps' cache of the start's tables, no persistent cache), so the
pairs time the first call, compile included, and the ratio resolves a change of the
compile time the same way.

Data: the benchmark scene and rigs of ``bench_solver.py`` (eq. 12, I_max varying), with
Gaussian noise of ``--noise`` times the mean intensity, clipped at 0.
"""

from __future__ import annotations

import argparse
import ast
import atexit
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def export_base(rev: str, dest: Path) -> None:
    """``git archive REV jaxps`` unpacked as ``dest/jaxps_base``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "jaxps"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    (dest / "jaxps").rename(dest / "jaxps_base")


def parse_kwargs(text: str) -> dict:
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, _, value = item.partition("=")
        out[key.strip()] = ast.literal_eval(value.strip())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", default="HEAD", help="git revision of the base version")
    ap.add_argument("--case", default="8:256", help="K:SIDE (SIDE² pixels)")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0])
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--kwargs", default="", help='extra solve arguments, e.g. "robust=True"')
    ap.add_argument("--cold", action="store_true",
                    help="clear the compilation caches before every call (time the first call)")
    args = ap.parse_args()
    k, side = (int(v) for v in args.case.split(":"))
    extra = parse_kwargs(args.kwargs)

    if args.cold:  # the persistent cache would turn a cold call into a warm one
        os.environ["JAXPS_NO_COMPILATION_CACHE"] = "1"
        jax.config.update("jax_enable_compilation_cache", False)
    tmp = Path(tempfile.mkdtemp(prefix="jaxps_ab_"))
    atexit.register(shutil.rmtree, tmp, True)
    export_base(args.base, tmp)
    sys.path.insert(0, str(tmp))
    import jaxps_base
    from bench_solver import rig, scene

    import jaxps

    lights = rig(k)
    n_true, imax_true = scene(side * side)
    clean = np.asarray(jaxps.render(n_true, lights, jaxps.reflectance.tagare_eq12(),
                                    imax=imax_true))
    print(f"base {args.base} vs working tree; K = {k}, {side}², {args.pairs} pairs, "
          f"jax {jax.__version__}")
    if args.cold:
        print("cold: every timed call compiles (its times are first calls)")
    print("| noise | version | first call s | best ms | median ms | median ° | ok |")
    print("|---|---|---|---|---|---|---|")
    for noise in args.noise:
        rng = np.random.default_rng(1)
        images = clean if not noise else np.maximum(
            clean + noise * clean.mean() * rng.normal(size=clean.shape), 0.0)
        calls = {}
        for name, pkg in (("new", jaxps), ("base", jaxps_base)):
            rmap = pkg.reflectance.tagare_eq12()
            calls[name] = (lambda pkg=pkg, rmap=rmap: pkg.solve(images, lights, rmap, **extra))
        first, acc = {}, {}
        for name, call in calls.items():
            t = time.perf_counter()
            out = jax.block_until_ready(call())
            first[name] = time.perf_counter() - t
            err = np.asarray(jaxps.geometry.angular_error_deg(np.asarray(out.normals), n_true))
            ok = np.asarray(out.status) == 0
            acc[name] = (float(np.median(err[ok])) if ok.any() else float("nan"), ok.mean())
        times = {name: [] for name in calls}
        for r in range(args.pairs):
            for name in (("new", "base") if r % 2 == 0 else ("base", "new")):
                if args.cold:
                    jax.clear_caches()
                    for pkg in (jaxps, jaxps_base):  # jaxps' own: the start's tables
                        getattr(pkg.solver._start, "_HOST_TABLES", {}).clear()
                t = time.perf_counter()
                jax.block_until_ready(calls[name]())
                times[name].append(time.perf_counter() - t)
        for name in calls:
            ts = np.asarray(times[name]) * 1e3
            print(f"| {noise:g} | {name} | {first[name]:.2f} | {ts.min():.1f} | "
                  f"{np.median(ts):.1f} | {acc[name][0]:.2e} | {acc[name][1]:.4f} |")
        ratio = np.asarray(times["new"]) / np.asarray(times["base"])
        print(f"noise {noise:g}: new/base, median of the per-pair ratios {np.median(ratio):.3f} "
              f"(quartiles {np.percentile(ratio, 25):.3f}-{np.percentile(ratio, 75):.3f})")


if __name__ == "__main__":
    main()
