"""FastAPI dependencies; the ``Annotated`` aliases say what a route needs.

The cheap ones (settings, broker, cookie checks) are ``async def`` so FastAPI calls them on the event
loop instead of sending each to the threadpool. Database work goes through ``Server.db``
(``server.db.Db.run``: one worker-thread call per request) and, for the lease and the answer,
``Server.dialect`` (``server.dialect``: on PostgreSQL on the event loop)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request

from contract.broker import Broker
from server.db import Db
from server.dialect import Dialect
from server.images import ImageCache
from server.outbox import Outbox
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
    return annotator_of(request.app.state, request.cookies.get(ANNOTATOR_COOKIE))


def annotator_of(state, cookie: str | None) -> str:
    """The annotator a cookie signs for, counted against their rate limit; 401 or 429 otherwise."""
    annotator_id = state.signer.annotator_id(cookie)
    if annotator_id is None:
        raise HTTPException(401, "no valid annotator session; start one with POST /api/v1/annotators")
    if not state.annotator_limiter.allow(annotator_id):
        raise HTTPException(429, "too many requests from this annotator; slow down and retry in a minute")
    return annotator_id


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
AdminDep = Annotated[None, Depends(require_admin)]
TrainerDep = Annotated[None, Depends(require_trainer)]
