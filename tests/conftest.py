"""Shared fixtures.

The default precision stays float32 (JAX's default): nothing here changes global JAX config.
Tests that need float64 ask for the ``x64`` fixture or the parametrized ``dtype`` fixture,
which run the test inside ``jax.enable_x64(True)``; ``strict_promotion`` opts a test module
into ``jax_numpy_rank_promotion="raise"`` (``pytestmark = pytest.mark.usefixtures(...)``).
"""

from __future__ import annotations

import itertools
import os

# The command line turns on JAX's persistent compilation cache by default; the tests call it
# in-process and in subprocesses, and must neither write to the user's cache directory nor
# depend on what is in it (test_cli checks the cache itself, in a directory of its own).
os.environ.setdefault("JAXPS_NO_COMPILATION_CACHE", "1")

import atexit  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


def _session_compilation_cache() -> str | None:
    """A persistent compilation cache of this test session only: a fresh temporary directory,
    removed at exit (``JAXPS_TEST_CACHE=0`` turns it off).

    The suite compiles the same programs again and again: `_release_compiled_code` drops
    every executable after each module, and modules rebuild the same solver chunks (the
    pixel counts are bucketed). With the cache, XLA's compilation of a program compiled
    before in the session is loaded from disk instead. It starts empty, so no test depends
    on an earlier session. Only the compiled code is cached: jaxps' store of the traced
    solver ([`jaxps.solver._exported`], which the command line uses) stays off in this
    directory, so every solve is traced as without a cache (the tests that count traces or
    spy on the traced code see it) and runs the plain `jax.jit` path of the API. Tests of
    the cache itself set a directory of their own and restore this one."""
    if os.environ.get("JAXPS_TEST_CACHE", "1").strip() in ("", "0"):
        return None
    from jaxps.solver import _exported

    path = tempfile.mkdtemp(prefix="jaxps-test-xla-cache-")
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    # Set here, not by jaxps.enable_compilation_cache: JAXPS_NO_COMPILATION_CACHE (above, for
    # the command line's own cache) makes that a no-op.
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    stored_dir = _exported._cache_dir

    def outside_the_session():
        return None if jax.config.jax_compilation_cache_dir == path else stored_dir()

    _exported._cache_dir = outside_the_session
    return path


SESSION_CACHE = _session_compilation_cache()


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """Run the test in float32 (x64 off) and in float64 (x64 on); yields the dtype."""
    if request.param == "float64":
        with jax.enable_x64(True):
            yield jnp.float64
    else:
        with jax.enable_x64(False):
            yield jnp.float32


@pytest.fixture
def x64():
    """Run the test with float64 enabled (``jax.enable_x64(True)``); yields ``jnp.float64``."""
    with jax.enable_x64(True):
        yield jnp.float64


@pytest.fixture
def strict_promotion():
    """Make implicit rank promotion an error for the duration of the test."""
    with jax.numpy_rank_promotion("raise"):
        yield


@pytest.fixture
def getkey():
    """A function returning a fresh, deterministic ``jax.random`` key on every call."""
    counter = itertools.count()
    return lambda: jax.random.key(next(counter))


@pytest.fixture
def rng():
    """A seeded NumPy generator (explicit seed: reproducible test data)."""
    return np.random.default_rng(0)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module.

    Every XLA:CPU executable keeps ~3 memory mappings (more for large, split modules) until
    its jit cache entry is dropped, and Linux allows a process ``vm.max_map_count`` (65 530
    here) of them. The whole suite in one process reached that limit: measured, each half of
    the test files followed by test_solver.py passed ~35 000 and ~38 000 mappings, and the full
    run segfaulted inside XLA's compiler (``backend_compile_and_load``) three times at
    ``test_solver.py``, where mapping memory for the next executable failed. Compilations
    shared within a module are kept; ``jax.clear_caches()`` unmaps the rest (300 small jitted
    functions: 1 392 -> 506 mappings)."""
    yield
    jax.clear_caches()
