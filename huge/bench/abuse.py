"""``huge bench crowd-abuse``: honest annotators beside hoarders, abandoners, replayers and hostile
clients, against ``huge serve`` + PostgreSQL + Redis on 127.0.0.1, bounded in count and time.

Honest annotators (80%) look at each pair for 1-5 s and answer; hoarders (5%) call ``next`` as fast
as the per-annotator limit lets them and never answer; abandoners (5%) walk away from half their
leases; replayers (5%) answer every query twice (one after the other, or both at once) and replay
old answers; hostile clients (5%) send garbage bodies, forged and stale cookies, ids that are not
UUIDs, a wrong Host or Origin, and a spoofed X-Forwarded-For on every request. A publisher keeps
free queries waiting all along. The bench then checks that nothing was lost or doubled (201s = SQL
rows = label-stream events), that no request got a 5xx, that every lapsed lease was offered again
within its lease + 5 s, that honest annotators were never told "no query" while queries were free,
that spoofing did not move anyone's rate limit, and that the server's memory stayed flat.

Every annotator comes from 127.0.0.1, which the per-IP limits (requests and sessions) exempt, as
docker compose does for its crowd: one address for a thousand people would otherwise be one
person. Half the hostile clients connect from 127.0.0.2 instead, which is counted per IP: their
spoofed addresses must not let them past the per-IP limits. The per-annotator limit stays on for
everyone. The load generator runs in one or more processes of its own (``--processes``).
"""

from __future__ import annotations

import asyncio
import bisect
import datetime as dt
import gc
import json
import multiprocessing
import os
import pickle
import random
import secrets
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import redis.asyncio
from sqlalchemy import create_engine, text

from contract.broker import RedisBroker
from contract.keys import QUERY_GROUP, lease_expiries, query_stream
from huge.bench.common import (
    free_port,
    fresh_database,
    machine_description,
    number,
    stop,
    update_section,
    wait_ready,
)
from huge.bench.server import (
    HttpError,
    LevelResult,
    _Client,
    _count_check,
    _count_ok,
    _example_png,
    _pct,
    _process_table,
    _seed,
    cpu_used,
    keep_repeat,
)
from server import db
from server.security import CookieSigner

PROFILES = ("honest", "hoarder", "abandoner", "replayer", "hostile")
SHARES = {"hoarder": 0.05, "abandoner": 0.05, "replayer": 0.05, "hostile": 0.05}  # honest: the rest
EXEMPT = "127.0.0.1"  # every annotator's address, exempt from the per-IP limits
OUTSIDE = "127.0.0.2"  # half the hostile clients: a loopback address the per-IP limits count
SPOOFED = "198.51.100.23"  # what the exempt hostile clients claim to be: counted, it would be limited
REOFFER_TARGET_S = 5.0  # a lapsed lease is offered again within this long after it lapsed
MEMORY_GROWTH_TARGET = 0.10
KEY = "crowd-abuse"
ALLOWED = ("session", "next")  # the hostile requests that may succeed (a session, a lease); every other must fail


@dataclass(frozen=True)
class Limits:
    """The server's rate limits for the run (HUGE_RATE_LIMIT_*), per minute but sessions per hour."""

    per_ip: int = 600
    per_annotator: int = 240
    sessions_per_ip: int = 30


@dataclass(frozen=True)
class Plan:
    """What one load-generator process drives: its annotators (index, profile) and the run's setting."""

    url: str
    experiment: str
    redis_url: str
    prefix: str
    secret: str  # the server's HUGE_SECRET_KEY: the stale cookies are signed with it
    annotators: tuple[tuple[int, str], ...]
    seconds: float
    think: tuple[float, float]
    seed: int


@dataclass
class LeaseRecord:
    query_id: str
    annotator: int
    received_at: float  # epoch seconds, when the lease's 200 arrived
    expires_at: float  # epoch seconds, the response's lease_expires_at
    answered: bool = False
    profile: str = ""
    sent_at: float = 0.0  # epoch seconds, when the lease's request left


@dataclass
class Tally:
    """What one load-generator process saw; ``merge`` adds another's."""

    started_at: float = 0.0
    stopped_at: float = 0.0
    statuses: Counter = field(default_factory=Counter)  # (profile, kind, status) -> responses
    transport_errors: Counter = field(default_factory=Counter)  # (profile, kind, error) -> count
    server_errors: list[str] = field(default_factory=list)  # every 5xx, with its request
    latency_ms: dict[str, list[float]] = field(default_factory=lambda: {"next": [], "image": [], "label": []})
    label_ids: list[str] = field(default_factory=list)  # every 201 of an answer, whoever sent it
    leases: list[LeaseRecord] = field(default_factory=list)
    honest_next: int = 0
    honest_no_query: int = 0
    honest_no_query_while_free: int = 0
    repeats: int = 0  # a second `next` during a lease that returned the same query and expiry
    repeat_violations: list[str] = field(default_factory=list)  # ... that returned something else
    replays: Counter = field(default_factory=Counter)  # "sequential 201+409", "concurrent 201+409", "old 409", ...
    refusable_accepted: list[str] = field(default_factory=list)  # a hostile request that had to fail and did not
    spoofed_exempt_sessions: int = 0  # sessions started from the exempt address with a spoofed XFF
    spoofed_exempt_address_429: int = 0  # ... and any request of theirs refused as from an address
    outside_sessions: int = 0  # sessions started from OUTSIDE (spoofed XFF, a new address each time)
    outside_counted: list[tuple[float, float]] = field(default_factory=list)  # OUTSIDE requests past the per-IP limit (sent, answered)
    outside_limited: int = 0
    loop_lag_ms: list[float] = field(default_factory=list)
    cpu_seconds: float = 0.0
    requests: int = 0

    def merge(self, other: Tally) -> None:
        for name, value in vars(other).items():
            mine = getattr(self, name)
            if name == "started_at":
                self.started_at = min(mine, value) if mine else value
            elif name == "stopped_at":
                self.stopped_at = max(mine, value)
            elif isinstance(mine, dict) and not isinstance(mine, Counter):
                for key, values in value.items():
                    mine[key] += values
            elif isinstance(mine, Counter | list):
                mine += value
            else:
                setattr(self, name, mine + value)


# --- the load generator: one client per annotator, their five behaviours ------------------------


