"""The annotator's signed cookie, admin sessions, the hosts the server answers to, the security
headers of every response, rate limits (shared by every server process through Redis)."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
import logging
import math
import secrets
import time
from collections.abc import Iterable
from typing import NamedTuple

import redis.asyncio
from itsdangerous import BadSignature, URLSafeTimedSerializer
from limits import RateLimitItem, RateLimitItemPerHour, RateLimitItemPerMinute
from limits import storage as memory_storage
from limits import strategies as memory_strategies
from limits.aio.storage import RedisStorage
from limits.aio.strategies import MovingWindowRateLimiter
from limits.errors import StorageError
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff

from contract import keys

log = logging.getLogger(__name__)
ANNOTATOR_COOKIE = "huge_annotator"
ADMIN_COOKIE = "huge_admin"
COOKIE_MAX_AGE = 60 * 60 * 24 * 30
ADMIN_MAX_AGE = 12 * 60 * 60  # an admin session (its cookie, and its id on the server)
REDIS_TIMEOUT = 5.0  # seconds, as the broker's: a Redis that hangs fails a call instead of holding it


class CookieSigner:
    VERIFIED_MAX = 50_000  # cookies remembered as verified (per process), about 10 MB at most

    def __init__(self, secret: str):
        self._annotator = URLSafeTimedSerializer(secret, salt="huge-annotator")
        self._secret = secret.encode()
        # cookie -> (annotator id, when it expires): checking the HMAC and timestamp on every
        # request cost about a twentieth of the server's CPU under load; a cookie verified once
        # stays valid until its max age, so it is checked once per process
        self._verified: dict[str, tuple[str, float]] = {}

    def annotator_cookie(self, annotator_id: str) -> str:
        return self._annotator.dumps(annotator_id)

    def annotator_id(self, cookie: str | None) -> str | None:
        if not cookie:
            return None
        known = self._verified.get(cookie)
        if known is not None and known[1] > time.time():
            return known[0]
        try:
            value, signed_at = self._annotator.loads(cookie, max_age=COOKIE_MAX_AGE, return_timestamp=True)
        except BadSignature:
            return None
        if len(self._verified) >= self.VERIFIED_MAX:
            self._verified.clear()
        self._verified[cookie] = (str(value), signed_at.timestamp() + COOKIE_MAX_AGE)
        return str(value)

    def completion_code(self, annotator_id: str) -> str:
        digest = hmac.new(self._secret, f"completion:{annotator_id}".encode(), "sha256").hexdigest()
        return digest[:10].upper()


def token_matches(given: str | None, expected: str) -> bool:
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


class _LoopClients(NamedTuple):
    client: redis.asyncio.Redis
    limiter: MovingWindowRateLimiter


class SharedRedis:
    """The Redis behind the rate limits and the admin sessions: an asyncio client (and a ``limits``
    limiter on its pool) per event loop, since a client is bound to the loop it was made in (a
    server process has one; tests start several)."""

    def __init__(self, url: str, *, prefix: str):
        self.url, self.prefix = url, prefix
        self._loops: dict[asyncio.AbstractEventLoop, _LoopClients] = {}

    def client(self) -> redis.asyncio.Redis:
        return self._here().client

    def limiter(self) -> MovingWindowRateLimiter:
        return self._here().limiter

    def _here(self) -> _LoopClients:
        loop = asyncio.get_running_loop()
        found = self._loops.get(loop)
        if found is None:
            for closed in [other for other in self._loops if other.is_closed()]:  # tests' finished loops
                del self._loops[closed]
            pool = redis.asyncio.BlockingConnectionPool.from_url(
                self.url, max_connections=64, timeout=20, socket_timeout=REDIS_TIMEOUT,
                socket_connect_timeout=REDIS_TIMEOUT, retry=Retry(NoBackoff(), 1))
            # the library's asyncio storage on redis-py's own asyncio client (no coredis needed), on
            # the same pool; it documents ``connection_pool`` but types its options as scalars
            storage = RedisStorage(f"async+{self.url}", implementation="redispy", wrap_exceptions=True,
                                   key_prefix=keys.rate_limit_head(self.prefix),
                                   connection_pool=pool)  # type: ignore[arg-type]
            found = self._loops[loop] = _LoopClients(redis.asyncio.Redis(connection_pool=pool),
                                                     MovingWindowRateLimiter(storage))
        return found

    async def aclose(self) -> None:
        found = self._loops.pop(asyncio.get_running_loop(), None)
        if found is not None:
            await found.client.aclose(close_connection_pool=True)


class Peers:
    """Client addresses matched against IP addresses and networks (``*``: any), each address
    judged once per process."""

    REMEMBERED_MAX = 4096

    def __init__(self, entries: Iterable[str] = ()):
        entries = list(entries)
        self.any = "*" in entries
        self.networks = [ipaddress.ip_network(entry, strict=False) for entry in entries if entry != "*"]
        self._judged: dict[str, bool] = {}

    def __contains__(self, address: object) -> bool:
        if not self.networks:
            return self.any
        known = self._judged.get(str(address))
        if known is None:
            if len(self._judged) >= self.REMEMBERED_MAX:
                self._judged.clear()
            try:
                ip = ipaddress.ip_address(str(address))
                known = any(ip in network for network in self.networks)
            except ValueError:  # not an address ("testclient", a unix socket)
                known = False
            self._judged[str(address)] = known = known or self.any
        return known


def _rule(amount: int, name: str, make: type[RateLimitItem] = RateLimitItemPerMinute, *,
          multiples: int = 1) -> RateLimitItem | None:
    return make(amount, multiples, namespace=name) if amount > 0 else None


class RateLimits:
    """The server's rate limits, as the ``limits`` library's moving windows: a rule lets at most N
    hits for one key through in any window of its length. With Redis the hits are counted there,
    so every server process shares them; without Redis (the embedded mode: one process) in this
    process's memory.

    A moving window and not a fixed one: a fixed window lets twice the limit through around the
    minute's turn (N at 0:59, N more at 1:00). Each hit is one round trip: the library's Lua
    script keeps a list of at most N timestamps per key, so its memory is bounded by the limit. A
    rule of 0 is None, and its checks cost nothing (callers test for None first on the hot path).
    When Redis fails, requests pass (logged): a limit is not worth an outage.

    The rules: ``per_ip`` and ``per_annotator`` (requests per minute), ``sessions_per_ip``
    (annotator sessions started per hour), ``admin_failures`` (wrong admin tokens per 15 minutes
    from one address); addresses in ``exempt`` are not counted per IP."""

    def __init__(self, *, redis: SharedRedis | None, per_ip: int = 0, per_annotator: int = 0,
                 sessions_per_ip: int = 0, admin_failures: int = 0, exempt: Iterable[str] = ()):
        self.per_ip = _rule(per_ip, "ip")
        self.per_annotator = _rule(per_annotator, "annotator")
        self.sessions_per_ip = _rule(sessions_per_ip, "sessions", RateLimitItemPerHour)
        self.admin_failures = _rule(admin_failures, "admin-failures", multiples=15)
        self.exempt = Peers(exempt)
        self._redis = redis
        # the library's synchronous memory storage: no I/O, so fine on the event loop, and (unlike
        # its asyncio one) bound to no loop and starting no task per hit
        self._memory = memory_strategies.MovingWindowRateLimiter(memory_storage.MemoryStorage()) \
            if redis is None else None
        self._warned_at = 0.0

    async def hit(self, rule: RateLimitItem | None, key: str) -> bool:
        """Count one hit for ``key``; False (and not counted) when its window is full."""
        if rule is None:
            return True
        if self._memory is not None:
            return self._memory.hit(rule, key)
        try:
            return await self._limiter().hit(rule, key)
        except StorageError as exc:
            self._unavailable(exc)
            return True

    async def retry_after(self, rule: RateLimitItem | None, key: str) -> int | None:
        """Seconds until ``key`` may hit ``rule`` again; None while it may now."""
        if rule is None:
            return None
        try:
            stats = self._memory.get_window_stats(rule, key) if self._memory is not None \
                else await self._limiter().get_window_stats(rule, key)
        except StorageError as exc:
            self._unavailable(exc)
            return None
        return None if stats.remaining > 0 else max(1, math.ceil(stats.reset_time - time.time()))

    def _limiter(self) -> MovingWindowRateLimiter:
        assert self._redis is not None
        return self._redis.limiter()

    def _unavailable(self, exc: Exception) -> None:
        if time.monotonic() - self._warned_at > 60:
            self._warned_at = time.monotonic()
            log.warning("rate limits are not counted: Redis failed (%s); requests pass meanwhile", exc)


class AdminSessions:
    """The dashboard's logins. The cookie signs a random session id with the secret key and the
    admin token, so a new HUGE_ADMIN_TOKEN ends every session made under the old one; the id is
    live on the server from login until logout or the cookie's max age (``ADMIN_MAX_AGE``): in
    Redis, shared by every server process, or without Redis (embedded mode) in memory. A cookie
    kept from before a logout names an id that is no longer live."""

    MEMORY_MAX = 10_000  # live sessions kept in memory at most (the oldest go first)

    def __init__(self, *, secret: str, admin_token: str, redis: SharedRedis | None):
        bound_to = hashlib.sha256(admin_token.encode()).hexdigest()
        self._signer = URLSafeTimedSerializer(secret, salt=f"huge-admin-session:{bound_to}")
        self._redis = redis
        self._memory: dict[str, float] = {}  # session id -> when it lapses

    async def start(self) -> str:
        """A new session's cookie. Raises ``redis.RedisError`` when its id cannot be stored."""
        session_id = secrets.token_urlsafe(18)
        if self._redis is None:
            self._forget_lapsed()
            self._memory[session_id] = time.time() + ADMIN_MAX_AGE
        else:
            await self._redis.client().set(keys.admin_session(self._redis.prefix, session_id), b"1",
                                           ex=ADMIN_MAX_AGE)
        return self._signer.dumps(session_id)

    async def valid(self, cookie: str | None) -> bool:
        session_id = self._session_id(cookie)
        if session_id is None:
            return False
        if self._redis is None:
            return self._memory.get(session_id, 0.0) > time.time()
        try:
            return bool(await self._redis.client().exists(keys.admin_session(self._redis.prefix, session_id)))
        except redis.RedisError as exc:
            log.warning("admin sessions are kept in Redis, which failed (%s): session refused", exc)
            return False

    async def end(self, cookie: str | None) -> None:
        """Revoke the cookie's session (logout); a cookie that is not valid ends nothing."""
        session_id = self._session_id(cookie)
        if session_id is None:
            return
        if self._redis is None:
            self._memory.pop(session_id, None)
        else:
            await self._redis.client().delete(keys.admin_session(self._redis.prefix, session_id))

    def _session_id(self, cookie: str | None) -> str | None:
        if not cookie:
            return None
        try:
            return str(self._signer.loads(cookie, max_age=ADMIN_MAX_AGE))
        except BadSignature:
            return None

    def _forget_lapsed(self) -> None:
        if len(self._memory) >= self.MEMORY_MAX:
            now = time.time()
            self._memory = {sid: until for sid, until in self._memory.items() if until > now}
            while len(self._memory) >= self.MEMORY_MAX:
                del self._memory[next(iter(self._memory))]


