r"""Light calibration from a sphere (known normals), through the calibration machinery.

Each light $l$ is a zenith $\theta_l$ and an azimuth $\phi_l$ (radians, unconstrained:
$i_l = u(\theta_l, \phi_l)$ is a unit vector by construction, SPEC §1) and a relative
intensity $g_l > 0$ (log-parametrised), with $g_1 = 1$ as the gauge. The model is

$$I_{lp} = I_{\max}\, g_l\, R(i_l, n_p; \theta),$$

fitted by Levenberg–Marquardt on the intensity residual exactly as in
[`calibrate`][jaxps.fit.calibrate]. By default the map is held fixed (a calibrated map, e.g.
from a previous [`calibrate`][jaxps.fit.calibrate]) and one global $I_{\max}$ is fitted; with
``fit_rmap=True`` its parameters are refined as well (then, with ``imax=None``, the first
albedo is also held fixed: the scale of $I_{\max} g_l \rho$ is one number).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike

from ..geometry import unit_from_angles
from ..lights import to_angles, validate
from ._calibrate import _auto_gauge, _flatten_inputs, _imax_guess, fit_known_normals, usable_weights
from ._params import Packer
from ._report import FitResult

__all__ = ["calibrate_lights"]


def calibrate_lights(
    images: ArrayLike,
    lights0: ArrayLike,
    normals: ArrayLike,
    rmap,
    *,
    imax: float | None = None,
    mask: ArrayLike | None = None,
    fit_intensities: bool = True,
    fit_rmap: bool = False,
    fixed=None,
    shadow_threshold: float | None = None,
    max_steps: int = 50,
    cond_tol: float = 1e6,
    rel_std_tol: float = 0.25,
) -> FitResult:
    r"""Refine light directions and relative intensities from images of known geometry.

    **Arguments:**

    - ``images``: ``(K, H, W)`` intensities; ``lights0``: ``(K, 3)`` initial unit directions;
      ``normals``: ``(H, W, 3)`` known normals (e.g. a calibration sphere).
    - ``rmap``: the reflectance map (held fixed unless ``fit_rmap``).
    - ``imax``: known global $I_{\max}$, or ``None`` to fit it.
    - ``mask``: pixel mask (default: non-zero normals).
    - ``fit_intensities``: fit $g_2..g_K$ (else all $g_l = 1$).
    - ``fit_rmap``: also fit the map's parameters.
    - ``fixed``: further leaves to hold, whole leaves only (``"zenith"`` holds every zenith).
    - ``shadow_threshold``, ``max_steps``, ``cond_tol``, ``rel_std_tol``: as in
      [`calibrate`][jaxps.fit.calibrate].

    **Returns:** a [`FitResult`][jaxps.fit.FitResult] with ``.lights`` ``(K, 3)``,
    ``.intensities`` ``(K,)`` (first = 1), ``.rmap``, ``.imax`` and ``.report`` (parameter
    names ``zenith[l]``, ``azimuth[l]`` in radians, ``gains[j]`` = intensity of light
    ``j + 1`` relative to light 0, ``imax``, and ``rmap.…``).
    """
    images_flat, normals_flat, mask_flat, shape = _flatten_inputs(images, normals, mask)
    dtype = images_flat.dtype
    lights0 = validate(lights0, min_lights=1).astype(dtype)
    k = lights0.shape[0]
    if k != images_flat.shape[0]:
        raise ValueError(f"calibrate_lights: {images_flat.shape[0]} images for {k} lights")
    w, clean = usable_weights(images_flat, mask_flat, shadow_threshold, lights0, normals_flat)
    zen, azi = to_angles(lights0)
    known = imax is not None
    im0 = float(imax) if known else _imax_guess(rmap, lights0, clean, normals_flat, w)
    tree0 = {
        "rmap": rmap,
        "zenith": jnp.deg2rad(zen).astype(dtype),
        "azimuth": jnp.deg2rad(azi).astype(dtype),
        "gains": jnp.ones(k - 1, dtype),
        "imax": jnp.asarray(im0, dtype),
    }
    hold = [] if fixed is None else ([fixed] if isinstance(fixed, str) else list(fixed))
    if known:
        hold.append("imax")
    if not fit_intensities:
        hold.append("gains")
    gauge = "relative intensities: gains[0] = 1 (the first light)"
    if fit_rmap and not known:
        g = _auto_gauge(Packer(tree0).leaf_names)
        if g is not None:
            hold.append(g)
            gauge += f"; {g} held at its start value (I_max·gain·albedo scale)"

    def is_fixed(name):
        if not fit_rmap and name.startswith("rmap."):
            return True
        return any(name == h or name.endswith("." + h) for h in hold)

    def predict(tree):
        lights = unit_from_angles(tree["zenith"], tree["azimuth"])
        gains = jnp.concatenate([jnp.ones(1, dtype), tree["gains"]])
        return tree["imax"] * gains[:, None] * tree["rmap"].image(lights, normals_flat)

    tree, u, report, _ = fit_known_normals(
        tree0, predict, clean, w, fixed=is_fixed, transforms={"zenith": "identity",
                                                               "azimuth": "identity"},
        max_steps=max_steps, gauge_text=gauge, cond_tol=cond_tol, rel_std_tol=rel_std_tol,
    )
    lights = unit_from_angles(tree["zenith"], tree["azimuth"])
    gains = jnp.concatenate([jnp.ones(1, dtype), tree["gains"]])
    return FitResult(rmap=tree["rmap"], imax=float(tree["imax"]), report=report,
                     normals=jnp.asarray(normals), lights=lights, intensities=gains)