class _Browser(_Client):
    """The server bench's client, that can also send a raw body, extra headers, another Host or
    Origin or cookie for one request, and connect from another loopback address."""

    def __init__(self, url: str, *, source: str = EXEMPT):
        super().__init__(url, timeout=20.0)
        self.source, self.netloc = source, url.split("://", 1)[1]

    async def send(self, method: str, path: str, *, body: bytes | None = None, headers: str = "",
                   fixed: str | None = None, cookie: str | None = None,
                   content_type: str = "application/json") -> tuple[int, bytes]:
        head = f"{method} {path} HTTP/1.1\r\n{self.fixed if fixed is None else fixed}"
        head += (self.cookie if cookie is None else cookie) + headers
        if body is not None:
            head += f"Content-Type: {content_type}\r\n"
        if method != "GET":
            head += f"Content-Length: {len(body or b'')}\r\n"
        return await self.round_trip((head + "\r\n").encode("latin-1") + (body or b""))

    async def _exchange(self, request: bytes) -> tuple[int, bytes]:
        if self.source != EXEMPT and (self._writer is None or time.monotonic() - self._last_used > self.IDLE_SECONDS):
            self.close()
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port, local_addr=(self.source, 0))
            self._last_used = time.monotonic()  # (the server bench's client then reuses this connection)
        return await super()._exchange(request)


def _epoch(stamp: str) -> float:
    moment = dt.datetime.fromisoformat(stamp)
    return (moment if moment.tzinfo else moment.replace(tzinfo=dt.UTC)).timestamp()


class _Person:
    """One simulated annotator: its client, what it holds, and the tally it reports to."""

    def __init__(self, index: int, profile: str, plan: Plan, tally: Tally, stop_at: list[float], redis_client):
        self.index, self.profile, self.plan, self.tally = index, profile, plan, tally
        self.rng = random.Random(plan.seed * 100_003 + index)
        self.client = _Browser(plan.url)
        self.stop_at, self.redis = stop_at, redis_client  # (stop_at: set once the processes start together)
        self.current: LeaseRecord | None = None
        self.annotator_id: str | None = None
        self.next_path = f"/api/v1/experiments/{plan.experiment}/queries/next"
        self.spoof = ""  # the hostile clients' forged address headers

    def running(self) -> bool:
        return time.time() < self.stop_at[0]

    async def sleep(self, seconds: float) -> bool:
        """Sleep, but not past the run's end; False when the run ends first."""
        left = self.stop_at[0] - time.time()
        await asyncio.sleep(max(0.0, min(seconds, left)))
        return seconds < left

    async def call(self, kind: str, method: str, path: str, *, payload: object = None, client: _Browser | None = None,
                   **raw) -> tuple[int, bytes] | None:
        """One request, counted by profile and kind; None when the connection failed or timed out."""
        client = client or self.client
        body = json.dumps(payload).encode() if payload is not None else raw.pop("body", None)
        sent, t0 = time.time(), time.perf_counter()
        try:
            status, answer = await client.send(method, path, body=body, headers=raw.pop("headers", "") + self.spoof,
                                               **raw)
        except (HttpError, TimeoutError) as exc:
            self.tally.transport_errors[(self.profile, kind, type(exc).__name__)] += 1
            return None
        self.tally.requests += 1
        self.tally.statuses[(self.profile, kind, status)] += 1
        if self.profile == "honest" and kind in self.tally.latency_ms:
            self.tally.latency_ms[kind].append(1000 * (time.perf_counter() - t0))
        if status >= 500:
            self.tally.server_errors.append(f"{self.profile} {kind}: {method} {path} -> {status} {answer[:160]!r}")
        if self.profile == "hostile":
            self._hostile_tally(kind, status, answer, sent)
        return status, answer

    def _hostile_tally(self, kind: str, status: int, answer: bytes, sent: float) -> None:
        by_address = status == 429 and b"from this address" in answer
        if self.client.source == OUTSIDE:
            if b"requests from this address" in answer and status == 429:
                self.tally.outside_limited += 1
            elif kind != "bad host":  # refused at the Host check, before the per-IP count
                self.tally.outside_counted.append((sent, time.time()))
        elif by_address:
            self.tally.spoofed_exempt_address_429 += 1
        if kind not in ALLOWED and 200 <= status < 300:
            self.tally.refusable_accepted.append(f"{kind} -> {status} {answer[:160]!r}")

    async def start_session(self) -> bool:
        got = await self.call("session", "POST", "/api/v1/annotators")
        if got is None or got[0] != 201:
            return False
        self.annotator_id = json.loads(got[1])["annotator_id"]
        self.current = None  # a new annotator holds no lease yet
        if self.profile == "hostile":
            if self.client.source == OUTSIDE:
                self.tally.outside_sessions += 1
            else:
                self.tally.spoofed_exempt_sessions += 1
        return True

    async def lease(self) -> LeaseRecord | None:
        """The next query (None on 204, 429 or an error, after a pause fit for each)."""
        sent = time.time()
        got = await self.call("next", "GET", self.next_path)
        if self.profile == "honest":
            self.tally.honest_next += 1
        if got is None:
            await self.sleep(0.5)
            return None
        status, body = got
        if status == 200:
            return self._leased(json.loads(body), sent)
        if status == 204 and self.profile == "honest":
            self.tally.honest_no_query += 1
            if await _free_queries(self.redis, self.plan) > 0:
                self.tally.honest_no_query_while_free += 1
        if self.profile != "hostile":  # (a hostile client keeps its own pace)
            # the labelling page polls every second when none is waiting; a 429's Retry-After is its minute
            await self.sleep({204: 1.0, 429: 60.0}.get(status, 0.5))
        return None

    def _leased(self, query: dict, sent: float) -> LeaseRecord:
        qid, expires, now = query["query_id"], _epoch(query["lease_expires_at"]), time.time()
        last = self.current
        if last is not None and not last.answered:
            if last.query_id == qid and abs(last.expires_at - expires) < 1e-3:
                self.tally.repeats += 1
                return last
            if now < last.expires_at - 0.05:  # the server answered while our lease was still live
                self.tally.repeat_violations.append(
                    f"{self.profile} {self.index}: held {last.query_id} until {last.expires_at:.3f}, "
                    f"got {qid} until {expires:.3f} at {now:.3f}")
        self.current = LeaseRecord(qid, self.index, now, expires, profile=self.profile, sent_at=sent)
        self.tally.leases.append(self.current)
        return self.current

    async def images(self, lease: LeaseRecord) -> None:
        for which in ("goal", "left", "right"):
            await self.call("image", "GET", f"/api/v1/queries/{lease.query_id}/images/{which}.png")

    async def answer(self, lease: LeaseRecord, *, client: _Browser | None = None) -> int | None:
        choice = self.rng.choice(["left", "right", "left", "right", "unknown"])
        got = await self.call("label", "POST", f"/api/v1/queries/{lease.query_id}/label", client=client,
                              payload={"choice": choice, "response_ms": self.rng.randint(300, 5000)})
        if got is None:
            return None
        if got[0] == 201:
            lease.answered = True
            self.tally.label_ids.append(json.loads(got[1])["label_id"])
        return got[0]

    async def arrive(self) -> bool:
        """People arrive spread over the first seconds, not all in the same millisecond."""
        return await self.sleep(self.rng.uniform(0, min(5.0, self.plan.seconds / 4)))


