"""The queue between trainer and server: queries out (with lease semantics), labels back.

One interface, two implementations that pass the same contract tests:
``RedisBroker`` (Redis Streams: one query stream and one label stream per experiment, consumer
groups for leases and acks, images under keys with a TTL) and ``InProcessBroker`` (the embedded
single-process mode). No business logic lives here: validation and SQL are the server's job.
"""

from __future__ import annotations

import asyncio
import threading
import time
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeVar

import redis
import redis.asyncio
from redis.asyncio.retry import Retry as AsyncRetry
from redis.backoff import NoBackoff
from redis.retry import Retry

from contract import keys
from contract.keys import ImageKind
from contract.wire import LabelPublic, QueryCreate


class LeasedQuery(NamedTuple):
    entry_id: str  # the broker's id of this delivery; complete_query takes it
    query: QueryCreate
    images: Mapping[str, bytes] = {}  # noqa: RUF012 - the PNGs still stored, when leased with images=True


class Delivery(NamedTuple):
    """An answered query to complete (its lease entry; None when there is none) and its label's event."""

    experiment: str
    entry_id: str | None
    label: LabelPublic


class LabelEvent(NamedTuple):
    entry_id: str  # ack_labels takes it
    label: LabelPublic


T = TypeVar("T")


class Broker(ABC):
    """Queries flow trainer -> annotators (leased for ``lease_seconds``), labels flow back.

    Each operation has one calling style, its callers': the server's (leasing, reading images,
    connecting at startup) are coroutines for its event loop; the trainer's (publishing queries,
    reading and acking labels) and the server's outbox thread's (delivering labels) are plain
    calls."""

    def __init__(self, *, lease_seconds: float = 30.0, image_ttl_seconds: float = 24 * 3600):
        self.lease_seconds = lease_seconds
        self.image_ttl_seconds = image_ttl_seconds

    @abstractmethod
    def announce_experiment(self, name: str, env: str | None) -> None:
        """Make an experiment known to the servers (they create its SQL row on first use)."""

    @abstractmethod
    def experiments(self) -> dict[str, str | None]:
        """Every announced experiment: name -> env."""

    @abstractmethod
    def publish_query(self, query: QueryCreate, images: Mapping[str, bytes]) -> None:
        """Store the query's PNGs (keys goal, left, right) and put the query in its experiment's pool."""

    @abstractmethod
    async def lease_query(self, experiment: str, consumer: str, *, images: bool = False) -> LeasedQuery | None:
        """The next waiting query (or one whose lease expired), leased to ``consumer``; None if none.
        With ``images`` its PNGs come along (``LeasedQuery.images``), in the same round trip where
        the broker allows: the server serves them from memory."""

    @abstractmethod
    def complete_query(self, experiment: str, entry_id: str) -> None:
        """The leased query was answered: it leaves the pool for good."""

    @abstractmethod
    async def image(self, query_id: str, which: ImageKind | str) -> bytes | None:
        """A query's PNG, or None when unknown or expired (the server's image route)."""

    @abstractmethod
    async def images(self, query_id: str) -> dict[str, bytes]:
        """All of a query's PNGs that are still stored (goal, left, right), in one round trip where
        the broker allows."""

    async def warm(self, connections: int) -> None:
        """Open up to ``connections`` connections for the running event loop now (a server's start),
        not in the first burst of requests."""
        return None  # nothing to open unless an implementation keeps loop-bound clients

    async def aclose(self) -> None:
        """Close what the coroutines opened on the running event loop (the server's shutdown)."""
        return None  # nothing to close unless an implementation keeps loop-bound clients

    @abstractmethod
    def publish_label(self, experiment: str, label: LabelPublic) -> str:
        """Append a label (already committed to SQL) to the experiment's label stream."""

    def deliver(self, deliveries: Sequence[Delivery]) -> list[bool]:
        """Complete each answered query and publish each label event, in one round trip where the
        broker allows. Returns, per delivery, whether its event was published; raises when the
        broker is unreachable (then nothing is known to be published)."""
        published = []
        for d in deliveries:
            if d.entry_id:
                self.complete_query(d.experiment, d.entry_id)
            self.publish_label(d.experiment, d.label)
            published.append(True)
        return published

    @abstractmethod
    def read_labels(self, experiment: str, consumer: str, *, count: int = 100,
                    block_seconds: float = 0.0) -> list[LabelEvent]:
        """Labels not yet acknowledged: first those delivered before and never acked, then new ones.
        Delivery is at least once; readers deduplicate by label id."""

    @abstractmethod
    def ack_labels(self, experiment: str, entry_ids: Sequence[str]) -> None:
        """The trainer has ingested these label events."""

    @abstractmethod
    def queue_depth(self, experiment: str) -> int:
        """Queries in the pool not yet answered (waiting or leased)."""

    @abstractmethod
    def ping(self) -> bool:
        """Whether the broker is reachable."""