class Hosts:
    """The Host header values this server answers to: loopback names, IP addresses, and the names
    given (the public origin's host, ``HUGE_ALLOWED_HOSTS``).

    Against DNS rebinding: a page on evil.example whose name is made to resolve to 127.0.0.1 (or a
    server on the visitor's network) sends ``Host: evil.example``, with a matching Origin, so only
    the Host tells it apart. An IP address cannot be rebound (a page at http://10.0.0.5 is that
    machine's own), so addresses are accepted, which keeps ``huge up --host 0.0.0.0`` reachable
    from a phone on the network."""

    LOOPBACK = frozenset({"localhost", "127.0.0.1", "::1"})
    REMEMBERED_MAX = 1024  # distinct Host values judged once per process (a client may send any)

    def __init__(self, names: Iterable[str] = ()):
        self.names = self.LOOPBACK | {name.lower().rstrip(".") for name in names}
        self._judged: dict[bytes, bool] = {}

    def allows(self, host: bytes) -> bool:
        known = self._judged.get(host)
        if known is None:
            if len(self._judged) >= self.REMEMBERED_MAX:
                self._judged.clear()
            known = self._judged[host] = self._allowed(host.decode("latin-1").lower())
        return known

    def _allowed(self, host: str) -> bool:
        if host.startswith("["):  # [v6 address]:port
            name, bracket, port = host[1:].partition("]")
            if not bracket or (port and not port.startswith(":")):
                return False
            port = port.removeprefix(":")
        else:
            name, _, port = host.partition(":")
        if port and not port.isdigit():
            return False
        name = name.rstrip(".")
        if name in self.names:
            return True
        try:
            ipaddress.ip_address(name)
        except ValueError:
            return False
        return True