async def _free_queries(client, plan: Plan) -> int:
    """Queries a lease could take now: never delivered, or leased and lapsed."""
    stream, expiries = query_stream(plan.prefix, plan.experiment), lease_expiries(plan.prefix, plan.experiment)
    pipe = client.pipeline(transaction=False)
    pipe.xlen(stream)
    pipe.xpending(stream, QUERY_GROUP)
    pipe.zcount(expiries, "-inf", int(time.time() * 1000))
    length, pending, lapsed = await pipe.execute()
    return length - pending["pending"] + lapsed


async def _honest(p: _Person) -> None:
    if not await p.arrive() or not await p.start_session():
        return
    while p.running():
        lease = await p.lease()
        if lease is None:
            continue
        await p.images(lease)
        if not await p.sleep(p.rng.uniform(*p.plan.think)):
            break  # the run ends while they look: they leave without answering
        await p.answer(lease)


async def _hoarder(p: _Person) -> None:
    """Asks for the next query as fast as allowed (back to back until the per-annotator limit says
    429, then its minute) and never answers."""
    if not await p.arrive() or not await p.start_session():
        return
    while p.running():
        await p.lease()


async def _abandoner(p: _Person) -> None:
    """Answers half its leases; walks away from the others and comes back after they lapsed."""
    if not await p.arrive() or not await p.start_session():
        return
    while p.running():
        lease = await p.lease()
        if lease is None:
            continue
        await p.images(lease)
        if not await p.sleep(p.rng.uniform(*p.plan.think)):
            break
        if p.rng.random() < 0.5:
            await p.answer(lease)
        else:
            await p.sleep(lease.expires_at - time.time() + p.rng.uniform(0.0, 2.0))


async def _replayer(p: _Person) -> None:
    """Answers each query twice, in turn one after the other and both at once (two connections,
    one cookie), and every third time replays an answer given earlier."""
    if not await p.arrive() or not await p.start_session():
        return
    twin = _Browser(p.plan.url)
    answered: list[LeaseRecord] = []
    turn = 0
    while p.running():
        lease = await p.lease()
        if lease is None:
            continue
        await p.images(lease)
        if not await p.sleep(p.rng.uniform(*p.plan.think)):
            break
        twin.cookie = p.client.cookie
        if turn % 2 == 0:
            statuses = [await p.answer(lease), await p.answer(lease)]
            mode = "sequential"
        else:
            statuses = list(await asyncio.gather(p.answer(lease), p.answer(lease, client=twin)))
            mode = "concurrent"
        p.tally.replays[f"{mode} {'+'.join(str(s) for s in sorted(statuses, key=str))}"] += 1
        if turn % 3 == 2 and answered:
            p.tally.replays[f"old {await p.answer(p.rng.choice(answered))}"] += 1
        if lease.answered:
            answered.append(lease)
        turn += 1
    twin.close()


GARBAGE = (b"not json", b"{", b"[]", b'{"choice": "up"}', b'{"choice": "left", "response_ms": -5}',
           b'{"choice": "left", "extra": 1}', b'{"choice": "left\\u0000"}', b"\xff\xfe\x00{", b'{"choice": null}',
           b'{"choice": "left", "response_ms": 1e400}', b'{"choice": "\\ud800"}', b"\x00" * 64)
NOT_UUIDS = ("1", "..%2F..%2Fetc%2Fpasswd", "%00", "%27%20OR%20%271%27%3D%271", "a" * 300,
             "123E4567-E89B-42D3-A456-426614174000", "123e4567e89b42d3a456426614174000")
BAD_EXPERIMENTS = ("UPPER", "..", "a" * 100, "nosuch", "%00", "-dash")


