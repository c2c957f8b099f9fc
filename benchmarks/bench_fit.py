"""The jaxps.fit issue scenario: eq. (12) sphere, 8 lights at 40°, 1 % noise, wrong start.

Prints the recovered parameters and their relative errors for the calibration fit (known
normals) and the joint fit (unknown normals, bilevel), compile and run times separately, the
accuracy of the normals solved with the fitted map against the true map, and the verdict on
the ill-posed 25° three-light rig with unknown I_max (SPEC §6).

    python benchmarks/bench_fit.py [--size 64]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import jaxps
import jaxps.fit as fit
import jaxps.surfaces
from jaxps import reflectance as rf

TRUE = dict(rho_fsc=1.0, rho_norm=0.5, c=2.578, b=0.0)
START = dict(rho_fsc=0.6, rho_norm=0.8, c=1.5, rho_bsc=0.05)


def params(rmap):
    return dict(rho_fsc=float(rmap.lobe_terms[0].albedo), rho_norm=float(rmap.lobe_terms[1].albedo),
                c=float(rmap.lobe_terms[0].roughness), b=float(rmap.b))


def show(title, est, extra, scale=1.0):
    parts = []
    for k in ("rho_fsc", "rho_norm", "c"):
        v = est[k] * (scale if k != "c" else 1.0)
        parts.append(f"{k}={v:.4f} ({100 * abs(v - TRUE[k]) / TRUE[k]:.2f} %)")
    parts.append(f"b={est['b'] * scale:.2e}")
    print(f"{title:<34} " + "  ".join(parts))
    print(f"{'':<34} compile {extra.get('time_compile_s', float('nan')):.2f} s, fit "
          f"{extra.get('time_fit_s', float('nan')):.2f} s")


def normal_errors(img, lights, rmap, mask, normals, imax):
    sol = jaxps.solve(img, lights, rmap, imax=imax, mask=mask)
    err = np.asarray(sol.angular_error_deg(normals))
    sel = np.asarray(sol.ok)
    return float(np.mean(err[sel])), float(np.sqrt(np.mean(err[sel] ** 2))), int(sel.sum())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--noise", type=float, default=0.01)
    args = ap.parse_args()
    sph = jaxps.surfaces.sphere(args.size)
    lights = jaxps.lights.ring(8, 40.0)
    img = jaxps.render(sph.normals, lights, rf.tagare_eq12(), 1.0, mask=sph.mask,
                       noise_std=args.noise, key=jax.random.key(0))
    img.block_until_ready()
    r0 = rf.tagare_eq12(**START)
    print(f"sphere {args.size}², 8 lights at 40°, {100 * args.noise:g} % noise, "
          f"start {START}, devices {jax.devices()}")

    t = time.perf_counter()
    cal = fit.calibrate(img, lights, sph.normals, r0, imax=1.0)
    t_cal = time.perf_counter() - t
    show("calibrate (known normals, I_max=1)", params(cal.rmap), cal.report.extra)
    cal_g = fit.calibrate(img, lights, sph.normals, r0)
    show("calibrate (global I_max, gauge)", params(cal_g.rmap), cal_g.report.extra,
         scale=cal_g.imax)

    t = time.perf_counter()
    jt = fit.joint(img, lights, r0, imax=1.0, mask=sph.mask)
    t_joint = time.perf_counter() - t
    show("joint (eq. 17, I_max=1)", params(jt.rmap), jt.report.extra)
    t = time.perf_counter()
    jt16 = fit.joint(img, lights, r0, mask=sph.mask)
    t_joint16 = time.perf_counter() - t
    p16 = params(jt16.rmap)
    show("joint (eq. 16, per-pixel I_max)", p16, jt16.report.extra, scale=1.0 / p16["rho_fsc"])
    print(f"{'':<34} (eq. 16 rows are ratios to rho_fsc, which is the gauge)")
    print(f"wall: calibrate {t_cal:.2f} s, joint eq.17 {t_joint:.2f} s "
          f"(2 starts), joint eq.16 {t_joint16:.2f} s")
    print(f"joint eq.17 condition number {jt.report.condition_number:.3g}, well posed "
          f"{jt.report.well_posed}; eq.16 {jt16.report.condition_number:.3g}, "
          f"{jt16.report.well_posed}")

    print("\nnormals (eq. 17, I_max = 1): mean / rms angular error, pixels ok")
    for name, m in [("true map", rf.tagare_eq12()), ("calibrated map", cal.rmap),
                    ("joint-fitted map", jt.rmap), ("start map", r0)]:
        mean, rms, n = normal_errors(img, lights, m, sph.mask, sph.normals, 1.0)
        print(f"  {name:<18} {mean:7.3f}° {rms:7.3f}°  {n}")

    print("\nill-posed case: 25° three-light rig (0°, 120°, −120°), unknown I_max (SPEC §6)")
    l3 = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
    s3 = jaxps.surfaces.sphere(32)
    img3 = jaxps.render(s3.normals, l3, rf.tagare_eq12(), 1.0, mask=s3.mask,
                        noise_std=args.noise, key=jax.random.key(1))
    bad = fit.joint(img3, l3, rf.tagare_eq12(1.0, 0.8, 0.0, 1.5), mask=s3.mask)
    rep = bad.report
    print(f"  well posed: {rep.well_posed}; condition number {rep.condition_number:.3g}; "
          f"redundancy {rep.extra['n_rows'] - rep.n_unknowns}; AMBIGUOUS "
          f"{100 * rep.extra['ambiguous_fraction']:.1f} %")
    for i, s in enumerate(rep.extra["starts"]):
        print(f"  start {i}: loss {s['loss']:.3g}  " + ", ".join(
            f"{k.split('.', 1)[1]}={v:.4g}" for k, v in s["params"].items()))
    print("  " + rep.message)

    print("\nmodel selection (known normals, I_max = 1)")
    maps = {
        "lambertian": rf.Lambertian(0.8),
        "phong": rf.phong_three_lobed(0.5, 0.5, 0.0, 10.0),
        "torrance-sparrow": r0,
        "trowbridge-reitz": rf.trowbridge_reitz_three_lobed(0.5, 0.5, 0.0, 0.3),
        "m-lobed (TS+Phong+N)": rf.MLobedMap(
            (rf.TorranceSparrowLobe(0.6, 1.5), rf.PhongLobe(0.2, 5.0), rf.NormalLobe(0.6)), 0.02),
    }
    print(fit.compare_models(img, lights, maps, normals=sph.normals, imax=1.0))


if __name__ == "__main__":
    main()
