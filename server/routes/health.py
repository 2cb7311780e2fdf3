"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server import db
from server.deps import ServerDep

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"description": "SQL or the broker is unreachable, or the database's "
                                                       "schema is not at this version's migration head"}})
async def readyz(server: ServerDep) -> JSONResponse:
    at, expected = await server.db.run(_schema)
    checks = {"sql": at is not None, "broker": await run_in_threadpool(server.broker.ping)}
    body: dict[str, object] = {"status": "ready", **checks}
    if at is not None and at != expected:  # reachable, but the tables are missing or from another version
        shown, wanted = ", ".join(sorted(at)) or None, ", ".join(sorted(expected))
        body["schema"] = {"revision": shown, "expected": wanted}
        body["detail"] = (f"the database's schema is at revision {shown or 'base (never migrated)'}; this server "
                          f"expects {wanted}: run `huge db upgrade` against it (docker compose: the migrate service)")
    ready = all(checks.values()) and "schema" not in body
    if not ready:
        body["status"] = "not ready"
    return JSONResponse(body, status_code=200 if ready else 503)


def _schema(session: Session) -> tuple[frozenset[str] | None, frozenset[str]]:
    """The revisions the database is at (None: it does not answer) and those the migrations end at."""
    return db.schema_revisions(session), db.migration_heads()
