"""Anonymous annotator sessions and their demographics."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response

from server import services
from server.deps import AnnotatorDep, ServerDep, client_address, remember_annotator
from server.schemas import (
    BODY_NOT_TEXT,
    AnnotatorCreate,
    AnnotatorMe,
    AnnotatorPublic,
    DemographicsUpdate,
    ErrorPublic,
)
from server.security import ANNOTATOR_COOKIE, COOKIE_MAX_AGE

router = APIRouter(prefix="/api/v1/annotators", tags=["annotators"])


@router.post("", status_code=201, response_model=AnnotatorPublic,
             responses={400: BODY_NOT_TEXT, 403: {"model": ErrorPublic}, 413: {"model": ErrorPublic}, 429: {"model": ErrorPublic}})
async def start_session(request: Request, response: Response, server: ServerDep,
                        body: AnnotatorCreate | None = None) -> AnnotatorPublic:
    """Start an anonymous session: a random annotator id in a signed, HttpOnly, SameSite cookie.
    Sessions per address are limited (``HUGE_RATE_LIMIT_SESSIONS_PER_IP`` an hour), so that new
    sessions cannot reset the per-annotator limit without end."""
    limits, address = server.limits, client_address(request)
    rule = limits.sessions_per_ip
    if rule is not None and address not in limits.exempt and not await limits.hit(rule, address):
        wait = await limits.retry_after(rule, address) or 60
        raise HTTPException(429, f"too many new sessions from this address; retry in {wait} s",
                            headers={"Retry-After": str(wait)})
    annotator = await server.db.run(services.create_annotator, **(body or AnnotatorCreate()).model_dump())
    remember_annotator(server.db, annotator.id)
    response.set_cookie(ANNOTATOR_COOKIE, request.app.state.signer.annotator_cookie(annotator.id),
                        max_age=COOKIE_MAX_AGE, httponly=True, samesite="lax", secure=server.settings.cookie_secure)
    return AnnotatorPublic(annotator_id=annotator.id)


@router.get("/me", response_model=AnnotatorMe, responses={401: {"model": ErrorPublic}})
async def me(request: Request, annotator_id: AnnotatorDep, server: ServerDep) -> AnnotatorMe:
    """This annotator's progress, and the completion code once the target is reached."""
    settings = server.settings
    done = await server.db.run(services.labels_done, annotator_id=annotator_id)
    code = request.app.state.signer.completion_code(annotator_id) if done >= settings.labels_target else None
    return AnnotatorMe(annotator_id=annotator_id, done=done, target=settings.labels_target, completion_code=code)


@router.put("/me/demographics", responses={400: BODY_NOT_TEXT, 401: {"model": ErrorPublic}})
async def put_demographics(body: DemographicsUpdate, annotator_id: AnnotatorDep, server: ServerDep) -> dict[str, str]:
    """Store the demographics form (all fields optional; a value outside the form's options is stored as "Other")."""
    await server.db.run(services.set_demographics, annotator_id=annotator_id, values=body.model_dump())
    return {"status": "ok"}