# ==================================================================================================
# Leasing in one round trip: a query whose lease ran out (idle in the group's pending list for
# longer than the lease) is claimed first, else the next one never delivered. Entries deleted
# meanwhile come back from XAUTOCLAIM as nil (Redis 6.2) or not at all (7+).
# With ARGV[4] = '1' the consumer group is created first (with the stream) unless it exists: the
# first lease of a stream in this process, or again after Redis lost the group (NOGROUP).
# With ARGV[5] (the head of the image keys) the query's three PNGs come back too, by the query_id
# in the entry's JSON: {entry id, fields, goal, left, right}, a PNG no longer stored as nil.
_LEASE_SCRIPT = """
if ARGV[4] == '1' then
    local made = redis.pcall('XGROUP', 'CREATE', KEYS[1], ARGV[1], '0', 'MKSTREAM')
    if type(made) == 'table' and made.err and not string.find(made.err, 'BUSYGROUP', 1, true) then
        return redis.error_reply(made.err)
    end
end
local function leased(entry)
    if not ARGV[5] then return entry end
    local fields = entry[2]
    for i = 1, #fields, 2 do
        if fields[i] == 'query' then
            local head = ARGV[5] .. cjson.decode(fields[i + 1])['query_id'] .. ':'
            local pngs = redis.call('MGET', head .. 'goal', head .. 'left', head .. 'right')
            return {entry[1], fields, pngs[1], pngs[2], pngs[3]}
        end
    end
    return entry
end
local claimed = redis.call('XAUTOCLAIM', KEYS[1], ARGV[1], ARGV[2], ARGV[3], '0-0', 'COUNT', 1)
for _, entry in ipairs(claimed[2]) do
    if entry and entry[2] then return leased(entry) end
end
local reply = redis.call('XREADGROUP', 'GROUP', ARGV[1], ARGV[2], 'COUNT', 1, 'STREAMS', KEYS[1], '>')
if reply and reply[1][2][1] then return leased(reply[1][2][1]) end
return false
"""
# (the image keys are not declared in KEYS: fine on one Redis, not on a Redis Cluster)


def _leased(reply: Any) -> LeasedQuery | None:
    """The lease script's reply: nothing, {entry id, fields} or {entry id, fields, goal, left, right}."""
    if not reply:
        return None
    entry_id, fields, *pngs = reply
    fields = dict(zip(fields[::2], fields[1::2], strict=True))
    images = {which.value: png for which, png in zip(ImageKind, pngs, strict=False) if png is not None}
    return LeasedQuery(entry_id.decode(), QueryCreate.model_validate_json(fields[b"query"]), images)


SOCKET_TIMEOUT = 5.0

