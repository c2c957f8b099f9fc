"""Maps by name, for the command line and configuration files."""

from __future__ import annotations

from collections.abc import Callable

from ._base import AbstractReflectanceMap
from ._lobes import TorranceSparrowLobe
from ._mlobed import (
    Lambertian,
    phong_three_lobed,
    tagare_eq12,
    three_lobed,
    trowbridge_reitz_three_lobed,
)

_MAPS: dict[str, Callable[[], AbstractReflectanceMap]] = {
    "lambertian": Lambertian,
    "tagare-eq12": tagare_eq12,
    "torrance-sparrow": lambda: three_lobed(TorranceSparrowLobe(1.0, 2.578), 0.5, 0.0),
    "phong": phong_three_lobed,
    "trowbridge-reitz": trowbridge_reitz_three_lobed,
}

#: The names accepted by [`by_name`][] (and the command line's ``--map``).
MAP_NAMES = tuple(_MAPS)


def by_name(name: str) -> AbstractReflectanceMap:
    """Build a named map with its default parameters: one of [`MAP_NAMES`][]."""
    key = name.strip().lower().replace("_", "-")
    if key not in _MAPS:
        raise ValueError(f"unknown reflectance map {name!r}; choose one of {', '.join(MAP_NAMES)}")
    return _MAPS[key]()
