r"""How a solve runs: compiled calls, fixed-size chunks, sharding and the compilation cache.

**Compiled once per chunk size.** The core is compiled per *chunk* of a bucketed size
(`bucket_size`: 16 384 · 4ʲ pixels, at most ``chunk_size``), never per image: a new image
size, a new mask or a new rig of the same K reuses the compiled function (the lights, the
map's parameters, the thresholds and the iteration counts are traced arguments). Pixels to
solve are gathered on the host, chunk by chunk, so memory grows with the chunk, not with the
image: the whole image is never converted, cleaned or weighted at once, and the outputs are
written into preallocated arrays in place (buffer donation).

**Compiled once per machine.** [`enable_compilation_cache`][jaxps.enable_compilation_cache]
turns on JAX's persistent compilation cache, so a later process loads the compiled solver
from disk instead of compiling it again (the ``jaxps`` command line does this by default),
and with it the traced chunk function itself ([`jaxps.solver._exported`]), so that it is
not traced again either.

**Over the processes of a job** (``distributed=True``, `jaxps.distributed`): the same chunks,
each process solving a contiguous run of them, the image's statistics computed whole on
every process, the outputs all-gathered at the end ([`jaxps.solver._multihost`]).

**Under a transformation** (``jit``, ``grad``, ``vmap`` of ``solve``) all pixels are solved
in one traced call (no host gathering), with the implicit-function-theorem gradients.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _xla
from . import _multihost
from ._core import solve_core
from ._exported import stored_call
from ._noise import image_noise, noise_rows, rows_noise
from ._observations import SHADOW_FRACTION, auto_saturation, image_peak, observations
from ._problem import Problem
from ._result import (
    HOST_OUTPUTS_MAX,
    SolveResult,
    assemble,
    empty_outputs,
    host_outputs,
    put_outputs,
)
from ._start import host_table, uses_table
from ._stream import AbstractPixelSource, source_peak

#: Smallest chunk (pixels) of a solve with the default ``chunk_size``: smaller images are
#: padded to it, so that every image up to this size shares one compilation.
MIN_BUCKET = 16384

#: Environment variables of the persistent compilation cache.
CACHE_DIR_ENV = "JAXPS_CACHE_DIR"
NO_CACHE_ENV = "JAXPS_NO_COMPILATION_CACHE"


def default_cache_dir() -> Path:
    """``$JAXPS_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxps/jax`` (``~/.cache/jaxps/jax``)."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxps" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path`` (default:
    `default_cache_dir`), for every compilation of this process from now on.

    Compiled solvers are then stored on disk and loaded by later processes instead of being
    compiled again, and for maps made of jaxps' own classes the traced solver as well
    ([`jaxps.solver._exported`]), so it is not traced again either (measured: the first
    ``solve`` of a warm process ~1.1 s, against ~2.6 s with the compiled code alone and
    ~8 s with neither). Entries are keyed by JAX on the computation, the shapes, the compiler options
    and the JAX version, so a stale entry is never used. Setting the environment variable
    ``JAXPS_NO_COMPILATION_CACHE=1`` makes this a no-op (returns ``None``). From the API::

        import jaxps
        jaxps.enable_compilation_cache()          # ~/.cache/jaxps/jax
        jaxps.enable_compilation_cache("/tmp/c")  # or a directory of your choice

    **Returns** the cache directory, or ``None`` when disabled.
    """
    if os.environ.get(NO_CACHE_ENV, "").strip() not in ("", "0"):
        return None
    d = Path(path).expanduser() if path is not None else default_cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    # Cache everything the solver compiles (JAX's defaults skip entries that compiled in
    # under a second, which is most of the small helpers).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:  # JAX decides once per process whether to use the cache: decide again now
        from jax._src import compilation_cache

        compilation_cache.reset_cache()
    except (ImportError, AttributeError):  # pragma: no cover - other JAX versions
        pass
    return d


def bucket_size(n: int, chunk_size: int, smallest: int = MIN_BUCKET) -> int:
    """The chunk size for ``n`` pixels: the smallest ``smallest · 4ʲ`` that holds them, at
    most ``chunk_size`` (then the image runs in several chunks)."""
    b = smallest
    while b < n and b < chunk_size:
        b *= 4
    return int(min(b, chunk_size))


def _chunk(rmap, lights, images, mask, imax, threshold, saturation, noise_img, model_tol,
           n_iter, refine_steps, opts, min_lights, table=None, views=None):
    """One chunk: ``images (K, C)``, ``mask (C,)``, ``imax (C,)`` or ``None`` → the per-pixel
    outputs (`OUTPUT_FIELDS`), observations included; ``noise_img`` the image noise
    estimate (`jaxps.solver._noise.image_noise`, ``inf``: none); ``model_tol`` the ok
    test's model tolerance (a traced scalar, `jaxps.solver._noise`); ``table`` the start's
    table when built outside (`jaxps.solver._start.host_table`); ``views (3, C)`` the
    per-pixel view vectors of a perspective camera, or ``None`` (camera issue 15).

    The observations are divided by a per-pixel power of two near their largest usable
    value before anything is squared (`jaxps.solver._core`)."""
    clean, sw, status0, active, n_used = observations(images, mask, threshold, saturation,
                                                      min_lights)
    peak = _xla.materialize(_xla.row_reduce(jnp.where(sw > 0, clean, 0.0), jnp.maximum, 0.0))
    expo = jax.lax.stop_gradient(_xla.pow2_exponent(peak))  # scale = 2^expo
    clean = _xla.scale_pow2(clean, -expo)
    imax_s = None if imax is None else _xla.scale_pow2(imax, -expo)
    problem = Problem.build(rmap, lights, clean, sw, imax_s, views)
    out = solve_core(problem, active, n_used, n_iter, refine_steps, opts, table, expo, noise_img,
                     min_lights, model_tol)
    out["status"] = jnp.where(active, out["status"], status0).astype(jnp.int8)
    out["n_used"] = n_used
    return out


_chunk_default = eqx.filter_jit(_chunk)


@functools.lru_cache(maxsize=4)
def _chunk_with_options(options: tuple):
    return eqx.filter_jit(_chunk, compiler_options=dict(options))


def _compiled_chunk(rmap, dtype):
    """``(fn, options)``: the compiled chunk function and its compiler options, with
    `jaxps._xla.CPU_COMPILER_OPTIONS` on CPU for float32 maps that declare them safe
    (`AbstractReflectanceMap.wide_vectors_safe`)."""
    opts = _xla.CPU_COMPILER_OPTIONS
    if opts and dtype == jnp.float32 and jax.default_backend() == "cpu" \
            and rmap.wide_vectors_safe():
        return _chunk_with_options(tuple(sorted(opts.items()))), dict(opts)
    return _chunk_default, {}


@eqx.filter_jit
def _whole(rmap, lights, images, mask, imax, threshold, saturation, n_iter, refine_steps,
           opts, min_lights, shape, backend, views=None, model_tol=0.0):
    peak, n_peak, n_valid = image_peak(images)
    if threshold is None:
        threshold = SHADOW_FRACTION * peak
    if isinstance(saturation, str):  # "auto"
        saturation = auto_saturation(peak, n_peak, n_valid, images.shape[0])
    out = _chunk(rmap, lights, images, mask, imax, threshold, saturation,
                 jnp.asarray(jnp.inf, images.dtype), model_tol, n_iter, refine_steps, opts,
                 min_lights, views=views)
    return assemble(out, shape, backend, imax is not None)


def solve_traced(rmap, lights, images, mask, imax, threshold, saturation, n_iter,
                 refine_steps, opts, min_lights, shape, backend, views=None,
                 model_tol: float = 0.0) -> SolveResult:
    """All pixels in one call (under an outer transformation, or for an empty image);
    ``views (3, N)`` per-pixel view vectors or ``None``; ``model_tol`` the ok test's model
    tolerance (traced)."""
    sat = saturation if isinstance(saturation, str) else \
        jnp.asarray(jnp.inf if saturation is None else saturation, images.dtype)
    thr = None if threshold is None else jnp.asarray(threshold, images.dtype)
    return _whole(rmap, lights, images, mask, imax, thr, sat, n_iter, refine_steps, opts,
                  min_lights, tuple(shape), backend, views, jnp.asarray(model_tol, images.dtype))


def _pixel_sharding(devices, distributed):
    """``(sharding, n_devices)`` of a chunk's pixel axis over ``devices`` (``None``: no
    sharding; ``"all"``: every device, in a job (``distributed``) this process's own, as the
    job shares out chunks, not devices)."""
    if devices is None:
        return None, 1
    if devices == "all":
        devices = jax.local_devices() if distributed else jax.devices()
    devs = list(devices)
    if len(devs) == 1:
        return None, 1
    mesh = jax.sharding.Mesh(np.asarray(devs), ("px",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("px")), len(devs)


def image_levels(images, shape, mask, threshold, saturation, noise_std, dtype):
    """The image-level values every chunk shares, from the whole image: ``(threshold,
    saturation, noise)`` as device scalars (the shadow threshold, ``SHADOW_FRACTION`` of the
    peak when ``None``; the saturation level, ``"auto"``: the plateau rule; the Immerkær noise
    estimate, ``inf`` when ``noise_std`` is given, i.e. not ``None``). ``images``: a
    ``(K, N)`` NumPy array or an `AbstractPixelSource` (read band by band: the same values,
    `jaxps.solver._stream`)."""
    source = isinstance(images, AbstractPixelSource)
    k = images.shape[0]
    if threshold is None or isinstance(saturation, str):
        peak, n_peak, n_valid = source_peak(images) if source else image_peak(images)
        if threshold is None:
            threshold = SHADOW_FRACTION * peak
        if isinstance(saturation, str):  # "auto"
            saturation = auto_saturation(peak, n_peak, n_valid, k)
    sat_level = np.inf if saturation is None else saturation
    if noise_std is not None:
        noise = np.inf
    elif source and len(shape) == 2 and min(shape) >= 3:
        rows = noise_rows(shape[0])
        m = None if mask is None else np.asarray(mask).reshape(shape)[rows]
        m = np.ones((rows.size, shape[1]), bool) if m is None else m
        noise = rows_noise((images.take_rows(rows, i) for i in range(k)), m, threshold,
                           sat_level)
    elif source:
        noise = np.inf
    else:
        noise = image_noise(images, shape, mask, threshold, sat_level)
    return (jnp.asarray(threshold, dtype), jnp.asarray(sat_level, dtype),
            jnp.asarray(min(noise, float(jnp.finfo(dtype).max)), dtype))


def solve_chunked(rmap, lights, images, mask, imax, threshold, saturation, n_iter,
                  refine_steps, opts, min_lights, shape, backend, chunk_size, progress,
                  devices, dtype, views=None, distributed=False,
                  sink=None, model_tol: float = 0.0) -> SolveResult | None:
    """Concrete inputs: the pixels in ``mask`` in chunks of `bucket_size` (host gathers,
    one compiled function, outputs written in place); with ``distributed``, this process's
    run of the chunks, then the outputs of all processes gathered
    ([`jaxps.solver._multihost`]; not with a ``sink``).

    ``images``: ``(K, N)`` NumPy array (any dtype; converted per chunk to ``dtype``), or an
    `AbstractPixelSource` (`jaxps.solver._stream`: the same chunks, gathered from it);
    ``mask``: ``(N,)`` bool NumPy array or ``None``; ``imax``: ``(N,)`` or ``None``;
    ``model_tol``: the ok test's model tolerance (`jaxps.solver._noise`; a traced value).
    ``views``: ``(N, 3)`` NumPy per-pixel view vectors (a perspective camera) or ``None``,
    gathered per chunk like the images (padding pixels: the axis). With an `AbstractSink`
    ``sink`` each chunk's outputs go to it (host arrays) and nothing is returned."""
    k = images.shape[0]
    npx = int(np.prod(shape))
    thr, sat, noise = image_levels(images, shape, mask, threshold, saturation, opts.noise_std,
                                   dtype)
    idx = None if mask is None else np.flatnonzero(mask)
    n_solve = npx if idx is None else idx.size
    sharding, n_dev = _pixel_sharding(devices, distributed)
    size = bucket_size(n_solve, int(chunk_size))
    size = -(-size // n_dev) * n_dev
    n_proc = jax.process_count() if distributed else 1
    if n_proc > 1:  # before anything is solved: what every process must agree on
        _multihost.check_same(np.concatenate([
            [k, npx, n_solve, size, float(thr), float(sat), float(noise)],
            np.asarray(lights, np.float64).ravel()]))
    n_chunks = math.ceil(n_solve / size)
    # One chunk of a modest image: its outputs are put together on the host.
    on_host = sink is None and n_proc == 1 and n_chunks == 1 and npx <= HOST_OUTPUTS_MAX
    outs = None if sink is not None or on_host else \
        empty_outputs(tuple(shape), jnp.dtype(dtype), k if opts.robust else 0)
    if n_solve == 0:
        if on_host:
            outs = empty_outputs(tuple(shape), jnp.dtype(dtype), k if opts.robust else 0)
        return None if sink is not None else assemble(outs, shape, backend, imax is not None)
    fn, copts = _compiled_chunk(rmap, dtype)
    if sharding is None and n_proc == 1:  # a warm process loads it without tracing
        fn = functools.partial(stored_call, "chunk", fn, _chunk, copts)
    lights = jnp.asarray(lights, dtype)
    tol = jnp.asarray(model_tol, dtype)
    # The start's table depends on the map and the lights only: built once per solve.
    table = jnp.asarray(host_table(rmap, lights, dtype)) if uses_table(rmap, opts.init) else None
    me = jax.process_index() if n_proc > 1 else 0
    shares = [_multihost.share(n_chunks, p, n_proc) for p in range(n_proc)]
    first, last = shares[me]
    pending = None  # with a sink: the previous chunk, handed over once the next is dispatched
    for c in range(first, last):
        lo, hi = c * size, min((c + 1) * size, n_solve)
        sel = np.arange(lo, hi) if idx is None else idx[lo:hi]
        m = hi - lo
        if m == size and idx is None and isinstance(images, np.ndarray) \
                and images.dtype == dtype:  # the images themselves (no padded copy)
            block = np.ascontiguousarray(images[:, lo:hi])
        else:
            block = np.zeros((k, size), dtype)
            if isinstance(images, AbstractPixelSource):
                block[:, :m] = images.gather(sel)
            else:
                block[:, :m] = images[:, lo:hi] if idx is None else images[:, sel]
        valid = np.zeros(size, bool)
        valid[:m] = True
        im_c = None
        if imax is not None:
            im_c = np.ones(size, dtype)
            im_c[:m] = imax[sel]
        args = [jnp.asarray(block), jnp.asarray(valid), None if im_c is None else jnp.asarray(im_c)]
        vw_c = None  # camera (issue 15): the chunk's view vectors, components first
        if views is not None:
            vw_c = np.zeros((3, size), dtype)
            vw_c[2] = 1.0
            vw_c[:, :m] = (views[lo:hi] if idx is None else views[sel]).T
            vw_c = jnp.asarray(vw_c)
        if sharding is not None:
            args = [None if a is None else jax.device_put(a, sharding) for a in args]
            if vw_c is not None:
                vw_c = jax.device_put(vw_c, jax.sharding.NamedSharding(
                    sharding.mesh, jax.sharding.PartitionSpec(None, "px")))
        res = fn(rmap, lights, *args, thr, sat, noise, tol, n_iter, refine_steps, opts,
                 min_lights, table, vw_c)
        if sink is not None:
            if pending is not None:
                _hand_over(sink, *pending)
            pending = (sel, res, m)
        elif on_host:
            outs = host_outputs(shape, dtype, k if opts.robust else 0, sel, res, m)
        else:
            pos = np.full(size, npx, np.int64)
            pos[:m] = sel
            outs = put_outputs(outs, jnp.asarray(pos), res, m)
            if progress is not None:
                jax.block_until_ready(outs["status"])  # report work done, not dispatched
        if progress is not None and (sink is None or c > first):
            # in a job: of this process's share
            done = (lo if sink is not None else hi) - first * size
            progress(done, min(last * size, n_solve) - first * size)
    if sink is not None:
        if pending is not None:
            _hand_over(sink, *pending)
        if progress is not None:
            progress(n_solve, n_solve)
        return None
    if n_proc > 1:
        bounds = [(a * size, min(b * size, n_solve)) for a, b in shares]
        outs = {name: jnp.asarray(v) for name, v in
                _multihost.gather(outs, npx, idx, n_solve, bounds, me).items()}
    # Not jitted: the outputs already have the image's shape, and a compiled call copied
    # several of them (5000², K = 8: +0.5 GB), donated or not.
    return assemble(outs, tuple(shape), backend, imax is not None)


def _hand_over(sink, sel, res, m) -> None:
    """A chunk's outputs, the first ``m`` rows of each as host arrays, to ``sink``."""
    sink.write(sel, {name: np.asarray(v)[:m] for name, v in res.items()})
