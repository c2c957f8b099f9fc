r"""The solver's chunk function stored across processes, so that a warm process skips tracing.

JAX's persistent compilation cache ([`enable_compilation_cache`][jaxps.enable_compilation_cache])
stores the *compiled* code, but its key is the lowered module, so every process still traces
and lowers the solver before it can look the code up: ~1.4 s of tracing and ~0.7 s of
lowering per map type, the larger part of a warm ``jaxps solve`` (``--map auto`` traces one
solver per family). With the cache enabled, the chunk function is also stored as a
serialized `jax.export.Exported` next to the compiled code, under a key computed without
tracing:

- the jaxps source (a hash of every ``.py`` file of the package), the versions of JAX,
  jaxlib and NumPy, the backend, ``XLA_FLAGS``, ``jax_enable_x64``, the default matmul
  precision and the compiler options;
- the structure of the arguments (the map's classes and static fields, the solver options,
  ``min_lights``) and the shape and dtype of every array argument.

A later process loads it (milliseconds) and calls it; the XLA compilation of the loaded
module is found in the persistent cache. Only maps made entirely of jaxps' own classes are
stored (`AbstractReflectanceMap.wide_vectors_safe` and the class's module): the code of a
user's class is not in the key, so editing it must retrace. Anything that fails (an
unserializable part, a full disk, a version that cannot read the file) falls back to the
traced call silently: the stored function is an optimisation, never a requirement.

Serialization needs the ``flatbuffers`` package (a core dependency). Measured (2 cores,
eq. 12, float32, one sphere per process): the first ``solve`` of a warm process 2.5-2.8 s
→ 1.1-1.3 s (K = 8, 256², and K = 96, 128²); the same steady speed; the process that
stores it ~1 s longer (the export).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import equinox as eqx
import jax
import jaxlib
import numpy as np

_SOURCE_HASH: str | None = None
_LOADED: dict = {}
_FAILED: set = set()  # keys whose stored call could not be made or run: traced calls


def _source_hash() -> str:
    """Hash of the contents of every ``.py`` file of the jaxps package (computed once)."""
    global _SOURCE_HASH
    if _SOURCE_HASH is None:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
        _SOURCE_HASH = h.hexdigest()
    return _SOURCE_HASH


def _cache_dir() -> Path | None:
    """The persistent compilation cache's directory, or None when it is not enabled."""
    d = jax.config.jax_compilation_cache_dir
    return Path(d) / "jaxps-exported" if d else None


def _own_map(rmap) -> bool:
    from ..reflectance._base import _module_parts

    return rmap.wide_vectors_safe() and all(
        type(m).__module__.startswith("jaxps.") for m in _module_parts(rmap))


def _key(name: str, treedef, leaves, static, compiler_options: dict) -> str | None:
    """The stored function's key (module docs) from the arguments' array ``leaves``, the
    ``treedef`` of their partition and its ``static`` rest; ``None``: not keyable."""
    text = repr((
        _source_hash(), jax.__version__, jaxlib.__version__, np.__version__,
        jax.default_backend(), os.environ.get("XLA_FLAGS", ""),
        bool(jax.config.jax_enable_x64), jax.config.jax_default_matmul_precision,
        sorted(compiler_options.items()), name, str(treedef),
        [(tuple(v.shape), v.dtype.str) for v in leaves], static,
    ))
    if " at 0x" in text:  # an object without a stable description: not keyed
        return None
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def stored_call(name: str, fn, raw, compiler_options: dict, rmap, *args):
    """``fn(rmap, *args)`` through a stored `jax.export.Exported` when the persistent cache
    is enabled and ``rmap`` is made of jaxps' own classes (module docs), else directly.
    ``fn`` is the compiled (``filter_jit``) function, ``raw`` the Python function it
    compiles (exported with ``compiler_options``); arrays are the traced arguments,
    everything else static."""
    d = _cache_dir()
    if d is None or not _own_map(rmap):
        return fn(rmap, *args)
    dyn, static = eqx.partition((rmap,) + tuple(args), eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dyn)
    try:
        key = _key(name, treedef, leaves, static, compiler_options)
    except Exception:  # noqa: BLE001 - an optimisation only
        key = None
    if key is None or key in _FAILED:
        return fn(rmap, *args)
    call = _LOADED.get(key)
    if call is not None:
        return call(*leaves)
    path = d / f"{name}-{key}.bin"
    call = _load(path, compiler_options)
    if call is None:
        call = _store(path, raw, treedef, static, leaves, compiler_options)
    if call is None:
        _FAILED.add(key)
        return fn(rmap, *args)
    try:  # the first call of a loaded module: any failure means the traced call instead
        out = call(*leaves)
    except Exception:  # noqa: BLE001 - an optimisation only
        _FAILED.add(key)
        return fn(rmap, *args)
    _LOADED[key] = call
    return out


def _load(path: Path, compiler_options: dict):
    if not path.exists():
        return None
    try:
        exp = jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # noqa: BLE001 - unreadable: retrace and overwrite
        return None
    return jax.jit(exp.call, compiler_options=compiler_options or None)


def _store(path: Path, fn, treedef, static, leaves, compiler_options: dict):
    def flat(*xs):
        return fn(*eqx.combine(jax.tree_util.tree_unflatten(treedef, list(xs)), static))

    try:
        exp = jax.export.export(jax.jit(flat))(
            *(jax.ShapeDtypeStruct(v.shape, v.dtype) for v in leaves))
        data = exp.serialize()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(bytes(data))
        os.replace(tmp, path)  # atomic: a concurrent reader sees all or nothing
    except Exception:  # noqa: BLE001 - an optimisation only
        return None
    return jax.jit(exp.call, compiler_options=compiler_options or None)
