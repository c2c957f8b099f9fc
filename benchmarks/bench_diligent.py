r"""Score photometric stereo methods on every DiLiGenT object folder found under ROOT.

An object folder is one holding ``filenames.txt``, ``light_directions.txt``,
``light_intensities.txt``, ``mask.png`` and ``Normal_gt.mat`` (the layout of Shi et al.,
CVPR 2016; see `jaxps.io.load_diligent`, which divides by the light intensities and reads the
ground truth from ``Normal_gt.mat``). Colour images are solved on their grey (channel mean).
The observations the loader finds saturated (any channel at the sensor's ceiling, before the
intensities are divided out: ``Dataset.saturated``) are left out by every method.
No data ships with jaxps: download DiLiGenT and point ROOT at it (``pmsData/``).

Per object and method: the mean and median angular error against ``Normal_gt.mat`` over the
mask (pixels with a valid ground truth), **unsolved pixels counted as 90°** (zero or
non-finite normals), and the time. The table also shows the published mean errors of the
classic calibrated methods on the benchmark where known — LS (Woodham 1980), WG10 (Wu et al.
ACCV 2010), ST14 (Shi et al. TPAMI 2014), IA14 (Ikehata & Aizawa CVPR 2014) — as quoted in
jaxps issue 14; other entries are left blank (not verified here). The "average" row
averages the per-object means over the objects found; the published averages are over the
ten DiLiGenT objects and comparable only when all ten are present.

Methods (``--methods``): the NumPy baselines of ``robust_baselines.py`` (``LS``, ``L1-IRLS``,
``SBL``, ``trimmed LS``) and ``jaxps:<map>`` for `jaxps.solve` with a named map
(`jaxps.reflectance.MAP_NAMES`, e.g. ``jaxps:lambertian``, ``jaxps:tagare-eq12``) or
``jaxps:auto`` (what ``jaxps solve --map auto`` runs, see ``bench_robust.py``);
``--jaxps-kwargs`` passes extra keywords (JSON) to `jaxps.solve`.

    python benchmarks/bench_diligent.py ~/data/DiLiGenT/pmsData
    python benchmarks/bench_diligent.py ROOT --methods LS L1-IRLS jaxps:lambertian jaxps:auto
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robust_baselines import METHODS as BASELINES  # noqa: E402
from robust_baselines import angular_errors  # noqa: E402

REQUIRED = ("filenames.txt", "light_directions.txt", "light_intensities.txt", "mask.png",
            "Normal_gt.mat")

#: Published mean angular errors [°] on DiLiGenT (as quoted in issue 14); absent = unknown.
PUBLISHED: dict[str, dict[str, float]] = {
    "ball": {"LS": 4.10, "WG10": 2.06, "ST14": 1.74, "IA14": 3.34},
    "cat": {"LS": 8.41, "ST14": 6.12},
    "pot1": {"LS": 8.89, "ST14": 6.51},
    "average": {"LS": 15.39, "ST14": 10.30, "IA14": 10.60},
}
PUBLISHED_COLUMNS = ("LS", "WG10", "ST14", "IA14")
DEFAULT_METHODS = ("LS", "L1-IRLS", "jaxps:lambertian")


def find_objects(root) -> list[Path]:
    """Every folder under ``root`` (itself included) holding all of `REQUIRED`, sorted."""
    root = Path(root)
    found = {p.parent for p in root.rglob("filenames.txt")}
    return sorted(d for d in found if all((d / f).is_file() for f in REQUIRED))


def object_name(folder: Path) -> str:
    """``ballPNG`` → ``ball`` (DiLiGenT's folder names), lower case."""
    name = folder.name
    return (name[:-3] if name.upper().endswith("PNG") and len(name) > 3 else name).lower()


def run_method(name: str, images, lights, mask, jaxps_kwargs, saturated=None) -> np.ndarray:
    """Normals ``(H, W, 3)`` of method ``name`` (zero where not solved). ``saturated``: the
    observations the loader found clipped (bool, the images' shape, or ``None``), left out
    by every method: NaN for the baselines (which use finite observations only), the
    ``saturation`` argument of jaxps (once the light intensities are divided out, clipped
    values are no longer at one level that a solver could detect)."""
    if name in BASELINES:
        out = np.zeros(mask.shape + (3,))
        obs = images[:, mask]
        if saturated is not None:
            obs = np.where(saturated[:, mask], np.nan, obs)
        out[mask] = BASELINES[name](obs, lights).normals
        return out
    if name.startswith("jaxps:"):
        import jaxps
        from jaxps import reflectance as rf

        map_name = name.split(":", 1)[1]
        if map_name == "auto":
            from bench_robust import auto_solve

            return auto_solve(images, lights, mask, jaxps_kwargs, saturation=saturated)[0]
        sat = {} if saturated is None else {"saturation": saturated}
        res = jaxps.solve(images, lights, rf.by_name(map_name), mask=mask,
                          **{**sat, **jaxps_kwargs})
        return np.asarray(res.normals)
    raise ValueError(f"unknown method {name!r}: one of {', '.join(BASELINES)} or jaxps:<map>")


def score(folder: Path, methods, jaxps_kwargs) -> dict:
    from jaxps.io import load_diligent

    ds = load_diligent(folder, grey=True)
    images = np.asarray(ds.images, dtype=np.float32)
    saturated = None if ds.saturated is None or not ds.saturated.any() else ds.saturated
    gt = ds.normals_gt
    valid = np.linalg.norm(gt, axis=-1) > 0
    mask = ds.mask & valid
    out = {"name": object_name(folder), "path": str(folder), "k": images.shape[0],
           "pixels": int(mask.sum()), "methods": {}}
    for m in methods:
        t = time.perf_counter()
        n = run_method(m, images, ds.lights, mask, jaxps_kwargs, saturated)
        dt = time.perf_counter() - t
        e = angular_errors(n[mask], gt[mask])
        out["methods"][m] = {"mean": float(e.mean()), "median": float(np.median(e)),
                             "unsolved": int(np.sum(e >= 90.0)), "time_s": dt}
        print(f"  {out['name']} / {m}: mean {e.mean():.2f}°, median {np.median(e):.2f}° "
              f"({dt:.1f} s)", file=sys.stderr, flush=True)
    return out


def _fmt(v) -> str:
    return "" if v is None else f"{v:.2f}"


def table(results, methods) -> str:
    head = ["object", "K", "pixels"] + [f"{m} mean / median [°]" for m in methods] + [
        f"{c} (published)" for c in PUBLISHED_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        pub = PUBLISHED.get(r["name"], {})
        cells = [r["name"], str(r["k"]), str(r["pixels"])]
        cells += [f"{r['methods'][m]['mean']:.2f} / {r['methods'][m]['median']:.2f}"
                  + (f" ({r['methods'][m]['unsolved']} unsolved)"
                     if r["methods"][m]["unsolved"] else "") for m in methods]
        cells += [_fmt(pub.get(c)) for c in PUBLISHED_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    if results:
        avg = [f"{np.mean([r['methods'][m]['mean'] for r in results]):.2f}" for m in methods]
        pub = PUBLISHED["average"]
        lines.append("| " + " | ".join(
            [f"average ({len(results)} objects)", "", ""] + avg
            + [_fmt(pub.get(c)) for c in PUBLISHED_COLUMNS]) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="folder to search for DiLiGenT object folders")
    ap.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS),
                    help=f"default: {' '.join(DEFAULT_METHODS)}")
    ap.add_argument("--objects", nargs="*", help="only these object names (e.g. ball cat)")
    ap.add_argument("--jaxps-kwargs", default="{}", help="JSON dict for jaxps.solve")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args(argv)
    for m in args.methods:
        if m not in BASELINES and not m.startswith("jaxps:"):
            ap.error(f"unknown method {m!r}: one of {', '.join(BASELINES)} or jaxps:<map>")
    folders = find_objects(args.root)
    if args.objects:
        folders = [f for f in folders if object_name(f) in {o.lower() for o in args.objects}]
    if not folders:
        print(f"no DiLiGenT object folder (with {', '.join(REQUIRED)}) under {args.root}",
              file=sys.stderr)
        return 1
    kwargs = json.loads(args.jaxps_kwargs)
    results = [score(f, args.methods, kwargs) for f in folders]
    print(table(results, args.methods))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