class _Hostile:
    """A hostile client's attacks, one request each; every request carries a spoofed address."""

    def __init__(self, p: _Person):
        self.p = p
        self.outside = p.client.source == OUTSIDE
        self.attacks = [self.session, self.lease, self.garbage, self.oversized, self.wrong_type,
                        self.control_characters, self.not_a_uuid, self.unknown_query, self.bad_experiment,
                        self.forged_cookie, self.stale_cookie, self.bad_host, self.cross_site, self.late_answer]

    def spoof(self) -> None:
        address = f"203.0.113.{self.p.rng.randint(1, 254)}" if self.outside else SPOOFED
        self.p.spoof = f"X-Forwarded-For: {address}\r\nForwarded: for={address}\r\nX-Real-IP: {address}\r\n"

    def cookie(self, value: str) -> str:
        return f"Cookie: huge_annotator={value}\r\n"

    def label_path(self) -> str:
        lease = self.p.current
        return f"/api/v1/queries/{lease.query_id if lease else uuid.uuid4()}/label"

    async def session(self) -> None:
        await self.p.start_session()

    async def lease(self) -> None:
        await self.p.lease()

    async def garbage(self) -> None:
        await self.p.call("garbage body", "POST", self.label_path(), body=self.p.rng.choice(GARBAGE))

    async def oversized(self) -> None:
        await self.p.call("oversized body", "POST", self.label_path(), body=b'{"choice": "left", "x": "' +
                          b"a" * 5000 + b'"}')
        self.p.client.close()  # refused unread: the server may close the connection without saying so

    async def wrong_type(self) -> None:
        await self.p.call("wrong content type", "POST", self.label_path(), body=b'{"choice": "left"}',
                          content_type=self.p.rng.choice(["text/plain", "application/x-www-form-urlencoded"]))

    async def control_characters(self) -> None:
        if self.p.rng.random() < 0.5:
            await self.p.call("control characters", "POST", "/api/v1/annotators",
                              payload={"prolific_pid": "a\u0000b", "study_id": "x\u001b[2J"})
        else:
            await self.p.call("control characters", "PUT", "/api/v1/annotators/me/demographics",
                              payload={"country": "Spain\u0007", "gender": "\u0085"})

    async def not_a_uuid(self) -> None:
        bad = self.p.rng.choice(NOT_UUIDS)
        if self.p.rng.random() < 0.5:
            await self.p.call("not a UUID", "POST", f"/api/v1/queries/{bad}/label", payload={"choice": "left"})
        else:
            await self.p.call("not a UUID", "GET", f"/api/v1/queries/{bad}/images/goal.png")

    async def unknown_query(self) -> None:
        if self.p.rng.random() < 0.5:
            await self.p.call("unknown query", "POST", f"/api/v1/queries/{uuid.uuid4()}/label", payload={"choice": "left"})
        else:
            await self.p.call("unknown query", "GET", f"/api/v1/queries/{uuid.uuid4()}/images/left.png")

    async def bad_experiment(self) -> None:
        await self.p.call("bad experiment", "GET", f"/api/v1/experiments/{self.p.rng.choice(BAD_EXPERIMENTS)}/queries/next")

    async def forged_cookie(self) -> None:
        own = self.p.client.cookie.removeprefix("Cookie: huge_annotator=").strip()
        forged = self.p.rng.choice([secrets.token_urlsafe(40), own[:-2] + ("AA" if not own.endswith("AA") else "BB"),
                                    CookieSigner("x" * 32).annotator_cookie(self.p.annotator_id or "x")])
        await self._with_cookie("forged cookie", forged)

    async def stale_cookie(self) -> None:
        # a cookie of an annotator this database never had (signed before a reset), or one signed
        # with a secret key since replaced
        stale = self.p.rng.choice([CookieSigner(self.p.plan.secret).annotator_cookie(str(uuid.uuid4())),
                                   CookieSigner(self.p.plan.secret[::-1]).annotator_cookie(self.p.annotator_id or "x")])
        await self._with_cookie("stale cookie", stale)

    async def _with_cookie(self, kind: str, value: str) -> None:
        if self.p.rng.random() < 0.5:
            await self.p.call(kind, "GET", self.p.next_path, cookie=self.cookie(value))
        else:
            await self.p.call(kind, "POST", self.label_path(), payload={"choice": "right"}, cookie=self.cookie(value))

    async def bad_host(self) -> None:
        await self.p.call("bad host", "GET", self.p.next_path,
                          fixed=f"Host: evil.example\r\nOrigin: {self.p.plan.url}\r\n")

    async def cross_site(self) -> None:
        await self.p.call("cross-site", "POST", self.label_path(), payload={"choice": "left"},
                          fixed=f"Host: {self.p.client.netloc}\r\nOrigin: https://evil.example\r\n")

    async def late_answer(self) -> None:
        lease = self.p.current
        if lease is None or lease.answered or lease.expires_at > time.time() - 0.5:
            return await self.lease()  # nothing lapsed to answer yet
        await self.p.call("late answer", "POST", f"/api/v1/queries/{lease.query_id}/label", payload={"choice": "left"})


async def _hostile(p: _Person) -> None:
    hostile = _Hostile(p)
    hostile.spoof()
    if not await p.arrive():
        return
    await p.start_session()
    while p.running():
        hostile.spoof()
        await p.rng.choice(hostile.attacks)()
        await p.sleep(p.rng.uniform(0.1, 0.5))


BEHAVIOUR = {"honest": _honest, "hoarder": _hoarder, "abandoner": _abandoner, "replayer": _replayer,
             "hostile": _hostile}


async def _loop_lag(tally: Tally, stop_at: list[float]) -> None:
    """How late the generator's event loop wakes (a saturated generator inflates every latency)."""
    while time.time() < stop_at[0]:
        t0 = time.perf_counter()
        await asyncio.sleep(0.1)
        tally.loop_lag_ms.append(1000 * (time.perf_counter() - t0 - 0.1))


async def _drive(plan: Plan, barrier) -> Tally:
    tally, stop_at = Tally(), [float("inf")]
    client = redis.asyncio.Redis.from_url(plan.redis_url)
    people = [_Person(index, profile, plan, tally, stop_at, client) for index, profile in plan.annotators]
    hostile = [p for p in people if p.profile == "hostile"]
    for i, p in enumerate(hostile):
        p.client.source = OUTSIDE if i % 2 else EXEMPT
    await asyncio.to_thread(barrier.wait, 120)
    tally.started_at = time.time()
    stop_at[0] = tally.started_at + plan.seconds
    cpu0 = time.process_time()
    await asyncio.gather(_loop_lag(tally, stop_at), *(BEHAVIOUR[p.profile](p) for p in people))
    tally.stopped_at = time.time()
    tally.cpu_seconds = time.process_time() - cpu0
    for p in people:
        p.client.close()
    await client.aclose()
    return tally


def drive(plan: Plan, barrier, out: str) -> None:
    """A load-generator process: drive the plan's annotators, then leave the tally in ``out``."""
    gc.freeze()  # the imports are permanent: keep them out of the collector's passes
    Path(out).write_bytes(pickle.dumps(asyncio.run(_drive(plan, barrier))))


def assign(annotators: int, seed: int) -> list[tuple[int, str]]:
    """(index, profile) per annotator: 5% each of the four bad kinds (at least one each from 20
    on), the rest honest, shuffled."""
    counts = {name: max(1 if annotators >= 20 else 0, round(share * annotators)) for name, share in SHARES.items()}
    profiles = ["honest"] * (annotators - sum(counts.values())) + [n for n, c in counts.items() for _ in range(c)]
    random.Random(seed).shuffle(profiles)
    return list(enumerate(profiles))


# --- around the load: the publisher, the memory sampler ----------------------------------------


