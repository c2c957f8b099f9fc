"""`jaxps.release_freed_memory`: freed heap pages go back to the system (glibc)."""

import gc
import sys

import pytest

import jaxps
from jaxps import _heap


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


@pytest.mark.skipif(not sys.platform.startswith("linux") or _heap._malloc_trim() is None,
                    reason="needs glibc's malloc_trim")
def test_freed_fragmented_heap_is_returned():
    # ~100 MB of heap blocks (too small for their own mappings), one in ten kept alive, so
    # that the free space lies between live blocks, where glibc keeps it without a trim.
    blocks = [bytearray(2500) for _ in range(40000)]
    keep = blocks[::10]
    del blocks
    gc.collect()
    before = _rss_mb()
    assert jaxps.release_freed_memory() is True
    after = _rss_mb()
    assert before - after > 40.0, (before, after)
    assert len(keep) == 4000


def test_without_malloc_trim_it_does_nothing(monkeypatch):
    monkeypatch.setattr(_heap, "_malloc_trim", lambda: None)
    assert jaxps.release_freed_memory() is False
