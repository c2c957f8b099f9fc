r"""The per-pixel photometric-stereo problem, and the `Problem` the batched solver carries.

Unknowns: the surface gradient $g = (p, q)$, which parametrises every visible normal without
a pole, $n(g) = (-p, -q, 1)/\sqrt{1 + p^2 + q^2}$, and for the unnormalized equation (16)
the illuminant strength $s = I_{\max} > 0$.

Weighted residuals with usable-observation weights $w_l \in \{0, 1\}$ (square roots
$\sqrt{w_l}$ are stored, so robust reweighting can use any weight in $[0, 1]$):

$$e_l = \sqrt{w_l}\,(s\,R(i_l, n(g)) - I_l),\qquad C = \tfrac12 \textstyle\sum_l e_l^2 .$$

For eq. (16) $s$ is eliminated in closed form (variable projection, Golub & Pereyra 1973):
$s^*(g) = \sum w R I / \sum w R^2$, clipped to stay positive; the reduced residual
$e(g) = s^* R - I$ has the exact Jacobian

$$J = s^* D - R\,c^\top,\qquad c = (s^* R^\top D + e^\top D)/R^\top R,$$

with $D = \partial R/\partial g$ (all weighted). For eq. (17) $s$ is the given $I_{\max}$ and
$J = s D$. The batched evaluation of these is [`jaxps.solver._evaluate`].

**Lights in blocks.** The batched solver never unrolls the K lights: a `Problem` holds them
in ``nb`` blocks of ``B = min(K, LIGHT_BLOCK)`` lights (the last block padded with lights of
weight 0), and every sum over the lights is a fold over the blocks
([`Problem.fold`][]): a ``fori_loop`` whose body is the same for any K, so the traced and
compiled size of the solver does not grow with K. Within a block the ``B`` lights are
``(B, N)`` arrays whose sums are written elementwise (`jaxps._xla.rowsum`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._xla import materialize

__all__ = [
    "LIGHT_BLOCK",
    "Problem",
    "normal_from_gradient",
    "normal_and_tangents",
    "model",
    "full_cost",
    "residuals",
]

#: Lights per block of the batched solver (see the module docs). 8 keeps the inner loop
#: of the K = 8 case unrolled, as it was tuned; larger K runs ``ceil(K / 8)`` blocks.
LIGHT_BLOCK = 8


def normal_from_gradient(p, q):
    """Unit normal ``(n_x, n_y, n_z)`` of gradients ``p, q`` (any matching shapes):
    ``(-p, -q, 1)/sqrt(1 + p² + q²)``, as a tuple of three arrays."""
    inv = jax.lax.rsqrt(1.0 + p * p + q * q)
    return -p * inv, -q * inv, inv


def normal_and_tangents(p, q):
    r"""The normal $n(p, q)$ and its partials $\partial n/\partial p$, $\partial n/\partial q$
    of gradients ``p, q (N,)``, each ``(3, N)`` (components first)."""
    w2 = 1.0 + p * p + q * q
    inv = jax.lax.rsqrt(w2)
    inv3 = inv / w2
    n = jnp.stack([-p * inv, -q * inv, inv])
    dndp = jnp.stack([-(1.0 + q * q) * inv3, p * q * inv3, -p * inv3])
    dndq = jnp.stack([p * q * inv3, -(1.0 + p * p) * inv3, -q * inv3])
    return n, dndp, dndq


def model(rmap, lights, g, view=None):
    """$R(i_l, n(g), r)$ of one pixel for all lights ``(K, 3)``: ``(K,)``; ``view`` the
    pixel's view vector ``(3,)`` (``None``: the default $(0, 0, 1)$)."""
    n = jnp.stack(normal_from_gradient(g[0], g[1]))
    if view is None:
        return jax.vmap(lambda light: rmap(light, n))(lights)
    return jax.vmap(lambda light: rmap(light, n, view))(lights)


def full_cost(x, rmap, lights, images, sw, imax, view=None):
    """$C$ of one pixel as a function of all unknowns ``x``: ``(p, q, s)`` for eq. (16)
    (``imax is None``), ``(p, q)`` for eq. (17); ``view`` the pixel's view vector ``(3,)``
    or ``None``. Used by the implicit-function-theorem backward pass, the library backends
    and the joint fit."""
    e = residuals(x, rmap, lights, images, sw, imax, view)
    return 0.5 * jnp.sum(e * e)


def residuals(x, rmap, lights, images, sw, imax, view=None):
    """Weighted residual vector ``(K,)`` of one pixel as a function of the unknowns ``x``
    (see `full_cost`)."""
    g = x[:2]
    s = x[2] if imax is None else imax
    return sw * (s * model(rmap, lights, g, view) - images)


def _totals(sw, wi):
    """``(Σ sw², Σ wi²)`` over the light blocks of ``(nb, B, N)`` arrays, each ``(N,)``:
    elementwise sums in a loop over the blocks (an axis reduction of ``(1, 8, 65 536)``
    arrays took 15 ms on XLA:CPU, this well under 1 ms)."""
    from .._xla import paired_sums

    def block(j, acc):
        ((a, b),) = paired_sums([((sw[j], sw[j]), (wi[j], wi[j]))])
        return acc[0] + a, acc[1] + b

    zero = jnp.zeros(sw.shape[-1], sw.dtype)
    if sw.shape[0] == 1:
        return block(0, (zero, zero))
    return jax.lax.fori_loop(0, sw.shape[0], block, (zero, zero))


