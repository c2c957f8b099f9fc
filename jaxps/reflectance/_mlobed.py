r"""The m-lobed reflectance maps of Tagare & deFigueiredo (1991), §III eq. (13)–(15).

$$
R(i_l, n, r) = \begin{cases}
\sum_{j=1}^{m-1} \rho_j\,\Phi_j(p_{lj}^\top n) + b & i_l^\top n > 0 \\
0 & \text{otherwise (self-shadow)}
\end{cases} \tag{14}
$$

with principal directions $p_{lj}$ in the principal plane of $i_l$, zeniths
$0 < \theta_{l1} < \dots < \theta_{l,m-1} < \pi/2$, positive increasing profiles $\Phi_j$,
albedos $\rho_j > 0$ and backscatter constant $b \ge 0$ (the paper's backscatter lobe, eq. 11).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry import dot3
from ._base import AbstractReflectanceMap, rows_dot
from ._directions import LightDirection
from ._lobes import (
    AbstractLobe,
    NormalLobe,
    PhongLobe,
    TorranceSparrowLobe,
    TrowbridgeReitzLobe,
    _check_param,
)
from ._math import as_float


class AbstractMLobedMap(AbstractReflectanceMap):
    """Base of every m-lobed map: subclasses provide ``lobes`` and ``backscatter``.

    ``m`` counts the lobes plus the backscatter term, as in the paper (a Lambertian map is
    the case m = 2 with b = 0).
    """

    is_m_lobed = True

    @property
    def lobes(self) -> tuple[AbstractLobe, ...]:
        raise NotImplementedError

    @property
    def backscatter(self) -> Array:
        raise NotImplementedError

    @property
    def m(self) -> int:
        return len(self.lobes) + 1

    @property
    def is_isotropic(self) -> bool:
        """True when every lobe's principal-direction zenith depends on the light zenith only."""
        return all(lobe.direction.is_isotropic for lobe in self.lobes)

    def principal_directions(self, light: Float[Array, " 3"], view=None) -> Float[Array, "m1 3"]:
        """The ``m − 1`` principal directions $p_{lj}$ of one light, stacked ``(m − 1, 3)``."""
        return jnp.stack([lobe.principal_direction(light, view) for lobe in self.lobes])

    def __call__(self, light, normal, view=None):
        light = jnp.asarray(light)
        normal = jnp.asarray(normal)
        lit = dot3(light, normal) > 0
        total = self.backscatter + sum(lobe(light, normal, view) for lobe in self.lobes)
        return jnp.where(lit, total, jnp.zeros_like(total))

    def is_lambertian(self) -> bool:
        """True for one normal lobe around the light with no backscatter (concrete ``b = 0``)."""
        lobes = self.lobes
        if type(self).__call__ not in _EQ14_CALLS or len(lobes) != 1:
            return False
        lobe = lobes[0]
        if type(lobe) is not NormalLobe or type(lobe.direction) is not LightDirection:
            return False
        try:
            return float(self.backscatter) == 0.0
        except (TypeError, jax.errors.ConcretizationTypeError):
            return False

    def shading(self, lights, normals, tangents=(), views=None):
        r"""Eq. (14) batched, in closed form: with $x_{bj} = p_{bj}^\top n$,
        $R_b = \sum_j \rho_j\Phi_j(x_{bj}) + b$ and
        $\nabla_n R_b \cdot t = \sum_j \rho_j\Phi_j'(x_{bj})\, p_{bj}^\top t$ where lit
        ($i_b^\top n > 0$), else 0; each lobe by
        [`AbstractLobe.shading`][jaxps.reflectance.AbstractLobe.shading] (one scalar JVP of
        its profile). Shapes as in
        [`AbstractReflectanceMap.shading`][jaxps.reflectance.AbstractReflectanceMap.shading].
        A subclass with a ``__call__`` of its own is differentiated as a black box.
        ``views (3, N)``: per-pixel view vectors (the lobes' directions then depend on the
        pixel, e.g. the specular direction $(i_b + r_j)/\lVert i_b + r_j\rVert$); ``None``:
        the default view."""
        if type(self).__call__ not in _EQ14_CALLS:
            return super().shading(lights, normals, tangents, views)
        lights = jnp.asarray(lights)
        normals = jnp.asarray(normals)
        lit = rows_dot(lights, normals) > 0
        total = self.backscatter
        derivs = [0.0] * len(tangents)
        for lobe in self.lobes:
            v, ds = lobe.shading(lights, normals, tangents, views)
            total = total + v
            derivs = [d + di for d, di in zip(derivs, ds)]
        values = jnp.where(lit, total, 0.0)
        return values, tuple(jnp.where(lit, d, 0.0) for d in derivs)


