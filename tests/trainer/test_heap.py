"""The trainer hands the C heap's free pages back (trainer/heap.py): freed memory pinned below
long-lived small blocks is what grew a block-stacking run to 17 GB."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

# Run in a fresh interpreter: inside the suite's process the allocator's state (its mmap threshold,
# which arena serves this thread, what earlier tests left free) is whatever they made it, and the
# blocks below may never reach the heap this measures (CI, 2026-12-18).
CHILD = """
import json, os
from trainer.heap import release_free_memory

def resident_mb():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

# 100 kB blocks (below the allocator's mmap threshold: they come from the heap), each followed by
# a small block that stays, as a run's label arrays do between its transient tensors
blocks, keep = [], []
for _ in range(2000):
    blocks.append(bytearray(100_000))
    keep.append(bytearray(2_000))
held = resident_mb()
del blocks  # 200 MB free, but inside the heap, so still resident
pinned = resident_mb()
trimmed = release_free_memory()
released = resident_mb()
print(json.dumps({"held": held, "pinned": pinned, "released": released, "trimmed": trimmed,
                  "kept": len(keep)}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's heap")
def test_freed_blocks_pinned_by_small_live_ones_are_given_back():
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", CHILD], cwd=root, capture_output=True, text=True,
                         check=True, timeout=120)
    m = json.loads(out.stdout)
    assert m["trimmed"]
    assert m["pinned"] > m["held"] - 50, ("the freed blocks were returned already: the test shows nothing", m)
    assert m["pinned"] - m["released"] > 100, m  # of 200 MB freed
    assert m["kept"] == 2000
