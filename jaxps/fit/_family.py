r"""One compiled solver for the three forescatter families of ``--map auto``.

[`auto_map`][jaxps.fit.auto_map] fits the three-lobed map of eq. (11) with a
Torrance–Sparrow, a Trowbridge–Reitz and a Phong forescatter lobe. As three map types, each
needed its own compilation of the robust solver (6.7–8.0 s each, K = 96) plus its start
table and outer Jacobian: ~28 s of a cold 36 s ``auto_map``. Here the three lobes are one
class, [`ForescatterFamilyLobe`][], whose profile is chosen by an integer *array* field
(traced, like the parameters), so the three fits share one compilation of everything:

$$\Phi(x) = \begin{cases} \exp(-c^2 \arccos^2 x) & \text{family } 0
\text{ (Torrance–Sparrow, } c > 0)\\
\bigl(c^2 / (x^2(c^2 - 1) + 1)\bigr)^2 & \text{family } 1
\text{ (Trowbridge–Reitz, } 0 < c < 1)\\
x^c & \text{family } 2 \text{ (Phong, exponent } c > 0)\end{cases}$$

with the formulas of the lobe classes themselves, $x = n_s^\top n$ (all three lobes lie
around the specular direction). All three profiles are evaluated and one is selected
(elementwise), which costs ~3× the forescatter lobe's arithmetic; that is nothing on a
500-pixel fit subsample. Each family keeps its own transform in the fit (``log``, or
``sigmoid`` for Trowbridge–Reitz: [`ForescatterFamilyLobe.fit_transform`][]), and the
results are handed back as the family's own map ([`as_family_map`][]), with its parameter
names in the report.

Measured (2 cores, float32, cold process, no persistent cache):
- ``auto_map`` on a 64² K = 96 eq. (12) scene with 0.3 % noise: 35.0–36.7 s → 18.6–19.9 s
  (one solver compilation of 9.2 s instead of three of 6.7–8.0 s), with the same table,
  choice and parameters;
- ``jaxps solve DIR --map auto`` on a 96-light 612×512 colour folder: the fit 36.0 → 19.0 s,
  the run 57.8 → 46.4 s, its peak RSS 1.84 → 1.71 GB; the normals within 0.05° of the
  previous ones (mean 0.009°: float rounding of the differently compiled fits).
"""

from __future__ import annotations

import dataclasses
import types
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..reflectance import (
    MLobedMap,
    NormalLobe,
    PhongLobe,
    TorranceSparrowLobe,
    TrowbridgeReitzLobe,
)
from ..reflectance._directions import AbstractDirection, SpecularDirection
from ..reflectance._lobes import AbstractLobe, _check_param
from ..reflectance._math import as_float

__all__ = ["ForescatterFamilyLobe", "as_family_map", "shared_family_map"]

#: The families, in the order of ``ForescatterFamilyLobe.family``: class and shape field.
FAMILIES = ((TorranceSparrowLobe, "roughness"), (TrowbridgeReitzLobe, "roughness"),
            (PhongLobe, "exponent"))


