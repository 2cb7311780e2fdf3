"""The calls of every label, answered without FastAPI's routing and dependency solving.

Each label an annotator gives is five requests: the next query, its three images, the answer.
Under load FastAPI's per-request machinery (middleware stack, router, dependency solving,
parameter parsing) took more of the server's CPU than the work itself, so this plain ASGI layer,
inside the body-limit, rate-limit and CSRF layers, answers those calls directly:

- ``GET  /api/v1/experiments/{experiment}/queries/next``: ``routes.queries.lease_query``;
- ``GET  /api/v1/queries/{id}/images/{which}.png``: from the ``ImageCache`` the lease filled;
- ``POST /api/v1/queries/{id}/label``: ``routes.queries.answer_query``.

They call the FastAPI routes' own functions, with the same cookie check, rate limit, body
model and error bodies (``{"detail": ...}``). Anything unusual goes on to FastAPI unchanged: an
image not in memory, a body that is not valid JSON for ``LabelCreate`` (FastAPI writes the 422),
an experiment name that is not a slug, a query id that is not a UUID (the route's 404), other
methods or paths. The OpenAPI schema and every other call stay FastAPI's.
"""

from __future__ import annotations

import json
import re

from fastapi import HTTPException
from pydantic import ValidationError
from starlette.requests import cookie_parser
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.deps import Server, annotator_of
from server.images import ImageCache
from server.routes.queries import answer_query, lease_query
from server.schemas import QUERY_ID_PATTERN, LabelCreate
from server.security import ANNOTATOR_COOKIE
from server.services import ServiceError

NEXT_PATH = re.compile(r"^/api/v1/experiments/([a-z0-9][a-z0-9_-]{0,63})/queries/next$")
IMAGE_PATH = re.compile(rf"^/api/v1/queries/({QUERY_ID_PATTERN})/images/(goal|left|right)\.png$")
LABEL_PATH = re.compile(rf"^/api/v1/queries/({QUERY_ID_PATTERN})/label$")
JSON = b"application/json"
IMAGE_HEADERS = [(b"content-type", b"image/png"), (b"cache-control", b"private, max-age=3600")]


class HotPaths:
    """ASGI: the label calls answered directly; everything else passed on to ``app``."""

    def __init__(self, app: ASGIApp, *, state, images: ImageCache):
        self.app, self.state, self.images = app, state, images

    @property
    def server(self) -> Server:
        return self.state.server

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            method, path = scope["method"], scope["path"]
            if method == "GET":
                if match := IMAGE_PATH.match(path):
                    png = self.images.get(match[1], match[2])
                    if png:
                        return await _respond(send, 200, png, IMAGE_HEADERS)
                elif match := NEXT_PATH.match(path):
                    return await self._next(scope, receive, send, match[1])
            elif method == "POST" and (match := LABEL_PATH.match(path)):
                return await self._answer(scope, receive, send, match[1])
        await self.app(scope, receive, send)

    async def _next(self, scope: Scope, receive: Receive, send: Send, experiment: str) -> None:
        cookie = _cookie(scope)
        if self.state.signer.annotator_id(cookie) is None:  # FastAPI writes the 401 (its own cookie parsing)
            return await self.app(scope, receive, send)
        try:
            annotator_id = await annotator_of(self.state, cookie)
            leased = await lease_query(experiment, annotator_id, self.server)
        except (HTTPException, ServiceError) as exc:
            return await _error(send, exc)
        if isinstance(leased, Response):  # the route's 204: no query waiting
            return await _respond(send, leased.status_code, b"", [])
        await _respond(send, 200, leased.model_dump_json().encode(), [(b"content-type", JSON)])

    async def _answer(self, scope: Scope, receive: Receive, send: Send, query_id: str) -> None:
        body = await _read_body(receive)
        if body is None:  # nobody to answer
            return
        cookie = _cookie(scope)
        try:
            if _header(scope, b"content-type").split(b";")[0].strip() != JSON:
                raise ValueError("not JSON")
            answer = LabelCreate.model_validate_json(body)
            if self.state.signer.annotator_id(cookie) is None:
                raise ValueError("no valid annotator cookie")
        except (ValueError, ValidationError):  # FastAPI writes the 401 or 422, from the same body
            return await self.app(scope, _replay(body, receive), send)
        try:
            annotator_id = await annotator_of(self.state, cookie)
            created = await answer_query(query_id, answer, annotator_id, self.server)
        except (HTTPException, ServiceError) as exc:
            return await _error(send, exc)
        await _respond(send, 201, created.model_dump_json().encode(), [(b"content-type", JSON)])


def _header(scope: Scope, name: bytes) -> bytes:
    return next((value for key, value in scope["headers"] if key == name), b"")


def _cookie(scope: Scope) -> str | None:
    """The annotator cookie as Starlette reads it (every Cookie header; the last value wins)."""
    joined = "; ".join(value.decode("latin-1") for key, value in scope["headers"] if key == b"cookie")
    return cookie_parser(joined).get(ANNOTATOR_COOKIE) if joined else None


async def _read_body(receive: Receive) -> bytes | None:
    """The whole request body, or None when the client went away before sending it all."""
    chunks = []
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """A receive that hands the already read body over once, then waits on the real one."""
    sent = False

    async def replayed() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replayed


async def _error(send: Send, exc: HTTPException | ServiceError) -> None:
    """The error body FastAPI's handlers write: {"detail": ...}, rendered as Starlette's JSONResponse
    does, with the exception's headers (the rate limit's Retry-After)."""
    body = json.dumps({"detail": exc.detail}, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
    headers = [(b"content-type", JSON)]
    for name, value in (getattr(exc, "headers", None) or {}).items():
        headers.append((name.lower().encode("latin-1"), value.encode("latin-1")))
    await _respond(send, exc.status_code, body.encode(), headers)


async def _respond(send: Send, status: int, body: bytes, headers: list[tuple[bytes, bytes]]) -> None:
    if status != 204:
        headers = [*headers, (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
