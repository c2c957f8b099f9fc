r"""Robust photometric stereo stress benchmark (issue 14): a scene that breaks the model in the
ways real images do, solved by the classic robust Lambertian baselines and by jaxps.

The scene, rendered by jaxps' own renderer (`jaxps.render`):

- a **bumpy sphere**: a hemisphere of radius 0.45·size plus a sinusoidal bump field
  $z_b = a\cos(2\pi x/\lambda)\cos(2\pi y/\lambda)$ (wavelength size/8, slopes up to ±0.3),
  normals from the exact gradients; mask: the disc of 0.95 of the radius;
- **spatially varying albedo** 0.3–0.9 (smooth pattern plus a few flat patches), as the
  per-pixel $I_{\max}$ (so the highlights scale with it, as eq. 16 assumes);
- **Lambertian diffuse + Cook–Torrance specular** (`jaxps.reflectance.CookTorrance`: Beckmann
  roughness 0.08, Schlick Fresnel $F_0$ = 0.2, $k_s$ = 0.5; not in the m-lobed family);
- **cast shadows**: from the height field (`jaxps.render(heights=...)`) and from an
  **occluder cone per pixel** (half-angle 15° around a direction at zenith 32° whose
  azimuth turns with the pixel's polar angle: each pixel loses the few lights behind it).
  The occluder enters as a per-light $I_{\max}$ map (the blocked light does not reach the
  pixel), so that noise and quantisation still come from the renderer;
- **50 lights** at zenith 15–47° (equal-area golden-angle spiral), **16-bit** quantisation of
  the full scale 1.0 (saturating above it), Gaussian noise of **0.3 %** of the largest
  $I_{\max}$. Rendered in float64, stored and solved as float32.

Rows: the NumPy baselines of ``robust_baselines.py`` (LS on all observations, L1-IRLS, SBL,
trimmed LS) and the jaxps rows of ``JAXPS_METHODS`` below (`jaxps.solve` with a Lambertian map,
plain and with ``loss="cauchy"``, and "jaxps auto": what ``jaxps solve --map auto`` runs —
`jaxps.fit.auto_map`: robust joint fits of three-lobed maps with a Torrance–Sparrow, a
Trowbridge–Reitz and a Phong lobe on a 500-pixel subsample, chosen by consensus, then
`jaxps.solve_models` with the chosen map and its alternatives). ``--jaxps-kwargs
'{"robust": true}'`` passes extra keywords to every jaxps call (for options the solver may
grow). Two **bound** rows say what
no method of its kind can beat on the render: Lambertian least squares on exactly the
observations that are diffuse within 3σ (an oracle that knows the shadows and highlights),
and the robust solve with the generating Cook–Torrance map itself. ``--scene`` picks the
specular preset (`SCENES`): ``narrow`` (the issue's m = 0.08, F0 = 0.2), ``broad``
(m = 0.15, F0 = 0.5, k_s = 2), ``mixed`` (`MIXED`: a surface of three materials in
vertical bands, narrow on the left 45 %, matte in the middle 10 %, m = 0.3 with F0 = 0.5 and
k_s = 0.5 on the right) or ``graded`` (`GRADED`: six equal bands of roughness m = 0.05 to
0.35, a surface whose shine varies across it; no one fitted map explains it), or
``relief`` (`relief`: a steep height field instead of the sphere, whose bumps shadow their
neighbours, no occluder cone, lights at zenith 5–50°, m = 0.12, F0 = 0.4; normals near the
camera axis see the most highlights); the bound row
of the banded scenes solves each band with its own generating map.
**Calibration errors** (``--light-error-deg``, ``--intensity-error``; `miscalibrated`): the
scene is rendered with the true lights, and every method (the bound rows too) is handed
light directions each turned off them by a random angle (RMS ``--light-error-deg``) and
images multiplied by per-light gains $1 + F\,\mathcal{N}(0, 1)$: what a chrome-sphere
calibration leaves in real data (DiLiGenT's directions are calibrated to about a degree).
Errors are over the mask;
unsolved pixels count as 90°. Times are wall-clock of one call (jaxps: the first call,
compile included, and for the solve rows a second, warm call; px/s from the warm call where
there is one).

    python benchmarks/bench_robust.py                       # 128², 50 lights
    python benchmarks/bench_robust.py --size 256 --lights 96 --write /tmp/stress
    python benchmarks/bench_robust.py --methods LS SBL "jaxps auto"
    python benchmarks/bench_robust.py --scene broad
    python benchmarks/bench_robust.py --scene mixed --size 256 --lights 96
    python benchmarks/bench_robust.py --scene graded
    python benchmarks/bench_robust.py --scene relief --lights 96
    python benchmarks/bench_robust.py --light-error-deg 0.5 --intensity-error 0.02
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robust_baselines import METHODS as BASELINES  # noqa: E402
from robust_baselines import angular_errors  # noqa: E402

import jaxps  # noqa: E402
from jaxps import reflectance as rf  # noqa: E402

# ---------------------------------------------------------------------------------------------
# the jaxps rows: name -> f(images (K, H, W) float32, lights (K, 3), mask (H, W), kwargs)
# returning (normals (H, W, 3), note). Add new robust options here.


def _solve_with(rmap_factory, **fixed):
    def run(images, lights, mask, kwargs):
        res = jaxps.solve(images, lights, rmap_factory(), mask=mask, **{**fixed, **kwargs})
        return np.asarray(res.normals), _solve_note(res, mask)

    return run


def _solve_note(res, mask) -> str:
    ok = np.asarray(res.ok)[mask]
    note = f"ok {100 * ok.mean():.1f} %"
    inliers = getattr(res, "inliers", None)  # the robust path may add one (issue 14)
    if inliers is not None:
        note += f", inliers {100 * float(np.mean(np.asarray(inliers)[:, mask])):.1f} %"
    return note


def auto_solve(images, lights, mask, kwargs, saturation=None):
    """``jaxps solve --map auto``: `jaxps.fit.auto_map` (what jaxps/cli.py ``_auto_map``
    calls), then `jaxps.solve_models` with the chosen map and its alternatives (none on a
    single-material scene: then one `jaxps.solve`), robust as the command line's default;
    ``saturation``: ``None`` (the solver finds a clipped plateau itself) or the saturated
    observations (bool, the images' shape), left out of both."""
    from jaxps.fit import FIT_ROBUST_OPTIONS, auto_map

    fit = auto_map(images, lights, mask=mask, saturation=saturation)
    sat = {} if saturation is None else {"saturation": saturation}
    res = jaxps.solve_models(images, lights, (fit.rmap, *fit.alternatives), mask=mask,
                             **{"robust": True, **FIT_ROBUST_OPTIONS, **sat, **kwargs})
    return np.asarray(res.normals), (f"{_solve_note(res, mask)}, {fit.name}, fit "
                                     f"{fit.seconds:.1f} s")


#: name -> (run, warm): ``warm`` = time a second call too (compile excluded); off for the
#: auto row, whose map fit dominates both calls.
JAXPS_METHODS: dict[str, tuple[Callable, bool]] = {
    "jaxps lambertian": (_solve_with(rf.Lambertian), True),
    "jaxps lambertian cauchy": (_solve_with(rf.Lambertian, loss="cauchy"), True),
    "jaxps lambertian robust": (_solve_with(rf.Lambertian, robust=True), True),
    "jaxps auto": (auto_solve, False),
}


# ---------------------------------------------------------------------------------------------
# the scene


def stress_lights(k: int, zmin: float = 15.0, zmax: float = 47.0) -> np.ndarray:
    """``k`` lights at zenith ``zmin``–``zmax``°, equal area per light, golden-angle azimuths."""
    j = np.arange(k) + 0.5
    cos_t = np.cos(np.deg2rad(zmin)) - j / k * (np.cos(np.deg2rad(zmin)) - np.cos(np.deg2rad(zmax)))
    az = np.arange(k) * np.pi * (3.0 - np.sqrt(5.0))
    st = np.sqrt(1.0 - cos_t**2)
    return np.stack([st * np.cos(az), st * np.sin(az), cos_t], axis=-1)


def bumpy_sphere(size: int):
    """Heights (H, W), unit normals (H, W, 3), mask (H, W), in pixel units (SPEC §1 frame)."""
    c = (size - 1) / 2
    col, row = np.meshgrid(np.arange(size, dtype=float), np.arange(size, dtype=float))
    x, y = col - c, c - row
    radius = 0.45 * size
    rho2 = x * x + y * y
    inside = rho2 < radius**2
    z_s = np.sqrt(np.where(inside, radius**2 - rho2, 1.0))
    lam = size / 8.0
    amp = 0.45 * lam / (2 * np.pi)
    kx = 2 * np.pi / lam
    z_b = amp * np.cos(kx * x) * np.cos(kx * y)
    p = np.where(inside, -x / z_s, 0.0) - amp * kx * np.sin(kx * x) * np.cos(kx * y)
    q = np.where(inside, -y / z_s, 0.0) - amp * kx * np.cos(kx * x) * np.sin(kx * y)
    height = np.where(inside, z_s + z_b, 0.0)
    n = np.stack([-p, -q, np.ones_like(p)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    mask = rho2 < (0.95 * radius) ** 2
    return height, np.where(mask[..., None], n, 0.0), mask


def relief(size: int, seed: int = 1):
    """A steep relief (the ``relief`` scene): 14 Gaussian bumps and pits of widths
    0.04–0.12·size and heights 1.5–3 times their width (slopes up to ~60°) on a tilted
    sinusoid (wavelength size/5), over the square minus a border of size/16. Returns as
    `bumpy_sphere`; the heights cast shadows over their neighbours."""
    rng = np.random.default_rng(seed)
    col, row = np.meshgrid(np.arange(size, dtype=float), np.arange(size, dtype=float))
    x, y = col, (size - 1) - row
    z, zx, zy = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
    for _ in range(14):
        cx, cy = rng.uniform(0.1, 0.9, 2) * size
        w = rng.uniform(0.04, 0.12) * size
        a = rng.uniform(1.5, 3.0) * w * rng.choice([1.0, 1.0, -0.6])
        g = a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * w * w))
        z, zx, zy = z + g, zx - g * (x - cx) / (w * w), zy - g * (y - cy) / (w * w)
    lam = size / 5.0
    amp, kx = 0.25 * lam / (2 * np.pi), 2 * np.pi / lam
    phase = kx * x + 0.3 * kx * y
    z = z + amp * np.sin(phase)
    zx, zy = zx + amp * kx * np.cos(phase), zy + 0.3 * amp * kx * np.cos(phase)
    n = np.stack([-zx, -zy, np.ones_like(z)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    mask = np.zeros((size, size), bool)
    b = size // 16
    mask[b:-b, b:-b] = True
    return z, np.where(mask[..., None], n, 0.0), mask


def albedo_map(size: int) -> np.ndarray:
    """Smooth albedo pattern in [0.3, 0.9] with three flat patches."""
    col, row = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size))
    a = 0.6 + 0.25 * np.sin(2 * np.pi * 1.5 * col + 0.7) * np.cos(2 * np.pi * 1.2 * row)
    for (r0, c0, v) in [(0.3, 0.35, 0.35), (0.6, 0.65, 0.85), (0.7, 0.3, 0.45)]:
        a = np.where((np.abs(row - r0) < 0.08) & (np.abs(col - c0) < 0.08), v, a)
    return np.clip(a, 0.3, 0.9)


def occluder_visibility(size: int, lights: np.ndarray, half_angle: float = 15.0,
                        zenith: float = 32.0) -> np.ndarray:
    """(K, H, W) 1 where the light is not behind the pixel's occluder cone, else 0."""
    c = (size - 1) / 2
    col, row = np.meshgrid(np.arange(size, dtype=float), np.arange(size, dtype=float))
    phi = np.arctan2(c - row, col - c) + np.pi / 3  # turns with the pixel's polar angle
    t = np.deg2rad(zenith)
    axis = np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi),
                     np.full_like(phi, np.cos(t))], axis=-1)
    cos_ang = np.einsum("kc,hwc->khw", lights, axis)
    return (cos_ang < np.cos(np.deg2rad(half_angle))).astype(float)