class ForescatterFamilyLobe(AbstractLobe):
    r"""$\rho\,\Phi_f(n_s^\top n)$ with the profile of family ``f`` (module docs):
    ``family`` 0 Torrance–Sparrow, 1 Trowbridge–Reitz, 2 Phong, an int32 array (traced: maps
    of every family share one compilation); ``shape`` the family's $c$ (roughness or
    exponent, unitless)."""

    albedo: Array = eqx.field(converter=as_float, default=1.0)
    shape: Array = eqx.field(converter=as_float, default=2.578)
    family: Array = eqx.field(converter=lambda v: jnp.asarray(v, jnp.int32), default=0)
    direction: AbstractDirection = eqx.field(default_factory=SpecularDirection)
    WIDE_VECTOR_SAFE: ClassVar[bool] = True

    def __check_init__(self):
        _check_param(self.albedo, "albedo", "ForescatterFamilyLobe", low=0.0, low_open=False)
        f = self._concrete_family()
        if f is not None and f not in (0, 1, 2):
            raise ValueError(f"ForescatterFamilyLobe: family must be 0, 1 or 2, got {f}")
        _check_param(self.shape, "shape", "ForescatterFamilyLobe", low=0.0,
                     high=1.0 if f == 1 else None)

    def _concrete_family(self) -> int | None:
        try:
            return int(np.asarray(self.family))
        except Exception:  # noqa: BLE001 - traced
            return None

    def profile(self, x):
        x = jnp.asarray(x)
        ts = TorranceSparrowLobe.profile(types.SimpleNamespace(roughness=self.shape), x)
        # Trowbridge–Reitz with a shape >= 1 (another family's) is finite: its denominator
        # stays >= min(1, c²/2).
        tr = TrowbridgeReitzLobe.profile(types.SimpleNamespace(roughness=self.shape), x)
        ph = PhongLobe.profile(types.SimpleNamespace(exponent=self.shape), x)
        return jnp.where(self.family == 0, ts, jnp.where(self.family == 1, tr, ph))

    def fit_transform(self, field: str) -> str | None:
        """The fit's transform of ``field`` (`jaxps.fit._params.default_transform`): the
        shape's range is the family's (``sigmoid`` onto (0, 1) for Trowbridge–Reitz, else
        ``log``); ``None``: the default rule."""
        if field != "shape":
            return None
        return "sigmoid" if self._concrete_family() == 1 else "log"


def shared_family_map(rmap):
    """``rmap`` as a map of [`ForescatterFamilyLobe`][] when it is an eq. (11) map of one of
    the three families (an `MLobedMap` of a Torrance–Sparrow, Trowbridge–Reitz or Phong lobe
    and a normal lobe), else ``None``."""
    if type(rmap) is not MLobedMap or len(rmap.lobes) != 2 \
            or type(rmap.lobes[1]) is not NormalLobe:
        return None
    lobe = rmap.lobes[0]
    for f, (cls, field) in enumerate(FAMILIES):
        if type(lobe) is cls and isinstance(lobe.direction, SpecularDirection):
            fam = ForescatterFamilyLobe(lobe.albedo, getattr(lobe, field), f, lobe.direction)
            return MLobedMap((fam, rmap.lobes[1]), rmap.b)
    return None


def _family_lobe(lobe: ForescatterFamilyLobe):
    """The family's own lobe with ``lobe``'s values, and the name of its shape field."""
    cls, field = FAMILIES[lobe._concrete_family()]
    return cls(**{"albedo": lobe.albedo, field: lobe.shape, "direction": lobe.direction}), field


def as_family_map(rmap):
    """The inverse of [`shared_family_map`][]: the map with its family's own lobe class
    (the same values). Other maps are returned as they are."""
    if type(rmap) is not MLobedMap or not isinstance(rmap.lobes[0], ForescatterFamilyLobe):
        return rmap
    lobe, _ = _family_lobe(rmap.lobes[0])
    return MLobedMap((lobe,) + tuple(rmap.lobes[1:]), rmap.b)


def as_family_fit(res):
    """A [`FitResult`][jaxps.fit.FitResult] of a shared-family map (`shared_family_map`) as
    one of the family's own map: its ``rmap`` converted, and the parameter names of the
    report (``…shape`` → ``…roughness`` or ``…exponent``)."""
    _, field = _family_lobe(res.rmap.lobes[0])

    def rename(name: str) -> str:
        return name.replace("lobe_terms[0].shape", f"lobe_terms[0].{field}")

    rep = res.report
    extra = dict(rep.extra)
    if "starts" in extra:  # the outer fits' final values, by parameter name
        extra["starts"] = [dict(st, params={rename(k): v for k, v in st["params"].items()})
                           for st in extra["starts"]]
    report = dataclasses.replace(
        rep,
        params={rename(k): v for k, v in rep.params.items()},
        flat_direction={rename(k): v for k, v in rep.flat_direction.items()},
        message=rename(rep.message), gauge=rename(rep.gauge), extra=extra,
    )
    return dataclasses.replace(res, rmap=as_family_map(res.rmap), report=report)
