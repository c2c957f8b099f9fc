r"""Workarounds for XLA:CPU, each with what it works around and what it was measured to gain.

Everything here computes exactly what the plain JAX expression would; only the way XLA:CPU
lowers it changes. Measurements: a 2-core CPU, float32, eq. (12), K = 8 lights, 65 536 px
(PERFORMANCE-NOTES.md); most were taken on an AVX-512 host. On an AVX2-only host (the
project's later VM: XLA emits 8-wide float vectors whatever the preference) the 512-bit
row below gains nothing (measured); the other rows were not all measured again there.

| workaround | what XLA:CPU does without it | gain |
|---|---|---|
| [`materialize`][] | a fusion with several outputs is emitted as one loop *per output*, each recomputing every cheap producer (no multi-output loop fusion; ``optimization_barrier`` does not stop the duplication) | one LM iteration 8.0 → 2.0 ms (with the next row) |
| [`paired_sums`][] | every output array re-reads all per-light inputs | two sums per loop: half the loops and the memory traffic |
| [`prefix_count`][] / [`compact_indices`][] | ``cumsum`` runs at ~5 ns/element, so ``jnp.nonzero`` (two cumsums) cost 0.87 ms per compaction | 0.16 ms (block prefix sums by 32×32 triangular products) |
| [`subsampled_nanmedian`][] | sorting 1024 values takes ~0.15 ms | a median over ≤ ~256 pixels |
| [`nth_smallest`][] | sorting 65 536 values takes 20 ms (four quantiles of a chunk: 80 ms, more than half an LM pass) | 1–2 ms: bisection on the float's bit pattern (exact) |
| [`order_statistic`][] | sorts a ``(50, 16 384)`` array along the lights in 96–105 ms (either axis; ``top_k``: 36 ms); an axis-0 integer count is a reduce-window kernel (~90 µs per pass, 14× that at LLVM ``-O1``) | 11 ms: bisection on the value, 20 counting passes, each count as row adds in blocks of 8 rows |
| [`row_reduce`][] | a float ``max`` or ``sum`` over the short leading axis of a ``(K, N)`` array goes to a library kernel: 3.2 / 8.3 ms for ``(8, 65 536)`` | 0.14 ms (elementwise over the rows) |
| [`any_true`][] / [`count_true`][] | a whole-array ``any`` of a bool vector, or an integer ``sum`` of a long one, is emitted as a tree of reduce-window kernels that is slow to compile: one ``any`` over 65 536 entries ~170 ms, an int32 ``sum`` ~55 ms, a float32 ``max`` or ``sum`` ~0-10 ms (over 2 048 entries every kind takes ≤ 10 ms) | the chunk's LLVM IR 3.44 → 3.16 MB (K = 8, 65 536 px) |
| [`scale_pow2`][] | flushes subnormals to zero and may divide by multiplying with the reciprocal, so ``x / y`` is 0 for ``y`` ≳ 2¹²⁶ in float32 (measured: images × 10³⁸ became all zeros) | exact scaling by powers of two for any finite scale |
| [`CPU_COMPILER_OPTIONS`][] | prefers 256-bit vectors; optimises the kernels' LLVM IR at the default level | 512-bit vectors: 10–20 % per LM iteration (AVX-512 host); LLVM ``-O1`` (``xla_backend_optimization_level=1``, the kernels are vectorised by XLA's own emitters): the chunk's XLA compile −8 % (K = 8, 65 536 px: 4.53 → 4.18 s, medians of 8 processes each, alternating), and the solve as fast or faster (paired in one process, AVX2 host: K = 8 0.99–1.00×, K = 96 0.91×, robust K = 50 0.82–0.96× by map) |

Upstream: XLA:CPU fuses sibling outputs into one loop only behind the opt-in
``--xla_backend_extra_options=xla_cpu_use_multi_output_fusion`` (still crashing on some
modules: openxla/xla#47367, fix in openxla/xla#48091), so jaxps does not rely on it; the
single-threaded, unfused reductions are openxla/xla#16792. The misaligned-load crash that
limits the 512-bit option to jaxps' own maps was seen here in XLA's out-of-line vector
``atan`` (no upstream report found); hence
[`AbstractReflectanceMap.wide_vectors_safe`][jaxps.reflectance.AbstractReflectanceMap.wide_vectors_safe].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "CPU_COMPILER_OPTIONS",
    "any_true",
    "count_true",
    "nth_smallest",
    "order_statistic",
    "pow2_exponent",
    "scale_pow2",
    "materialize",
    "paired_sums",
    "prefix_count",
    "compact_indices",
    "subsampled_nanmedian",
    "rowsum",
    "row_reduce",
]

#: XLA options for the solver's compiled calls on CPU: 512-bit vectors (plain XLA prefers
#: 256-bit) and LLVM's ``-O1`` instead of its default level (a shorter compile, and no
#: slower: module table; the one kernel it slowed, an axis-0 integer sum that only LLVM's
#: loop vectoriser made fast, is written as row adds in `order_statistic`). Used only for
#: float32 solves of maps whose every part is one of jaxps' own classes
#: (`AbstractReflectanceMap.wide_vectors_safe`); clear this dict to compile every solve
#: with XLA's defaults.
CPU_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512, "xla_backend_optimization_level": 1}


#: Float32 adds 0/1 values exactly up to this many entries.
_EXACT_F32 = 2**24


def count_true(x):
    """``jnp.sum(x)`` of a bool (or 0/1) array, int32, summed as float32 (exact below 2²⁴
    entries; an int32 sum from there on): see the module table."""
    if x.size >= _EXACT_F32:
        return jnp.sum(x, dtype=jnp.int32)
    return jnp.sum(jnp.where(x, 1.0, 0.0).astype(jnp.float32)).astype(jnp.int32)


def any_true(x):
    """``jnp.any(x)`` of a bool array, as a float32 max (see the module table)."""
    return jnp.max(jnp.where(x, 1.0, 0.0).astype(jnp.float32), initial=0.0) > 0.5


def order_statistic(values, valid, rank, iters: int = 20):
    """Per column of ``values (K, N)`` (non-negative), an upper bound within
    ``max · 2^-iters`` of the ``rank``-th smallest (1-based, ``rank (N,)`` int) of the entries
    where ``valid (K, N)``, by bisection on the value: at least ``rank`` valid entries are
    ``<=`` the result (all of them when there are fewer). No sort (see the module table)."""
    x = jnp.where(valid, values, jnp.inf)
    hi0 = row_reduce(jnp.where(valid, values, 0.0), jnp.maximum, 0.0)
    lo0 = jnp.zeros_like(hi0)
    rank = rank.astype(values.dtype)  # counts below 2^24 are exact floats

    def count_le(mid):
        """How many entries of each column are ``<= mid (N,)``, as row adds with the
        comparisons in their loop (`row_reduce`; an axis-0 integer sum is emitted as a
        reduce-window kernel: ~90 us per pass at K = 50, 16 384 px, and 14x that when LLVM
        does not vectorise it, at -O1)."""
        return row_reduce(x, jnp.add, 0.0,
                          each=lambda r: jnp.where(r <= mid, 1.0, 0.0).astype(x.dtype))

    def body(_, c):
        lo, hi = c
        mid = 0.5 * (lo + hi)
        enough = count_le(mid) >= rank
        return jnp.where(enough, lo, mid), jnp.where(enough, mid, hi)

    return jax.lax.fori_loop(0, iters, body, (lo0, hi0))[1]


def nth_smallest(values, where, rank):
    """The ``rank``-th smallest (1-based, a scalar) of the non-negative ``values (N,)`` where
    ``where``, exactly, without a sort: non-negative floats order as their bit patterns read
    as integers, so a bisection over those (32 or 64 counting passes) finds it. ``inf``
    when fewer than ``rank`` entries are selected."""
    itype = jnp.int64 if values.dtype == jnp.float64 else jnp.int32
    big = jnp.iinfo(itype).max
    x = jax.lax.bitcast_convert_type(jnp.maximum(values, 0.0), itype)
    x = jnp.where(where, x, big)
    rank = jnp.asarray(rank, jnp.int32)
    lo0 = jnp.asarray(-1, itype)
    # The largest selected bit pattern, from a float max (non-negative floats order as
    # their bit patterns; an integer max compiles slowly, see the module table).
    hi0 = jax.lax.bitcast_convert_type(
        jnp.max(jnp.where(where, jnp.maximum(values, 0.0), 0.0)), itype)

    def body(_, c):
        lo, hi = c
        mid = lo + (hi - lo) // 2
        enough = count_true(x <= mid) >= rank
        return jnp.where(enough, lo, mid), jnp.where(enough, mid, hi)

    _, hi = jax.lax.fori_loop(0, 8 * jnp.dtype(itype).itemsize, body, (lo0, hi0))
    out = jax.lax.bitcast_convert_type(hi, values.dtype)
    return jnp.where(count_true(where) >= rank, out, jnp.inf)


def pow2_exponent(x):
    """``e`` (int32, same shape) with ``x = m·2^e``, ``m ∈ [0.5, 1)`` for normal ``x > 0``
    (subnormals: the smallest normal exponent; 0 where ``x`` is not positive and finite):
    the power of two that scales ``x`` to about 1, read from the exponent bits (``frexp``
    compiled to far more)."""
    good = jnp.isfinite(x) & (x > 0)
    if x.dtype == jnp.float64:
        field = (jax.lax.bitcast_convert_type(x, jnp.int64) >> 52) & 0x7FF
        e = jnp.maximum(field, 1) - 1022
    else:
        field = (jax.lax.bitcast_convert_type(x, jnp.int32) >> 23) & 0xFF
        e = jnp.maximum(field, 1) - 126
    return jnp.where(good, e, 0).astype(jnp.int32)


def _pow2(e, dtype):
    """``2^e`` for int ``e`` within the normal range (|e| <= 126 in float32), built from the
    exponent bits (``jnp.ldexp`` handles every special case and compiled to far more)."""
    if jnp.dtype(dtype) == jnp.float64:
        bits = (e.astype(jnp.int64) + 1023) << 52
        return jax.lax.bitcast_convert_type(bits, jnp.float64)
    bits = (e.astype(jnp.int32) + 127) << 23
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def scale_pow2(x, e):
    """``x · 2^e`` exactly (``e`` int32, broadcasting; |e| <= 252), in two steps whose factors
    stay normal floats (a single ``2^e`` would be subnormal, and flushed to zero, for
    ``|e| > 126`` in float32; see the module table)."""
    e = jnp.asarray(e, jnp.int32)
    e1 = e // 2
    e2 = e - e1
    return (x * _pow2(e1, x.dtype)) * _pow2(e2, x.dtype)


def materialize(tree):
    """Force XLA:CPU to compute the floating (real or complex) array leaves of ``tree`` once
    and store them (other leaves pass through).

    A conditional boundary stops XLA from fusing (and so recomputing) the producer into
    every consumer. Both branches return the same values (``-(-v)`` keeps the simplifier
    from merging them), so the data-dependent predicate does not affect the result. Under
    ``vmap`` the conditional becomes a select: call it outside ``vmap``.
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    sel = [
        i
        for i, v in enumerate(leaves)
        if jnp.ndim(v) >= 1 and jnp.issubdtype(jnp.result_type(v), jnp.inexact)
    ]
    if not sel:
        return tree
    vals = [leaves[i] for i in sel]
    pred = jnp.real(vals[0].reshape(-1)[0]) > -jnp.inf
    vals = jax.lax.cond(pred, lambda t: t, lambda t: [-(-v) for v in t], vals)
    for i, v in zip(sel, vals):
        leaves[i] = v
    return jax.tree_util.tree_unflatten(treedef, leaves)


