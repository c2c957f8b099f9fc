r"""Reparametrisation: the fitted leaves of a pytree ↔ one unconstrained vector $u$.

Every fitted scalar $x$ is written $x = T(u)$ with a smooth bijection $T$ from $\mathbb{R}$
onto the parameter's valid range, so that any optimiser may move $u$ freely:

| transform | $x = T(u)$ | range | used by default for |
|---|---|---|---|
| ``"softplus"`` | $\log(1 + e^u)$ | $x > 0$ (may approach 0) | albedos $\rho_j$, backscatter $b$ |
| ``"log"`` | $e^u$ | $x > 0$, scale-like | $c$ (Torrance–Sparrow, Phong), $I_{\max}$, gains |
| ``"sigmoid"`` | $1/(1 + e^{-u})$ | $0 < x < 1$ | Trowbridge–Reitz $c$ |
| ``"identity"`` | $u$ | $\mathbb{R}$ | light angles, leaves that can be negative |

Which leaves are fitted: every inexact array leaf of the tree (equinox's
``eqx.is_inexact_array``) except those named in ``fixed``. A leaf is named by its pytree path
without the leading dot, e.g. ``"lobe_terms[0].albedo"``, ``"lobe_terms[0].roughness"``,
``"lobe_terms[1].albedo"``, ``"b"`` for [`MLobedMap`][jaxps.reflectance.MLobedMap] (the
fitting functions prefix ``"rmap."`` where the map sits inside a larger tree). ``fixed``
entries match a name exactly or as a dotted suffix (``"b"`` matches ``"rmap.b"``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

_TRANSFORMS = ("softplus", "log", "sigmoid", "identity")
# Lower clamp used when inverting a positive transform at a start value of 0 (e.g. b = 0).
_POS_FLOOR = 1e-4


def forward(kind: str, u):
    """$x = T(u)$ for a transform name (see the module table)."""
    if kind == "softplus":
        return jax.nn.softplus(u)
    if kind == "log":
        return jnp.exp(u)
    if kind == "sigmoid":
        return jax.nn.sigmoid(u)
    return u


def inverse(kind: str, x):
    r"""$u = T^{-1}(x)$, with $x$ clamped into the open range first (numpy, concrete)."""
    x = np.asarray(x, dtype=float)
    if kind == "softplus":
        x = np.maximum(x, _POS_FLOOR)
        return x + np.log(-np.expm1(-x))
    if kind == "log":
        return np.log(np.maximum(x, _POS_FLOOR))
    if kind == "sigmoid":
        x = np.clip(x, _POS_FLOOR, 1.0 - _POS_FLOOR)
        return np.log(x) - np.log1p(-x)
    return x


def derivative(kind: str, u):
    r"""$dx/du$ (for the delta method): softplus → $\sigma(u)$, log → $e^u$,
    sigmoid → $\sigma(u)(1-\sigma(u))$, identity → 1."""
    u = np.asarray(u, dtype=float)
    if kind == "softplus":
        return 1.0 / (1.0 + np.exp(-u))
    if kind == "log":
        return np.exp(u)
    if kind == "sigmoid":
        s = 1.0 / (1.0 + np.exp(-u))
        return s * (1.0 - s)
    return np.ones_like(u)


def _key_str(k) -> str:
    if isinstance(k, jax.tree_util.GetAttrKey):
        return "." + k.name
    if isinstance(k, jax.tree_util.SequenceKey):
        return f"[{k.idx}]"
    if isinstance(k, jax.tree_util.DictKey):
        return "." + str(k.key)
    return jax.tree_util.keystr((k,))


def _path_name(path) -> str:
    return "".join(_key_str(k) for k in path).lstrip(".")


def _parent(tree, path):
    obj = tree
    for k in path[:-1]:
        if isinstance(k, jax.tree_util.GetAttrKey):
            obj = getattr(obj, k.name)
        elif isinstance(k, jax.tree_util.SequenceKey):
            obj = obj[k.idx]
        elif isinstance(k, jax.tree_util.DictKey):
            obj = obj[k.key]
        else:  # pragma: no cover - flattened-index keys of custom nodes
            return None
    return obj


def default_transform(parent, field: str, value) -> str:
    """The transform of a leaf from its owning object and field name (module table); an
    object with a ``fit_transform(field)`` method decides for its own fields (a bounded
    parameter: `jaxps.reflectance.TrowbridgeReitzLobe`'s roughness, and
    `jaxps.fit._family.ForescatterFamilyLobe`, whose shape's range depends on its family)."""
    own = getattr(parent, "fit_transform", None)
    if callable(own):
        kind = own(field)
        if kind is not None:
            return kind
    if field in ("albedo", "b"):
        return "softplus"
    if field in ("roughness", "exponent", "scale", "imax", "gains"):
        return "log"
    if field in ("angles",):
        return "identity"
    v = np.asarray(value, dtype=float)
    return "log" if v.size and np.all(v > 0) else "identity"


def _matches(name: str, pattern: str) -> bool:
    return name == pattern or name.endswith("." + pattern)


def _fill(treedef, slots, leaves, u):
    """The tree of ``leaves`` with the fitted ``slots`` replaced by $T(u)$."""
    leaves = list(leaves)
    pos = 0
    for i, kind, shape, dtype in slots:
        n = int(np.prod(shape))
        leaves[i] = forward(kind, u[pos:pos + n]).reshape(shape).astype(dtype)
        pos += n
    return jax.tree_util.tree_unflatten(treedef, leaves)


class Packer:
    r"""Map the fitted leaves of ``tree`` to an unconstrained vector and back.

    **Arguments:**

    - ``tree``: the pytree holding the start values (a reflectance map, or a dict holding one).
    - ``fixed``: names (exact or dotted suffix) of leaves held at their start value, or a
      callable ``fixed(name) -> bool``.
    - ``transforms``: optional ``{name: transform}`` overrides (names as for ``fixed``).

    Attributes: ``names`` (one per fitted *scalar*; array leaves get ``name[i]``),
    ``kinds`` (the transform of each scalar), ``leaf_names`` (all inexact leaves, fitted or
    not) and ``fixed_names``.
    """

    def __init__(
        self,
        tree,
        fixed: Iterable[str] | Callable[[str], bool] | None = None,
        transforms: dict[str, str] | None = None,
    ):
        transforms = dict(transforms or {})
        for t in transforms.values():
            if t not in _TRANSFORMS:
                raise ValueError(f"fit: unknown transform {t!r}; choose one of {_TRANSFORMS}")
        if fixed is None:
            is_fixed = lambda name: False  # noqa: E731
        elif callable(fixed):
            is_fixed = fixed
        else:
            pats = [fixed] if isinstance(fixed, str) else list(fixed)
            is_fixed = lambda name: any(_matches(name, p) for p in pats)  # noqa: E731
        leaves, self.treedef = jax.tree_util.tree_flatten_with_path(tree)
        self.leaves = [leaf for _, leaf in leaves]
        self.slots = []  # (leaf index, transform, shape, dtype)
        self.names, self.kinds = [], []
        self.leaf_names, self.fixed_names = [], []
        u0 = []
        for i, (path, leaf) in enumerate(leaves):
            if not eqx.is_inexact_array(leaf):
                continue
            name = _path_name(path)
            self.leaf_names.append(name)
            if is_fixed(name):
                self.fixed_names.append(name)
                continue
            field = path[-1].name if isinstance(path[-1], jax.tree_util.GetAttrKey) else (
                str(path[-1].key) if isinstance(path[-1], jax.tree_util.DictKey) else ""
            )
            kind = next(
                (t for n, t in transforms.items() if _matches(name, n)),
                default_transform(_parent(tree, path), field, leaf),
            )
            self.slots.append((i, kind, leaf.shape, leaf.dtype))
            size = int(np.prod(leaf.shape))
            if leaf.shape == ():
                self.names.append(name)
            else:
                self.names.extend(f"{name}[{j}]" for j in range(size))
            self.kinds.extend([kind] * size)
            u0.append(inverse(kind, np.asarray(leaf, dtype=float)).ravel())
        self.u0 = np.concatenate(u0) if u0 else np.zeros(0)
        self.size = self.u0.size

    def build(self, u):
        """The tree with the fitted leaves replaced by $T(u)$ (traceable)."""
        return _fill(self.treedef, self.slots, self.leaves, u)

    def static_spec(self):
        """A hashable description of everything but the tree's array leaves (the structure,
        the fitted slots and the other leaves), or ``None`` when some other leaf is not
        hashable. With it, `build_from_spec` builds the tree from any tree of the same
        structure: a compiled function of the arrays is shared by every fit with an equal
        spec."""
        rest = tuple(None if eqx.is_array(v) else v for v in self.leaves)
        spec = (self.treedef, tuple(self.slots), rest)
        try:
            hash(spec)
        except TypeError:
            return None
        return spec

    def natural_spec(self):
        """`static_spec` with every fitted slot's transform the identity: the spec of a
        function of the natural values $x = T(u)$ (`values`), which does not depend on the
        transforms (the fits of maps that differ only in them share its compilation; the
        derivative in $u$ is that in $x$ times `jacobian_diag`). ``None`` as `static_spec`."""
        spec = self.static_spec()
        if spec is None:
            return None
        treedef, slots, rest = spec
        return treedef, tuple((i, "identity", shape, dtype) for i, _, shape, dtype in slots), \
            rest

    @staticmethod
    def build_from_spec(spec, u, tree):
        """`build` from a `static_spec` ``spec`` and a ``tree`` of the packer's structure
        whose array leaves are the ones to build on (traceable; no Packer needed)."""
        treedef, slots, rest = spec
        it = iter(v for v in jax.tree_util.tree_leaves(tree) if eqx.is_array(v))
        leaves = [next(it) if r is None else r for r in rest]
        return _fill(treedef, slots, leaves, u)

    def to_u(self, tree) -> np.ndarray:
        """$u = T^{-1}$ of the fitted leaves of a tree with the same structure."""
        leaves = jax.tree_util.tree_leaves(tree)
        return np.concatenate(
            [inverse(kind, np.asarray(leaves[i], dtype=float)).ravel()
             for i, kind, _, _ in self.slots]
        ) if self.slots else np.zeros(0)

    def values(self, u) -> np.ndarray:
        """The natural-range values $x = T(u)$ of every fitted scalar (numpy)."""
        u = np.asarray(u, dtype=float)
        return np.array([float(forward(k, jnp.asarray(ui))) for k, ui in zip(self.kinds, u)])

    def jacobian_diag(self, u) -> np.ndarray:
        """$dx/du$ of every fitted scalar (numpy), for the delta method."""
        u = np.asarray(u, dtype=float)
        return np.array([float(derivative(k, ui)) for k, ui in zip(self.kinds, u)])


def check_start_map(where: str, rmap0):
    """``rmap0`` must be a reflectance map; a name or anything else is refused with a hint."""
    from ..reflectance import AbstractReflectanceMap

    if isinstance(rmap0, AbstractReflectanceMap):
        return rmap0
    hint = ""
    if isinstance(rmap0, str):
        hint = (f"; for a named map use jaxps.reflectance.by_name({rmap0!r}) "
                "(e.g. by_name('tagare-eq12'))")
    raise TypeError(
        f"{where}: rmap0 must be a jaxps reflectance map (e.g. "
        f"jaxps.reflectance.tagare_eq12()), got {type(rmap0).__name__} {rmap0!r:.60}{hint}"
    )
