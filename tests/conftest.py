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

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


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
