"""Generate the example notebooks of ``notebooks/`` (no outputs stored).

Run from the repository root: ``python notebooks/_make_notebooks.py``. The notebooks are
executed top to bottom by ``tests/test_notebooks.py``; keep their sizes small.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = """\
import equinox as eqx
import matplotlib.pyplot as plt
import numpy as np
import jax
import jax.numpy as jnp

import jaxps
import jaxps.reflectance as rf
from jaxps import plotting"""


def md(text: str):
    return new_markdown_cell(text.strip())


def code(text: str):
    return new_code_cell(text.strip())


NOTEBOOKS: dict[str, list] = {}

# ---------------------------------------------------------------------------------------------
NOTEBOOKS["01_reflectance_maps.ipynb"] = [
    md(r"""
# Reflectance maps and their lobes

Tagare & deFigueiredo (1991) model a diffuse non-Lambertian surface by an **m-lobed
reflectance map** (§III, eq. 14): for a light $i_l$ with principal directions
$p_{l1}, \dots, p_{l,m-1}$ in its principal plane (the plane of $i_l$ and the view
$r = (0, 0, 1)$),

$$R(i_l, n, r) = \sum_{j=1}^{m-1} \rho_j\,\Phi_j(p_{lj}^\top n) + b \quad\text{if } i_l^\top n > 0,
\qquad 0 \text{ otherwise.} \tag{14}$$

The physical lobes (eq. 5–11) are a **forescatter** lobe around the specular direction
$n_s = (i + r)/\lVert i + r\rVert$ (Phong $x^c$, Torrance–Sparrow $e^{-(c\arccos x)^2}$,
Trowbridge–Reitz), the approximately Lambertian **normal** lobe $i^\top n$, and a
**backscatter** constant $b$. The paper's fitted map, eq. (12), is Torrance–Sparrow
forescatter with $\rho_{fsc} = 1$, $c = 2.578$ plus a normal lobe $\rho_{norm} = 0.5$, $b = 0$.
"""),
    code(SETUP),
    md("""
## The named maps

`jaxps.reflectance.by_name` builds the maps the command line knows, with default parameters;
`check_m_lobed` says whether the paper's uniqueness theorems apply.
"""),
    code("""
for name in rf.MAP_NAMES:
    m = rf.by_name(name)
    print(f"{name:18s} {type(m).__name__:12s} m-lobed: {rf.check_m_lobed(m).is_m_lobed}")
print()
print(rf.check_m_lobed(rf.PhongMirror()))  # Phong with the mirror vector is NOT m-lobed
"""),
    md(r"""
## Intensity profiles (the paper's Fig. 5 style)

$R$ for the normals on the great circle through a light's principal plane, plotted against
the signed zenith of the normal ($> 0$: leaning towards the light), with every lobe's
contribution. The forescatter lobe peaks at the specular direction (zenith $\theta_i/2$), the
normal lobe at the light (zenith $\theta_i$); beyond $90°$ from the light the patch is in
self-shadow and $R = 0$.
"""),
    code("""
lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])  # the paper's rig (Fig. 7)
fig, axs = plt.subplots(1, 3, figsize=(15, 4))
for ax, name in zip(axs, ["tagare-eq12", "phong", "trowbridge-reitz"]):
    plotting.intensity_profile(rf.by_name(name), lights, ax=ax, title=name)
plt.show()
"""),
    md(r"""
## A lower light, and all three lights

Lowering the light to zenith 60° separates the two lobes; the dotted curves are the other
lights of the rig along the same circle of normals.
"""),
    code("""
low = jaxps.lights.from_angles(60.0, [0.0, 120.0, -120.0])
fig = plotting.intensity_profile(rf.tagare_eq12(), low, all_lights=True)
plt.show()
"""),
    md(r"""
## The paper's witness (§VIII)

Two normals in the principal plane of light 1 (azimuth 0), zenith 50° and 20.83°, have
proportional intensity vectors under eq. (12): with an unknown $I_{\max}$ the unnormalized
equation (16) cannot tell them apart (Theorem 6.1; see notebook 03).
"""),
    code("""
