r"""One image solved by the processes of a ``jax.distributed`` job (``solve(distributed=True)``).

**What each process solves.** The single-process solve cuts the pixels to solve into
chunks of one size (`jaxps.solver._dispatch.bucket_size`) and solves each chunk in one
compiled call. The job cuts them the same way and gives process $p$ of $P$ the contiguous
run of chunks $[\lfloor pC/P \rfloor, \lfloor (p+1)C/P \rfloor)$ of the $C$ chunks. The
chunk, not the pixel, is the unit of work because the chunk is where the solver's
statistics over pixels live: the fit-based noise level and the reference scale of the
goodness-of-fit test (`jaxps.solver._noise.poor_fit`), the typical cost that picks the
pixels for a second start (`jaxps.solver._multistart`), the end of the first LM pass (once
at most a quarter of the chunk iterates) and the compaction of the stragglers are all
computed over the pixels of one chunk (measured: solving half of a 48² sphere's mask alone
changed 6 of its 832 normals). A chunk solved by another process is solved with the same
pixels, the same inputs and the same compiled function, so it gives the same bits (on nodes
of one CPU type: XLA:CPU compiles for the host's vector instructions, so a node of another
type may differ in the last bits, as one process on it would).

**What every process computes whole.** The statistics of the image — the peak and the
default shadow threshold, the ``"auto"`` saturation plateau and Immerkær's noise estimate
(`jaxps.solver._noise.image_noise`) — are computed by every process from the whole image
(each process is given all of it), and checked to be equal across the job before any
pixel is solved (`check_same`): processes given different images or options fail at once,
on every process, instead of returning a mixture or waiting for each other.

**Where the results go.** After its chunks, each process sends the outputs of its pixels
to all the others (one all-gather over the job's collectives: gloo on CPU), so every
process returns the whole image's `SolveResult`. There is no other communication: chunks
are solved without collectives.

Measured (2 local processes of one CPU device each, eq. 12, K = 8, 128 × 256 px with
noise, ``chunk_size=16384``): sharding each chunk over both processes' devices instead
(one global array, ``devices="all"``) took 42 s per solve against 0.11 s in one process
(the solver's loops, quantiles and compactions become cross-process collectives), and
23 755 of the 32 768 normals differed in the last bits (up to 1.4·10⁻⁴); the split by
chunks is bit-identical to the single-process solve.
"""

from __future__ import annotations

import numpy as np

__all__ = ["share", "check_same", "gather", "pack", "unpack"]


def share(n_chunks: int, index: int, count: int) -> tuple[int, int]:
    """Chunks ``[first, last)`` of process ``index`` of ``count`` (module docs): contiguous,
    their numbers differ by at most one between processes."""
    return n_chunks * index // count, n_chunks * (index + 1) // count


def _allgather(local: np.ndarray) -> np.ndarray:
    """``(P, *local.shape)``: ``local`` of every process, in process order (each process's
    ``local`` must have the same shape and dtype)."""
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(local, tiled=False))


def check_same(values: np.ndarray) -> None:
    """Raise on every process unless every process passed the same float64 ``values``
    (the image's statistics, sizes and lights: what the split assumes to be equal)."""
    values = np.ascontiguousarray(values, np.float64)
    every = _allgather(values)
    differ = [p for p in range(every.shape[0]) if every[p].tobytes() != every[0].tobytes()]
    if differ:
        who = ("processes " if len(differ) > 1 else "process ") + ", ".join(map(str, differ))
        raise ValueError(
            f"solve(distributed=True): {who} {'were' if len(differ) > 1 else 'was'} given "
            "other images, mask, lights, options or number of devices than process 0 (each "
            "process must call solve with the same arguments: the whole image)"
        )


def gather(outs: dict, npx: int, idx: np.ndarray | None, n_solve: int,
           bounds: list[tuple[int, int]], index: int) -> dict:
    """The outputs of the whole image on every process. ``outs``: this process's per-pixel
    outputs of the ``npx`` pixels (pixel axes first), written at its own pixels only;
    ``idx``: the flat indices of the pixels to solve (``None``: all), in solve order;
    ``bounds``: per process, the range ``[lo, hi)`` of solve order it solved; ``index``:
    this process. Returns NumPy arrays of the same shapes.

    All fields travel as the bytes of one buffer per process (`pack`: one collective, and
    no dtype the collectives might not carry, e.g. ``bool``), padded to the longest share."""
    order = np.arange(n_solve) if idx is None else np.asarray(idx)[:n_solve]
    return unpack(outs, npx, order, bounds, _allgather(pack(outs, npx, order, bounds, index)))


def pack(outs: dict, npx: int, order: np.ndarray, bounds, index: int) -> np.ndarray:
    """The bytes process ``index`` sends: per output field, its rows at the pixels
    ``order[lo:hi]`` it solved, padded to the longest share (`gather`)."""
    lo, hi = bounds[index]
    width = max(b - a for a, b in bounds)
    parts = []
    for v in outs.values():
        f = np.asarray(v).reshape(npx, -1)
        mine = np.zeros((width, f.shape[1]), f.dtype)
        mine[: hi - lo] = f[order[lo:hi]]
        parts.append(mine.reshape(-1).view(np.uint8))
    return np.concatenate(parts)


def unpack(outs: dict, npx: int, order: np.ndarray, bounds, every: np.ndarray) -> dict:
    """Copies of ``outs`` with the rows of every process's share written in: ``every``
    ``(P, bytes)`` the buffers of `pack`, in process order."""
    width = max(b - a for a, b in bounds)
    host, offset = {}, 0
    for name, v in outs.items():
        host[name] = np.array(v)
        f = host[name].reshape(npx, -1)  # a view of the copy
        n = width * f.shape[1] * f.dtype.itemsize
        rows = every[:, offset: offset + n].copy().view(f.dtype)
        rows = rows.reshape(len(bounds), width, f.shape[1])
        f[order] = np.concatenate([rows[p, : b - a] for p, (a, b) in enumerate(bounds)])
        offset += n
    return host