CONTENT_SECURITY_POLICY = ("default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; form-action 'self'; "
                           "base-uri 'none'")
# FastAPI's /docs and /redoc pages load their scripts from a CDN and start them inline
DOCS_CONTENT_SECURITY_POLICY = ("default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
                                "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net https://fonts.googleapis.com; "
                                "font-src 'self' https://fonts.gstatic.com; img-src 'self' data: https://fastapi.tiangolo.com; "
                                "worker-src 'self' blob:; frame-ancestors 'none'; form-action 'self'; base-uri 'none'")
HSTS_MAX_AGE = 365 * 24 * 3600


def security_headers(*, https: bool, policy: str = CONTENT_SECURITY_POLICY) -> list[tuple[bytes, bytes]]:
    """The headers every response carries (raw ASGI pairs, built once): no framing, no sniffing of
    content types, no Referer to another site (the labelling page's URL carries PROLIFIC_PID), and
    HSTS when the cookies are Secure (the server is reached over HTTPS).

    The Referer policy is ``same-origin``, not ``no-referrer``: under ``no-referrer`` browsers send
    ``Origin: null`` on the page's own form posts (the admin login), which the CSRF check must refuse."""
    headers = [(b"content-security-policy", policy.encode()), (b"x-content-type-options", b"nosniff"),
               (b"referrer-policy", b"same-origin")]
    if https:
        headers.append((b"strict-transport-security", f"max-age={HSTS_MAX_AGE}".encode()))
    return headers
