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
from server.security import ADMIN_COOKIE, ANNOTATOR_COOKIE, token_matches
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


async def get_server(request: Request) -> Server:
    return request.app.state.server


async def current_annotator(request: Request) -> str:
    return await annotator_of(request.app.state, request.cookies.get(ANNOTATOR_COOKIE))


KNOWN_ANNOTATORS_MAX = 100_000  # (database, id) pairs remembered per process, about 20 MB at most
_known_annotators: set[tuple[str, str]] = set()


async def annotator_of(state, cookie: str | None) -> str:
    """The annotator a cookie signs for, counted against their rate limit; 401 when the cookie is
    not validly signed or names an annotator the database lacks (a reset with the same secret), 429
    over the limit.

    An annotator's row is looked up once per process (one SQL round trip; a session started here
    is known at once, ``remember_annotator``), then remembered: rows are never deleted while the
    server runs. Should one be (a reset under a running server), the answer's statement finds it
    gone and says 401 too (``services.UnknownAnnotator``), and ``forget_annotator`` drops it here."""
    annotator_id = state.signer.annotator_id(cookie)
    if annotator_id is None:
        raise HTTPException(401, "no valid annotator session; start one with POST /api/v1/annotators")
    if not state.annotator_limiter.allow(annotator_id):
        raise HTTPException(429, "too many requests from this annotator; slow down and retry in a minute")
    db: Db = state.server.db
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
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not token_matches(token, settings.admin_token):
            raise HTTPException(403, "wrong admin token")
        return
    if request.app.state.signer.is_admin_cookie(request.cookies.get(ADMIN_COOKIE)):
        return
    raise HTTPException(401, "admin only: send Authorization: Bearer <HUGE_ADMIN_TOKEN>")


async def require_trainer(request: Request) -> None:
    """The label backfill: the trainer token (HUGE_TRAINER_TOKEN) or anything the admin may use."""
    settings: Settings = request.app.state.server.settings
    header = request.headers.get("authorization") or ""
    scheme, _, token = header.partition(" ")
    if settings.trainer_token and scheme.lower() == "bearer" and token_matches(token, settings.trainer_token):
        return
    await require_admin(request)


ServerDep = Annotated[Server, Depends(get_server)]
AnnotatorDep = Annotated[str, Depends(current_annotator)]
QueryIdDep = Annotated[str, Depends(query_id_in_path)]
AdminDep = Annotated[None, Depends(require_admin)]
TrainerDep = Annotated[None, Depends(require_trainer)]
