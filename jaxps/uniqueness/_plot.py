r"""Pictures of the uniqueness analysis: the paper's Fig. 16 for any rig."""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike

from ..reflectance import AbstractReflectanceMap
from ._common import zenith_azimuth_deg
from ._theorem61 import Theorem61Report, theorem61

_QUANTITIES = {
    "J": ("J", r"$J$ of eq. (44)"),
    "J_pole_free": ("J_pole_free", r"$\tilde J = J/\sin\theta$"),
    "J_normalized": ("J_normalized", r"$\hat J = \tilde J/\|R\|^3$"),
    "sigma": ("sigma", r"normalised $\sigma_{\min}$ $s$"),
}


def _disc(theta, phi):
    """Azimuthal-equidistant disc coordinates (degrees of zenith as radius)."""
    r = np.degrees(theta)
    return r * np.cos(phi), r * np.sin(phi)


def plot_jacobian(
    rmap: AbstractReflectanceMap | None = None,
    lights: ArrayLike | None = None,
    *,
    report: Theorem61Report | None = None,
    quantity: str = "J",
    resolution: int = 90,
    ax=None,
    title: str | None = None,
):
    r"""Draw $J$ (or another local quantity) over the disc of visible normals, with the sign
    change $J = 0$ (solid black), the shadow boundary of $A$ (dashed), the lights and, if
    there is one, the witness pair: the paper's Fig. 16 for any rig.

    The disc is azimuthal-equidistant: a normal of zenith $\theta$ and azimuth $\phi$ is drawn
    at radius $\theta$ (degrees) and polar angle $\phi$, so the rim is the horizon; $x$ to the
    right, $y$ up, as in the image (SPEC §1).

    **Arguments:**

    - ``rmap``, ``lights``: the map and rig (not needed when ``report`` is given).
    - ``report``: a [`Theorem61Report`][jaxps.uniqueness.Theorem61Report] to draw, to reuse
      its computation.
    - ``quantity``: ``"J"`` (eq. 44), ``"J_pole_free"``, ``"J_normalized"`` (three lights) or
      ``"sigma"`` (any number of lights).
    - ``resolution``: grid for the analysis when no report is given; ``ax``: an existing
      matplotlib Axes; ``title``: the title (default: verdict and rig size).

    **Returns:** the matplotlib ``Figure``. matplotlib is imported here, not at package import.
    """
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    if quantity not in _QUANTITIES:
        raise ValueError(f"quantity must be one of {sorted(_QUANTITIES)}, got {quantity!r}")
    if report is None:
        if rmap is None or lights is None:
            raise ValueError("plot_jacobian needs rmap and lights, or a report")
        report = theorem61(rmap, lights, resolution=resolution)
    field, label = _QUANTITIES[quantity]
    values = np.asarray(getattr(report, field), dtype=float)
    if not np.any(np.isfinite(values)):
        raise ValueError(
            f"quantity {quantity!r} is not defined for {report.k} lights; use 'sigma'"
        )
    theta, phi = report.theta, report.phi
    dth = theta[1] - theta[0]
    dph = phi[1] - phi[0]
    te = np.concatenate([theta - dth / 2, [theta[-1] + dth / 2]])
    pe = np.concatenate([phi - dph / 2, [phi[-1] + dph / 2]])
    tx, px = np.meshgrid(te, pe, indexing="ij")
    xe, ye = _disc(tx, px)

    if ax is None:
        fig, ax = plt.subplots(figsize=(6.0, 5.2))
    else:
        fig = ax.figure
    vmin, vmax = np.nanmin(values), np.nanmax(values)
    # Diverging colours centred on 0 when the sign changes, sequential otherwise.
    two_signs = vmin < 0 < vmax
    mesh = ax.pcolormesh(
        xe, ye, np.ma.masked_invalid(values), cmap="RdBu_r" if two_signs else "viridis",
        norm=TwoSlopeNorm(0.0, vmin, vmax) if two_signs else None, shading="flat",
    )
    fig.colorbar(mesh, ax=ax, label=label)

    # Closed (periodic) centre grids for the contours.
    tc, pc = np.meshgrid(theta, np.concatenate([phi, phi[:1] + 2 * np.pi]), indexing="ij")
    xc, yc = _disc(tc, pc)

    def periodic(a):
        return np.concatenate([a, a[:, :1]], axis=1)

    if report.k == 3 and report.sign_changes:
        jt = np.where(report.lit, report.J_pole_free, np.nan)
        ax.contour(xc, yc, periodic(jt), levels=[0.0], colors="k", linewidths=1.6)
        ax.plot([], [], "k-", label="J = 0 (sign change)")
    lights_np = np.asarray(report.lights, dtype=float)
    normals = np.stack(
        [np.sin(tc) * np.cos(pc), np.sin(tc) * np.sin(pc), np.cos(tc)], axis=-1
    )
    margin = np.min(normals @ lights_np.T, axis=-1)
    ax.contour(xc, yc, margin, levels=[0.0], colors="0.25", linestyles="--", linewidths=1.2)
    ax.plot([], [], "--", color="0.25", label="shadow boundary of A")
    lz, la = zenith_azimuth_deg(lights_np)
    lx, ly = _disc(np.deg2rad(lz), np.deg2rad(la))
    ax.plot(lx, ly, "*", color="gold", mec="k", ms=13, label="lights", zorder=5)
    if report.witness is not None:
        w = report.witness
        pts = np.array([w.n1_zenith_azimuth_deg, w.n2_zenith_azimuth_deg])
        wx, wy = _disc(np.deg2rad(pts[:, 0]), np.deg2rad(pts[:, 1]))
        ax.plot(wx, wy, "o-", color="m", mec="k", ms=7, label=f"witness, β = {w.beta:.4g}",
                zorder=6)
    horizon = np.linspace(0, 2 * np.pi, 361)
    ax.plot(90 * np.cos(horizon), 90 * np.sin(horizon), color="k", lw=0.8)
    for r in (30, 60):
        ax.plot(r * np.cos(horizon), r * np.sin(horizon), color="0.6", lw=0.5, ls=":")
    ax.set_aspect("equal")
    ax.set_xlim(-95, 95)
    ax.set_ylim(-95, 95)
    ax.set_xlabel(r"$\theta\cos\phi$ [deg]")
    ax.set_ylabel(r"$\theta\sin\phi$ [deg]")
    ax.legend(loc="lower left", fontsize=8, framealpha=0.85)
    if title is None:
        title = (
            f"Theorem 6.1, {report.k} lights: "
            + ("unique" if report.unique else "NOT unique")
        )
    ax.set_title(title)
    return fig