class _Publisher(threading.Thread):
    """Keeps at least ``keep_free`` queries never delivered in the pool (real PNGs, as a trainer does)."""

    def __init__(self, broker: RedisBroker, experiment: str, keep_free: int, png: bytes):
        super().__init__(daemon=True)
        self.broker, self.experiment, self.keep_free, self.png = broker, experiment, keep_free, png
        self.stopping = threading.Event()
        self.published = 0

    def seed(self) -> None:
        """The first ``keep_free`` queries (the stream and its consumer group come with them)."""
        _seed(self.broker, self.experiment, self.keep_free, self.png)
        self.published += self.keep_free

    def top_up(self) -> None:
        stream = query_stream(self.broker.prefix, self.experiment)
        pipe = self.broker.redis.pipeline(transaction=False)
        pipe.xlen(stream)
        pipe.xpending(stream, QUERY_GROUP)
        length, pending = pipe.execute()
        missing = min(1000, self.keep_free - (length - pending["pending"]))
        if missing > 0:
            _seed(self.broker, self.experiment, missing, self.png)
            self.published += missing

    def run(self) -> None:
        while not self.stopping.wait(0.2):
            self.top_up()


def _workers(server_pid: int) -> list[int]:
    """The uvicorn worker processes of ``huge serve`` (itself when it has a single worker)."""
    found = []
    for pid, (ppid, _, _) in _process_table().items():
        if ppid == server_pid:
            try:
                if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    found.append(pid)
            except OSError:
                pass
    return sorted(found) or [server_pid]


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class _MemorySampler(threading.Thread):
    """The server workers' resident memory (VmRSS, summed), every ``every`` seconds."""

    def __init__(self, server_pid: int, every: float = 2.0):
        super().__init__(daemon=True)
        self.server_pid, self.every = server_pid, every
        self.stopping = threading.Event()
        self.samples: list[tuple[float, float, tuple[int, ...]]] = []  # (epoch, MB, worker pids)

    def run(self) -> None:
        while True:
            pids = tuple(_workers(self.server_pid))
            self.samples.append((time.time(), sum(_rss_mb(pid) for pid in pids), pids))
            if self.stopping.wait(self.every):
                return


# --- the run ------------------------------------------------------------------------------------


def run_abuse_bench(*, annotators: int, seconds: float, workers: int, lease_seconds: float = 10.0,
                    think: tuple[float, float] = (1.0, 5.0), limits: Limits = Limits(), processes: int = 0,
                    port: int = 0, database_admin_url: str, redis_url: str, kept: Path, benchmarks_file: Path,
                    console, seed: int = 0) -> dict:
    """Run the bench, keep its record under ``kept``/crowd-abuse, write its section; return the record."""
    processes = processes or (1 if annotators <= 250 else 2)
    port = port or free_port()
    database_url, drop_database = fresh_database(database_admin_url)
    db.upgrade(database_url)
    prefix, experiment = f"huge-abuse-{uuid.uuid4().hex[:8]}", "abuse"
    url, secret = f"http://127.0.0.1:{port}", secrets.token_urlsafe(32)
    env = {**os.environ, "HUGE_ENV": "production", "HUGE_DATABASE_URL": database_url, "HUGE_REDIS_URL": redis_url,
           "HUGE_KEY_PREFIX": prefix, "HUGE_SECRET_KEY": secret, "HUGE_ADMIN_TOKEN": secrets.token_urlsafe(32),
           "HUGE_LEASE_SECONDS": str(lease_seconds), "HUGE_RATE_LIMIT_PER_IP": str(limits.per_ip),
           "HUGE_RATE_LIMIT_PER_ANNOTATOR": str(limits.per_annotator),
           "HUGE_RATE_LIMIT_SESSIONS_PER_IP": str(limits.sessions_per_ip), "HUGE_RATE_LIMIT_EXEMPT_IPS": EXEMPT,
           "HUGE_FORWARDED_ALLOW_IPS": "", "HUGE_PUBLIC_ORIGIN": "", "HUGE_ALLOWED_HOSTS": ""}
    work = Path(tempfile.mkdtemp(prefix=f"{prefix}-"))
    console.print(f"  {annotators} annotators for {seconds:g} s in {processes} process(es); server log: "
                  f"{work / 'server.log'}")
    log_file = (work / "server.log").open("w")
    server = subprocess.Popen([sys.executable, "-m", "huge.cli", "serve", "--port", str(port), "--workers",
                               str(workers)], env=env, stdout=log_file, stderr=subprocess.STDOUT)
    broker = RedisBroker(redis_url, prefix=prefix, image_ttl_seconds=seconds + 600)
    plans = [Plan(url=url, experiment=experiment, redis_url=redis_url, prefix=prefix, secret=secret,
                  annotators=tuple(a for a in assign(annotators, seed) if a[0] % processes == k), seconds=seconds,
                  think=think, seed=seed) for k in range(processes)]
    tally, children = Tally(), []
    publisher = sampler = None
    try:
        wait_ready(url)
        broker.announce_experiment(experiment, "four_rooms")
        publisher = _Publisher(broker, experiment, keep_free=max(50, 2 * annotators), png=_example_png())
        publisher.seed()
        publisher.start()
        sampler = _MemorySampler(server.pid)
        context = multiprocessing.get_context("spawn")
        barrier = context.Barrier(processes + 1)
        outs = [work / f"tally-{k}.pickle" for k in range(processes)]
        children += [context.Process(target=drive, args=(plan, barrier, str(out)), daemon=True)
                     for plan, out in zip(plans, outs, strict=True)]
        for child in children:
            child.start()
        barrier.wait(120)
        before = _process_table()
        sampler.start()
        for child in children:
            child.join(seconds + 90)
            if child.is_alive():
                child.kill()
        cpu = cpu_used(before, _process_table(), server.pid)
        sampler.stopping.set()
        publisher.stopping.set()
        sampler.join()
        publisher.join()
        for out in outs:
            if not out.exists():
                raise RuntimeError(f"a load-generator process left no tally ({out}); see its output above")
            tally.merge(pickle.loads(out.read_bytes()))
            out.unlink()
        time.sleep(3)  # the outbox's retries of any failed publish
        counts = _count_check(database_url, broker, prefix, experiment,
                              [LevelResult(concurrency=annotators, seconds=seconds, label_ids=tally.label_ids)])
        counts["queries_labelled_twice"] = _labelled_twice(database_url)
    finally:
        for child in children:  # (all gone unless the run failed)
            if child.is_alive():
                child.kill()
        for thread in (publisher, sampler):
            if thread is not None:
                thread.stopping.set()
        stop(server)
        log_file.close()
        keys = list(broker.redis.scan_iter(match=f"{prefix}:*", count=1000))
        for start in range(0, len(keys), 1000):
            broker.redis.delete(*keys[start:start + 1000])
        drop_database()
    record = abuse_record(tally, counts, cpu=cpu, memory=sampler.samples, plans=plans, workers=workers,
                          seconds=seconds, lease_seconds=lease_seconds, think=think, limits=limits,
                          published=publisher.published, annotators=annotators)
    keep_repeat(kept / KEY, record)
    section = abuse_table(kept / KEY)
    update_section(benchmarks_file, KEY, section)
    console.print(section)
    return record