class RedisBroker(Broker):
    """A sync client for the plain calls; for the coroutines, an asyncio client per event loop
    (a client is bound to the loop it was made in: a server process has one, tests start several)."""

    def __init__(self, url: str, *, prefix: str = "huge", socket_timeout: float = SOCKET_TIMEOUT,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        # A Redis that hangs fails a call within two socket timeouts (label reads block for at most a
        # second or two) instead of wedging the server's SQL threads and its delivery thread:
        # redis-py's default is 10 retries with backoff, over a minute and a half per call. One
        # retry, on a fresh connection, is what a Redis restart needs.
        self.socket_timeout = socket_timeout
        self.redis: Any = redis.Redis.from_url(url, decode_responses=False, socket_timeout=socket_timeout,
                                               socket_connect_timeout=socket_timeout,
                                               retry=Retry(NoBackoff(), 1))  # sync|async unions
        self.prefix = prefix
        self._groups: set[tuple[str, str]] = set()
        self.url = url
        # per event loop: its asyncio client and that client's handle on the lease script (aclose drops them)
        self._loop_clients: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, tuple[Any, Any]] = (
            weakref.WeakKeyDictionary())

    def _group(self, stream: str, group: str) -> None:
        if (stream, group) in self._groups:
            return
        try:
            self.redis.xgroup_create(stream, group, id="0", mkstream=True)
        except redis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise
        self._groups.add((stream, group))

    def announce_experiment(self, name: str, env: str | None) -> None:
        self.redis.hset(keys.experiments_hash(self.prefix), name, env or "")

    def experiments(self) -> dict[str, str | None]:
        raw = self.redis.hgetall(keys.experiments_hash(self.prefix))
        return {k.decode(): (v.decode() or None) for k, v in raw.items()}

    def publish_query(self, query: QueryCreate, images: Mapping[str, bytes]) -> None:
        stream = keys.query_stream(self.prefix, query.experiment)
        self._group(stream, keys.QUERY_GROUP)
        pipe = self.redis.pipeline(transaction=True)
        ttl = max(1, int(self.image_ttl_seconds))
        for which, png in images.items():
            pipe.set(keys.image_key(self.prefix, query.query_id, which), png, ex=ttl)
        pipe.xadd(stream, {"query": query.model_dump_json()})
        pipe.execute()

    def _grouped(self, stream: str, group: str, action: Callable[[], T]) -> T:
        """Run a consumer-group command; if Redis lost the group (restart, flush), recreate it once."""
        self._group(stream, group)
        try:
            return action()
        except redis.ResponseError as exc:
            if "NOGROUP" not in str(exc):
                raise
            self._groups.discard((stream, group))
            self._group(stream, group)
            return action()

    async def lease_query(self, experiment: str, consumer: str, *, images: bool = False) -> LeasedQuery | None:
        stream = keys.query_stream(self.prefix, experiment)
        _, script = self._loop_client()
        known = (stream, keys.QUERY_GROUP) in self._groups  # else the script creates the group first
        try:
            reply = await script(keys=[stream], args=self._lease_args(consumer, images, make_group=not known))
        except redis.ResponseError as exc:  # Redis lost the group (restart, flush): recreate it once
            if "NOGROUP" not in str(exc):
                raise
            reply = await script(keys=[stream], args=self._lease_args(consumer, images, make_group=True))
        self._groups.add((stream, keys.QUERY_GROUP))
        return _leased(reply)

    def _lease_args(self, consumer: str, images: bool, *, make_group: bool) -> list[str | int]:
        args: list[str | int] = [keys.QUERY_GROUP, consumer, int(self.lease_seconds * 1000), int(make_group)]
        return [*args, keys.image_key_head(self.prefix)] if images else args

    def complete_query(self, experiment: str, entry_id: str) -> None:
        pipe = self.redis.pipeline(transaction=True)
        self._complete(pipe, experiment, entry_id)
        pipe.execute()

    def _complete(self, pipe: Any, experiment: str, entry_id: str) -> None:
        """Queue the completion on a MULTI/EXEC pipeline: acknowledged in the group and deleted
        from the stream, atomically (2 commands)."""
        stream = keys.query_stream(self.prefix, experiment)
        pipe.xack(stream, keys.QUERY_GROUP, entry_id)
        pipe.xdel(stream, entry_id)

    async def image(self, query_id: str, which: ImageKind | str) -> bytes | None:
        client, _ = self._loop_client()
        return await client.get(keys.image_key(self.prefix, query_id, which))

    async def images(self, query_id: str) -> dict[str, bytes]:
        kinds = [which.value for which in ImageKind]
        client, _ = self._loop_client()
        found = await client.mget([keys.image_key(self.prefix, query_id, which) for which in kinds])
        return {which: png for which, png in zip(kinds, found, strict=True) if png is not None}

    async def warm(self, connections: int) -> None:
        client, _ = self._loop_client()
        await asyncio.gather(*(client.ping() for _ in range(connections)))  # each takes a connection of its own
        await client.script_load(_LEASE_SCRIPT)

    async def aclose(self) -> None:
        found = self._loop_clients.pop(asyncio.get_running_loop(), None)
        if found is not None:
            await found[0].aclose(close_connection_pool=True)  # a pool passed in is not closed by default

    def _loop_client(self) -> tuple[Any, Any]:
        """The running event loop's asyncio client and its handle on the lease script."""
        loop = asyncio.get_running_loop()
        found = self._loop_clients.get(loop)
        if found is None:
            # a bounded pool that makes a request wait for a free connection instead of failing
            pool = redis.asyncio.BlockingConnectionPool.from_url(
                self.url, max_connections=64, timeout=20, socket_timeout=self.socket_timeout,
                socket_connect_timeout=self.socket_timeout, retry=AsyncRetry(NoBackoff(), 1))
            client = redis.asyncio.Redis(connection_pool=pool)
            found = self._loop_clients[loop] = (client, client.register_script(_LEASE_SCRIPT))
        return found

    def publish_label(self, experiment: str, label: LabelPublic) -> str:
        stream = keys.label_stream(self.prefix, experiment)
        return self.redis.xadd(stream, {"label": label.model_dump_json()}).decode()

    def deliver(self, deliveries: Sequence[Delivery]) -> list[bool]:
        # one MULTI/EXEC round trip: per delivery the completion and the label's XADD
        pipe = self.redis.pipeline(transaction=True)
        for d in deliveries:
            if d.entry_id:
                self._complete(pipe, d.experiment, d.entry_id)
            pipe.xadd(keys.label_stream(self.prefix, d.experiment), {"label": d.label.model_dump_json()})
        results = iter(pipe.execute(raise_on_error=False))
        published = []
        for d in deliveries:
            if d.entry_id:
                next(results), next(results)  # a failed completion only means the query is offered again
            published.append(not isinstance(next(results), Exception))
        return published

    def read_labels(self, experiment: str, consumer: str, *, count: int = 100,
                    block_seconds: float = 0.0) -> list[LabelEvent]:
        stream = keys.label_stream(self.prefix, experiment)
        return self._grouped(stream, keys.LABEL_GROUP, lambda: self._read(stream, consumer, count, block_seconds))

    def _read(self, stream: str, consumer: str, count: int, block_seconds: float) -> list[LabelEvent]:
        pending = self.redis.xreadgroup(keys.LABEL_GROUP, consumer, {stream: "0"}, count=count)
        entries = [e for e in (pending[0][1] if pending else []) if e[1]]
        if not entries:
            block = int(block_seconds * 1000) or None
            reply = self.redis.xreadgroup(keys.LABEL_GROUP, consumer, {stream: ">"}, count=count, block=block)
            entries = reply[0][1] if reply else []
        return [LabelEvent(i.decode(), LabelPublic.model_validate_json(f[b"label"])) for i, f in entries]

    def ack_labels(self, experiment: str, entry_ids: Sequence[str]) -> None:
        if entry_ids:
            self.redis.xack(keys.label_stream(self.prefix, experiment), keys.LABEL_GROUP, *entry_ids)

    def queue_depth(self, experiment: str) -> int:
        return int(self.redis.xlen(keys.query_stream(self.prefix, experiment)))

    def ping(self) -> bool:
        try:
            return bool(self.redis.ping())
        except Exception:  # noqa: BLE001 - any connection failure means "not reachable"
            return False


