"""FastAPI dependencies; the ``Annotated`` aliases say what a route needs.

The cheap ones (settings, broker, cookie checks) are ``async def`` so FastAPI calls them on the event
loop instead of sending each to the threadpool. On PostgreSQL the lease and the answer run on the
event loop too (``Db.direct``); other database work goes through ``Db.run``: one threadpool
call per request that opens a session, does the work and closes it, so a request never holds a
pooled connection while it waits for a thread (with a generator dependency the session is closed in
a later threadpool call, and under load every thread could wait for a connection that only a queued
close would return: a deadlock until the pool's 30 s timeout)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, TypeVar

import anyio
import anyio.to_thread
from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import sessionmaker

from contract.broker import Broker
from server.db import DirectStatements
from server.images import ImageCache
from server.security import ADMIN_COOKIE, ANNOTATOR_COOKIE, token_matches
from server.services import LabelDelivery, PublishedMarks, database_key
from server.settings import Settings

T = TypeVar("T")


class Db:
    """Runs one unit of database work in a worker thread, in a session of its own; at most
    ``threads`` at once (the engine's pool has as many connections). On PostgreSQL ``direct``
    runs the lease and answer statements on the event loop, without a session or a worker thread
    (``server.db.DirectStatements``)."""

    def __init__(self, sessions: sessionmaker, *, threads: int, direct: DirectStatements | None = None):
        self.sessions, self.threads, self.direct = sessions, threads, direct
        self.key = database_key(sessions.kw["bind"])  # what the services' caches know this database by
        self._limiter: tuple[asyncio.AbstractEventLoop, anyio.CapacityLimiter] | None = None

    async def run(self, work: Callable[..., T], /, **kwargs) -> T:
        """``work(session, **kwargs)`` in a worker thread; the session is closed before it returns."""
        def unit() -> T:
            with self.sessions() as session:
                return work(session, **kwargs)

        return await anyio.to_thread.run_sync(unit, limiter=self._limiter_for_this_loop())

    def _limiter_for_this_loop(self) -> anyio.CapacityLimiter:
        """A limiter belongs to one event loop (a server process has one; tests start several)."""
        loop = asyncio.get_running_loop()
        if self._limiter is None or self._limiter[0] is not loop:
            self._limiter = (loop, anyio.CapacityLimiter(self.threads))
        return self._limiter[1]


@dataclass(frozen=True)
class Server:
    """What the routes work with, one per app (a single dependency: FastAPI solves each one per request)."""

    settings: Settings
    db: Db
    broker: Broker
    marks: PublishedMarks
    delivery: LabelDelivery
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