rmap = rf.tagare_eq12()
n50 = jaxps.geometry.unit_from_angles(jnp.deg2rad(50.0), 0.0)
n21 = jaxps.geometry.unit_from_angles(jnp.deg2rad(20.83), 0.0)
r1, r2 = np.asarray(rmap.image(lights, n50)), np.asarray(rmap.image(lights, n21))
print("R(n50) =", r1.round(5), " R(n21) =", r2.round(5), " ratio =", (r2 / r1).round(4))
assert np.allclose(r1, [0.51117, 0.21174, 0.21174], atol=2e-5)
"""),
    md("""
## Maps are differentiable

Every map is an equinox module: gradients with respect to its parameters come for free.
"""),
    code("""
n = jaxps.geometry.unit_from_angles(jnp.deg2rad(15.0), 0.0)
g = eqx.filter_grad(lambda m: m(lights[0], n))(rmap)
print(jax.tree_util.tree_leaves(g))
"""),
]

# ---------------------------------------------------------------------------------------------
NOTEBOOKS["02_sphere_experiment.ipynb"] = [
    md(r"""
# The paper's sphere experiment (§VIII)

The paper photographs a non-Lambertian sphere under three lights at zenith 25°, azimuths
0°, ±120° (the standard rig of Fig. 7, eq. 18–19), fits eq. (12) and solves the
**normalized** photometric-stereo equation per pixel by Levenberg–Marquardt:

$$\frac{I_l}{I_{\max}} = R(i_l, n, r), \qquad l = 1, 2, 3. \tag{17}$$

With a Lambertian map the rms angular error to the best-fit sphere is 19.46°, with eq. (12)
1.82°. Here the sphere is synthetic (rendered with eq. (12), 0.5 % noise, 16-bit), so only
the contrast carries over. `jaxps demo` runs the same experiment from the command line.
"""),
    code(SETUP),
    code("""
from jaxps.surfaces import sphere
from jaxps.io import angular_error_stats

s = sphere(40)
mask, truth = np.asarray(s.mask), np.asarray(s.normals)
lights = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
rmap = rf.tagare_eq12()
images = jaxps.render(s.normals, lights, rmap, 1.0, mask=s.mask, noise_std=0.005,
                      key=jax.random.key(0), bit_depth=16)
fig, axs = plt.subplots(1, 3, figsize=(10, 3))
for k, ax in enumerate(axs):
    ax.imshow(images[k], cmap="gray"); ax.set_title(f"light {k}"); ax.axis("off")
plt.show()
"""),
    md("""
## Normalized solve (17) with the Lambertian map and with eq. (12)

`imax=1.0` selects eq. (17). Pixels in shadow under a light have fewer than three usable
observations and are left unsolved (`TOO_FEW_LIGHTS`).
"""),
    code("""
results = {}
for name, m in [("lambertian", rf.Lambertian()), ("tagare-eq12", rmap)]:
    r = jaxps.solve(images, lights, m, imax=1.0, mask=mask, multistart=False)
    err, st = angular_error_stats(np.asarray(r.normals), truth, mask)
    results[name] = (r, err, st)
    print(f"{name:12s} rms {st['rms']:7.3f}°  median {st['median']:7.3f}°  ({st['count']} px)",
          r.summary())
assert results["lambertian"][2]["rms"] > 5 * results["tagare-eq12"][2]["rms"]
"""),
    md("""
## Error maps and needle diagrams (the paper's Figs. 10–15)

Needles are the normals' projections onto the image plane ($n_x$ right, $n_y$ up).
"""),
    code("""
fig, axs = plt.subplots(2, 2, figsize=(10, 9))
for col, name in enumerate(results):
    r, err, st = results[name]
    plotting.error_map(err, mask, ax=axs[0, col], vmax=40.0, title=f"error, {name}")
    plotting.needle_diagram(np.asarray(r.normals), mask, ax=axs[1, col], title=name)
plt.show()
"""),
    md(r"""
## Depth from the eq. (12) normals

$p = -n_x/n_z$, $q = -n_y/n_z$, integrated by masked Poisson (`jaxps.integrate`).
"""),
    code("""
