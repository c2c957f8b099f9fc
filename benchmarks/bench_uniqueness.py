"""Time the whole uniqueness analysis of one rig (paper §V–VII), first call vs repeat.

The first call of each step includes tracing and XLA compilation; the repeat reuses the
compiled functions (same map structure, number of lights and grid shapes). Results are numpy
(already synchronised), so wall time is measured directly.

Run: ``python benchmarks/bench_uniqueness.py [--x64]``.
"""

from __future__ import annotations

import argparse
import time

import jax

import jaxps
from jaxps import uniqueness as u


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--x64", action="store_true", help="run the grids in float64")
    parser.add_argument("--resolution", type=int, default=90)
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", args.x64)

    rmap = jaxps.reflectance.tagare_eq12()
    lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    n1 = jaxps.geometry.unit_from_angles(jax.numpy.deg2rad(50.0), 0.0)
    steps = {
        "theorem61 (grid + Lemma 5.3 + witness search)": lambda: u.theorem61(
            rmap, lights, resolution=args.resolution
        ),
        "normalized_uniqueness (theorems + search)": lambda: u.normalized_uniqueness(
            rmap, lights
        ),
        "find_witness (n1 = 50°, azimuth 0)": lambda: u.find_witness(
            rmap, lights, n1=n1, azimuth=0.0
        ),
        "completeness (exact)": lambda: u.completeness(lights),
        "optimize_rig (300 Adam steps + certificate)": lambda: u.optimize_rig(rmap, lights),
    }
    print(f"device: {jax.devices()[0]}, x64: {args.x64}, resolution {args.resolution}")
    total_first = total_repeat = 0.0
    for name, fn in steps.items():
        _, first = _timed(fn)
        _, repeat = _timed(fn)
        total_first += first
        total_repeat += repeat
        print(f"{name:50s} first {first:7.2f} s   repeat {repeat:7.3f} s")
    print(f"{'total':50s} first {total_first:7.2f} s   repeat {total_repeat:7.3f} s")


if __name__ == "__main__":
    main()
