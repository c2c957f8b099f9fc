r"""Lobes of the m-lobed family (paper §III eq. 14 and the physical lobes of eq. 5–11).

A lobe is $\rho_j\,\Phi_j(p_{lj}^\top n)$: an albedo $\rho_j > 0$, a positive, monotonically
increasing profile $\Phi_j$ on $(0, 1]$, and a principal-direction rule $p_{lj}$
(see [`jaxps.reflectance._directions`]).

| lobe | direction | profile $\Phi(x)$ | paper |
|---|---|---|---|
| [`NormalLobe`][] | $i$ | $x$ (Lambert) | eq. 9–10 |
| [`PhongLobe`][] | $n_s$ | $x^c$ | eq. 6, Blinn (thesis 3.8) |
| [`TorranceSparrowLobe`][] | $n_s$ | $\exp(-(c \arccos x)^2)$ | eq. 8, 12 |
| [`TrowbridgeReitzLobe`][] | $n_s$ | $\left(c^2 / (x^2(c^2-1) + 1)\right)^2$ | eq. 7 |
| [`CustomLobe`][] | any rule | any function | eq. 14 |

The forescatter profiles are $\Phi(x) = \Phi^*(\arccos x)$ for the facet slope distributions
$\Phi^*(\theta)$ of §2.2 of SPEC, normalised to $\Phi(1) = 1$. The Trowbridge–Reitz form
(damaged in the OCR of eq. 7) is the standard one of Trowbridge & Reitz, *J. Opt. Soc. Am.* 65
(1975) 531–536, with $0 < c < 1$.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..geometry import dot3
from .._xla import materialize
from ..lights import is_concrete
from ._base import rows_dot
from ._directions import AbstractDirection, LightDirection, SpecularDirection
from ._math import arccos_squared, as_float, positive_power


def _check_param(value, name: str, cls: str, *, low=None, high=None, low_open=True):
    """Raise a clear ValueError for a concrete out-of-range parameter (skipped under jit)."""
    if not is_concrete(value):
        return
    v = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{cls}: {name} must be finite, got {v}")
    if low is not None:
        bad = np.any(v <= low) if low_open else np.any(v < low)
        if bad:
            op = ">" if low_open else ">="
            raise ValueError(f"{cls}: {name} must be {op} {low}, got {v}")
    if high is not None and np.any(v >= high):
        raise ValueError(f"{cls}: {name} must be < {high}, got {v}")


class AbstractLobe(eqx.Module):
    r"""One term $\rho\,\Phi(p^\top n)$ of eq. (14).

    Concrete lobes have the fields ``albedo`` ($\rho$, an array) and ``direction`` (an
    [`AbstractDirection`][jaxps.reflectance.AbstractDirection]), plus their shape parameters.
    """

    albedo: eqx.AbstractVar[Array]

    @abc.abstractmethod
    def profile(self, x: Float[Array, "..."]) -> Float[Array, "..."]:
        r"""The profile $\Phi(x)$ of $x = p^\top n$ (unitless, $x \in [-1, 1]$)."""

    def principal_direction(self, light, view=None) -> Float[Array, " 3"]:
        """$p_{lj}$ for one light ``(3,)``."""
        return self.direction(light, view)

    def __call__(self, light, normal, view=None) -> Float[Array, ""]:
        """$\\rho\\,\\Phi(p^\\top n)$ for one light and normal (no self-shadow applied)."""
        p = self.principal_direction(jnp.asarray(light), view)
        return self.albedo * self.profile(dot3(p, jnp.asarray(normal)))

    #: Whether the profile's value and slope are stored once (`jaxps._xla.materialize`)
    #: before their several uses; ``max(x, 0)`` is cheaper to recompute.
    _store_profile: ClassVar[bool] = True

    def shading(self, lights, normals, tangents=(), views=None):
        r"""Batched $\rho\,\Phi(p_b^\top n_j)$ for lights ``(B, 3)`` and normals ``(3, N)``
        and its derivatives $\rho\,\Phi'(p_b^\top n_j)\,p_b^\top t_j$ along tangent
        fields ``(3, N)`` (no self-shadow applied): see
        [`AbstractReflectanceMap.shading`][jaxps.reflectance.AbstractReflectanceMap.shading].
        With per-pixel ``views (3, N)`` the directions are $p_b(r_j)$
        ([`AbstractDirection.batched`][jaxps.reflectance.AbstractDirection.batched]);
        ``None``: the default view, one direction per light.
        """
        lights = jnp.asarray(lights)
        normals = jnp.asarray(normals)
        if views is not None:
            views = jnp.asarray(views, normals.dtype)
        if type(self).__call__ is not AbstractLobe.__call__:  # a lobe of its own formula
            if views is None:
                def f(n):
                    return jax.vmap(lambda lt: jax.vmap(lambda nn: self(lt, nn), in_axes=1)(n))(
                        lights
                    )
            else:
                def f(n):
                    return jax.vmap(lambda lt: jax.vmap(
                        lambda nn, v: self(lt, nn, v), in_axes=(1, 1))(n, views))(lights)

            if not tangents:
                return f(normals), ()
            v, lin = jax.linearize(f, normals)
            return v, tuple(lin(t) for t in tangents)
        dirs = self._batched_directions(lights, views)  # (B, 3), or 3 × (B, N) per pixel
        x = _dirs_dot(dirs, normals)
        if not tangents:
            return self.albedo * self.profile(x), ()
        phi, dphi = jax.jvp(self.profile, (x,), (jnp.ones_like(x),))
        if self._store_profile:  # one loop for both (profile polynomials, branches)
            (z,) = materialize([jax.lax.complex(phi, dphi)])
            phi, dphi = jnp.real(z), jnp.imag(z)
        return self.albedo * phi, tuple(self.albedo * dphi * _dirs_dot(dirs, t) for t in tangents)

    def _batched_directions(self, lights, views):
        """The principal directions of lights ``(B, 3)``: ``(B, 3)`` without ``views``, else
        as [`AbstractDirection.batched`][jaxps.reflectance.AbstractDirection.batched]."""
        if views is None:
            return jax.vmap(self.principal_direction)(lights)
        if type(self).principal_direction is AbstractLobe.principal_direction:
            return self.direction.batched(lights, views)
        d = jax.vmap(lambda lt: jax.vmap(
            lambda v: self.principal_direction(lt, v), in_axes=1, out_axes=1)(views))(lights)
        return d[:, 0], d[:, 1], d[:, 2]


def _dirs_dot(dirs, vectors):
    """``p_b · v_j`` of directions ``(B, 3)`` (one per light) or ``(p_x, p_y, p_z)`` of
    ``(B, N)`` (per light and pixel) with vectors ``(3, N)``: ``(B, N)``, elementwise."""
    if isinstance(dirs, tuple):
        return dirs[0] * vectors[0][None, :] + dirs[1] * vectors[1][None, :] \
            + dirs[2] * vectors[2][None, :]
    return rows_dot(dirs, vectors)


class NormalLobe(AbstractLobe):
    r"""Lambertian normal (bulk-scattering) lobe: $\rho\, i^\top n$ (paper eq. 9–10).

    Principal direction $p = i$, profile $\Phi(x) = x$.
    """

    albedo: Array = eqx.field(converter=as_float, default=1.0)
    direction: AbstractDirection = eqx.field(default_factory=LightDirection)
    WIDE_VECTOR_SAFE: ClassVar[bool] = True
    _store_profile: ClassVar[bool] = False

    def __check_init__(self):
        _check_param(self.albedo, "albedo", "NormalLobe", low=0.0, low_open=False)

    def profile(self, x):
        return jnp.maximum(jnp.asarray(x), 0.0)


class PhongLobe(AbstractLobe):
    r"""Phong forescatter lobe $\rho\,(n_s^\top n)^c$ (paper eq. 6; Blinn's half-vector form,
    thesis eq. 3.8), facet distribution $\Phi^*(\theta) = \cos^c\theta$, exponent $c > 0$."""

    albedo: Array = eqx.field(converter=as_float, default=1.0)
    exponent: Array = eqx.field(converter=as_float, default=20.0)
    direction: AbstractDirection = eqx.field(default_factory=SpecularDirection)
    WIDE_VECTOR_SAFE: ClassVar[bool] = True

    def __check_init__(self):
        _check_param(self.albedo, "albedo", "PhongLobe", low=0.0, low_open=False)
        _check_param(self.exponent, "exponent", "PhongLobe", low=0.0)

    def profile(self, x):
        return positive_power(x, self.exponent)


class TorranceSparrowLobe(AbstractLobe):
    r"""Torrance–Sparrow forescatter lobe $\rho\,\exp(-(c\,\arccos(n_s^\top n))^2)$
    (paper eq. 8 and 12): Gaussian facet-slope distribution $\Phi^*(\theta)=\exp(-c^2\theta^2)$
    with $c > 0$ (the paper's fit: $c = 2.578$, angle in radians).

    $\arccos^2$ is evaluated with [`arccos_squared`][jaxps.reflectance._math.arccos_squared],
    so the gradient is finite at $n = n_s$.
    """

    albedo: Array = eqx.field(converter=as_float, default=1.0)
    roughness: Array = eqx.field(converter=as_float, default=2.578)
    direction: AbstractDirection = eqx.field(default_factory=SpecularDirection)
    WIDE_VECTOR_SAFE: ClassVar[bool] = True

    def __check_init__(self):
        _check_param(self.albedo, "albedo", "TorranceSparrowLobe", low=0.0, low_open=False)
        _check_param(self.roughness, "roughness", "TorranceSparrowLobe", low=0.0)

    def profile(self, x):
        return jnp.exp(-(self.roughness**2) * arccos_squared(x))


class TrowbridgeReitzLobe(AbstractLobe):
    r"""Trowbridge–Reitz forescatter lobe $\rho\,\bigl(c^2/(x^2(c^2-1)+1)\bigr)^2$,
    $x = n_s^\top n$, $0 < c < 1$ (standard form of Trowbridge & Reitz 1975, normalised so
    $\Phi(1)=1$; the OCR of the paper's eq. 7 is damaged, SPEC §2.2)."""

    albedo: Array = eqx.field(converter=as_float, default=1.0)
    roughness: Array = eqx.field(converter=as_float, default=0.3)
    direction: AbstractDirection = eqx.field(default_factory=SpecularDirection)
    WIDE_VECTOR_SAFE: ClassVar[bool] = True

    def __check_init__(self):
        _check_param(self.albedo, "albedo", "TrowbridgeReitzLobe", low=0.0, low_open=False)
        _check_param(self.roughness, "roughness", "TrowbridgeReitzLobe", low=0.0, high=1.0)

    def fit_transform(self, field: str) -> str | None:
        """The fit's transform of ``field`` (`jaxps.fit._params.default_transform`):
        ``sigmoid`` onto (0, 1) for the roughness; ``None``: the default rule."""
        return "sigmoid" if field == "roughness" else None

    def profile(self, x):
        # The formula is even in x; for x < 0 (facets facing away from n_s) it is held at its
        # value at x = 0, c^4, so that Φ stays continuous and non-decreasing on [-1, 1].
        # Denominator written as c² + (1 − c²) sin²θ with sin²θ = 1 − x²; sin²θ is bounded
        # below at −c²/2 (not clipped at x = 1, which would halve the slope at n = n_s and
        # zero it where rounding gives x slightly above 1) so the denominator stays >= c²/2.
        x = jnp.maximum(jnp.asarray(x), 0.0)
        c2 = self.roughness**2
        sin2 = jnp.maximum(1.0 - x * x, -0.5 * c2)
        d = c2 / (c2 + (1.0 - c2) * sin2)
        return d * d


class CustomLobe(AbstractLobe):
    r"""A user lobe $\rho\,\Phi(p^\top n)$ with any traceable ``profile_fn`` and direction rule.

    Use it to build new members of the family (eq. 14) or to test the m-lobed check:
    ``CustomLobe(1.0, lambda x: jnp.sin(3 * x), SpecularDirection())`` is not monotone and is
    rejected by [`check_m_lobed`][jaxps.reflectance.check_m_lobed].
    """

    albedo: Array
    direction: AbstractDirection
    profile_fn: Callable[[Array], Array] = eqx.field(static=True)

    def __init__(self, albedo, profile_fn, direction=None):
        self.albedo = as_float(albedo)
        self.profile_fn = profile_fn
        self.direction = SpecularDirection() if direction is None else direction

    def profile(self, x):
        return self.profile_fn(jnp.asarray(x))
