"""Handing freed heap memory back to the operating system after a compilation.

XLA:CPU compiles a solver chunk with a few hundred MB of short-lived allocations (LLVM and
MLIR objects, many of them small). When the compilation ends they are freed, but glibc's
``malloc`` keeps freed memory that is not at the top of its heaps for reuse, so the
process's resident size stays where the compilation left it. ``malloc_trim(0)`` returns
every free page to the system.

Measured (``jaxps solve`` of a 96-light 612×512 colour DiLiGenT-layout folder,
``--map tagare-eq12``, cold compilation cache, RSS sampled every 0.1 s): after the solve
the resident size fell from ~1.41 to ~0.96 GB on the call, and the run's peak, which comes
later (the colour albedo and the outputs), from 1.53-1.63 to 1.35-1.43 GB. With a warm
cache (nothing compiled) there is little to hand back.

The command line calls `release_freed_memory` after its compiling stages; a script can
call it the same way (``jaxps.release_freed_memory``). It is a no-op where the C library
has no ``malloc_trim`` (macOS, Windows, musl).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_freed_memory"]


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, or ``None`` where the C library has none."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        fn = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


def release_freed_memory() -> bool:
    """Return the heap memory the process has freed to the operating system
    (``malloc_trim(0)``, glibc): after a compilation of the solver, the few hundred MB its
    temporary objects occupied, which glibc otherwise keeps for reuse, so that the resident
    size stays at the compilation's peak. Worth a call between a first ``solve`` and a
    memory-hungry next step (``jaxps solve`` makes it after its solve and its map fits:
    measured on a 96-light 612×512 colour folder, cold cache, the run's peak 1.53-1.63 →
    1.35-1.43 GB).

    **Returns** whether the C library has the call (``False``: nothing was done, as on
    macOS, Windows or musl). Takes milliseconds; it frees nothing that is still in use."""
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True
