r"""Radiometric linearisation and division by the light intensities.

Photometric stereo models the pixel value as proportional to the scene radiance,
$I = I_{\max} R(i, n, r)$. A camera's pixel values are often a non-linear function of the
irradiance (its *response curve*: a display gamma, a tone curve), so they must first be mapped
back to linear intensities (lecture, "radiometric linearization"; SPEC §8). Then the images are
divided by the relative brightness of each light, so that every light counts as unit intensity.
Order: linearise first (pixel value → irradiance), then divide.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._errors import DataError

__all__ = ["linearize", "divide_intensities", "load_response"]


def load_response(path: str | os.PathLike) -> np.ndarray:
    """Read an inverse response curve from ``.npy``, ``.csv`` or whitespace ``.txt``.

    The file holds ``n`` samples (one column: one curve for all channels) or ``n`` rows of
    ``C`` columns (one curve per channel). **Returns** ``(n,)`` or ``(C, n)``.
    """
    from ._images import _read_npy
    from ._lights import read_table

    path = Path(path)
    if path.suffix.lower() == ".npy":
        r = np.asarray(_read_npy(path), dtype=np.float64)
    else:
        t = read_table(path, delimiter="," if path.suffix.lower() == ".csv" else None)
        r = t[:, 0] if t.shape[1] == 1 else t.T
    try:
        return _check_response(r)
    except ValueError as e:
        raise DataError(
            path, str(e), "give a non-decreasing curve of >= 2 finite samples"
        ) from None


def _check_response(response) -> np.ndarray:
    r = np.asarray(response, dtype=np.float64)
    if r.ndim not in (1, 2) or r.shape[-1] < 2:
        raise ValueError(
            f"response must be (n,) or (C, n) samples with n >= 2, got shape {r.shape}"
        )
    if not np.all(np.isfinite(r)):
        raise ValueError("response contains NaN or inf")
    if np.any(np.diff(r, axis=-1) < 0):
        raise ValueError("response must be non-decreasing (an inverse camera response)")
    return r


def linearize(images, *, gamma: float | None = None, response=None) -> np.ndarray:
    r"""Map pixel values to linear intensities (radiometric linearisation).

    Give exactly one of:

    - ``gamma``: the pixel values encode $v = E^{1/\gamma}$, so $E = v^{\gamma}$ (e.g.
      ``gamma=2.2`` for sRGB-like images). Negative values are clipped to 0 first.
    - ``response``: the **inverse** camera response $g$ sampled at ``n`` equally spaced pixel
      values on ``[0, 1]``: $E = g(v)$, linearly interpolated (``np.interp``; values outside
      ``[0, 1]`` take the end samples). Shape ``(n,)`` for all channels or ``(C, n)`` for one
      curve per channel of colour images ``(..., C)``; or a path (see `load_response`).

    **Arguments:** ``images`` array-like, values in ``[0, 1]`` as given by `load_images`.

    **Returns:** array of the same shape and float type.
    """
    a = np.asarray(images)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    if (gamma is None) == (response is None):
        raise ValueError("linearize: give exactly one of gamma= or response=")
    if gamma is not None:
        g = float(gamma)
        if not np.isfinite(g) or g <= 0:
            raise ValueError(f"linearize: gamma must be a positive finite number, got {gamma!r}")
        return np.power(np.clip(a, 0, None), g).astype(a.dtype)
    if isinstance(response, (str, os.PathLike)):
        r = load_response(response)
    else:
        r = _check_response(response)
    grid = np.linspace(0.0, 1.0, r.shape[-1])
    if r.ndim == 1:
        return np.interp(a, grid, r).astype(a.dtype)
    if a.ndim < 1 or a.shape[-1] != r.shape[0]:
        raise ValueError(
            f"linearize: {r.shape[0]} response curves need images with {r.shape[0]} channels "
            f"(last axis), got shape {a.shape}"
        )
    out = np.empty_like(a)
    for c in range(r.shape[0]):
        out[..., c] = np.interp(a[..., c], grid, r[c])
    return out


def divide_intensities(images, intensities) -> np.ndarray:
    """Divide each image by its light's intensity.

    **Arguments:**

    - ``images``: ``(K, H, W)`` or ``(K, H, W, C)`` linear images.
    - ``intensities``: ``(K,)`` (one per light) or ``(K, C)`` (per light and channel). For
      grey images with ``(K, C)`` intensities the channel mean is used (exact when the channels
      are equal; otherwise divide the colour images first, then convert with `to_grey`).

    **Returns:** array of the images' shape and float type (a new array; the input is not
    modified).
    """
    a = np.asarray(images)
    a = np.array(a, dtype=a.dtype if np.issubdtype(a.dtype, np.floating) else np.float64)
    return _divide_in_place(a, intensities)


def _divide_in_place(a: np.ndarray, intensities) -> np.ndarray:
    """`divide_intensities` on a float array ``a`` the caller owns, in place (no float64
    temporaries: a 96-image 612×512 colour stack would need 0.7 GB more). Returns ``a``."""
    e = np.asarray(intensities, dtype=np.float64)
    if e.ndim == 2 and e.shape[1] == 1:
        e = e[:, 0]
    if e.ndim not in (1, 2) or e.shape[0] != a.shape[0]:
        raise ValueError(
            f"divide_intensities: intensities shape {e.shape} does not match {a.shape[0]} images"
        )
    if not np.all(np.isfinite(e) & (e > 0)):
        raise ValueError("divide_intensities: intensities must be positive and finite")
    if a.ndim == 3:
        if e.ndim == 2:
            e = e.mean(axis=1)
        a /= e.astype(a.dtype)[:, None, None]
        return a
    if a.ndim != 4:
        raise ValueError(f"divide_intensities: images must be (K, H, W[, C]), got {a.shape}")
    if e.ndim == 1:
        e = e[:, None]
    if e.shape[1] not in (1, a.shape[-1]):
        raise ValueError(
            f"divide_intensities: {e.shape[1]} intensity channels for {a.shape[-1]} image channels"
        )
    a /= e.astype(a.dtype)[:, None, None, :]
    return a
