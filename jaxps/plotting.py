r"""Pictures of photometric-stereo results with matplotlib (paper Figs. 5, 10–16).

| function | picture |
|---|---|
| `normal_map` | normals as RGB, $(n + 1)/2$ (x → red, y → green, z → blue) |
| `error_map` | angular error in degrees, with a colour bar |
| `needle_diagram` | short segments of the projected normal on a grid of pixels (Figs. 10–15) |
| `depth_relief` | depth as a shaded relief (hill shading by `matplotlib.colors.LightSource`) |
| `intensity_profile` | $R$ along the normals of a light's principal plane, by lobe (Fig. 5) |
| `jacobian_disc` | $J$ of eq. (44) over the $(\theta, \phi)$ disc (Fig. 16) |

Conventions (SPEC §1): arrays are indexed ``[row, col]`` with row 0 at the top of the image;
$x$ grows with the column and $y$ **up**, so a normal's projection $(n_x, n_y)$ is drawn as the
image-plane offset $(n_x, -n_y)$ in (column, row) units. Every function takes an optional
matplotlib ``ax`` (a new figure otherwise) and returns the ``Figure``. matplotlib is imported
only when a function is called (``pip install jaxps[plot]``); scripts without a display should
use the Agg backend (``MPLBACKEND=Agg``).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "normal_map",
    "error_map",
    "needle_diagram",
    "depth_relief",
    "intensity_profile",
    "jacobian_disc",
    "figure_png",
]


def _pyplot():
    try:
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the installation
        raise ImportError(
            "jaxps.plotting needs matplotlib: pip install 'jaxps[plot]'"
        ) from e
    return plt


def _fig_ax(ax, figsize=(5.0, 4.5)):
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize)
    else:
        fig = ax.figure
    return fig, ax


def _as_mask(mask, shape) -> np.ndarray:
    if mask is None:
        return np.ones(shape, bool)
    m = np.asarray(mask, dtype=bool)
    if m.shape != tuple(shape):
        raise ValueError(f"mask must have shape {tuple(shape)}, got {m.shape}")
    return m


def _normals(normals) -> np.ndarray:
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"normals must have shape (H, W, 3), got {n.shape}")
    return n


def _valid_normals(n: np.ndarray, mask) -> np.ndarray:
    """Pixels inside the mask with a finite, non-zero normal."""
    m = _as_mask(mask, n.shape[:2])
    finite = np.all(np.isfinite(n), axis=-1)
    return m & finite & (np.linalg.norm(np.where(finite[..., None], n, 0.0), axis=-1) > 0)


def _image_axes(ax, title):
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title)


def normal_map(normals, mask=None, ax=None, *, title: str | None = "normals", background=1.0):
    r"""Show a normal map as RGB $(n + 1)/2$.

    **Arguments:** ``normals`` ``(H, W, 3)`` (SPEC frame; NaN or zero where unknown);
    ``mask`` optional ``(H, W)`` bool; ``ax`` an Axes to draw into; ``title``;
    ``background`` the grey level (0–1) of pixels outside the mask or without a normal.

    **Returns:** the ``Figure``.
    """
    n = _normals(normals)
    valid = _valid_normals(n, mask)
    rgb = np.clip((np.nan_to_num(n) + 1.0) / 2.0, 0.0, 1.0)
    rgb = np.where(valid[..., None], rgb, float(background))
    fig, ax = _fig_ax(ax)
    ax.imshow(rgb, interpolation="nearest")
    _image_axes(ax, title)
    return fig


def error_map(
    err_deg,
    mask=None,
    ax=None,
    vmax: float | None = None,
    *,
    title: str | None = "angular error",
    cmap: str = "magma",
):
    r"""Show a per-pixel angular error (degrees) with a colour bar.

    **Arguments:** ``err_deg`` ``(H, W)`` (NaN where not evaluated, drawn blank); ``mask``
    optional ``(H, W)`` bool (pixels outside are blank); ``vmax`` the top of the colour
    scale (default: the 99th percentile of the finite errors, at least 1e-6); ``title``;
    ``cmap``. The title gets the rms and median error appended.

    **Returns:** the ``Figure``.
    """
    e = np.asarray(err_deg, dtype=np.float64)
    if e.ndim != 2:
        raise ValueError(f"err_deg must have shape (H, W), got {e.shape}")
    m = _as_mask(mask, e.shape) & np.isfinite(e)
    vals = e[m]
    if vmax is None:
        vmax = float(np.percentile(vals, 99)) if vals.size else 1.0
        vmax = max(vmax, 1e-6)
    fig, ax = _fig_ax(ax)
    im = ax.imshow(np.ma.masked_where(~m, e), cmap=cmap, vmin=0.0, vmax=vmax,
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label="angular error [deg]", extend="max")
    if title is not None and vals.size:
        rms = float(np.sqrt(np.mean(vals**2)))
        title = f"{title}\nrms {rms:.3g}°, median {float(np.median(vals)):.3g}°"
    _image_axes(ax, title)
    return fig


def needle_diagram(
    normals,
    mask=None,
    step: int | None = None,
    ax=None,
    *,
    length: float | None = None,
    title: str | None = "needle diagram",
    color: str = "k",
    linewidth: float = 0.8,
    dots: bool = True,
):
    r"""The paper's needle diagrams (Figs. 10–15): at a grid of pixels, a short segment from
    the pixel along the normal's projection onto the image plane.

    A normal $n$ at pixel (row $r$, column $c$) is drawn from $(c, r)$ to
    $(c + \ell n_x,\ r - \ell n_y)$: $y$ points up (SPEC §1), rows down. A normal facing the
    camera is a dot; a grazing one a needle of full length $\ell$.

    **Arguments:** ``normals`` ``(H, W, 3)``; ``mask`` optional ``(H, W)`` bool; ``step``
    the grid spacing in pixels (default: about 24 needles across the larger side);
    ``length`` $\ell$ in pixels (default ``0.9 · step``); ``title``, ``color``,
    ``linewidth``; ``dots`` mark the foot of each needle.

    **Returns:** the ``Figure``.
    """
    from matplotlib.collections import LineCollection

    n = _normals(normals)
    h, w = n.shape[:2]
    valid = _valid_normals(n, mask)
    if step is None:
        step = max(1, int(round(max(h, w) / 24)))
    step = int(step)
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    ell = 0.9 * step if length is None else float(length)
    rows = np.arange(step // 2, h, step)
    cols = np.arange(step // 2, w, step)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    keep = valid[rr, cc]
    rr, cc = rr[keep], cc[keep]
    nn = n[rr, cc]
    nn = nn / np.linalg.norm(nn, axis=-1, keepdims=True)
    start = np.stack([cc, rr], axis=-1).astype(float)
    end = start + ell * np.stack([nn[:, 0], -nn[:, 1]], axis=-1)
    fig, ax = _fig_ax(ax)
    ax.add_collection(LineCollection(np.stack([start, end], axis=1), colors=color,
                                     linewidths=linewidth))
    if dots and len(start):
        ax.plot(start[:, 0], start[:, 1], ".", color=color, ms=2.0)
    outline = _as_mask(mask, (h, w))
    if mask is not None and outline.any() and not outline.all():
        ax.contour(outline.astype(float), levels=[0.5], colors="0.6", linewidths=0.6)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)  # row 0 at the top, as in the image
    ax.set_aspect("equal")
    _image_axes(ax, title)
    return fig


def depth_relief(
    depth,
    mask=None,
    ax=None,
    *,
    title: str | None = "depth (shaded relief)",
    azdeg: float = 315.0,
    altdeg: float = 45.0,
    vert_exag: float = 1.0,
    cmap: str = "gist_earth",
    colorbar: bool = True,
    vmin: float | None = None,
    vmax: float | None = None,
):
    r"""Show a depth map as a shaded relief: colour by height, shading by a light from
    azimuth ``azdeg`` (degrees clockwise from north, matplotlib's convention) at elevation
    ``altdeg``, with `matplotlib.colors.LightSource` (``blend_mode="soft"``).

    **Arguments:** ``depth`` ``(H, W)`` (row 0 at the top; NaN where unknown); ``mask``
    optional ``(H, W)`` bool; ``vert_exag`` vertical exaggeration of the shading; ``cmap``
    the height colours; ``colorbar`` add a colour bar of the depth; ``vmin``, ``vmax`` the
    depth range of the colours and the shading (default: the 1st and 99th percentiles over
    the mask, so that a few outlying pixels do not flatten the picture; depth is clipped to
    it).

    **Returns:** the ``Figure``.
    """
    import matplotlib
    from matplotlib import cm
    from matplotlib.colors import LightSource, Normalize

    z = np.asarray(depth, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {z.shape}")
    m = _as_mask(mask, z.shape) & np.isfinite(z)
    fill = float(np.mean(z[m])) if m.any() else 0.0
    zf = np.where(m, z, fill)
    if m.any():  # robust colour range: isolated outliers (rim pixels) do not wash it out
        lo, hi = (float(v) for v in np.percentile(zf[m], [1.0, 99.0]))
    else:
        lo, hi = 0.0, 1.0
    lo = lo if vmin is None else float(vmin)
    hi = hi if vmax is None else float(vmax)
    zf = np.clip(zf, lo, hi)
    if hi <= lo:
        hi = lo + 1.0
    norm = Normalize(lo, hi)
    ls = LightSource(azdeg=azdeg, altdeg=altdeg)
    cmap_obj = matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap
    rgb = ls.shade(zf, cmap=cmap_obj, vert_exag=vert_exag, blend_mode="soft", vmin=lo, vmax=hi)
    rgba = np.concatenate([rgb[..., :3], m[..., None].astype(float)], axis=-1)
    fig, ax = _fig_ax(ax)
    ax.imshow(rgba, interpolation="nearest")
    if colorbar:
        fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap_obj), ax=ax, label="depth z")
    _image_axes(ax, title)
    return fig


def intensity_profile(
    rmap,
    lights,
    *,
    light: int = 0,
    num: int = 361,
    imax: float = 1.0,
    lobes: bool = True,
    all_lights: bool = False,
    ax=None,
    title: str | None = None,
):
    r"""Fig. 5 style intensity profile: $R(i, n, r)$ for normals on the great circle through
    the principal plane of one light (the plane of $i$ and $r$).

    The normals are $n(t) = (\sin t\cos\phi_i, \sin t\sin\phi_i, \cos t)$ for signed zenith
    $t \in (-90°, 90°)$, $\phi_i$ the light's azimuth: $t > 0$ leans towards the light.
    For an m-lobed map (eq. 14) each lobe $\rho_j\Phi_j(p_j^\top n)$ and the backscatter
    constant $b$ are drawn too (zero in self-shadow, $i^\top n \le 0$); their sum is $R$.
    Vertical lines mark the light ($t = \theta_i$) and the specular direction
    ($t = \theta_i / 2$).

    **Arguments:** ``rmap`` any reflectance map; ``lights`` ``(K, 3)`` or one ``(3,)``
    light; ``light`` which one defines the plane; ``num`` samples; ``imax`` a scale
    ($I = I_{\max} R$); ``lobes`` draw the lobe terms; ``all_lights`` also draw the profile
    of every other light along the same circle (dotted); ``ax``; ``title``.

    **Returns:** the ``Figure``.
    """
    import jax
    import jax.numpy as jnp

    L = np.asarray(lights, dtype=np.float64).reshape(-1, 3)
    if not 0 <= light < len(L):
        raise ValueError(f"light must index one of the {len(L)} lights, got {light}")
    li = L[light] / np.linalg.norm(L[light])
    theta_i = float(np.degrees(np.arccos(np.clip(li[2], -1.0, 1.0))))
    phi_i = float(np.arctan2(li[1], li[0])) if np.hypot(li[0], li[1]) > 1e-12 else 0.0
    t = np.linspace(-90.0, 90.0, int(num))[1:-1]
    tr = np.radians(t)
    normals = np.stack([np.sin(tr) * np.cos(phi_i), np.sin(tr) * np.sin(phi_i), np.cos(tr)],
                       axis=-1)
    dtype = jnp.asarray(0.0).dtype
    nj = jnp.asarray(normals, dtype)
    lit = normals @ li > 0

    def along(fn, lvec):
        lv = jnp.asarray(lvec, dtype)
        return np.asarray(jax.vmap(lambda n: fn(lv, n))(nj), dtype=np.float64)

    fig, ax = _fig_ax(ax, figsize=(6.0, 4.0))
    total = imax * along(rmap, li)
    ax.plot(t, total, "k-", lw=2.0, label=f"R, light {light}")
    parts = getattr(rmap, "lobes", None) if lobes else None
    if parts:
        for j, lobe in enumerate(parts):
            y = imax * np.where(lit, along(lobe, li), 0.0)
            ax.plot(t, y, "--", lw=1.2, label=f"lobe {j + 1}: {type(lobe).__name__}")
        b = float(np.asarray(rmap.backscatter))
        if b:
            ax.plot(t, imax * np.where(lit, b, 0.0), ":", lw=1.2, label=f"backscatter b = {b:g}")
    if all_lights:
        for k in range(len(L)):
            if k != light:
                ax.plot(t, imax * along(rmap, L[k] / np.linalg.norm(L[k])), ":", lw=1.0,
                        label=f"R, light {k}")
    ax.axvline(theta_i, color="0.5", lw=0.8)
    ax.axvline(theta_i / 2, color="0.5", lw=0.8, ls="-.")
    xtr = ax.get_xaxis_transform()  # x in data, y in axes fraction
    ax.text(theta_i, 0.02, " light", va="bottom", fontsize=8, color="0.4", transform=xtr)
    ax.text(theta_i / 2, 0.02, "specular ", va="bottom", ha="right", fontsize=8, color="0.4",
            transform=xtr)
    ax.set_xlim(-90, 90)
    ax.set_xlabel("signed zenith of the normal in the principal plane [deg]")
    ax.set_ylabel(r"$I_{\max}\,R(i, n, r)$" if imax != 1.0 else r"$R(i, n, r)$")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title if title is not None else
                 f"{type(rmap).__name__}: light at zenith {theta_i:.3g}°")
    return fig


def jacobian_disc(rmap=None, lights=None, *, report=None, ax=None, **kwargs):
    r"""$J$ of Theorem 6.1 (eq. 44) over the $(\theta, \phi)$ disc of visible normals, with the
    zero curve, the shadow boundary of $A$, the lights and a witness pair: the paper's Fig. 16.

    A thin wrapper of `jaxps.uniqueness.plot_jacobian` (same arguments: ``rmap``, ``lights``
    or a ``report`` from `jaxps.uniqueness.theorem61`, ``quantity``, ``resolution``,
    ``title``). **Returns:** the ``Figure``.
    """
    from .uniqueness import plot_jacobian

    return plot_jacobian(rmap, lights, report=report, ax=ax, **kwargs)


def figure_png(fig, *, dpi: int = 110, close: bool = True) -> bytes:
    """Render a figure to PNG bytes (and close it), e.g. to write it atomically with
    `jaxps.io.atomic_write_bytes`."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    if close:
        _pyplot().close(fig)
    return buf.getvalue()