# ==================================================================================================
@dataclass
class _Pool:
    entries: dict[str, QueryCreate] = field(default_factory=dict)  # insertion order = arrival order
    leases: dict[str, tuple[str, float]] = field(default_factory=dict)  # entry -> (consumer, expires)


@dataclass
class _LabelLog:
    entries: list[tuple[str, LabelPublic]] = field(default_factory=list)
    delivered: dict[str, str] = field(default_factory=dict)  # entry -> consumer, until acked
    acked: set[str] = field(default_factory=set)
    cursor: int = 0  # next never-delivered index


class InProcessBroker(Broker):
    """The same semantics in one process (embedded mode): thread-safe, nothing survives a restart."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._lock = threading.Condition()
        self._pools: dict[str, _Pool] = {}
        self._labels: dict[str, _LabelLog] = {}
        self._images: dict[str, tuple[bytes, float]] = {}
        self._experiments: dict[str, str | None] = {}
        self._seq = 0

    def _next_id(self) -> str:
        self._seq += 1
        return f"{int(time.time() * 1000)}-{self._seq}"

    def announce_experiment(self, name: str, env: str | None) -> None:
        with self._lock:
            self._experiments[name] = env

    def experiments(self) -> dict[str, str | None]:
        with self._lock:
            return dict(self._experiments)

    def publish_query(self, query: QueryCreate, images: Mapping[str, bytes]) -> None:
        expires = time.monotonic() + self.image_ttl_seconds
        with self._lock:
            for which, png in images.items():
                self._images[keys.image_key("mem", query.query_id, which)] = (png, expires)
            self._pools.setdefault(query.experiment, _Pool()).entries[self._next_id()] = query

    async def lease_query(self, experiment: str, consumer: str, *, images: bool = False) -> LeasedQuery | None:
        # in memory, under a lock held for microseconds: no need to leave the event loop
        now = time.monotonic()
        with self._lock:
            pool = self._pools.get(experiment)
            if pool is None:
                return None
            for entry_id, query in pool.entries.items():
                lease = pool.leases.get(entry_id)
                if lease is None or lease[1] <= now:
                    pool.leases[entry_id] = (consumer, now + self.lease_seconds)
                    return LeasedQuery(entry_id, query, self._stored_images(query.query_id) if images else {})
        return None

    def complete_query(self, experiment: str, entry_id: str) -> None:
        with self._lock:
            pool = self._pools.get(experiment)
            if pool is not None:
                pool.entries.pop(entry_id, None)
                pool.leases.pop(entry_id, None)

    async def image(self, query_id: str, which: ImageKind | str) -> bytes | None:
        return self._stored(query_id, which)  # a dict lookup under a lock held for microseconds

    async def images(self, query_id: str) -> dict[str, bytes]:
        return self._stored_images(query_id)

    def _stored(self, query_id: str, which: ImageKind | str) -> bytes | None:
        with self._lock:
            item = self._images.get(keys.image_key("mem", query_id, which))
        if item is None or item[1] <= time.monotonic():
            return None
        return item[0]

    def _stored_images(self, query_id: str) -> dict[str, bytes]:
        found = {which.value: self._stored(query_id, which) for which in ImageKind}
        return {which: png for which, png in found.items() if png is not None}

    def publish_label(self, experiment: str, label: LabelPublic) -> str:
        with self._lock:
            entry_id = self._next_id()
            self._labels.setdefault(experiment, _LabelLog()).entries.append((entry_id, label))
            self._lock.notify_all()
        return entry_id

    def read_labels(self, experiment: str, consumer: str, *, count: int = 100,
                    block_seconds: float = 0.0) -> list[LabelEvent]:
        deadline = time.monotonic() + block_seconds
        with self._lock:
            log = self._labels.setdefault(experiment, _LabelLog())
            pending = [(i, lab) for i, lab in log.entries if log.delivered.get(i) == consumer and i not in log.acked]
            if pending:
                return [LabelEvent(i, lab) for i, lab in pending[:count]]
            while log.cursor >= len(log.entries) and time.monotonic() < deadline:
                self._lock.wait(timeout=deadline - time.monotonic())
            fresh = log.entries[log.cursor : log.cursor + count]
            log.cursor += len(fresh)
            for entry_id, _ in fresh:
                log.delivered[entry_id] = consumer
            return [LabelEvent(i, lab) for i, lab in fresh]

    def ack_labels(self, experiment: str, entry_ids: Sequence[str]) -> None:
        with self._lock:
            self._labels.setdefault(experiment, _LabelLog()).acked.update(entry_ids)

    def queue_depth(self, experiment: str) -> int:
        with self._lock:
            pool = self._pools.get(experiment)
            return 0 if pool is None else len(pool.entries)

    def ping(self) -> bool:
        return True
