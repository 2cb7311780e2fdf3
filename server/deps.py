"""FastAPI dependencies; the ``Annotated`` aliases say what a route needs."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session

from huge.broker import Broker
from server.security import ADMIN_COOKIE, ANNOTATOR_COOKIE, token_matches
from server.settings import Settings


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


def get_broker(request: Request) -> Broker:
    return request.app.state.broker


def current_annotator(request: Request) -> str:
    annotator_id = request.app.state.signer.annotator_id(request.cookies.get(ANNOTATOR_COOKIE))
    if annotator_id is None:
        raise HTTPException(401, "no valid annotator session; start one with POST /api/v1/annotators")
    limiter = request.app.state.annotator_limiter
    if not limiter.allow(annotator_id):
        raise HTTPException(429, "too many requests from this annotator; slow down and retry in a minute")
    return annotator_id


def require_admin(request: Request) -> None:
    settings: Settings = request.app.state.settings
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not token_matches(token, settings.admin_token):
            raise HTTPException(403, "wrong admin token")
        return
    if request.app.state.signer.is_admin_cookie(request.cookies.get(ADMIN_COOKIE)):
        return
    raise HTTPException(401, "admin only: send Authorization: Bearer <HUGE_ADMIN_TOKEN>")


def require_trainer(request: Request) -> None:
    """The label backfill: the trainer token (HUGE_TRAINER_TOKEN) or anything the admin may use."""
    settings: Settings = request.app.state.settings
    header = request.headers.get("authorization") or ""
    scheme, _, token = header.partition(" ")
    if settings.trainer_token and scheme.lower() == "bearer" and token_matches(token, settings.trainer_token):
        return
    require_admin(request)


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
SessionDep = Annotated[Session, Depends(get_session)]
BrokerDep = Annotated[Broker, Depends(get_broker)]
AnnotatorDep = Annotated[str, Depends(current_annotator)]
AdminDep = Annotated[None, Depends(require_admin)]
TrainerDep = Annotated[None, Depends(require_trainer)]
