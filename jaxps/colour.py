r"""Colour stacks with one reflectance map per channel, one normal per pixel.

The default colour recipe solves the normals on the channel-weighted grey images with one
map and then fits a per-channel albedo ([`jaxps.io.channel_albedo`][]). That is exact when
the channels differ by a scale only. A dielectric's highlight is white over a coloured
diffuse part, so its lobes weigh differently in each channel: channel $c$ follows its own
map $R_c$ (e.g. fitted per channel by [`jaxps.fit.auto_map_channels`][]) and its own
$I_{\max,c}$, with the normal shared,

$$I_{lc} = I_{\max,c}\,R_c(i_l, n),\qquad c = 1 \dots C .$$

[`solve_channels`][jaxps.colour.solve_channels] solves every channel with its map
([`jaxps.solve`][]) and combines the channels' normals by their Gauss–Newton precision
(inverse-variance weights of the ``ok`` channels, $w_c = 1/\max(\sigma_c, \sigma_{\min})^2$
with $\sigma_c$ the channel's ``normal_std_deg``):

$$n = \frac{\sum_c w_c n_c}{\lVert \sum_c w_c n_c \rVert} .$$

A pixel is ``ok`` when at least one channel is ``ok`` and every ``ok`` channel agrees with
the combined normal within ``agree_sigmas`` of its own standard deviation (and at least
``agree_min_deg``); channels that disagree mean the maps do not describe the pixel in the
same way, and the pixel is ``POOR_FIT``. Where no channel is ok the status and normal of
the brightest channel (largest $I_{\max}$) are returned.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike

from .solver import SolveResult, Status, solve, solve_models

__all__ = ["ChannelSolve", "solve_channels"]


@dataclasses.dataclass(frozen=True)
class ChannelSolve:
    """Result of [`solve_channels`][jaxps.colour.solve_channels] (pixel shape ``S``)."""

    normals: np.ndarray
    """``(*S, 3)`` combined unit normals (zero where no channel solved the pixel)."""
    imax: np.ndarray
    """``(*S, C)`` each channel's $I_{\\max,c}$ (its albedo times the light's strength)."""
    status: np.ndarray
    """``(*S,)`` int8 [`Status`][jaxps.Status] codes of the combination (module docs)."""
    normal_std_deg: np.ndarray
    """``(*S,)`` standard deviation of the combined normal, degrees
    ($1/\\sqrt{\\sum_c w_c}$ over the ok channels; that of the brightest channel elsewhere)."""
    channel_angle_deg: np.ndarray
    """``(*S, C)`` angle between each channel's normal and the combined one (NaN where the
    channel did not solve the pixel)."""
    channels: tuple[SolveResult, ...]
    """The per-channel [`SolveResult`][jaxps.SolveResult]s."""

    @property
    def ok(self) -> np.ndarray:
        """``status == CONVERGED``."""
        return self.status == int(Status.CONVERGED)

    def summary(self) -> dict[str, int]:
        """Pixel counts per status."""
        from .solver._status import status_counts

        return status_counts(self.status)


def solve_channels(
    images: ArrayLike,
    lights: ArrayLike,
    rmaps,
    *,
    agree_sigmas: float = 4.0,
    agree_min_deg: float = 0.25,
    min_std_deg: float = 1e-4,
    alternatives=None,
    **solve_kwargs,
) -> ChannelSolve:
    """Solve a colour stack with one map per channel and combine the normals (module docs).

    **Arguments:**

    - ``images``: ``(K, *S, C)`` linear colour images (channels last, as
      [`jaxps.io.load_images`][] returns them).
    - ``lights``: ``(K, 3)`` unit light directions.
    - ``rmaps``: one reflectance map for every channel (a sequence of ``C``), or a single
      map used for all of them.
    - ``agree_sigmas``, ``agree_min_deg``: an ok channel agrees with the combined normal
      when their angle is at most ``max(agree_sigmas * std_c, agree_min_deg)`` degrees.
    - ``min_std_deg``: floor of a channel's standard deviation in the weights (degrees;
      noise-free channels would otherwise weigh infinitely).
    - ``alternatives``: per channel, a tuple of more maps to choose among per pixel (that
      channel solved by [`jaxps.solve_models`][] with ``(rmaps[c], *alternatives[c])``;
      an empty tuple: `jaxps.solve`), e.g. ``ChannelMaps.alternatives`` of
      [`jaxps.fit.auto_map_channels`][]; default none.
    - ``solve_kwargs``: passed to every [`jaxps.solve`][] call (``mask``, ``robust``,
      ``imax`` …); a ``saturation`` mask of the images' shape ``(K, *S, C)`` (e.g.
      ``Dataset.saturated`` of `jaxps.io.load_diligent`) gives each channel its own slice.

    **Returns:** a [`ChannelSolve`][jaxps.colour.ChannelSolve].

    **Raises:** ``ValueError`` for images that are not ``(K, *S, C)`` with ``C >= 1``, or a
    number of maps (or of ``alternatives``) that is not ``C``.
    """
    im = np.asarray(images)
    if im.ndim < 3:
        raise ValueError(f"solve_channels: images must be (K, *S, C) with channels last, got "
                         f"shape {im.shape}; for one channel use jaxps.solve")
    c = im.shape[-1]
    maps = list(rmaps) if isinstance(rmaps, Sequence) else [rmaps] * c
    if len(maps) != c:
        raise ValueError(f"solve_channels: {len(maps)} maps for {c} channels; give one map "
                         "per channel, or one map for all")
    for name, v in (("agree_sigmas", agree_sigmas), ("agree_min_deg", agree_min_deg),
                    ("min_std_deg", min_std_deg)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"solve_channels: {name} must be a positive number, got {v!r}")
    alts = [()] * c if alternatives is None else [tuple(a) for a in alternatives]
    if len(alts) != c:
        raise ValueError(f"solve_channels: alternatives for {len(alts)} channels, the images "
                         f"have {c}; give one tuple of maps per channel (or None)")
    sat = solve_kwargs.pop("saturation", "auto")
    own = not isinstance(sat, str | int | float | type(None)) and np.shape(sat) == im.shape

    def one(j):
        kw = dict(solve_kwargs, saturation=np.asarray(sat)[..., j] if own else sat)
        if alts[j]:
            return solve_models(im[..., j], lights, (maps[j], *alts[j]), **kw)
        return solve(im[..., j], lights, maps[j], **kw)

    results = tuple(one(j) for j in range(c))

    n = np.stack([np.asarray(r.normals, np.float64) for r in results])  # (C, *S, 3)
    ok = np.stack([np.asarray(r.ok) for r in results])  # (C, *S)
    std = np.stack([np.asarray(r.normal_std_deg, np.float64) for r in results])
    imax = np.stack([np.asarray(r.imax, np.float64) for r in results])
    status = np.stack([np.asarray(r.status) for r in results])
    solved = np.linalg.norm(n, axis=-1) > 0

    w = np.where(ok, 1.0 / np.maximum(np.where(np.isfinite(std), std, np.inf),
                                      min_std_deg) ** 2, 0.0)
    total = np.sum(w[..., None] * n, axis=0)
    norm = np.linalg.norm(total, axis=-1, keepdims=True)
    combined = np.where(norm > 0, total / np.where(norm > 0, norm, 1.0), 0.0)
    any_ok = np.any(ok, axis=0)

    # Where no channel is ok: the brightest channel's normal and status.
    bright = np.argmax(np.where(solved, imax, -np.inf), axis=0)  # (*S,)
    pick = np.take_along_axis
    n_bright = pick(n, bright[None, ..., None], axis=0)[0]
    normals = np.where(any_ok[..., None], combined, n_bright)
    # atan2(|a × b|, a·b): exact near 0° (arccos of a float32 dot product is not: 0.02°)
    cross = np.linalg.norm(np.cross(n, normals[None]), axis=-1)
    angle = np.degrees(np.arctan2(cross, np.sum(n * normals[None], axis=-1)))
    angle = np.where(solved, angle, np.nan)
    limit = np.maximum(agree_sigmas * std, agree_min_deg)
    disagree = np.any(ok & ~(np.nan_to_num(angle, nan=np.inf) <= limit), axis=0)
    out_status = pick(status, bright[None], axis=0)[0].astype(np.int8)
    out_status = np.where(any_ok, np.int8(Status.CONVERGED), out_status)
    out_status = np.where(any_ok & disagree, np.int8(Status.POOR_FIT), out_status)
    sum_w = np.sum(w, axis=0)
    out_std = np.where(any_ok, 1.0 / np.sqrt(np.where(sum_w > 0, sum_w, 1.0)),
                       pick(std, bright[None], axis=0)[0])
    dtype = np.asarray(results[0].normals).dtype
    return ChannelSolve(
        normals=normals.astype(dtype),
        imax=np.moveaxis(imax, 0, -1).astype(dtype),
        status=out_status.astype(np.int8),
        normal_std_deg=out_std.astype(dtype),
        channel_angle_deg=np.moveaxis(angle, 0, -1).astype(dtype),
        channels=results,
    )