from jaxps.integrate import integrate
r = results["tagare-eq12"][0]
solved = mask & np.asarray(r.ok)
depth = np.asarray(integrate(np.where(solved[..., None], np.asarray(r.normals), 0.0), solved))
plotting.depth_relief(np.where(solved, depth, np.nan), solved)
plt.show()
"""),
    md(r"""
## Unknown $I_{\max}$: the unnormalized equation (16)

For this rig and map Theorem 6.1 says $(I_{\max}, n)$ is **not** unique. The solver's
multi-start test marks pixels where a second normal with another $I_{\max}$ explains the
intensities equally well as `AMBIGUOUS`.
"""),
    code("""
ru = jaxps.solve(images, lights, rmap, mask=mask)
print(ru.summary())
amb = np.asarray(ru.status) == int(jaxps.Status.AMBIGUOUS)
plt.imshow(np.where(mask, amb, np.nan), cmap="Reds"); plt.title("AMBIGUOUS pixels, eq. (16)")
plt.axis("off"); plt.show()
"""),
]

# ---------------------------------------------------------------------------------------------
NOTEBOOKS["03_uniqueness_light_placement.ipynb"] = [
    md(r"""
# Uniqueness and light placement (the paper's §V–VII, Fig. 16)

With three lights, write $R(\theta, \phi) = (R_1, R_2, R_3)$ for the intensity vector of
the normal $u(\theta, \phi)$. If the normalized equation (17) is uniquely solvable, the
unnormalized equation (16) has two distinct solutions iff somewhere in the lit region $A$

$$J(\theta, \phi) = \det\left[R,\ \frac{\partial R}{\partial\theta},\
\frac{\partial R}{\partial\phi}\right] = 0 \tag{44}$$

(Theorem 6.1). So: $J$ of one sign on $A$ ⇔ $(I_{\max}, n)$ unique. For Lambertian,
$J = \det(L)\sin\theta \neq 0$. The paper's Fig. 16 shows that $J$ of eq. (12) under the
25° rig changes sign.
"""),
    code(SETUP),
    code("""
import jaxps.uniqueness as u
rmap = rf.tagare_eq12()
paper = jaxps.lights.from_angles(25.0, [0.0, 120.0, -120.0])
rep = u.theorem61(rmap, paper, resolution=30)
print(rep)
assert not rep.unique
"""),
    md("The J picture over the disc of visible normals (radius = zenith):"),
    code("""
fig = plotting.jacobian_disc(report=rep)
plt.show()
"""),
    md("""
## The normalized equation: Theorems 5.1–5.3

For the standard rig (eq. 18–19), Theorem 5.2b (isotropic three-lobed maps) gives uniqueness
for $\\pi > \\phi_i > \\arccos(\\tan\\theta_1/\\tan\\theta_2)$ (eq. 30).
"""),
    code("print(rep.normalized)"),
    md(r"""
## Lambertian: always unique

$J = \det(L)\sin\theta$ keeps its sign for any three independent lights.
"""),
    code("""
lam = u.theorem61(rf.Lambertian(), paper, resolution=30)
print(lam)
assert lam.unique
"""),
    md(r"""
## Moving the lights

Raising the lights' zenith changes the shape of the lit region $A$ and of the map's
intensity surface; the docstring of `jaxps.uniqueness` reports that three lights at zenith
≈ 42.6° (azimuths 0, ±120°) are certified unique for eq. (12). We check a higher rig:
"""),
    code("""
high = jaxps.lights.from_angles(45.0, [0.0, 120.0, -120.0])
rep45 = u.theorem61(rmap, high, resolution=30)
print(rep45)
fig, axs = plt.subplots(1, 2, figsize=(12, 5))
plotting.jacobian_disc(report=rep, ax=axs[0], title="zenith 25° (paper)")
plotting.jacobian_disc(report=rep45, ax=axs[1], title="zenith 45°")
plt.show()
"""),
    md(r"""
## Completeness (§VII, Theorem 7.1)

A normal is $k$-illuminated if $k$ lights have $i^\top n > 0$. $2k$ lights at one zenith
with azimuth gaps $\le \pi$ $k$-illuminate every visible normal; the three-light rig leaves
normals lit by only one light near the rim.
"""),
    code("""
