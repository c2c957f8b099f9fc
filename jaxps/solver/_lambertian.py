r"""Classical Lambertian photometric stereo by least squares (Woodham; lecture §8 of SPEC).

$I = \rho L n$ at each pixel, with $L$ the ``(K, 3)`` light matrix. With $K$ lights the
least-squares solution of $L\tilde n = I$ is $\tilde n = (L^\top L)^{-1}L^\top I$; then
$\rho = \lVert\tilde n\rVert$ and $n = \tilde n/\rho$.

Shadows violate the linear model. Two remedies are offered:

- ``shadow_threshold``: observations with $I_l \le$ threshold get weight 0 (dropped);
- ``weighting="intensity"``: the lecture's trick, weigh each equation by its own brightness,
  $I_l \cdot I_l = I_l\,\rho\, s_l^\top n$, i.e. weighted least squares with $w_l = I_l^2$,
  so dark (shadowed) equations barely count.

With per-pixel weights the normal equations $\tilde n = (L^\top W L)^{-1} L^\top W I$ are
solved in closed form (3×3 adjugate), which is far faster than batched LAPACK.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = ["lambertian_ls", "LambertianResult", "solve3x3_sym"]


class LambertianResult(NamedTuple):
    """Result of [`lambertian_ls`][jaxps.lambertian_ls] (pixel shape ``S``)."""

    normals: Float[Array, "*S 3"]
    """Unit normals (zero where not solvable)."""
    albedo: Float[Array, "*S"]
    """$\\rho = \\lVert \\tilde n \\rVert$ (in units of the image intensity)."""
    n_used: Int[Array, "*S"]
    """Number of lights with non-zero weight."""
    ok: Bool[Array, "*S"]
    """True where at least 3 lights were used and the system was well conditioned."""


def adjugate3_sym_entries(a, b, c, d, e, f):
    """Cofactors ``(c00, c01, c02, c11, c12, c22)`` and determinant of the symmetric 3×3
    matrix $[[a, b, c], [b, d, e], [c, e, f]]$ given by its entries (any matching shapes):
    closed form, elementwise."""
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    return (c00, c01, c02, c11, c12, c22), det


def adjugate3_sym(m: Float[Array, "*B 3 3"]):
    """Cofactors ``(c00, c01, c02, c11, c12, c22)`` and determinant of symmetric 3×3
    matrices, in closed form (batched LAPACK is slow for such tiny systems)."""
    return adjugate3_sym_entries(
        m[..., 0, 0], m[..., 0, 1], m[..., 0, 2], m[..., 1, 1], m[..., 1, 2], m[..., 2, 2]
    )


def solve3x3_sym(m: Float[Array, "*B 3 3"], b: Float[Array, "*B 3"], rcond: float = 1e-6):
    """Solve symmetric 3×3 systems by the adjugate; returns ``(x, well_conditioned)``.

    ``well_conditioned`` is ``|det| > rcond · (trace/3)^3``.
    """
    (c00, c01, c02, c11, c12, c22), det = adjugate3_sym(m)
    scale = (m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]) / 3.0
    good = jnp.abs(det) > rcond * scale**3
    inv_det = jnp.where(good, 1.0 / jnp.where(good, det, 1.0), 0.0)
    x0 = (c00 * b[..., 0] + c01 * b[..., 1] + c02 * b[..., 2]) * inv_det
    x1 = (c01 * b[..., 0] + c11 * b[..., 1] + c12 * b[..., 2]) * inv_det
    x2 = (c02 * b[..., 0] + c12 * b[..., 1] + c22 * b[..., 2]) * inv_det
    return jnp.stack([x0, x1, x2], axis=-1), good


def _lambertian_flat(images, lights, weights):
    """images (K, N), lights (K, 3), weights (K, N) or None -> (n_tilde (N,3), good (N,))."""
    if weights is None:
        pinv = jnp.linalg.pinv(lights)  # (3, K)
        nt = (pinv @ images).T
        return nt, jnp.ones(images.shape[1], bool)
    m = jnp.einsum("kn,ki,kj->nij", weights, lights, lights)
    b = jnp.einsum("kn,kn,ki->ni", weights, images, lights)
    return solve3x3_sym(m, b)


def lambertian_ls(
    images: Float[ArrayLike, "K *S"],
    lights: Float[ArrayLike, "K 3"],
    *,
    mask: Bool[ArrayLike, "*S"] | None = None,
    shadow_threshold: float | None = None,
    weighting: str = "none",
) -> LambertianResult:
    r"""Lambertian least-squares photometric stereo: $\tilde n = (L^\top W L)^{-1} L^\top W I$.

    **Arguments:**

    - ``images``: ``(K, *S)`` linear intensities (e.g. ``(K, H, W)`` or ``(K, N)``).
    - ``lights``: ``(K, 3)`` unit light directions (validated; K ≥ 3).
    - ``mask``: optional boolean ``S``; pixels outside get ``ok = False`` and zero normals.
    - ``shadow_threshold``: drop observations with intensity ≤ this value.
    - ``weighting``: ``"none"`` (plain pseudo-inverse) or ``"intensity"`` ($w_l = I_l^2$,
      the lecture's shadow trick). Both can be combined with ``shadow_threshold``.

    **Returns:** a [`LambertianResult`][jaxps.solver.LambertianResult] with ``normals (*S, 3)``,
    ``albedo (*S)`` ($\rho$ in image units, i.e. $I_{\max}\rho$ of the model),
    ``n_used (*S)`` and ``ok (*S)``.

    This is the baseline of the benchmarks and the initialiser of [`jaxps.solve`][].
    """
    from ..lights import validate

    images = jnp.asarray(images)
    if not jnp.issubdtype(images.dtype, jnp.floating):
        images = images.astype(jnp.result_type(float))
    lights = validate(lights, min_lights=3).astype(images.dtype)
    if images.ndim < 2 or images.shape[0] != lights.shape[0]:
        raise ValueError(
            f"lambertian_ls: images must have shape (K, ...) with K = {lights.shape[0]} lights, "
            f"got {tuple(images.shape)}"
        )
    if weighting not in ("none", "intensity"):
        raise ValueError(f"lambertian_ls: weighting must be 'none' or 'intensity', got {weighting!r}")
    shape = images.shape[1:]
    flat = images.reshape(images.shape[0], -1)
    weights = None
    if shadow_threshold is not None or weighting == "intensity":
        weights = jnp.ones_like(flat)
        if shadow_threshold is not None:
            weights = jnp.where(flat > shadow_threshold, weights, 0.0)
        if weighting == "intensity":
            weights = weights * flat * flat
    return _finish(*_lambertian_jit(flat, lights, weights), shape, mask, weights, flat)


@jax.jit
def _lambertian_jit(flat, lights, weights):
    nt, good = _lambertian_flat(flat, lights, weights)
    return nt, good


def _finish(nt, good, shape, mask, weights, flat):
    rho = jnp.linalg.norm(nt, axis=-1)
    pos = rho > 0
    normals = jnp.where(pos[:, None], nt / jnp.where(pos, rho, 1.0)[:, None], 0.0)
    if weights is None:
        n_used = jnp.full(flat.shape[1], flat.shape[0], jnp.int32)
    else:
        n_used = jnp.sum(weights > 0, axis=0).astype(jnp.int32)
    ok = good & pos & (n_used >= 3) & jnp.all(jnp.isfinite(flat), axis=0)
    if mask is not None:
        m = jnp.asarray(mask, bool).reshape(-1)
        ok = ok & m
    normals = jnp.where(ok[:, None], normals, 0.0)
    rho = jnp.where(ok, rho, 0.0)
    return LambertianResult(
        normals.reshape(shape + (3,)), rho.reshape(shape), n_used.reshape(shape), ok.reshape(shape)
    )