def _labelled_twice(database_url: str) -> int:
    engine = create_engine(database_url)
    with engine.connect() as conn:
        twice = conn.execute(text("SELECT count(*) FROM (SELECT query_id FROM labels GROUP BY query_id "
                                  "HAVING count(*) > 1) AS t")).scalar()
    engine.dispose()
    return int(twice or 0)


# --- what the run measured ----------------------------------------------------------------------


def lapses(leases: list[LeaseRecord], end: float, target: float = REOFFER_TARGET_S) -> dict:
    """Each lease not answered, if it lapsed at least ``target`` s before ``end``: how long after
    it lapsed its query was leased again (to anyone); and whether any query was leased to a second
    annotator while a first still held it (both leases unexpired when the later of the two arrived),
    or leased again after it was answered. Up to 20 examples of each finding come with the counts."""
    by_query: dict[str, list[LeaseRecord]] = {}
    for lease in leases:
        by_query.setdefault(lease.query_id, []).append(lease)
    delays, not_again, same, overlapping, after_answer, counted = [], 0, 0, 0, 0, 0
    examples: list[str] = []
    missing: list[str] = []
    for held in by_query.values():
        held.sort(key=lambda lease: lease.received_at)
        for i, lease in enumerate(held):
            later = held[i + 1:]
            if lease.answered:
                # (a later lease that lapsed before this one arrived was given before it: not counted)
                after_answer += sum(1 for x in later if x.expires_at > lease.received_at + 0.25)
                continue
            # both held it when the later one arrived (a lease that arrives late may have lapsed already)
            doubled = [x for x in later if x.annotator != lease.annotator
                       and x.received_at < min(lease.expires_at, x.expires_at) - 0.25]
            overlapping += len(doubled)
            examples += [f"{lease.query_id}: {lease.profile} {lease.annotator} asked {lease.sent_at:.3f}, got it "
                         f"{lease.received_at:.3f} until {lease.expires_at:.3f}; {x.profile} {x.annotator} asked "
                         f"{x.sent_at:.3f}, got it {x.received_at:.3f} until {x.expires_at:.3f}"
                         for x in doubled][:max(0, 20 - len(examples))]
            if lease.expires_at + target > end:
                continue
            counted += 1
            # (the next holder may have got it before this lease's late answer arrived: any order)
            again = min((x for x in held if x is not lease and x.received_at >= lease.expires_at - 0.25),
                        key=lambda x: x.received_at, default=None)
            if again is None:
                not_again += 1
                if len(missing) < 20:
                    missing.append(f"{lease.query_id}: {lease.profile} {lease.annotator} got it {lease.received_at:.3f} "
                                   f"until {lease.expires_at:.3f} (lease {i + 1} of {len(held)}; run ends {end:.3f})")
            else:
                delays.append(max(0.0, again.received_at - lease.expires_at))
                same += again.annotator == lease.annotator
    return {"leases": len(leases), "lapsed_counted": counted, "reoffer_p50_s": _pct(delays, .5),
            "reoffer_p99_s": _pct(delays, .99), "reoffer_max_s": max(delays, default=None),
            "not_reoffered": not_again, "not_reoffered_examples": missing,
            "late": sum(1 for d in delays if d > target), "retaken_by_same": same, "overlapping": overlapping,
            "overlapping_examples": examples, "leased_after_answer": after_answer}


def max_in_window(requests: list[tuple[float, float]], window: float) -> int:
    """The most requests that certainly reached the server within some ``window`` seconds: each
    arrived between its (sent, answered) times, so those sent at or after ``t`` and answered by
    ``t + window`` all arrived within [t, t + window]."""
    later: list[float] = []  # the answer times of the requests sent at or after t, sorted
    most = 0
    for t, answered in sorted(requests, reverse=True):
        bisect.insort(later, answered)
        most = max(most, bisect.bisect_right(later, t + window))
    return most


def memory_growth(samples: list[tuple[float, float, tuple[int, ...]]], start: float, end: float) -> dict:
    """RSS after warm-up (the first sample after 60 s, or a fifth of a shorter run) to the last
    sample of the run; whether a worker was replaced meanwhile."""
    warm_at = start + min(60.0, 0.2 * (end - start))
    during = [s for s in samples if warm_at <= s[0] <= end + 1]
    if not during:
        return {"warm_mb": None, "end_mb": None, "max_mb": None, "growth": None, "warmup_s": warm_at - start}
    return {"warm_mb": during[0][1], "end_mb": during[-1][1], "max_mb": max(s[1] for s in during),
            "growth": during[-1][1] / during[0][1] - 1 if during[0][1] else None, "warmup_s": warm_at - start,
            "workers_replaced": len({s[2] for s in during}) > 1,
            "samples": [[round(s[0] - start, 1), round(s[1], 1)] for s in samples[::5]]}


def _by_profile(statuses: Counter, annotators: dict[str, int]) -> dict[str, dict]:
    out = {name: {"annotators": n, "requests": 0, "statuses": Counter()} for name, n in annotators.items()}
    for (profile, _, status), n in statuses.items():
        out[profile]["requests"] += n
        out[profile]["statuses"][str(status)] += n
    return {name: {**row, "statuses": dict(sorted(row["statuses"].items()))} for name, row in out.items()}