print(u.completeness(paper))
ring6 = u.optimal_rig(3, 30.0)
print(u.completeness(ring6))
assert u.completeness(ring6).min_count == 3
"""),
]

# ---------------------------------------------------------------------------------------------
NOTEBOOKS["04_reflectance_fitting.ipynb"] = [
    md(r"""
# Fitting a reflectance map

The paper obtained eq. (12) by fitting the m-lobed form to images of a sphere of known shape
(§VIII) and noted that fitting the map *together with* the normals "can become ill-posed and
some initial estimates of the parameters are needed" (§IX). `jaxps.fit` does both:

- `calibrate(images, lights, normals, rmap0)`: known normals → map parameters (and
  $I_{\max}$) by Levenberg–Marquardt on $\sum (I - I_{\max} R(i_l, n))^2$;
- `joint(images, lights, rmap0)`: unknown normals, solved by `jaxps.solve` inside the loss
  (bilevel, differentiated by the implicit function theorem), with a well-posedness verdict.
"""),
    code(SETUP),
    code("""
import jaxps.fit as fit
from jaxps.surfaces import sphere

s = sphere(24)
lights = np.concatenate([np.asarray(jaxps.lights.ring(6, 20.0)),
                         np.asarray(jaxps.lights.ring(6, 45.0, 30.0))])
truth = rf.tagare_eq12()
images = jaxps.render(s.normals, lights, truth, 0.8, mask=s.mask, noise_std=0.002,
                      key=jax.random.key(1))
"""),
    md("""
## Calibration on a sphere of known shape

Start from a Torrance–Sparrow three-lobed map with wrong parameters; $I_{\\max} = 0.8$ known.
"""),
    code("""
start = rf.by_name("torrance-sparrow")
start = eqx.tree_at(lambda m: m.lobe_terms[0].roughness, start, jnp.asarray(1.5))
cal = fit.calibrate(images, lights, s.normals, start, imax=0.8)
print(cal.report)
print(cal.rmap)
"""),
    md("""
Compare the fitted map with the true one along the principal plane of a light (Fig. 5 style):
"""),
    code("""
fig, ax = plt.subplots(figsize=(7, 4))
plotting.intensity_profile(truth, lights, ax=ax, lobes=False, title="true (black) vs fitted")
plotting.intensity_profile(cal.rmap, lights, ax=ax, lobes=False, title="true vs fitted")
ax.get_lines()[-1].set_color("tab:red")
plt.show()
"""),
    md(r"""
## Joint fit: map and normals together

With $I_{\max}$ known (the normalized equation 17) all parameters are absolute; we fit on a
subsample of pixels to keep the bilevel problem small.
"""),
    code("""
mask = np.asarray(s.mask)
idx = np.flatnonzero(mask)[::4]
flat = np.asarray(images).reshape(len(lights), -1)[:, idx]
res = fit.joint(flat, lights, start, imax=0.8, n_starts=1, max_steps=15)
print(res.report)
"""),
    code("""
err = np.asarray(jaxps.geometry.angular_error_deg(
    jnp.asarray(res.normals), jnp.asarray(np.asarray(s.normals).reshape(-1, 3)[idx])))
print(f"normals of the joint fit: median error {np.median(err):.3f}°")
"""),
    md("""
## Comparing models

`compare_models` fits several maps ({name: start map}) to the same data (here with the
known normals, i.e. calibration fits) and tabulates residuals, AIC/BIC and the
reconstruction errors of a solve with each fitted map.
"""),
    code("""
table = fit.compare_models(images, lights, {"lambertian": rf.Lambertian(),
                                            "torrance-sparrow": start},
                           normals=s.normals, imax=0.8)
print(table)
"""),
]

# ---------------------------------------------------------------------------------------------
NOTEBOOKS["05_surfaces_integration.ipynb"] = [
    md(r"""
# Synthetic surfaces and normal integration

Surfaces by power spectrum (thesis §3.4): fractal $k/\omega^3$, Mulvanney, Ogilvy, sand
ripple, with random phase. Normals $n = (-p, -q, 1)/\sqrt{1 + p^2 + q^2}$ with
$p = \partial z/\partial x$, $q = \partial z/\partial y$ ($y$ up, SPEC §1); depth back from
normals by

