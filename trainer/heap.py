"""Giving the C heap's free pages back to the system.

A run allocates and frees tensors of many sizes (the goal selector's pairs grow by one batch at every
update, candidate sets vary) between small arrays that live for the whole run (each label's states).
glibc's allocator then serves ever larger blocks from the top of a heap it cannot shrink, and freed
memory stays counted against the process: a block-stacking run grew by about 230 kB per env step,
17 GB in an hour, until the kernel killed it. ``malloc_trim`` hands the free pages inside the heap
back; once per evaluation it bounded that growth to about 100 MB per 3,000 env steps at no
measurable cost (journal, 2026-12-18). Elsewhere (another libc, another system) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys


def _malloc_trim():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None


_TRIM = _malloc_trim()


def release_free_memory() -> bool:
    """Return the heap's free pages to the system; True where the C library can (glibc)."""
    if _TRIM is None:
        return False
    _TRIM(0)
    return True
