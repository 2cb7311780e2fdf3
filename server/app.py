"""The FastAPI application: wiring, and our own layers in front of it (the Host check, per-IP rate
limit, CSRF origin check and security headers; the body limit)."""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import math
from collections.abc import Sequence
from contextlib import asynccontextmanager
from urllib.parse import urlsplit

from fastapi import FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from contract.broker import Broker, InProcessBroker, RedisBroker
from server import db, services
from server.deps import Server
from server.dialect import Dialect, dialect_for
from server.hotpath import HotPaths
from server.images import ImageCache
from server.outbox import Outbox
from server.routes import admin, annotators, dashboard, experiments, health, pages, queries
from server.security import (
    DOCS_CONTENT_SECURITY_POLICY,
    AdminSessions,
    CookieSigner,
    Hosts,
    RateLimits,
    SharedRedis,
    security_headers,
)
from server.settings import Settings, get_settings

log = logging.getLogger(__name__)
UNSAFE = {"POST", "PUT", "PATCH", "DELETE"}


class BodyLimit:
    """413 for request bodies over ``max_bytes``, whether or not Content-Length is sent."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes
        self.detail = f"request body over {max_bytes} bytes"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = next((value for name, value in scope["headers"] if name == b"content-length"), None)
        if length is not None and int(length) > self.max_bytes:
            return await _reject(send, 413, self.detail)
        seen, started = 0, False

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                raise _TooLarge(self.detail)
            return message

        async def sending(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited, sending)
        except _TooLarge:
            if not started:  # else the app has answered (FastAPI's handler: 413), or failed midway
                await _reject(send, 413, self.detail)


class Guard:
    """Every request, as plain ASGI (cheaper than BaseHTTPMiddleware): a Host the server does not
    answer to gets 400 (DNS rebinding), then the per-IP rate limit (shared by every server process,
    ``RateLimits``; one Redis round trip, none when the limit is 0 or the address exempt), the
    CSRF origin check on unsafe methods, and the security headers (built once) on every response,
    refusals included.

    The client address is the peer's, or the X-Forwarded-For of a peer in
    ``HUGE_FORWARDED_ALLOW_IPS`` (uvicorn rewrites it, ``huge serve``); the same goes for the
    scheme of the request's own origin."""

    DOCS = frozenset({"/docs", "/docs/oauth2-redirect", "/redoc"})

    def __init__(self, app: ASGIApp, *, limits: RateLimits, hosts: Hosts, origins: list[str], https: bool):
        self.app, self.limits, self.hosts = app, limits, hosts
        self.origins = frozenset(origin.encode("latin-1") for origin in origins)
        self.headers = security_headers(https=https)
        self.docs_headers = security_headers(https=https, policy=DOCS_CONTENT_SECURITY_POLICY)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        extra = self.docs_headers if scope["path"] in self.DOCS else self.headers

        async def secured(message: Message) -> None:
            if message["type"] == "http.response.start":  # a new list: a response's own may be shared
                message["headers"] = [*message["headers"], *extra]
            await send(message)

        for name, value in scope["headers"]:  # clients send Host first
            if name == b"host":
                host = value
                break
        else:
            host = b""
        if not self.hosts.allows(host):
            return await _reject(secured, 400, f"this server does not answer to the host {host[:100].decode('latin-1')!r}; "
                                               "set HUGE_PUBLIC_ORIGIN (or HUGE_ALLOWED_HOSTS) to serve it")
        if (rule := self.limits.per_ip) is not None:
            client = scope.get("client")
            address = client[0] if client else "unknown"
            if address not in self.limits.exempt and not await self.limits.hit(rule, address):
                # a minute's window: all of it has passed by then
                return await _reject(secured, 429, "too many requests from this address; retry in a minute",
                                     headers=[(b"retry-after", b"60")])
        if scope["method"] in UNSAFE:
            headers = dict(scope["headers"])
            origin = headers.get(b"origin") or None
            if origin is not None and origin not in self.origins \
                    and origin != (b"https://" if scope.get("scheme") == "https" else b"http://") + host:
                return await _reject(secured, 403, f"cross-site request from {origin.decode('latin-1')} refused")
            if headers.get(b"sec-fetch-site") == b"cross-site":
                return await _reject(secured, 403, "cross-site request refused")
        return await self.app(scope, receive, secured)


class _TooLarge(HTTPException):
    """Raised from ``receive``: a route that reads the body itself gets FastAPI's 413 response."""

    def __init__(self, detail: str):
        super().__init__(413, detail)


async def _reject(send: Send, status: int, detail: str, *, headers: Sequence[tuple[bytes, bytes]] = ()) -> None:
    body = JSONResponse({"detail": detail}, status_code=status).body
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *headers]})
    await send({"type": "http.response.body", "body": body})


