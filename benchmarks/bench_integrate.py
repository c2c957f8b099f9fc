"""Benchmark of jaxps.integrate: speed against NumPy/SciPy transforms, accuracy, noise.

    python benchmarks/bench_integrate.py [--size 1024] [--repeat 11]

Prints three tables:

1. speed: compile time (``jit(...).lower(...).compile()``) separately from the median run time
   (``block_until_ready``) of Frankot–Chellappa against a NumPy ``rfft2``/``irfft2`` pair,
   of the DCT Poisson solver against a SciPy ``dctn``/``idctn`` pair (both on float32 arrays
   of the same size), and of the masked solver on a 256² sphere;
2. accuracy: rms depth error (up to the constant) of each method on analytic surfaces;
3. robustness: rms depth error against the standard deviation of Gaussian gradient noise.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft

import jaxps.integrate as I
import jaxps.surfaces as S


def median_time(fn, *args, repeat):
    jax.block_until_ready(fn(*args))  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def paired_times(fa, args_a, fb, args_b, *, repeat):
    """Median run times of two functions timed alternately, so that load changes on a shared
    machine hit both alike."""
    jax.block_until_ready(fa(*args_a))
    jax.block_until_ready(fb(*args_b))
    ta, tb = [], []
    for _ in range(repeat):
        for f, args, acc in ((fa, args_a, ta), (fb, args_b, tb)):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            acc.append(time.perf_counter() - t0)
    return float(np.median(ta)), float(np.median(tb))


def compiled(fn, *args):
    t0 = time.perf_counter()
    exe = jax.jit(fn).lower(*args).compile()
    return exe, time.perf_counter() - t0


def rms_err(est, ref, mask=None):
    e = np.asarray(est, float) - np.asarray(ref, float)
    if mask is not None:
        e = e[np.asarray(mask)]
    e = e - e.mean()
    return float(np.sqrt(np.mean(e**2)))


def speed_table(n, repeat):
    rng = np.random.default_rng(0)
    p_np = rng.standard_normal((n, n)).astype(np.float32)
    q_np = rng.standard_normal((n, n)).astype(np.float32)
    p, q = jnp.asarray(p_np), jnp.asarray(q_np)
    rows = []

    fc, c_fc = compiled(lambda p, q: I.frankot_chellappa(p, q), p, q)
    t_fc, t_np = paired_times(
        fc, (p, q), lambda a: np.fft.irfft2(np.fft.rfft2(a), s=a.shape), (p_np,), repeat=repeat
    )
    rows.append((f"frankot_chellappa {n}²", c_fc, t_fc, "numpy rfft2+irfft2", t_np))

    dct, c_dct = compiled(lambda p, q: I.poisson_dct(p, q), p, q)
    t_dct, t_sp = paired_times(
        dct, (p, q), lambda a: scipy.fft.idctn(scipy.fft.dctn(a, type=2), type=2), (p_np,),
        repeat=repeat,
    )
    rows.append((f"poisson_dct {n}²", c_dct, t_dct, "scipy dctn+idctn", t_sp))

    ball = S.sphere(256)
    mask = ball.mask & (ball.normals[..., 2] > 0.2)
    ms, c_ms = compiled(
        lambda p, q, m: I.masked_poisson(p, q, m, return_info=True), ball.p, ball.q, mask
    )
    t_ms = median_time(ms, ball.p, ball.q, mask, repeat=max(3, repeat // 2))
    steps = int(ms(ball.p, ball.q, mask)[1].num_steps)
    ms0, c_ms0 = compiled(
        lambda p, q, m: I.masked_poisson(p, q, m, precondition=False, return_info=True),
        ball.p, ball.q, mask,
    )
    t_ms0 = median_time(ms0, ball.p, ball.q, mask, repeat=max(3, repeat // 2))
    info0 = ms0(ball.p, ball.q, mask)[1]
    steps0 = f"{int(info0.num_steps)} steps" + ("" if bool(info0.converged) else " (max)")

    print(f"\n## Speed (float32, CPU, {os.cpu_count()} cores; median of {repeat} runs)\n")
    print(f"| {'jaxps':<30} | compile s | run ms | {'baseline':<20} | base ms | ratio |")
    print(f"|{'-' * 32}|-----------|--------|{'-' * 22}|---------|-------|")
    for name, c, t, bname, tb in rows:
        print(f"| {name:<30} | {c:9.2f} | {t * 1e3:6.1f} | {bname:<20} | {tb * 1e3:7.1f} "
              f"| {t / tb:5.2f} |")
    print(f"| {'masked_poisson 256² (DCT-PCG)':<30} | {c_ms:9.2f} | {t_ms * 1e3:6.1f} | "
          f"{f'{steps} steps':<20} |         |       |")
    print(f"| {'masked_poisson 256² (plain CG)':<30} | {c_ms0:9.2f} | {t_ms0 * 1e3:6.1f} | "
          f"{steps0:<20} |         |       |")


def accuracy_table(n):
    key = jax.random.key(0)
    x, y = (np.asarray(a, float) for a in S.pixel_grid(n))
    cases = []
    # Periodic, band-limited sinusoid.
    a, b = 2 * np.pi * 3 / n, 2 * np.pi * 2 / n
    z = np.sin(a * x) * np.cos(b * y)
    cases.append(("sinusoid (periodic)", z, a * np.cos(a * x) * np.cos(b * y),
                  -b * np.sin(a * x) * np.sin(b * y), None))
    # Non-periodic quadratic and a sphere cap covering the whole rectangle.
    s = 1.0 / n
    z = s * (0.5 * x**2 - x * y + 1.5 * y**2) + 0.3 * x
    cases.append(("quadratic", z, s * (x - y) + 0.3, s * (-x + 3 * y), None))
    cap = S.sphere(n, radius=2.0 * n)
    cases.append(("sphere cap R=2N", cap.depth, cap.p, cap.q, None))
    ball = S.sphere(n)
    inner = ball.mask & (ball.normals[..., 2] > 0.2)
    cases.append(("sphere, mask n_z>0.2", ball.depth, ball.p, ball.q, inner))
    cases.append(("sphere, full mask", ball.depth, ball.p, ball.q, ball.mask))
    for name in ("fractal", "mulvanney", "ogilvy", "sand_ripple"):
        surf = getattr(S, name)(key, 2 * n, rms=1.0)
        half = getattr(S, name)(key, n, rms=1.0)
        cases.append((f"{name} (periodic, rms 1)", half.depth, half.p, half.q, None))
        crop = (slice(n // 4, n // 4 + n), slice(n // 3, n // 3 + n))
        cases.append((f"{name} crop (non-periodic)", surf.depth[crop], surf.p[crop],
                      surf.q[crop], None))

    print(f"\n## Accuracy: rms depth error up to a constant ({n}², float32, unit pixels)\n")
    print(f"| {'surface':<32} | depth rms |      fft |      dct |   masked |")
    print(f"|{'-' * 34}|-----------|----------|----------|----------|")
    for name, z, p, q, m in cases:
        mm = np.ones(np.shape(z), bool) if m is None else np.asarray(m)
        pz = jnp.where(mm, jnp.asarray(p, jnp.float32), 0.0)
        qz = jnp.where(mm, jnp.asarray(q, jnp.float32), 0.0)
        e_fft = rms_err(I.frankot_chellappa(pz, qz), z, mm)
        e_dct = rms_err(I.poisson_dct(pz, qz), z, mm)
        e_ms = rms_err(I.masked_poisson(p, q, mm), z, mm)
        zr = np.asarray(z, float)[mm]
        print(f"| {name:<32} | {zr.std():9.3g} | {e_fft:8.2e} | {e_dct:8.2e} | {e_ms:8.2e} |")
    e_w = rms_err(I.masked_poisson(ball.p, ball.q, ball.mask, weights=ball.normals[..., 2] ** 2),
                  ball.depth, inner)
    e_u = rms_err(I.masked_poisson(ball.p, ball.q, ball.mask), ball.depth, inner)
    print(f"\nFull sphere mask, error measured on n_z>0.2: unweighted {e_u:.3g}, "
          f"weights n_z² {e_w:.3g} (the grazing rim has unbounded slopes).")


def noise_table(n):
    ball = S.sphere(n)
    inner = ball.mask & (ball.normals[..., 2] > 0.2)
    frac = S.fractal(jax.random.key(1), n, rms=float(n) / 16)
    print(f"\n## Robustness: rms depth error vs gradient noise σ ({n}²; sphere R={n // 2 - 1} "
          f"on its n_z>0.2 mask, fractal rms {n / 16:g} periodic)\n")
    print("| noise σ | sphere masked | sphere dct (0 outside) | fractal fft | fractal dct |")
    print("|---------|---------------|------------------------|-------------|-------------|")
    for i, sigma in enumerate((0.0, 0.01, 0.03, 0.1, 0.3)):
        k = jax.random.split(jax.random.key(10 + i), 4)
        noise = [sigma * jax.random.normal(kk, (n, n)) for kk in k]
        p, q = ball.p + noise[0], ball.q + noise[1]
        e_m = rms_err(I.masked_poisson(p, q, inner), ball.depth, inner)
        e_d = rms_err(I.poisson_dct(jnp.where(inner, p, 0.0), jnp.where(inner, q, 0.0)),
                      ball.depth, inner)
        fp, fq = frac.p + noise[2], frac.q + noise[3]
        e_ff = rms_err(I.frankot_chellappa(fp, fq), frac.depth)
        e_fd = rms_err(I.poisson_dct(fp, fq), frac.depth)
        print(f"| {sigma:7.2f} | {e_m:13.3e} | {e_d:22.3e} | {e_ff:11.3e} | {e_fd:11.3e} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1024, help="grid size of the speed test")
    parser.add_argument("--accuracy-size", type=int, default=256)
    parser.add_argument("--repeat", type=int, default=11)
    args = parser.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, numpy {np.__version__}, "
          f"scipy {scipy.__version__}")
    speed_table(args.size, args.repeat)
    accuracy_table(args.accuracy_size)
    noise_table(args.accuracy_size)


if __name__ == "__main__":
    main()
