r"""One image solved by several processes, on JAX's own distributed runtime.

A job is $P$ processes (typically one per node), each running the same script on the same
data: [`initialize`][jaxps.distributed.initialize] joins the job (``jax.distributed`` with
CPU collectives), then ``jaxps.solve(..., distributed=True)`` is called by every process
with the whole image. The pixels to solve are cut into the solver's chunks exactly as in
one process; process $p$ solves the $p$-th contiguous run of chunks; the outputs are
all-gathered, so **every** process returns the whole [`SolveResult`][jaxps.SolveResult],
bit-identical to one process solving the image alone with the same ``chunk_size`` (the
statistics of the solve are those of one process: the image's are computed whole on every
process, the others live in a chunk; see [`jaxps.solver._multihost`]). Chunks are solved
without communication; the only collectives are a check that every process was given the
same inputs and the final gather. Write the outputs from one process
([`is_main`][jaxps.distributed.is_main]).

**A script** (``solve_job.py``)::

    import numpy
    import jaxps

    jaxps.distributed.initialize()  # under SLURM / Open MPI: everything from the scheduler
    images, lights, mask = ...      # every process loads the whole image
    res = jaxps.solve(images, lights, jaxps.reflectance.tagare_eq12(), mask=mask,
                      distributed=True)
    if jaxps.distributed.is_main():
        numpy.save("normals.npy", numpy.asarray(res.normals))

**Under SLURM**, one process per node (the coordinator address, the number of processes
and each process's id come from SLURM's variables; the coordinator is the first node)::

    srun --nodes=4 --ntasks-per-node=1 python solve_job.py
    srun --nodes=4 --ntasks-per-node=1 jaxps solve DATA --map tagare-eq12 --out OUT --distributed

**By hand**, e.g. two processes on one machine (or ``HOST`` = the first node's address on
several machines)::

    jaxps solve DATA --map tagare-eq12 --out OUT --coordinator localhost:12345 \
        --num-processes 2 --process-id 0 &
    jaxps solve DATA --map tagare-eq12 --out OUT --coordinator localhost:12345 \
        --num-processes 2 --process-id 1

(from Python: ``initialize("localhost:12345", 2, 0)`` and ``initialize("localhost:12345",
2, 1)``). ``JAX_COORDINATOR_ADDRESS`` may replace the address.

**A step that may fail on one process only** (reading its node's copy of the files) is best
followed by [`first_failure`][jaxps.distributed.first_failure], so that every process stops
instead of the others waiting for the failed one in the solve (``jaxps solve`` does this).

**Work is shared in chunks** (``chunk_size``, default 65 536 pixels in the API, 16 384 on
the command line): an image of $C$ chunks keeps $\min(C, P)$ processes busy, so choose a
``chunk_size`` of at most the number of pixels over $P$. Each process holds the whole
image and, at the end, the whole result (memory per process as for one process).
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["initialize", "is_main", "first_failure"]


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    **kwargs,
) -> tuple[int, int]:
    """Join a job: `jax.distributed.initialize` with CPU collectives (gloo) switched on.

    **Arguments:**

    - ``coordinator_address``: ``"HOST:PORT"`` of process 0, where it serves the job's
      coordinator (any free port all processes agree on; default
      ``$JAX_COORDINATOR_ADDRESS``, or the scheduler's).
    - ``num_processes``, ``process_id``: the job's size and this process's id
      (``0 … num_processes - 1``). Each of the three may be ``None`` under SLURM or Open MPI
      (JAX reads them from the scheduler's environment).
    - ``**kwargs``: passed on to `jax.distributed.initialize` (e.g.
      ``initialization_timeout``, ``heartbeat_timeout_seconds``, ``local_device_ids``).

    Must be called before anything runs on JAX in this process (the CPU backend is created
    with the job's collectives). Blocks until every process of the job has joined.

    CPU collectives: ``jax_cpu_collectives_implementation`` is set to ``"gloo"`` when it
    is unset (recent JAX, e.g. 0.10, has gloo as its default already; a value set by the
    user, e.g. ``"mpi"``, is kept); a JAX that only has the older switch
    ``jax_cpu_enable_gloo_collectives`` gets that switch on.

    **Returns** ``(process_id, num_processes)``.

    **Raises** ``RuntimeError`` when JAX has already run something in this process, or the
    job is already joined.
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "jaxps.distributed.initialize: JAX has already run in this process; call it "
            "first, before any solve, render or other JAX computation"
        )
    if hasattr(jax.config, "jax_cpu_collectives_implementation"):
        if jax.config.jax_cpu_collectives_implementation is None:
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
    elif hasattr(jax.config, "jax_cpu_enable_gloo_collectives"):  # pragma: no cover - old JAX
        jax.config.update("jax_cpu_enable_gloo_collectives", True)
    jax.distributed.initialize(coordinator_address, num_processes, process_id, **kwargs)
    return jax.process_index(), jax.process_count()


def is_main() -> bool:
    """Whether this is process 0 of the job (the one to write outputs); ``True`` outside a
    job."""
    return jax.process_index() == 0


def first_failure(code: int) -> tuple[int, int] | None:
    """Agree on success: every process of the job passes its own ``code`` (0: it succeeded)
    and gets ``(process, code)`` of the first process (in process order) whose code is not
    0, or ``None`` when all succeeded; ``None`` or ``(0, code)`` outside a job. A collective:
    every process must call it, so a script calls it after a step that may fail on one node
    only (reading its files) and stops every process on a failure instead of leaving the
    others waiting for it in the solve."""
    if jax.process_count() == 1:
        return None if code == 0 else (0, int(code))
    from jax.experimental import multihost_utils

    codes = np.asarray(multihost_utils.process_allgather(np.int32(code))).ravel()
    bad = np.flatnonzero(codes)
    return None if bad.size == 0 else (int(bad[0]), int(codes[bad[0]]))
