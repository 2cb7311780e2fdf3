"""Query images kept in the server's memory: fetched with the lease, served by ``server.hotpath``.

An annotator asks for a query and then, at once, for its three PNGs. ``ImageCache`` holds the
PNGs of recently leased queries (one Redis round trip with the lease, instead of one per image).
A request the cache cannot answer (another process leased the query, or the cache is off) goes
to the FastAPI route, which reads Redis and gives the documented errors. Images never change
once published, so serving a cached copy is always right.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Mapping


class ImageCache:
    """PNGs by (query id, which), each kept ``keep_seconds`` after it is put, and dropped then (at
    the next put, so the cache holds what recent leases brought, not up to its bound whatever the
    load); at most ``max_bytes`` in all (the oldest go first). Thread-safe (a lock), though the
    lease puts and the hot path gets on the event loop."""

    def __init__(self, *, max_bytes: int, keep_seconds: float):
        self.max_bytes, self.keep_seconds = max_bytes, keep_seconds
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple[str, str], tuple[bytes, float]] = OrderedDict()
        self._bytes = 0

    def put(self, query_id: str, images: Mapping[str, bytes]) -> None:
        if self.max_bytes <= 0:
            return
        now = time.monotonic()
        expires = now + self.keep_seconds
        with self._lock:
            for which, png in images.items():
                old = self._items.pop((query_id, which), None)
                if old is not None:
                    self._bytes -= len(old[0])
                self._items[(query_id, which)] = (png, expires)
                self._bytes += len(png)
            # the oldest first: those past their time (puts come in time order, all kept as long), then
            # any over the bound
            while self._items and (self._bytes > self.max_bytes or next(iter(self._items.values()))[1] <= now):
                _, (png, _) = self._items.popitem(last=False)
                self._bytes -= len(png)

    def get(self, query_id: str, which: str) -> bytes | None:
        now = time.monotonic()
        with self._lock:
            item = self._items.get((query_id, which))
            if item is None:
                return None
            if item[1] <= now:
                del self._items[(query_id, which)]
                self._bytes -= len(item[0])
                return None
            return item[0]

    @property
    def size_bytes(self) -> int:
        return self._bytes