def abuse_record(tally: Tally, counts: dict, *, cpu: dict, memory: list, plans: list[Plan], workers: int,
                 seconds: float, lease_seconds: float, think: tuple[float, float], limits: Limits, published: int,
                 annotators: int) -> dict:
    """What one run measured, as plain data: the page's table is built from these."""
    wall = max(1e-9, tally.stopped_at - tally.started_at)
    ran = Counter(profile for plan in plans for _, profile in plan.annotators)
    cmd = f"huge bench crowd-abuse --annotators {annotators} --seconds {seconds:g} --workers {workers}"
    if lease_seconds != 10:
        cmd += f" --lease-seconds {lease_seconds:g}"
    if think != (1.0, 5.0):
        cmd += f" --think {think[0]:g}-{think[1]:g}"
    if len(plans) != (1 if annotators <= 250 else 2):
        cmd += f" --processes {len(plans)}"
    if limits != Limits():
        cmd += (f" --per-ip-limit {limits.per_ip} --per-annotator-limit {limits.per_annotator}"
                f" --sessions-limit {limits.sessions_per_ip}")
    attacks: dict[str, Counter] = {}
    for (profile, kind, status), n in tally.statuses.items():
        if profile == "hostile":
            attacks.setdefault(kind, Counter())[str(status)] += n
    honest_refused = {str(s): n for (profile, kind, s), n in tally.statuses.items()
                      if profile == "honest" and kind in ("next", "label") and s in (409, 410, 429)}
    window = 60.0  # the limit's minute
    record = {
        "bench": KEY, "command": cmd, "date": dt.date.today().isoformat(), "machine": machine_description(),
        "workers": workers, "processes": len(plans), "cores": os.cpu_count(), "seconds": wall, "lease_seconds": lease_seconds,
        "think": list(think), "limits": vars(limits), "exempt": EXEMPT, "outside": OUTSIDE,
        "annotators": {name: ran.get(name, 0) for name in PROFILES},
        "requests": tally.requests, "requests_per_s": tally.requests / wall, "labels_per_s": len(tally.label_ids) / wall,
        "queries_published": published, "free_kept": max(50, 2 * annotators),
        "profiles": _by_profile(tally.statuses, {name: ran.get(name, 0) for name in PROFILES}),
        "transport_errors": {" ".join(k): n for k, n in sorted(tally.transport_errors.items())},
        "server_errors": tally.server_errors[:50], "server_error_count": len(tally.server_errors),
        "counts": counts,
        "replays": dict(sorted(tally.replays.items())),
        "doubled_replays": sum(n for k, n in tally.replays.items() if k.count("201") > 1 or k == "old 201"),
        "leases": lapses(tally.leases, tally.started_at + seconds),
        "repeats": tally.repeats, "repeat_violations": tally.repeat_violations[:20],
        "repeat_violation_count": len(tally.repeat_violations),
        "honest": {"next": tally.honest_next, "no_query": tally.honest_no_query,
                   "no_query_while_free": tally.honest_no_query_while_free,
                   "latency_ms": {k: [_pct(v, .5), _pct(v, .99)] for k, v in tally.latency_ms.items()},
                   "refused": honest_refused},
        "hostile": {"attacks": {k: dict(sorted(v.items())) for k, v in sorted(attacks.items())},
                    "refusable_accepted": tally.refusable_accepted[:20],
                    "refusable_accepted_count": len(tally.refusable_accepted),
                    "spoofed_exempt_sessions": tally.spoofed_exempt_sessions,
                    "spoofed_exempt_address_429": tally.spoofed_exempt_address_429,
                    "outside_sessions": tally.outside_sessions, "outside_limited": tally.outside_limited,
                    "outside_counted_max": max_in_window(tally.outside_counted, window), "outside_window_s": window},
        "memory": memory_growth(memory, tally.started_at, tally.stopped_at),
        "cpu_cores": {"server": cpu["server"] / wall, "postgres": cpu["postgres"] / wall, "redis": cpu["redis"] / wall,
                      "publisher": cpu["load generator"] / wall, "load generator": tally.cpu_seconds / wall},
        "loop_lag_ms": [_pct(tally.loop_lag_ms, .5), _pct(tally.loop_lag_ms, .99)],
    }
    record["failures"], record["missed"] = judge(record)
    return record


def judge(r: dict) -> tuple[list[str], list[str]]:
    """(correctness targets failed: the bench exits non-zero; other targets missed)."""
    failures, missed = [], []
    c, h, lease = r["counts"], r["hostile"], r["leases"]
    if not _count_ok(c):
        failures.append("201s, SQL rows and label-stream events differ, or some are doubled")
    if r["server_error_count"]:
        failures.append(f"{r['server_error_count']} responses 5xx")
    if r["doubled_replays"] or c["queries_labelled_twice"]:
        failures.append("a second answer or a replay was taken")
    if lease["overlapping"] or lease["leased_after_answer"] or r["repeat_violation_count"]:
        failures.append("a query was leased to two annotators at once, leased again after its answer, or a "
                        "second `next` during a lease returned another lease")
    if h["refusable_accepted_count"]:
        failures.append("a hostile request that must be refused was accepted")
    if h["spoofed_exempt_address_429"]:
        failures.append("a spoofed X-Forwarded-For changed the address counted")
    limits = r["limits"]
    if h["outside_sessions"] > limits["sessions_per_ip"] > 0 or h["outside_counted_max"] > limits["per_ip"] > 0:
        failures.append("spoofed addresses from 127.0.0.2 got past the per-IP limits")
    if lease["not_reoffered"] or lease["late"]:
        missed.append(f"lapsed leases not offered again within lease + {REOFFER_TARGET_S:g} s")
    if r["honest"]["no_query_while_free"]:
        missed.append("honest `next` answered 204 while free queries existed")
    growth = r["memory"]["growth"]
    if growth is None or growth >= MEMORY_GROWTH_TARGET:
        missed.append("server memory grew by 10% or more after warm-up")
    return failures, missed


# --- the page's section -------------------------------------------------------------------------


def ok(passed: bool) -> str:
    """A correctness check's cell."""
    return "passed" if passed else "**FAILED**"


def met(passed: bool) -> str:
    """A target's cell (missing it fails no run)."""
    return "met" if passed else "**missed**"


def _statuses(statuses: dict[str, int]) -> str:
    return ", ".join(f"{s}: {number(n)}" for s, n in statuses.items()) or "-"


def _ms(pair: list[float | None]) -> str:
    return "-" if pair[0] is None else f"{pair[0]:.0f} / {pair[1]:.0f}"


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f} s"


