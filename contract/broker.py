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
    lease_left: float | None = None  # seconds left when this is the consumer's open lease again; None: just leased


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
    def publish_reliability(self, experiment: str, estimates: Mapping[str, float]) -> None:
        """The trainer's newest estimate of each annotator's reliability in an experiment (the goal
        selector's reliability model), for the admin dashboard and the export."""

    @abstractmethod
    def reliability(self, experiment: str) -> dict[str, float]:
        """The estimates last published for an experiment: annotator id -> reliability in [0, 1]."""

    @abstractmethod
    def publish_query(self, query: QueryCreate, images: Mapping[str, bytes]) -> None:
        """Store the query's PNGs (keys goal, left, right) and put the query in its experiment's pool."""

    @abstractmethod
    async def lease_query(self, experiment: str, consumer: str, *, images: bool = False,
                          answered: str | None = None) -> LeasedQuery | None:
        """A query leased to ``consumer`` (the annotator) for ``lease_seconds``; None if none is free.

        One open lease per consumer: while its lease is live, a second call returns the same entry
        with what is left of its lease (``LeasedQuery.lease_left``), and does not extend it; once
        it lapsed, the query is anyone's again. Otherwise a query whose lease lapsed (in Redis the
        one that lapsed first) or else the next one never delivered. A query that has lost a PNG it
        was published with (its images expired) is never leased: it leaves the pool, and the next
        one is tried.
        ``answered`` is an entry of this consumer's that it has answered, whose completion may not
        have reached the broker yet (the server's outbox delivers it after the answer): it is
        completed first, so that the next query comes instead of the same one.
        With ``images`` the PNGs come along (``LeasedQuery.images``), in the same round trip where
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
        """The trainer has ingested these label events. The stream then drops the events no reader
        still needs (acknowledged by every consumer group, in Redis), so it stays as long as what
        is unacknowledged; those are all still read again by ``read_labels``."""

    @abstractmethod
    def queue_depth(self, experiment: str) -> int:
        """Queries in the pool not yet answered (waiting or leased)."""

    @abstractmethod
    def ping(self) -> bool:
        """Whether the broker is reachable."""


# ==================================================================================================
# Leasing in one round trip. The consumer group's pending entries are the leases, and a sorted set
# (keys.lease_expiries) scores each by when it lapses, so the lease that lapsed first is found in
# O(log n) wherever it sits among them: XAUTOCLAIM looks at only 10 x COUNT pending entries from its
# cursor, and scanning them all (XPENDING IDLE) costs a pass over every live lease on every call.
# In order:
# 1. the consumer's open lease (a consumer holds at most one pending entry, so XPENDING with its
#    name and COUNT 1 finds it): the same entry and the milliseconds left, the lease untouched;
#    lapsed and taken by nobody since, the consumer takes it again;
# 2. the lease that lapsed first (XCLAIM with min idle = the lease checks the score: an entry
#    scored a millisecond early, or claimed without a score, is scored again from its idle time);
# 3. the next entry never delivered;
# 4. a lapsed lease the set does not know (taken before it was kept), among the first pending ones.
# A query that has lost a PNG it was published with (the entry's `images` field names them) is
# completed instead of leased and the next one is tried, at most `budget` per call. A completion
# (here and in RedisBroker._complete) acks, deletes and unscores the entry.
# ARGV: group, consumer, lease ms, '1' to create the group first (the first lease of a stream in
# this process, or again after Redis lost it: NOGROUP), an entry answered by the consumer to
# complete first ('' for none), the head of the image keys, '1' to return the PNGs (by the query_id
# in the entry's JSON). The reply: nil, or {entry id, fields, ms left on an open lease (nil for a
# lease just taken)[, goal, left, right]}, a PNG no longer stored as nil.
_LEASE_SCRIPT = """
local stream, expiries = KEYS[1], KEYS[2]
local group, consumer, lease_ms, head = ARGV[1], ARGV[2], tonumber(ARGV[3]), ARGV[6]
if ARGV[4] == '1' then
    local made = redis.pcall('XGROUP', 'CREATE', stream, group, '0', 'MKSTREAM')
    if type(made) == 'table' and made.err and not string.find(made.err, 'BUSYGROUP', 1, true) then
        return redis.error_reply(made.err)
    end
end
local clock = redis.call('TIME')
local now = tonumber(clock[1]) * 1000 + math.floor(tonumber(clock[2]) / 1000)
local budget = 100  -- dead queries dropped (or entries scored again) per call, at most
local position = {goal = 1, left = 2, right = 3}

