r"""Picture encodings of normal and depth maps.

**Normal maps** store a unit normal $n$ (SPEC §1 frame: ``x`` right, ``y`` up, ``z`` to the
camera; row 0 is the top of the image) as RGB $v = \operatorname{round}((n + 1)/2 \cdot M)$ with
$M = 2^{b} - 1$ for bit depth $b$ (8 or 16); decoding is $n = 2 v / M - 1$, renormalised.
A pixel with all channels 0 means "no normal" (background); it decodes to the zero vector.
The quantisation error is at most about $0.5/M$ per component (about 0.2° at 8 bits).
"""

from __future__ import annotations

import numpy as np

__all__ = ["encode_normal_map", "decode_normal_map", "depth_to_uint16"]


def encode_normal_map(normals, mask=None, *, bit_depth: int = 8) -> np.ndarray:
    """Encode ``(H, W, 3)`` normals as an RGB image (see module docstring).

    **Arguments:** ``normals`` ``(H, W, 3)``; ``mask`` optional ``(H, W)`` bool (pixels outside
    become 0, as do non-finite or zero normals); ``bit_depth`` 8 or 16.

    **Returns:** ``(H, W, 3)`` ``uint8`` or ``uint16``.
    """
    if bit_depth not in (8, 16):
        raise ValueError(f"encode_normal_map: bit_depth must be 8 or 16, got {bit_depth}")
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"encode_normal_map: normals must be (H, W, 3), got {n.shape}")
    m = (2**bit_depth) - 1
    valid = np.all(np.isfinite(n), axis=-1) & (np.linalg.norm(np.nan_to_num(n), axis=-1) > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    v = np.round((np.clip(np.nan_to_num(n), -1, 1) + 1) / 2 * m)
    v = np.where(valid[..., None], v, 0)
    # A valid normal must not encode as the "no normal" code (0, 0, 0): n = -(1,1,1)/sqrt(3)
    # rounds to (27, 27, 27) at 8 bits, so this cannot happen for unit normals.
    return v.astype(np.uint8 if bit_depth == 8 else np.uint16)


def decode_normal_map(rgb, *, max_value: int | None = None) -> np.ndarray:
    """Decode an RGB normal map; ``max_value`` defaults to the full range of ``rgb``'s integer
    type (255 or 65535). **Returns** ``(H, W, 3)`` float64 unit normals, 0 where the pixel
    is (0, 0, 0)."""
    v = np.asarray(rgb)
    if v.ndim != 3 or v.shape[-1] < 3:
        raise ValueError(f"decode_normal_map: need (H, W, 3) RGB, got {v.shape}")
    v = v[..., :3]
    if max_value is None:
        if not np.issubdtype(v.dtype, np.unsignedinteger):
            raise ValueError("decode_normal_map: give max_value for non-integer input")
        max_value = np.iinfo(v.dtype).max
    vf = v.astype(np.float64)
    n = 2.0 * vf / float(max_value) - 1.0
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    valid = np.any(vf > 0, axis=-1, keepdims=True) & (norm > 1e-6)
    return np.where(valid, n / np.where(norm > 0, norm, 1.0), 0.0)


def depth_to_uint16(depth, mask=None) -> tuple[np.ndarray, tuple[float, float] | None]:
    """Depth as 16-bit grey for viewing: ``[min, max]`` over the (finite) masked pixels maps to
    ``[0, 65535]``; outside the mask 0. **Returns** ``(image, (min, max))`` (``None`` range if
    no pixel is valid; a flat depth gives 0 everywhere)."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    valid = np.isfinite(d)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if not valid.any():
        return np.zeros(d.shape, np.uint16), None
    lo = float(d[valid].min())
    hi = float(d[valid].max())
    scale = 65535.0 / (hi - lo) if hi > lo else 0.0
    img = np.where(valid, np.round((np.where(valid, d, lo) - lo) * scale), 0)
    return img.astype(np.uint16), (lo, hi)