#: Specular presets of the scene (Cook–Torrance parameters): ``narrow`` is the issue's
#: description (Beckmann m = 0.08, F0 = 0.2), ``broad`` a wider, stronger lobe (m = 0.15,
#: F0 = 0.5, twice the specular weight: 4x as many highlight observations) where trimming
#: the highlights away costs the Lambertian baselines accuracy.
SCENES = {
    "narrow": dict(roughness=0.08, f0=0.2, k_s=1.0),
    "broad": dict(roughness=0.15, f0=0.5, k_s=2.0),
    "relief": dict(roughness=0.12, f0=0.4, k_s=1.0, geometry="relief"),
}


#: The ``mixed`` scene: ``(first column, last column)`` as fractions of the width, and the
#: Cook–Torrance parameters of each band (k_s = 0: matte).
MIXED = (
    ((0.0, 0.45), dict(roughness=0.08, f0=0.2, k_s=1.0)),
    ((0.45, 0.55), dict(roughness=0.3, f0=0.5, k_s=0.0)),
    ((0.55, 1.0), dict(roughness=0.3, f0=0.5, k_s=0.5)),
)


#: The ``graded`` scene: six equal bands of columns whose Cook–Torrance roughness grows from
#: m = 0.05 to 0.35 (a surface whose shine varies across it), as `MIXED`.
GRADED = tuple(((j / 6, (j + 1) / 6), dict(roughness=m, f0=f0, k_s=ks)) for j, (m, f0, ks) in
               enumerate(((0.05, 0.2, 1.0), (0.08, 0.3, 1.0), (0.12, 0.4, 1.5),
                          (0.18, 0.5, 1.5), (0.25, 0.5, 1.0), (0.35, 0.6, 0.8))))