class Problem(eqx.Module):
    """The batched problem of ``N`` pixels, lights in blocks (see the module docs).

    Build it with [`Problem.build`][]; the solver's stages take it instead of the map,
    lights, images, weights and I_max separately.
    """

    rmap: eqx.Module
    """The reflectance map."""
    lights: Float[Array, "nb B 3"]
    """Light directions in blocks (padding: the camera axis, weight 0)."""
    images: Float[Array, "nb B N"]
    """Observed intensities (0 where not usable)."""
    sw: Float[Array, "nb B N"]
    """Square-root weights of the observations, in [0, 1] (0: not used)."""
    wi: Float[Array, "nb B N"]
    """The weighted images ``sw * images``, stored once."""
    imax: Float[Array, " N"] | None
    """The known I_max of eq. (17), or ``None`` for eq. (16)."""
    n_obs: Float[Array, " N"]
    """$\\sum_l w_l$: the (weighted) count of used observations."""
    brightness: Float[Array, " N"]
    """$\\sum_l w_l I_l^2$."""
    n_lights: int = eqx.field(static=True)
    """K, the number of real lights (the first K rows of the blocks)."""
    views: Float[Array, "3 N"] | None = None
    """Per-pixel unit view vectors, components first (a perspective camera), or ``None``:
    $r = (0, 0, 1)$ at every pixel (nothing per pixel is traced for the view then)."""

    @staticmethod
    def build(rmap, lights, images, sw, imax=None, views=None) -> Problem:
        """From ``lights (K, 3)``, ``images, sw (K, N)``, ``imax (N,)`` or ``None`` and
        ``views (3, N)`` or ``None``."""
        k = lights.shape[0]
        b = min(k, LIGHT_BLOCK)
        nb = -(-k // b)
        pad = nb * b - k
        if pad:
            axis = jnp.zeros((pad, 3), lights.dtype).at[:, 2].set(1.0)
            lights = jnp.concatenate([lights, axis])
            images = jnp.pad(images, ((0, pad), (0, 0)))
            sw = jnp.pad(sw, ((0, pad), (0, 0)))
        n = images.shape[1]
        return Problem._make(rmap, lights.reshape(nb, b, 3), images.reshape(nb, b, n),
                             sw.reshape(nb, b, n), imax, k, views)

    @staticmethod
    def _make(rmap, lights, images, sw, imax, k, views=None) -> Problem:
        wi = materialize(sw * images)
        n_obs, brightness = _totals(sw, wi)
        return Problem(rmap, lights, images, sw, wi, imax, n_obs, brightness, k, views)

    @property
    def real_lights(self) -> Float[Array, "K 3"]:
        """The ``(K, 3)`` lights without the padding."""
        return self.lights.reshape(-1, 3)[: self.n_lights]

    @property
    def n_pixels(self) -> int:
        return self.images.shape[-1]

    @property
    def dtype(self):
        return self.images.dtype

    @property
    def normalized(self) -> bool:
        return self.imax is not None

    def rows(self, x=None) -> Float[Array, "K N"]:
        """A per-observation array of the problem's layout (default: the images) as
        ``(K, N)`` rows, without the padding lights."""
        x = self.images if x is None else x
        return x.reshape(-1, x.shape[-1])[: self.n_lights]

    def blocks(self, rows: Float[Array, "Kp N"]) -> Float[Array, "nb B N"]:
        """``(nb·B, N)`` rows (padding lights included) in the problem's layout."""
        return rows.reshape(self.images.shape)

    def with_weights(self, sw: Float[Array, "nb B N"]) -> Problem:
        """The same problem with other square-root weights (robust reweighting)."""
        return Problem._make(self.rmap, self.lights, self.images, sw, self.imax, self.n_lights,
                             self.views)

    def take(self, idx, valid=None) -> Problem:
        """The pixels ``idx (M,)`` (a gather); with ``valid (M,)`` bool, the pixels where it
        is false get weight 0 (padding of a compacted block)."""
        sw = self.sw[:, :, idx]
        n_obs, brightness = self.n_obs[idx], self.brightness[idx]
        if valid is not None:
            sw = sw * valid
            n_obs, brightness = n_obs * valid, brightness * valid
        images = self.images[:, :, idx]
        imax = None if self.imax is None else self.imax[idx]
        views = None if self.views is None else self.views[:, idx]
        return Problem(self.rmap, self.lights, images, sw, sw * images, imax, n_obs, brightness,
                       self.n_lights, views)

    def window(self, start, size: int) -> Problem:
        """The ``size`` pixels from ``start`` (may be traced; a slice, no gather)."""
        def cut(x):
            return jax.lax.dynamic_slice_in_dim(x, start, size, axis=x.ndim - 1)

        return Problem(self.rmap, self.lights, cut(self.images), cut(self.sw), cut(self.wi),
                       None if self.imax is None else cut(self.imax), cut(self.n_obs),
                       cut(self.brightness), self.n_lights,
                       None if self.views is None else cut(self.views))

    def fold(self, fn, pixel_args, init):
        """``acc = fn(acc, args, lights_b (B, 3), images_b, sw_b, wi_b (B, N))`` over the light
        blocks, from ``init`` (a tuple of ``(N,)`` accumulators); ``args`` is the tuple
        ``pixel_args`` of per-pixel ``(N,)`` arrays. A ``fori_loop`` (the body is traced
        once, for any K), or one call when a single block holds every light.

        (Measured and dropped: tiling the pixels so that a tile's per-light arrays stay in
        the cache — 2048 to 8192-pixel tiles made K = 96 LM iterations 18–42 % slower; the
        smaller loops lose XLA's two-thread split.)"""
        nb = self.lights.shape[0]
        if nb == 1:
            return fn(init, pixel_args, self.lights[0], self.images[0], self.sw[0], self.wi[0])

        def body(j, acc):
            return fn(acc, pixel_args, self.lights[j], self.images[j], self.sw[j], self.wi[j])

        return jax.lax.fori_loop(0, nb, body, init)