async def _warm(dialect: Dialect, broker: Broker, *, connections: int, timeout: float = 5.0) -> None:
    """Connect to PostgreSQL and Redis before the first request, both at once and for at most
    ``timeout`` seconds; if either is down or slow the server still starts (``/readyz`` says what
    is missing) and connects on demand."""
    warming = {"Redis": broker.warm(connections), dialect.name: dialect.warm()}
    tasks = {what: asyncio.ensure_future(warm) for what, warm in warming.items()}
    await asyncio.wait(tasks.values(), timeout=timeout)
    for what, task in tasks.items():
        if not task.done():
            task.cancel()
            log.warning("connecting to %s at startup took over %.0f s; connecting on demand", what, timeout)
        elif task.exception() is not None:
            log.warning("could not connect to %s at startup (%s); connecting on demand", what, task.exception())


def _finite(value):
    """``value`` with every float that JSON cannot hold (inf, nan) written as its text."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def make_broker(settings: Settings) -> Broker:
    kwargs = {"lease_seconds": settings.lease_seconds, "image_ttl_seconds": settings.image_ttl_seconds}
    if settings.redis_url:
        return RedisBroker(settings.redis_url, prefix=settings.key_prefix, **kwargs)
    return InProcessBroker(**kwargs)


def create_app(settings: Settings | None = None, *, broker: Broker | None = None) -> FastAPI:
    settings = settings or get_settings()
    engine = db.make_engine(settings.database_url, pool_size=settings.db_threads + 1)  # + the outbox thread
    sessions = db.session_factory(engine)
    database = db.Db(sessions, threads=settings.db_threads)
    dialect = dialect_for(database, connections=settings.db_threads)
    broker = broker or make_broker(settings)
    outbox = Outbox(sessions, broker, dialect, interval_seconds=settings.outbox_interval_seconds)
    # an image is asked for right after its query is leased; keep it for two leases' time
    images = ImageCache(max_bytes=int(settings.image_cache_mb * 2**20), keep_seconds=2 * settings.lease_seconds)
    # rate limits and admin sessions: in Redis, shared by every server process; else in memory
    shared = SharedRedis(settings.redis_url, prefix=settings.key_prefix) if settings.redis_url else None
    limits = RateLimits(redis=shared, per_ip=settings.rate_limit_per_ip, per_annotator=settings.rate_limit_per_annotator,
                        sessions_per_ip=settings.rate_limit_sessions_per_ip,
                        admin_failures=settings.rate_limit_admin_failures, exempt=settings.rate_limit_exempt_ips)
    admin_sessions = AdminSessions(secret=settings.secret_key, admin_token=settings.admin_token, redis=shared)

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        # everything loaded so far lives as long as the process: keep it out of the collector's
        # full passes, which otherwise walk every module, model and route on each run
        gc.collect()
        gc.freeze()
        await _warm(dialect, broker, connections=settings.db_threads)
        outbox.start()
        yield
        outbox.stop()
        await broker.aclose()
        if shared is not None:
            await shared.aclose()
        await dialect.aclose()
        engine.dispose()

    app = App(title="HuGE Crowd", version="0.1.0", lifespan=lifespan,
              description="Crowdsourced state comparisons for HuGE (annotator, trainer and admin APIs).")
    app.state.sessions = sessions
    app.state.server = Server(settings=settings, db=database, dialect=dialect, broker=broker, outbox=outbox,
                              images=images, limits=limits, admin_sessions=admin_sessions)
    app.state.broker = broker
    app.state.signer = CookieSigner(settings.secret_key)

    @app.exception_handler(services.ServiceError)
    async def service_error(_: Request, exc: services.ServiceError):
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError):
        # FastAPI's own 422 body, with ASCII escapes: the errors echo the input, and a lone surrogate
        # (JSON's "\ud800" is valid) cannot be encoded as UTF-8, which made the 422 a 500
        # (and a number JSON cannot hold, 1e400 read as inf, is echoed as its text)
        body = json.dumps({"detail": _finite(jsonable_encoder(exc.errors()))}, allow_nan=False, separators=(",", ":"))
        return Response(body, status_code=422, media_type="application/json")

    for module in (queries, annotators, experiments, health, admin, pages, dashboard):  # hot routes first: matched in order
        app.include_router(module.router)
    app.mount("/static", StaticFiles(directory=str(pages.WEBUI / "static")), name="static")
    # the hot paths innermost of ours: the Host check, rate limit, CSRF check, security headers and
    # body limit apply to them too
    public = [settings.public_origin] if settings.public_origin else []
    hosts = Hosts([*(urlsplit(origin).hostname or "" for origin in public), *settings.allowed_hosts])
    app.front = Guard(BodyLimit(HotPaths(app.fastapi, state=app.state, images=images), max_bytes=settings.max_body_bytes),
                      limits=limits, hosts=hosts, origins=[*public, *settings.allowed_origins],
                      https=settings.cookie_secure)
    return app


class App(FastAPI):
    """FastAPI behind our own layers (``front``: the Host check, per-IP rate limit, CSRF check and
    security headers, the body limit, then the hot paths), which run before FastAPI's own
    middleware: the label calls skip its per-request layers (telemetry, error pages), about 4% of
    the server's CPU per label."""

    front: ASGIApp

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        await self.front(scope, receive, send)

    async def fastapi(self, scope: Scope, receive: Receive, send: Send) -> None:
        """The FastAPI app itself (its middleware, routing, the routes), behind ``front``."""
        await super().__call__(scope, receive, send)