#: The scenes made of bands of columns, each its own material.
BANDED = {"mixed": MIXED, "graded": GRADED}


def render_bands(size: int, k: int, bands=MIXED, *, noise: float = 0.003, seed: int = 0,
                 return_truth: bool = False):
    """A scene of ``bands`` (`MIXED`, `GRADED`): `render_scene` once per material (the same
    geometry, albedo, occluder and noise draw) and each band of columns taken from its own
    render. Returns as `render_scene`; the truth has ``regions``, a list of ``(band mask
    (H, W), generating map)``, instead of one ``rmap``."""
    cols = np.arange(size)[None, :] * np.ones((size, 1)) / size
    images = diffuse = None
    regions, stats = [], {}
    for (lo, hi), preset in bands:
        out = render_scene(size, k, noise=noise, seed=seed, return_truth=True, **preset)
        band = (cols >= lo) & (cols < hi)
        images = out[0].copy() if images is None else np.where(band[None], out[0], images)
        diffuse = out[5]["diffuse"].copy() if diffuse is None else np.where(
            band[None], out[5]["diffuse"], diffuse)
        regions.append((band, out[5]["rmap"]))
        w = float(band.mean())
        stats = {key: stats.get(key, 0.0) + w * v for key, v in out[4].items()}
        lights, normals, mask, sigma = out[1], out[2], out[3], out[5]["sigma"]
    if return_truth:
        return images, lights, normals, mask, stats, dict(regions=regions, diffuse=diffuse,
                                                          sigma=sigma)
    return images, lights, normals, mask, stats