- Frankot–Chellappa: $\hat Z(\omega) = \dfrac{-j\omega_x P(\omega) - j\omega_y Q(\omega)}
  {\omega_x^2 + \omega_y^2}$ (periodic boundaries),
- DCT/Poisson with a Neumann boundary (rectangles),
- masked Poisson by preconditioned conjugate gradients (any mask).
"""),
    code(SETUP),
    code("""
import jaxps.surfaces as su
from jaxps.integrate import integrate

key = jax.random.key(3)
surfaces = {
    "fractal": su.fractal(key, 64, rms=2.0),
    "mulvanney": su.mulvanney(key, 64, rms=2.0) if hasattr(su, "mulvanney") else None,
    "sphere": su.sphere(64),
}
surfaces = {k: v for k, v in surfaces.items() if v is not None}
fig, axs = plt.subplots(1, len(surfaces), figsize=(5 * len(surfaces), 4))
for ax, (name, s) in zip(axs, surfaces.items()):
    plotting.depth_relief(np.where(s.mask, s.depth, np.nan), s.mask, ax=ax, title=name)
plt.show()
print(su.roughness(surfaces["fractal"]))
"""),
    md("""
## Integrating the exact normals

The fractal surface is periodic (it is synthesised by an inverse FFT), so Frankot–Chellappa
is exact up to discretisation; the DCT solver assumes a Neumann boundary instead.
"""),
    code("""
s = surfaces["fractal"]
truth = np.asarray(s.depth)
for method in ["fft", "dct", "masked"]:
    z = np.asarray(integrate(s.normals, method=method))
    e = (z - z.mean()) - (truth - truth.mean())
    rms = np.sqrt(np.mean(e**2))
    print(f"{method:7s} rms depth error {rms:.4f}  (depth rms {truth.std():.3f})")
"""),
    md("""
## Photometric stereo, then integration

Render the fractal surface with a Lambertian map under an 8-light ring, recover the normals by
Lambertian least squares (Woodham; `jaxps.lambertian_ls`) and integrate them.
"""),
    code("""
lights = jaxps.lights.ring(8, 40.0)
images = jaxps.render(s.normals, lights, rf.Lambertian(), 0.9, noise_std=0.005,
                      key=jax.random.key(4))
ls = jaxps.lambertian_ls(images, lights)
err = np.asarray(jaxps.geometry.angular_error_deg(ls.normals, s.normals))
print(f"Lambertian least squares: median normal error {np.median(err):.3f}°")
z = np.asarray(integrate(ls.normals, method="fft"))
fig, axs = plt.subplots(1, 3, figsize=(15, 4))
plotting.normal_map(np.asarray(ls.normals), ax=axs[0], title="recovered normals")
plotting.error_map(err, ax=axs[1], title="normal error")
plotting.depth_relief(z, ax=axs[2], title="integrated depth")
plt.show()
"""),
    md("""
## A masked object

For the sphere only the disc is valid: masked Poisson integrates over the mask only.
"""),
    code("""
b = surfaces["sphere"]
m = np.asarray(b.mask)
z = np.asarray(integrate(b.normals, b.mask))
t = np.asarray(b.depth)
e = (z - z[m].mean()) - (t - t[m].mean())
print(f"masked Poisson on the sphere: rms depth error {np.sqrt(np.mean(e[m]**2)):.3f} px "
      f"(height {t[m].max() - t[m].min():.1f} px; the rim is steep)")
plotting.needle_diagram(np.asarray(b.normals), b.mask)
plt.show()
"""),
]


def build(path: Path = HERE) -> list[Path]:
    written = []
    for name, cells in NOTEBOOKS.items():
        nb = new_notebook(cells=cells)
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                     "language": "python"}
        nb.metadata["language_info"] = {"name": "python"}
        nbformat.validate(nb)
        p = path / name
        nbformat.write(nb, p)
        written.append(p)
    return written


if __name__ == "__main__":
    for p in build():
        print(p)
