"""The trainer hands the C heap's free pages back (trainer/heap.py): freed memory pinned below
long-lived small blocks is what grew a block-stacking run to 17 GB."""

import os
import sys

import pytest

from trainer.heap import release_free_memory


def resident_mb() -> float:
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's heap")
def test_freed_blocks_pinned_by_small_live_ones_are_given_back():
    # 100 kB blocks (below the allocator's mmap threshold: they come from the heap), each followed by
    # a small block that stays, as a run's label arrays do between its transient tensors
    blocks, keep = [], []
    for _ in range(2000):
        blocks.append(bytearray(100_000))
        keep.append(bytearray(2_000))
    held = resident_mb()
    del blocks  # 200 MB free, but inside the heap, so still resident
    pinned = resident_mb()
    assert release_free_memory()
    released = resident_mb()
    assert pinned > held - 50, "the freed blocks were returned already: the test shows nothing"
    assert pinned - released > 100, (held, pinned, released)  # of 200 MB freed
    assert len(keep) == 2000