local function complete(id)
    redis.call('XACK', stream, group, id)
    redis.call('XDEL', stream, id)
    redis.call('ZREM', expiries, id)
end

local function offer(entry, left)  -- the reply for an entry; nil when its query is dead
    local fields, query, kinds = entry[2], nil, ''
    for i = 1, #fields, 2 do
        if fields[i] == 'query' then query = fields[i + 1] elseif fields[i] == 'images' then kinds = fields[i + 1] end
    end
    local out = {entry[1], fields, left}
    if kinds == '' and ARGV[7] ~= '1' then return out end
    local base = head .. cjson.decode(query)['query_id'] .. ':'
    if ARGV[7] == '1' then
        local pngs = redis.call('MGET', base .. 'goal', base .. 'left', base .. 'right')
        out[4], out[5], out[6] = pngs[1], pngs[2], pngs[3]
        for kind in string.gmatch(kinds, '%S+') do
            if not pngs[position[kind]] then return nil end
        end
    else
        local stored = {}
        for kind in string.gmatch(kinds, '%S+') do stored[#stored + 1] = base .. kind end
        if redis.call('EXISTS', unpack(stored)) < #stored then return nil end
    end
    return out
end

local function taken(id, entry)  -- a lease just taken (entry nil: deleted meanwhile): scored, or dropped
    local out = entry and entry[2] and offer(entry, false)
    if out then redis.call('ZADD', expiries, now + lease_ms, id) else complete(id) end
    return out
end

if ARGV[5] ~= '' then complete(ARGV[5]) end

local mine = redis.call('XPENDING', stream, group, '-', '+', 1, consumer)[1]
if mine then
    local id, idle = mine[1], mine[3]
    if idle < lease_ms then
        local entry = redis.call('XRANGE', stream, id, id)[1]
        local out = entry and offer(entry, lease_ms - idle)
        if out then return out end
        complete(id)
    else
        local out = taken(id, redis.call('XCLAIM', stream, group, consumer, lease_ms, id)[1])
        if out then return out end
    end
end

while budget > 0 do
    local due = redis.call('ZRANGE', expiries, '-inf', now, 'BYSCORE', 'LIMIT', 0, 1)[1]
    if not due then break end
    budget = budget - 1
    local entry = redis.call('XCLAIM', stream, group, consumer, lease_ms, due)[1]
    if entry then
        local out = taken(due, entry)
        if out then return out end
    else
        local pending = redis.call('XPENDING', stream, group, due, due, 1)[1]
        if pending then redis.call('ZADD', expiries, now - pending[3] + lease_ms, due)
        else redis.call('ZREM', expiries, due) end
    end
end

while budget > 0 do
    local read = redis.call('XREADGROUP', 'GROUP', group, consumer, 'COUNT', 1, 'STREAMS', stream, '>')
    local entry = read and read[1][2][1]
    if not entry then break end
    budget = budget - 1
    local out = taken(entry[1], entry)
    if out then return out end
end

if budget > 0 then
    local claimed = redis.call('XAUTOCLAIM', stream, group, consumer, lease_ms, '0-0', 'COUNT', 1)[2][1]
    if claimed then
        local out = taken(claimed[1], claimed)
        if out then return out end
    end
end
return false
"""
# (the image keys are not declared in KEYS: fine on one Redis, not on a Redis Cluster)


def _leased(reply: Any) -> LeasedQuery | None:
    """The lease script's reply: nothing, or {entry id, fields, ms left or nil[, goal, left, right]}."""
    if not reply:
        return None
    entry_id, fields, left_ms, *pngs = reply
    fields = dict(zip(fields[::2], fields[1::2], strict=True))
    images = {which.value: png for which, png in zip(ImageKind, pngs, strict=False) if png is not None}
    return LeasedQuery(entry_id.decode(), QueryCreate.model_validate_json(fields[b"query"]), images,
                       None if left_ms is None else left_ms / 1000)


# Acking label events, then trimming the label stream below what every consumer group still needs,
# in one round trip (the trainer's ack, never a request of the server). A group needs its first
# pending entry (delivered, not acked: the trainer reads it again after a restart) or, with nothing
# pending, the one after its last delivered id; XTRIM MINID keeps every entry from the smallest of
# those on. A stream no group reads yet is kept whole: a reader's group starts at its first entry.
# A failed trim (pcall) leaves the stream as it was and never fails the ack; it is tried again at
# the next one. ARGV: group, entry ids. The reply: entries trimmed, -1 when the trim failed.
_ACK_SCRIPT = """
local stream, group = KEYS[1], ARGV[1]
for i = 2, #ARGV, 1000 do
    redis.call('XACK', stream, group, unpack(ARGV, i, math.min(i + 999, #ARGV)))
end
local function trim()
    local floor, floor_ms, floor_seq
    for _, info in ipairs(redis.call('XINFO', 'GROUPS', stream)) do
        local fields = {}
        for i = 1, #info, 2 do fields[info[i]] = info[i + 1] end
        local first, next_one = fields['last-delivered-id'], 1  -- nothing pending: the id after it
        if fields['pending'] > 0 then first, next_one = redis.call('XPENDING', stream, fields['name'])[2], 0 end
        local ms, seq = string.match(first, '^(%d+)-(%d+)$')
        seq = tonumber(seq) + next_one
        if not floor or tonumber(ms) < floor_ms or (tonumber(ms) == floor_ms and seq < floor_seq) then
            floor, floor_ms, floor_seq = string.format('%s-%d', ms, seq), tonumber(ms), seq
        end
    end
    if not floor then return 0 end
    return redis.call('XTRIM', stream, 'MINID', floor)
end
if redis.call('EXISTS', stream) == 0 then return 0 end
local ok, trimmed = pcall(trim)
if ok then return trimmed end
return -1
"""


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
        self._ack = self.redis.register_script(_ACK_SCRIPT)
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

    def publish_reliability(self, experiment: str, estimates: Mapping[str, float]) -> None:
        if estimates:
            self.redis.hset(keys.reliability_hash(self.prefix, experiment),
                            mapping={a: repr(float(e)) for a, e in estimates.items()})

    def reliability(self, experiment: str) -> dict[str, float]:
        raw = self.redis.hgetall(keys.reliability_hash(self.prefix, experiment))
        return {k.decode(): float(v) for k, v in raw.items()}

    def publish_query(self, query: QueryCreate, images: Mapping[str, bytes]) -> None:
        stream = keys.query_stream(self.prefix, query.experiment)
        self._group(stream, keys.QUERY_GROUP)
        pipe = self.redis.pipeline(transaction=True)
        ttl = max(1, int(self.image_ttl_seconds))
        for which, png in images.items():
            pipe.set(keys.image_key(self.prefix, query.query_id, which), png, ex=ttl)
        # the PNGs it is published with: once one of them has expired, the lease script drops the query
        pipe.xadd(stream, {"query": query.model_dump_json(), "images": " ".join(images)})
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

    async def lease_query(self, experiment: str, consumer: str, *, images: bool = False,
                          answered: str | None = None) -> LeasedQuery | None:
        stream = keys.query_stream(self.prefix, experiment)
        script_keys = [stream, keys.lease_expiries(self.prefix, experiment)]
        _, script = self._loop_client()
        known = (stream, keys.QUERY_GROUP) in self._groups  # else the script creates the group first
        try:
            reply = await script(keys=script_keys, args=self._lease_args(consumer, images, answered,
                                                                         make_group=not known))
        except redis.ResponseError as exc:  # Redis lost the group (restart, flush): recreate it once
            if "NOGROUP" not in str(exc):
                raise
            reply = await script(keys=script_keys, args=self._lease_args(consumer, images, answered, make_group=True))
        self._groups.add((stream, keys.QUERY_GROUP))
        return _leased(reply)

    def _lease_args(self, consumer: str, images: bool, answered: str | None, *, make_group: bool) -> list[str | int]:
        return [keys.QUERY_GROUP, consumer, int(self.lease_seconds * 1000), int(make_group), answered or "",
                keys.image_key_head(self.prefix), int(images)]

    def complete_query(self, experiment: str, entry_id: str) -> None:
        pipe = self.redis.pipeline(transaction=True)
        self._complete(pipe, experiment, entry_id)
        pipe.execute()

    def _complete(self, pipe: Any, experiment: str, entry_id: str) -> int:
        """Queue the completion on a MULTI/EXEC pipeline: acknowledged in the group, deleted from
        the stream and from the lease expiries, atomically. Returns how many commands it queued."""
        stream = keys.query_stream(self.prefix, experiment)
        pipe.xack(stream, keys.QUERY_GROUP, entry_id)
        pipe.xdel(stream, entry_id)
        pipe.zrem(keys.lease_expiries(self.prefix, experiment), entry_id)
        return 3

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
        completions = []
        for d in deliveries:
            completions.append(self._complete(pipe, d.experiment, d.entry_id) if d.entry_id else 0)
            pipe.xadd(keys.label_stream(self.prefix, d.experiment), {"label": d.label.model_dump_json()})
        results = iter(pipe.execute(raise_on_error=False))
        published = []
        for commands in completions:
            for _ in range(commands):
                next(results)  # a failed completion only means the query is offered again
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
            self._ack(keys=[keys.label_stream(self.prefix, experiment)], args=[keys.LABEL_GROUP, *entry_ids])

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
    published: dict[str, tuple[str, ...]] = field(default_factory=dict)  # entry -> the PNGs it came with


@dataclass
class _LabelLog:
    entries: list[tuple[str, LabelPublic]] = field(default_factory=list)  # from the first one not acked on
    delivered: dict[str, str] = field(default_factory=dict)  # entry -> consumer, until trimmed
    acked: set[str] = field(default_factory=set)  # acked, behind an entry not acked yet (trimmed with it)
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
        self._reliability: dict[str, dict[str, float]] = {}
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

    def publish_reliability(self, experiment: str, estimates: Mapping[str, float]) -> None:
        with self._lock:
            self._reliability.setdefault(experiment, {}).update({a: float(e) for a, e in estimates.items()})

    def reliability(self, experiment: str) -> dict[str, float]:
        with self._lock:
            return dict(self._reliability.get(experiment, {}))

    def publish_query(self, query: QueryCreate, images: Mapping[str, bytes]) -> None:
        expires = time.monotonic() + self.image_ttl_seconds
        with self._lock:
            for which, png in images.items():
                self._images[keys.image_key("mem", query.query_id, which)] = (png, expires)
            pool = self._pools.setdefault(query.experiment, _Pool())
            entry_id = self._next_id()
            pool.entries[entry_id] = query
            pool.published[entry_id] = tuple(images)

    async def lease_query(self, experiment: str, consumer: str, *, images: bool = False,
                          answered: str | None = None) -> LeasedQuery | None:
        # in memory, under a lock held for microseconds: no need to leave the event loop
        now = time.monotonic()
        with self._lock:
            pool = self._pools.get(experiment)
            if pool is None:
                return None
            if answered is not None:
                self._drop(pool, answered)
            mine = next((e for e, (holder, expires) in pool.leases.items() if holder == consumer and expires > now),
                        None)
            if mine is not None:  # the consumer's open lease: the same query again, the lease as it was
                if self._alive(pool, mine):
                    return self._leased(pool, mine, images, lease_left=pool.leases[mine][1] - now)
                self._drop(pool, mine)
            for entry_id in list(pool.entries):
                lease = pool.leases.get(entry_id)
                if lease is None or lease[1] <= now:
                    if not self._alive(pool, entry_id):
                        self._drop(pool, entry_id)
                        continue
                    pool.leases[entry_id] = (consumer, now + self.lease_seconds)
                    return self._leased(pool, entry_id, images)
        return None

    def _alive(self, pool: _Pool, entry_id: str) -> bool:
        """Whether every PNG the entry was published with is still stored."""
        query_id = pool.entries[entry_id].query_id
        return all(self._stored(query_id, which) is not None for which in pool.published.get(entry_id, ()))

    def _leased(self, pool: _Pool, entry_id: str, images: bool, *, lease_left: float | None = None) -> LeasedQuery:
        query = pool.entries[entry_id]
        return LeasedQuery(entry_id, query, self._stored_images(query.query_id) if images else {}, lease_left)

    def complete_query(self, experiment: str, entry_id: str) -> None:
        with self._lock:
            pool = self._pools.get(experiment)
            if pool is not None:
                self._drop(pool, entry_id)

    @staticmethod
    def _drop(pool: _Pool, entry_id: str) -> None:
        pool.entries.pop(entry_id, None)
        pool.leases.pop(entry_id, None)
        pool.published.pop(entry_id, None)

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
            log = self._labels.setdefault(experiment, _LabelLog())
            log.acked.update(i for i in entry_ids if i in log.delivered)
            done = 0  # the delivered and acked entries at the front leave the log (Redis trims them)
            while done < log.cursor and log.entries[done][0] in log.acked:
                done += 1
            for entry_id, _ in log.entries[:done]:
                log.acked.discard(entry_id)
                log.delivered.pop(entry_id, None)
            del log.entries[:done]
            log.cursor -= done

    def queue_depth(self, experiment: str) -> int:
        with self._lock:
            pool = self._pools.get(experiment)
            return 0 if pool is None else len(pool.entries)

    def ping(self) -> bool:
        return True