def abuse_table(folder: Path) -> str:
    """The page's crowd-abuse section: the last kept run of its command, and whether every kept run passed."""
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob("run-*.json"))]
    if not runs:
        return f"### crowd abuse\n\nNo kept runs in `{folder}`.\n"
    r = runs[-1]
    a, c, h, lease, hon, mem, lim = (r["annotators"], r["counts"], r["hostile"], r["leases"], r["honest"], r["memory"],
                                     r["limits"])
    total = sum(a.values())
    share = hon["no_query_while_free"] / hon["next"] if hon["next"] else 0.0
    growth = "-" if mem["growth"] is None else f"{100 * mem['growth']:+.1f}%"
    replays = sum(r["replays"].values())
    refusable = sum(n for kind, by in h["attacks"].items() if kind not in ALLOWED for n in by.values())
    cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["cpu_cores"].items())
    cpu += f"; {sum(r['cpu_cores'].values()):.2f} of {r['cores']}"
    lines = [
        "### crowd abuse: honest annotators beside hoarders, abandoners, replayers and hostile clients",
        "",
        f"`{r['command']}` ({r['date']}; {r['machine']}): `huge serve --workers {r['workers']}` + PostgreSQL + "
        f"Redis + the load generator ({r['processes']} asyncio process(es)) + a publisher keeping "
        f"{r['free_kept']:,} queries free, all on this machine; leases of {r['lease_seconds']:g} s. Honest "
        f"annotators think {r['think'][0]:g}-{r['think'][1]:g} s per pair. Limits as in production: "
        f"{lim['per_annotator']} requests a minute per annotator; {lim['per_ip']} a minute and "
        f"{lim['sessions_per_ip']} new sessions an hour per IP, from which {r['exempt']}, where every annotator "
        "comes from, is exempt (one address for all of them would be one person); half the hostile clients "
        f"connect from {r['outside']} instead, which is counted, with a new spoofed X-Forwarded-For each request, "
        f"the others from {r['exempt']} claiming to be {SPOOFED}. {len(runs)} run(s) kept, "
        f"{sum(1 for x in runs if not x['failures'])} passed every correctness check.",
        "",
        "| check | target | measured | |",
        "|---|---|---|---|",
        f"| annotators that ran: honest / hoarders / abandoners / replayers / hostile | 1,000 | "
        f"{total:,}: {' / '.join(f'{a[p]:,}' for p in PROFILES)} | |",
        f"| load | - | {number(r['requests'])} requests in {r['seconds']:.0f} s ({r['requests_per_s']:,.0f}/s), "
        f"{r['labels_per_s']:,.1f} labels/s; {sum(r['transport_errors'].values())} requests without a response "
        f"(connection closed or timed out) | |",
        f"| 201s = SQL rows = label-stream events | equal, none doubled | {number(c['responses_201'])} = "
        f"{number(c['sql_rows'])} = {number(c['stream_events'])} ({c['sql_duplicates'] + c['stream_duplicates']} "
        f"doubled) | {ok(_count_ok(c))} |",
        f"| 5xx responses, every profile | 0 | {r['server_error_count']} | {ok(not r['server_error_count'])} |",
        f"| second answers and replays taken | 0 | {r['doubled_replays']} of {number(replays)} "
        f"({c['queries_labelled_twice']} queries with two labels) "
        f"| {ok(not r['doubled_replays'] and not c['queries_labelled_twice'])} |",
        f"| a second `next` during a lease: the same query and expiry | all | {number(r['repeats'])} of "
        f"{number(r['repeats'] + r['repeat_violation_count'])}; {lease['overlapping']} queries leased to two at "
        f"once, {lease['leased_after_answer']} leased after their answer "
        f"| {ok(not (r['repeat_violation_count'] or lease['overlapping'] or lease['leased_after_answer']))} |",
        f"| lapsed leases offered again within lease + {REOFFER_TARGET_S:g} s | all | "
        f"{number(lease['lapsed_counted'])} lapsed: p99 {_seconds(lease['reoffer_p99_s'])}, max "
        f"{_seconds(lease['reoffer_max_s'])}, {lease['not_reoffered']} not offered again, {lease['late']} later "
        f"({number(lease['retaken_by_same'])} taken back by their own holder) "
        f"| {met(not lease['not_reoffered'] and not lease['late'])} |",
        f"| honest `next` answered 204 while free queries existed | 0% | {100 * share:.2f}% "
        f"({hon['no_query_while_free']} of {number(hon['next'])}; {hon['no_query']} x 204 in all) "
        f"| {met(not hon['no_query_while_free'])} |",
        f"| honest latency p50 / p99 ms: next, image, label | - | {_ms(hon['latency_ms']['next'])}, "
        f"{_ms(hon['latency_ms']['image'])}, {_ms(hon['latency_ms']['label'])} (generator loop lag p99 "
        f"{number(r['loop_lag_ms'][1])} ms) | |",
        f"| honest requests refused (409, 410, 429) | 0 | {_statuses(hon['refused'])} | |",
        f"| hostile requests that must fail (garbage, cookies, ids, Host, Origin, late) | all refused | "
        f"{number(refusable - h['refusable_accepted_count'])} of {number(refusable)} | "
        f"{ok(not h['refusable_accepted_count'])} |",
        f"| spoofed X-Forwarded-For from {r['exempt']}: refused as from an address | never | "
        f"{h['spoofed_exempt_address_429']} ({h['spoofed_exempt_sessions']} sessions started) "
        f"| {ok(not h['spoofed_exempt_address_429'])} |",
        f"| spoofed X-Forwarded-For from {r['outside']}: past the per-IP limits | never | "
        f"{h['outside_sessions']} sessions (limit {lim['sessions_per_ip']}), at most "
        f"{number(h['outside_counted_max'])} requests in {h['outside_window_s']:.0f} s (limit {lim['per_ip']}/min), "
        f"{number(h['outside_limited'])} x 429 "
        f"| {ok(not (h['outside_sessions'] > lim['sessions_per_ip'] > 0 or h['outside_counted_max'] > lim['per_ip'] > 0))} |",
        f"| server RSS ({r['workers']} workers) after {mem['warmup_s']:.0f} s of warm-up | growth < 10% | "
        f"{number(mem['warm_mb'])} -> {number(mem['end_mb'])} MB ({growth}) "
        f"| {met(mem['growth'] is not None and mem['growth'] < MEMORY_GROWTH_TARGET)} |",
        f"| CPU, cores busy on average | - | {cpu} | |",
        "",
        "| profile | annotators | requests | responses |",
        "|---|---|---|---|",
    ]
    for name, row in r["profiles"].items():
        lines.append(f"| {name} | {row['annotators']:,} | {number(row['requests'])} | {_statuses(row['statuses'])} |")
    if r["server_errors"]:
        lines += ["", "5xx responses: " + "; ".join(f"`{e}`" for e in r["server_errors"][:5])]
    return "\n".join(lines) + "\n"

