"""The abstract reflectance map and the batching helper."""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry import VIEW


def default_view(dtype) -> Array:
    return jnp.asarray(VIEW, dtype=dtype)


class AbstractReflectanceMap(eqx.Module):
    r"""A reflectance map $R(i, n, r)$ (paper §II, eq. 3): the normalised intensity of a patch
    with unit normal $n$ under a distant light $i$, seen from $r$. A pixel reads
    $I = I_{\max} R(i, n, r)$.

    Subclasses are equinox Modules: their parameters are pytree leaves, so a map can be passed
    through ``jit``, differentiated with respect to its parameters, and fitted.

    **Calling convention:** ``rmap(light, normal, view=None)`` with ``light`` and ``normal``
    of shape ``(3,)`` returns a scalar; ``view`` defaults to $r = (0, 0, 1)$. Use
    [`AbstractReflectanceMap.image`][] or ``jax.vmap`` to batch.

    Class attributes:

    - ``is_m_lobed``: whether the map is a member of the m-lobed family of eq. (14);
    - ``not_m_lobed_reason``: for the comparators, why not (used by
      [`jaxps.reflectance.check_m_lobed`][]).
    """

    is_m_lobed: ClassVar[bool] = False
    not_m_lobed_reason: ClassVar[str] = ""

    @abc.abstractmethod
    def __call__(
        self,
        light: Float[Array, " 3"],
        normal: Float[Array, " 3"],
        view: Float[Array, " 3"] | None = None,
    ) -> Float[Array, ""]:
        """Reflectance of one normal under one light (scalar)."""

    def image(
        self, lights: Float[Array, "K 3"], normals: Float[Array, "*S 3"]
    ) -> Float[Array, "K *S"]:
        r"""Evaluate the map for every light and every normal: ``(K, 3)`` × ``(*S, 3)`` →
        ``(K, *S)``. (A single normal ``(3,)`` gives ``(K,)``.) No input validation; use
        [`jaxps.render`][] for the checked, user-facing version.
        """
        return _image(self, jnp.asarray(lights), jnp.asarray(normals))


# Compiled as one computation (cached per map structure, shapes and dtypes): called eagerly,
# the nested vmap would otherwise dispatch and compile every primitive separately, ~5-10x
# slower on the first call for each image shape. Inside an outer jit it is simply inlined.
@eqx.filter_jit
def _image(rmap: AbstractReflectanceMap, lights: Array, normals: Array) -> Array:
    shape = normals.shape[:-1]
    flat = normals.reshape(-1, 3)
    per_light = jax.vmap(lambda light: jax.vmap(lambda n: rmap(light, n))(flat))
    return per_light(lights).reshape((lights.shape[0],) + shape)