def render_scene(size: int, k: int, *, noise: float = 0.003, seed: int = 0,
                 roughness: float = 0.08, f0: float = 0.2, k_s: float = 1.0,
                 occluder_deg: float = 15.0, geometry: str = "bumpy sphere",
                 return_truth: bool = False):
    """The stress scene: ``images (K, H, W)`` float32 in [0, 1], ``lights (K, 3)``,
    ``normals (H, W, 3)``, ``mask (H, W)`` and scene statistics; with ``return_truth`` also
    a dict with the generating map ``rmap`` (float32 `CookTorrance`), the noise-free
    ``diffuse (K, H, W)`` part of the images (occluder included) and the noise ``sigma``."""
    if geometry == "relief":  # its own shadows only, lights down to near the axis
        lights = stress_lights(k, 5.0, 50.0)
        height, normals, mask = relief(size)
        vis = np.ones((k, size, size))
    else:
        lights = stress_lights(k)
        height, normals, mask = bumpy_sphere(size)
        vis = occluder_visibility(size, lights, occluder_deg)
    imax = 0.6 * albedo_map(size) * mask
    with jax.enable_x64(True):
        rmap = rf.CookTorrance(k_d=1.0, k_s=k_s, roughness=roughness, f0=f0)  # float64 fields
        keys = jax.random.split(jax.random.key(seed), k)
        nj = jnp.asarray(normals, jnp.float64)

        # One light per call, vmapped: its I_max map carries the occluder. Normals and mask
        # are arguments (both traced: render's value checks need both or neither concrete).
        def one(light, imax_k, key, n, m, z):
            return jaxps.render(n, light[None], rmap, imax_k, mask=m, heights=z,
                                noise_std=noise * float(imax.max()), key=key, saturation=1.0,
                                bit_depth=16)[0]

        images = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None, None, None)))(
            jnp.asarray(lights), jnp.asarray(imax[None] * vis), keys, nj, jnp.asarray(mask),
            jnp.asarray(height))
        images = np.asarray(images, dtype=np.float32)
        clean = np.asarray(rmap.image(jnp.asarray(lights), nj)) * imax
        diffuse = np.asarray(rf.Lambertian().image(jnp.asarray(lights), nj)) * imax
        lit_geom = np.asarray(jaxps.cast_shadows(jnp.asarray(height), jnp.asarray(lights)))
    m = mask[None] & (diffuse > 0)
    stats = {
        "cast (height field)": float(np.mean(~lit_geom[m])),
        "cast (occluder)": float(np.mean(vis[np.broadcast_to(m, vis.shape)] == 0)),
        "highlight (> 10 % above diffuse)": float(np.mean((clean - diffuse)[m] > 0.1 * diffuse[m])),
        "saturated": float(np.mean(images[np.broadcast_to(mask[None], images.shape)] >= 1.0)),
    }
    if return_truth:
        truth = dict(rmap=rf.CookTorrance(k_d=1.0, k_s=k_s, roughness=roughness, f0=f0),
                     diffuse=(diffuse * vis).astype(np.float32),
                     sigma=noise * float(imax.max()))
        return images, lights, normals, mask, stats, truth
    return images, lights, normals, mask, stats