def rowsum(rows):
    """``Σ_b rows[b]`` over the leading axis of a ``(B, N)`` array (or a list of ``(N,)``),
    written as ``B − 1`` elementwise additions: one loop over the pixels, where XLA:CPU runs
    an axis reduction of such an array single-threaded. ``B`` is a small fixed block size
    (the solver's light block), so the traced size does not depend on the number of
    lights."""
    return _unrolled(rows, jnp.add)


def _unrolled(rows, op):
    """``op`` over the rows of a short ``(B, N)`` array or list, one elementwise op each."""
    n = len(rows) if isinstance(rows, (list, tuple)) else rows.shape[0]
    out = rows[0]
    for b in range(1, n):
        out = op(out, rows[b])
    return out


def row_reduce(x, op, init, each=None):
    """``op``-reduction over the leading axis of ``x (K, N)`` (``op`` elementwise,
    associative, with identity ``init``), written as elementwise ops over the rows: unrolled
    for K ≤ 8, else a ``fori_loop`` over blocks of 8 rows (the traced size does not depend on
    K). XLA:CPU hands an axis-0 float reduction to a library kernel that is slow for a short
    reduced axis (see the module table). With ``each``, an elementwise function of a row
    ``(N,)``, the rows ``each(x[k])`` are reduced, each computed in the loop that reduces it
    (not stored as a ``(K, N)`` array first; padding rows are left out)."""
    k, n = x.shape
    if k <= 8:
        return _unrolled(x if each is None else [each(r) for r in x], op)
    nb = -(-k // 8)
    xb = jnp.pad(x, ((0, nb * 8 - k), (0, 0)), constant_values=init).reshape(nb, 8, n)
    if each is None:
        return jax.lax.fori_loop(0, nb, lambda j, acc: _unrolled([acc, *xb[j]], op),
                                 jnp.full((n,), init, x.dtype))
    dtype = jax.eval_shape(each, x[0]).dtype

    def block(j, acc):
        rows = [jnp.where(j * 8 + r < k, each(xb[j, r]), init).astype(dtype) for r in range(8)]
        return _unrolled([acc, *rows], op)

    return jax.lax.fori_loop(0, nb, block, jnp.full((n,), init, dtype))


def paired_sums(pairs):
    """``[(Σ_b x y, Σ_b u v), ...]`` for ``pairs = [((x, y), (u, v)), ...]`` of ``(B, N)``
    arrays, summed over the leading (light) axis; each pair is computed in one loop over the
    pixels as the real and imaginary part of one complex array (see the module table)."""
    packed = materialize(
        [jax.lax.complex(rowsum(x * y), rowsum(u * v)) for (x, y), (u, v) in pairs]
    )
    return [(jnp.real(z), jnp.imag(z)) for z in packed]


def prefix_count(sel):
    """Inclusive prefix count of the bool vector ``sel (N,)``, int32 ``(N,)``: blocks of 32
    by small triangular matrix products (exact: float32 counts below 2²⁴); plain ``cumsum``
    from 2²⁴ elements on."""
    n = sel.shape[0]
    if n >= 2**24:  # float32 counts would round
        return jnp.cumsum(sel.astype(jnp.int32))
    block = 32

    def csum(x):
        m = x.shape[0]
        if m <= block:
            return x @ jnp.triu(jnp.ones((m, m), x.dtype))
        pad = (-m) % block
        xb = jnp.pad(x, (0, pad)).reshape(-1, block)
        within = xb @ jnp.triu(jnp.ones((block, block), x.dtype))
        tot = within[:, -1]
        return (within + (csum(tot) - tot)[:, None]).reshape(-1)[:m]

    return csum(sel.astype(jnp.float32)).astype(jnp.int32)


def compact_indices(sel, size):
    """The indices where ``sel (N,)`` is true, in order, padded with ``N`` to ``size``
    entries: ``jnp.nonzero(sel, size=size, fill_value=N)[0]`` from one fast prefix count and
    one scatter."""
    n = sel.shape[0]
    target = jnp.where(sel, prefix_count(sel) - 1, size)
    return jnp.full((size,), n, jnp.int32).at[target].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop", unique_indices=True
    )


def subsampled_nanmedian(values, where, target: int = 256):
    """Median of ``values (N,)`` over the entries where ``where``, estimated on every
    ``N // target``-th entry (NaN if none is selected). With ``values, where (M, N)``: the
    ``M`` medians, row by row, from one sort (each median is a handful of kernels that
    XLA:CPU compiles separately)."""
    stride = max(1, values.shape[-1] // target)
    v, w = values[..., ::stride], where[..., ::stride]
    # One sort with the unselected entries last, and the middle one (or two) picked by the
    # count: what jnp.nanmedian computes, in half its kernels.
    srt = jnp.sort(jnp.where(w, v, jnp.inf), axis=-1)
    n = jnp.sum(w, axis=-1, dtype=jnp.int32)
    lo = jnp.take_along_axis(srt, jnp.maximum(n - 1, 0)[..., None] // 2, axis=-1)[..., 0]
    hi = jnp.take_along_axis(srt, jnp.maximum(n, 1)[..., None] // 2, axis=-1)[..., 0]
    return jnp.where(n > 0, 0.5 * (lo + hi), jnp.nan)