class MLobedMap(AbstractMLobedMap):
    r"""A general m-lobed map (eq. 14): a tuple of lobes plus the backscatter constant $b$.

    ```python
    >>> import jaxps.reflectance as rf
    >>> rmap = rf.MLobedMap((rf.TorranceSparrowLobe(1.0, 2.578), rf.NormalLobe(0.5)), 0.0)
    >>> rmap.m
    3

    ```
    """

    WIDE_VECTOR_SAFE: ClassVar[bool] = True

    lobe_terms: tuple[AbstractLobe, ...]
    b: Array = eqx.field(converter=as_float, default=0.0)

    def __init__(self, lobes, backscatter=0.0):
        lobes = tuple(lobes)
        if len(lobes) == 0:
            raise ValueError("MLobedMap needs at least one lobe (m >= 2)")
        for lobe in lobes:
            if not isinstance(lobe, AbstractLobe):
                raise TypeError(
                    f"MLobedMap lobes must be jaxps.reflectance lobes, got {type(lobe).__name__}"
                )
        self.lobe_terms = lobes
        self.b = as_float(backscatter)

    def __check_init__(self):
        _check_param(self.b, "backscatter", "MLobedMap", low=0.0, low_open=False)

    @property
    def lobes(self):
        return self.lobe_terms

    @property
    def backscatter(self):
        return self.b

    def diffuse_part(self) -> MLobedMap:
        r"""The map's diffuse part: the same map with the albedo of every lobe not around
        the light (the forescatter and backscatter lobes: $p_j \ne i$) and the constant
        $b$ set to 0, i.e. $R = \sum_{p_j = i}\rho_j\, i^\top n$ (Lambertian). The same
        pytree structure with other values, so the solver does not compile again for it
        (`jaxps.solve_models`: per-pixel choice between a fitted map and its diffuse part,
        for surfaces that are shiny in places)."""
        out = self
        for j, lobe in enumerate(self.lobe_terms):
            if type(lobe.direction) is not LightDirection:
                out = eqx.tree_at(lambda m, j=j: m.lobe_terms[j].albedo, out,
                                  jnp.zeros_like(lobe.albedo))
        return eqx.tree_at(lambda m: m.b, out, jnp.zeros_like(self.b))


class Lambertian(AbstractMLobedMap):
    r"""Lambertian map $R = \rho\, i^\top n$ for $i^\top n > 0$, else 0: the one-lobe member
    (m = 2, $p = i$, $\Phi$ = identity, $b = 0$)."""

    WIDE_VECTOR_SAFE: ClassVar[bool] = True

    albedo: Array = eqx.field(converter=as_float, default=1.0)

    def __check_init__(self):
        _check_param(self.albedo, "albedo", "Lambertian", low=0.0, low_open=False)

    @property
    def lobes(self):
        return (NormalLobe(self.albedo, LightDirection()),)

    @property
    def backscatter(self):
        return jnp.zeros_like(self.albedo)

    def is_lambertian(self) -> bool:
        return True

    def __call__(self, light, normal, view=None):
        c = dot3(jnp.asarray(light), jnp.asarray(normal))
        return self.albedo * jnp.maximum(c, 0.0)


def three_lobed(
    forescatter: AbstractLobe, rho_norm: float = 0.5, rho_bsc: float = 0.0
) -> MLobedMap:
    r"""The physical three-lobed map of eq. (11):
    $R = \rho_{fsc}\Phi(n_s^\top n) + \rho_{norm}\, i^\top n + \rho_{bsc}$ when lit, else 0.

    ``forescatter`` carries $\rho_{fsc}$ and $\Phi$ (a Phong, Torrance–Sparrow or
    Trowbridge–Reitz lobe around $n_s$).
    """
    return MLobedMap((forescatter, NormalLobe(rho_norm)), rho_bsc)


def tagare_eq12(
    rho_fsc: float = 1.0, rho_norm: float = 0.5, rho_bsc: float = 0.0, c: float = 2.578
) -> MLobedMap:
    r"""The map the paper fitted to its real sphere, eq. (12):

    $$R = \rho_{fsc}\exp\!\bigl(-(c\,\arccos(n_s^\top n))^2\bigr) + \rho_{norm}\,i^\top n
    + \rho_{bsc},\quad \rho_{fsc}=1,\ \rho_{norm}=0.5,\ \rho_{bsc}=0,\ c=2.578$$

    (zero in self-shadow). It is not normalised: at $n = n_s$ it is
    $1 + 0.5\cos(\theta_i/2)$, about 1.49 (the paper's witness values reach 1.37), so treat
    $I_{\max}$ as a free scale. Under the 25° three-light rig the normals of zenith 50° and
    20.83° at azimuth 0 give proportional intensity vectors (paper §VIII).
    """
    return three_lobed(TorranceSparrowLobe(rho_fsc, c), rho_norm, rho_bsc)


def phong_three_lobed(
    rho_fsc: float = 1.0, rho_norm: float = 0.5, rho_bsc: float = 0.0, exponent: float = 20.0
) -> MLobedMap:
    """Eq. (11) with a Phong forescatter lobe $(n_s^\\top n)^c$ (default parameters)."""
    return three_lobed(PhongLobe(rho_fsc, exponent), rho_norm, rho_bsc)


def trowbridge_reitz_three_lobed(
    rho_fsc: float = 1.0, rho_norm: float = 0.5, rho_bsc: float = 0.0, c: float = 0.3
) -> MLobedMap:
    """Eq. (11) with a Trowbridge–Reitz forescatter lobe (default parameters)."""
    return three_lobed(TrowbridgeReitzLobe(rho_fsc, c), rho_norm, rho_bsc)


#: The ``__call__`` methods that are eq. (14) itself (for `AbstractMLobedMap.shading`).
_EQ14_CALLS = (AbstractMLobedMap.__call__, Lambertian.__call__)
