"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from server.deps import BrokerDep, SessionDep

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"description": "SQL or the broker is unreachable"}})
def readyz(session: SessionDep, broker: BrokerDep) -> JSONResponse:
    checks = {"sql": False, "broker": broker.ping()}
    try:
        session.execute(text("SELECT 1"))
        checks["sql"] = True
    except Exception:  # noqa: BLE001 - any failure means not ready
        pass
    ready = all(checks.values())
    return JSONResponse({"status": "ready" if ready else "not ready", **checks}, status_code=200 if ready else 503)
