"""What ``ok`` promises on noisy data: how many pixels reported ok are far from the truth.

The scene is where a wrong normal can pass every residual test: the rim of a sphere under a
ring of lights, where most lights are shadowed and the few lit observations are dim. With
noise, a normal tilted towards the camera with a lower I_max (it puts the shadowed lights
in the light) fits the lit observations about as well as the right one
(``jaxps.solver._consensus``). Each row solves the same rendered sphere with ``--seeds``
noise draws and counts the ok pixels more than ``--bound`` degrees wrong.

    python benchmarks/bench_ok.py                         # 24², 8 lights at 40°, 1 % noise
    python benchmarks/bench_ok.py --noise 0.02 --seeds 20
    PYTHONPATH=/path/to/old/checkout python benchmarks/bench_ok.py   # another version

Measured (this machine, 24², 12 seeds, 1 % noise, eq. 12): before the consensus safeguard
(a1b66d9) 292 of 9106 ok pixels more than 10° wrong, the worst 51°; after it 8 of 9167, the
worst 21°.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=24, help="sphere image side (default 24)")
    ap.add_argument("--lights", type=int, default=8, help="ring of lights (default 8)")
    ap.add_argument("--zenith", type=float, default=40.0, help="their zenith, degrees")
    ap.add_argument("--noise", type=float, default=0.01, help="noise std (I_max = 1)")
    ap.add_argument("--seeds", type=int, default=12, help="noise draws (default 12)")
    ap.add_argument("--bound", type=float, default=10.0, help="error bound, degrees")
    args = ap.parse_args()

    import jaxps
    from jaxps import reflectance as rf

    s = jaxps.surfaces.sphere(args.size)
    lights = np.asarray(jaxps.lights.ring(args.lights, args.zenith))
    rmap = rf.tagare_eq12()
    images = np.asarray(jaxps.render(s.normals, lights, rmap, imax=1.0, mask=s.mask))
    print(f"jaxps {jaxps.__file__}")
    print(f"sphere {args.size}², {args.lights} lights at {args.zenith:g}°, eq. (12), noise "
          f"{args.noise:g}, {args.seeds} draws\n")
    print(f"| solve | ok pixels | ok > {args.bound:g}° | worst ok [°] | mean ok [°] |")
    print("|---|---|---|---|---|")
    for robust in (False, True):
        errors = []
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            noisy = images + args.noise * rng.standard_normal(images.shape) * s.mask
            noisy = np.maximum(noisy, 0.0).astype(np.float32)
            res = jaxps.solve(noisy, lights, rmap, mask=s.mask, robust=robust)
            err = np.asarray(jaxps.geometry.angular_error_deg(res.normals, s.normals))
            errors.append(err[np.asarray(res.ok)])
        e = np.concatenate(errors)
        print(f"| {'robust' if robust else 'plain'} | {e.size} | {int(np.sum(e > args.bound))} "
              f"| {e.max():.1f} | {e.mean():.2f} |")


if __name__ == "__main__":
    main()
