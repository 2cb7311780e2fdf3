"""FastAPI dependencies; the ``Annotated`` aliases say what a route needs.

The cheap ones (settings, broker, cookie checks) are ``async def`` so FastAPI calls them on the event
loop instead of sending each to the threadpool. Database work goes through ``Server.db``
(``server.db.Db.run``: one worker-thread call per request) and, for the lease and the answer,
``Server.dialect`` (``server.dialect``: on PostgreSQL on the event loop)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from sqlalchemy import select
from sqlalchemy.orm import Session

from contract.broker import Broker
from server.db import Db
from server.dialect import Dialect
from server.images import ImageCache
from server.models import Annotator
from server.outbox import Outbox
from server.schemas import QUERY_ID, UNKNOWN_ANNOTATOR
from server.security import ADMIN_COOKIE, ANNOTATOR_COOKIE, AdminSessions, RateLimits, token_matches
from server.settings import Settings


@dataclass(frozen=True)
class Server:
    """What the routes work with, one per app (a single dependency: FastAPI solves each one per request)."""

    settings: Settings
    db: Db
    dialect: Dialect
    broker: Broker
    outbox: Outbox
    images: ImageCache
    limits: RateLimits
    admin_sessions: AdminSessions


async def get_server(request: Request) -> Server:
    return request.app.state.server


async def current_annotator(request: Request) -> str:
    return await annotator_of(request.app.state, request.cookies.get(ANNOTATOR_COOKIE))


KNOWN_ANNOTATORS_MAX = 100_000  # (database, id) pairs remembered per process, about 20 MB at most
_known_annotators: set[tuple[str, str]] = set()


async def annotator_of(state, cookie: str | None) -> str:
    """The annotator a cookie signs for, counted against their rate limit (shared by every server
    process); 401 when the cookie is not validly signed or names an annotator the database lacks (a
    reset with the same secret), 429 over the limit.

    An annotator's row is looked up once per process (one SQL round trip; a session started here
    is known at once, ``remember_annotator``), then remembered: rows are never deleted while the
    server runs. Should one be (a reset under a running server), the answer's statement finds it
    gone and says 401 too (``services.UnknownAnnotator``), and ``forget_annotator`` drops it here."""
    annotator_id = state.signer.annotator_id(cookie)
    if annotator_id is None:
        raise HTTPException(401, "no valid annotator session; start one with POST /api/v1/annotators")
    server: Server = state.server
    rule = server.limits.per_annotator
    if rule is not None and not await server.limits.hit(rule, annotator_id):
        raise HTTPException(429, "too many requests from this annotator; slow down and retry in a minute",
                            headers={"Retry-After": "60"})  # a minute's window: all of it has passed by then
    db: Db = server.db
    if (db.key, annotator_id) not in _known_annotators:
        if not await db.run(_annotator_exists, annotator_id=annotator_id):
            raise HTTPException(401, UNKNOWN_ANNOTATOR)
        remember_annotator(db, annotator_id)
    return annotator_id


def _annotator_exists(session: Session, *, annotator_id: str) -> bool:
    return session.scalar(select(Annotator.id).where(Annotator.id == annotator_id)) is not None


def remember_annotator(db: Db, annotator_id: str) -> None:
    if len(_known_annotators) >= KNOWN_ANNOTATORS_MAX:
        _known_annotators.clear()
    _known_annotators.add((db.key, annotator_id))


def forget_annotator(db: Db, annotator_id: str) -> None:
    _known_annotators.discard((db.key, annotator_id))


async def query_id_in_path(query_id: Annotated[str, Path(description="the query's id, a UUID")]) -> str:
    """The path's query id; 404 when it is not a UUID (it names no query, and would not fit the column)."""
    if QUERY_ID.fullmatch(query_id) is None:
        shown = query_id if len(query_id) <= 40 else f"{query_id[:40]}..."
        raise HTTPException(404, f"no query {shown!r}: query ids are UUIDs (such as "
                                 "123e4567-e89b-42d3-a456-426614174000)")
    return query_id


async def require_admin(request: Request) -> None:
    settings: Settings = request.app.state.server.settings
    await _authorize(request, (settings.admin_token,))


async def require_trainer(request: Request) -> None:
    """The label backfill: the trainer token (HUGE_TRAINER_TOKEN) or anything the admin may use."""
    settings: Settings = request.app.state.server.settings
    await _authorize(request, (settings.admin_token, settings.trainer_token) if settings.trainer_token
                     else (settings.admin_token,))


async def _authorize(request: Request, tokens: tuple[str, ...]) -> None:
    """A bearer token among ``tokens`` (403 when wrong), else a live dashboard session (401 when
    none). Wrong tokens are counted per address: past ``rate_limit_admin_failures`` in 15 minutes
    every token from there gets 429, the right one too, so guessing gains nothing. Bearer tokens
    have a count of their own, apart from the login form's (``admin_failure_key``): an admin who
    mistypes in the browser does not stop a trainer's backfill from the same machine."""
    server: Server = request.app.state.server
    header = request.headers.get("authorization")
    if header is None:
        if await server.admin_sessions.valid(request.cookies.get(ADMIN_COOKIE)):
            return
        raise HTTPException(401, "admin only: send Authorization: Bearer <HUGE_ADMIN_TOKEN>")
    key = admin_failure_key("bearer", client_address(request))
    wait = await server.limits.retry_after(server.limits.admin_failures, key)
    if wait is not None:
        raise HTTPException(429, f"too many wrong admin tokens from this address; retry in {wait} s",
                            headers={"Retry-After": str(wait)})
    scheme, _, token = header.partition(" ")
    if scheme.lower() == "bearer" and any(token_matches(token, expected) for expected in tokens):
        return
    await server.limits.hit(server.limits.admin_failures, key)
    raise HTTPException(403, "wrong admin token")


def client_address(request: Request) -> str:
    """The address the per-IP limits count: the peer's, or the X-Forwarded-For of a peer in
    HUGE_FORWARDED_ALLOW_IPS (uvicorn has rewritten it)."""
    return request.client.host if request.client else "unknown"


def admin_failure_key(where: str, address: str) -> str:
    """What wrong admin tokens are counted under: ``where`` they came ("login" form, "bearer"
    header) and from which address."""
    return f"{where}:{address}"


ServerDep = Annotated[Server, Depends(get_server)]
AnnotatorDep = Annotated[str, Depends(current_annotator)]
QueryIdDep = Annotated[str, Depends(query_id_in_path)]
AdminDep = Annotated[None, Depends(require_admin)]
TrainerDep = Annotated[None, Depends(require_trainer)]