def miscalibrated(lights, error_deg: float, intensity_error: float, seed: int = 7):
    """What a calibration with errors hands the solver: each light direction turned by a
    random angle about a random axis perpendicular to it (the angles' RMS
    ``error_deg``, degrees: a Rayleigh-distributed angle of scale ``error_deg/√2``), and
    per-light gains ``1 + intensity_error · N(0, 1)`` (floored at 0.5) that multiply the
    images. Returns ``(lights (K, 3) unit, gains (K,), turned (K,) degrees)``."""
    rng = np.random.default_rng(seed)
    lights = np.asarray(lights, np.float64)
    k = lights.shape[0]
    # Two tangent directions per light, and a 2-D Gaussian offset in them (radians).
    helper = np.where(np.abs(lights[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(lights, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(lights, t1)
    off = rng.standard_normal((k, 2)) * np.deg2rad(error_deg) / np.sqrt(2.0)
    ang = np.linalg.norm(off, axis=1)
    axis_dir = (off[:, :1] * t1 + off[:, 1:] * t2) / np.maximum(ang, 1e-300)[:, None]
    turned = np.cos(ang)[:, None] * lights + np.sin(ang)[:, None] * axis_dir
    turned /= np.linalg.norm(turned, axis=1, keepdims=True)
    gains = np.maximum(1.0 + intensity_error * rng.standard_normal(k), 0.5)
    deg = np.rad2deg(np.arccos(np.clip(np.sum(turned * lights, axis=1), -1.0, 1.0)))
    return turned.astype(np.asarray(lights).dtype), gains, deg


def oracle_lambertian(images, lights, diffuse, sigma):
    """The bound of every Lambertian estimator: least squares on exactly the observations
    that are diffuse within noise (|I - diffuse| < 3 sigma, diffuse > 0), as if an oracle
    knew the shadows and highlights. ``images, diffuse (K, N)``; returns normals ``(N, 3)``."""
    w = ((np.abs(images - diffuse) < 3.0 * sigma) & (diffuse > 0)).astype(np.float64)
    a = np.asarray(lights, np.float64)
    ata = np.einsum("kn,ki,kj->nij", w, a, a) + 1e-12 * np.eye(3)
    atb = np.einsum("kn,ki,kn->ni", w, a, images.astype(np.float64))
    x = np.linalg.solve(ata, atb[..., None])[..., 0]
    nrm = np.linalg.norm(x, axis=1, keepdims=True)
    return np.where(nrm > 0, x / np.where(nrm > 0, nrm, 1.0), 0.0)


# ---------------------------------------------------------------------------------------------
# the table


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=128, help="image side in pixels (default 128)")
    ap.add_argument("--lights", type=int, default=50, help="number of lights (default 50)")
    ap.add_argument("--noise", type=float, default=0.003, help="noise std / max I_max")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene", choices=sorted([*SCENES, *BANDED]), default="narrow",
                    help="specular preset (SCENES): narrow (the issue's m = 0.08) or broad; "
                         "or bands of materials (BANDED): mixed, graded")
    ap.add_argument("--methods", nargs="*", default=None,
                    help=f"rows to run (default all): {', '.join([*BASELINES, *JAXPS_METHODS])}, "
                         "bounds")
    ap.add_argument("--jaxps-kwargs", default="{}",
                    help="JSON dict of extra keyword arguments for every jaxps.solve call")
    ap.add_argument("--no-warm", action="store_true", help="jaxps rows: first call only")
    ap.add_argument("--write", metavar="DIR", help="also write the scene as a DiLiGenT folder "
                    "(with the miscalibrated lights and images, where asked for)")
    ap.add_argument("--light-error-deg", type=float, default=0.0, metavar="DEG",
                    help="calibration error: every method gets light directions each turned "
                         "by a random angle of this RMS (degrees) off the rendered ones")
    ap.add_argument("--intensity-error", type=float, default=0.0, metavar="F",
                    help="calibration error: each image is multiplied by 1 + F·N(0, 1) "
                         "(a light intensity known to relative RMS error F)")
    args = ap.parse_args(argv)
    kwargs = json.loads(args.jaxps_kwargs)
    names = args.methods or [*BASELINES, *JAXPS_METHODS]
    names = [n for n in names if n != "bounds"]
    unknown = [n for n in names if n not in BASELINES and n not in JAXPS_METHODS]
    if unknown:
        ap.error(f"unknown method(s) {unknown}")

    t0 = time.perf_counter()
    if args.scene in BANDED:
        images, lights, normals, mask, stats, truth = render_bands(
            args.size, args.lights, BANDED[args.scene], noise=args.noise, seed=args.seed,
            return_truth=True)
        desc = ("three Cook-Torrance materials in bands (MIXED)" if args.scene == "mixed" else
                "six bands of Cook-Torrance m = 0.05-0.35 (GRADED)")
    else:
        preset = SCENES[args.scene]
        images, lights, normals, mask, stats, truth = render_scene(
            args.size, args.lights, noise=args.noise, seed=args.seed, return_truth=True,
            **preset)
        desc = (f"Cook-Torrance m = {preset['roughness']:g}, F0 = {preset['f0']:g}, "
                f"k_s = {preset['k_s']:g}")
    npx = int(mask.sum())
    shape, zenith = (("relief", "5-50") if SCENES.get(args.scene, {}).get("geometry")
                     == "relief" else ("bumpy sphere", "15-47"))
    print(f"stress scene ({args.scene}): {shape} {args.size}², {npx} pixels, "
          f"{args.lights} lights at zenith {zenith}°, {desc}, 16-bit, noise "
          f"{100 * args.noise:g} % (rendered in {time.perf_counter() - t0:.1f} s)")
    print("observations of lit (n·l > 0) pixels: " + ", ".join(
        f"{k} {100 * v:.1f} %" for k, v in stats.items()))
    if args.light_error_deg or args.intensity_error:
        lights, gains, turned = miscalibrated(lights, args.light_error_deg,
                                              args.intensity_error, seed=args.seed + 7)
        images = (images * gains[:, None, None]).astype(images.dtype)
        print(f"miscalibrated: light directions off by {turned.mean():.2f}° on average "
              f"(max {turned.max():.2f}°), intensities by a factor "
              f"{gains.min():.3f}-{gains.max():.3f}")
    if args.write:
        jaxps.io.write_diligent(args.write, images, lights, mask=mask, normals_gt=normals,
                                normals_mat=True, bit_depth=16)
        print(f"wrote {args.write}/ (DiLiGenT layout)")

    gt = normals[mask]
    rows = []
    for name in names:
        if name in BASELINES:
            t = time.perf_counter()
            est = BASELINES[name](images[:, mask], lights)
            dt = time.perf_counter() - t
            rows.append((name, angular_errors(est.normals, gt), dt, None, "numpy"))
        else:
            run, repeat = JAXPS_METHODS[name]
            t = time.perf_counter()
            n, note = run(images, lights, mask, kwargs)
            dt = time.perf_counter() - t
            warm = None
            if repeat and not args.no_warm:
                t = time.perf_counter()
                n, note = run(images, lights, mask, kwargs)
                warm = time.perf_counter() - t
            rows.append((name, angular_errors(n[mask], gt), dt, warm, note))
        e = rows[-1][1]
        print(f"  {name}: mean {e.mean():.2f}°", file=sys.stderr, flush=True)

    if not args.methods or "bounds" in args.methods:
        # What no method of its kind can beat on this render: the oracle Lambertian LS (the
        # shadows and highlights known) and a robust solve with the generating map itself.
        est = oracle_lambertian(images[:, mask], lights, truth["diffuse"][:, mask],
                                truth["sigma"])
        rows.append(("bound: oracle-inlier Lambertian LS", angular_errors(est, gt), 0.0, None,
                     "numpy; the observations within 3σ of the diffuse part"))
        t = time.perf_counter()
        if "regions" in truth:  # each band with its own map
            n = np.zeros(mask.shape + (3,))
            for band, rmap in truth["regions"]:
                nb, note = _solve_with(lambda r=rmap: r, robust=True)(images, lights,
                                                                       mask & band, kwargs)
                n = np.where(band[..., None], nb, n)
            note = "each band solved with its own map"
        else:
            n, note = _solve_with(lambda: truth["rmap"], robust=True)(images, lights, mask,
                                                                       kwargs)
        rows.append(("bound: generating Cook-Torrance map, robust", angular_errors(n[mask], gt),
                     time.perf_counter() - t, None, note))

    print()
    print("| method | mean [°] | median [°] | p90 [°] | time [s] | warm [s] | px/s | notes |")
    print("|---|---|---|---|---|---|---|---|")
    for name, e, dt, warm, note in rows:
        best = warm if warm is not None else dt
        rate = f"{npx / best:,.0f}" if best > 0 else "—"
        print(f"| {name} | {e.mean():.3f} | {np.median(e):.3f} | {np.percentile(e, 90):.3f} | "
              f"{dt:.2f} | {'—' if warm is None else f'{warm:.2f}'} | {rate} | {note} |")
    means = {name: float(e.mean()) for name, e, *_ in rows}
    if "L1-IRLS" in means:
        print(f"\nratios to L1-IRLS ({means['L1-IRLS']:.3f}°): " + ", ".join(
            f"{name} {means[name] / means['L1-IRLS']:.2f}" for name in means
            if name != "L1-IRLS"))
    if kwargs:
        print(f"\njaxps keyword arguments: {kwargs}")


if __name__ == "__main__":
    main()
