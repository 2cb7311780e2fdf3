"""Leasing queries to annotators, their images, and answering them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Response

from contract.keys import ImageKind
from server import services
from server.deps import AnnotatorDep, QueryIdDep, ServerDep, forget_annotator
from server.schemas import (
    BODY_NOT_TEXT,
    ErrorPublic,
    LabelCreate,
    LabelCreated,
    Progress,
    QueryPublic,
)

router = APIRouter(prefix="/api/v1", tags=["queries"])
Slug = Annotated[str, Path(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$")]


@router.get("/experiments/{experiment}/queries/next", response_model=QueryPublic,
            responses={204: {"description": "no query is waiting"}, 401: {"model": ErrorPublic},
                       404: {"model": ErrorPublic}, 429: {"model": ErrorPublic}})
async def lease_query(experiment: Slug, annotator_id: AnnotatorDep, server: ServerDep) -> QueryPublic | Response:
    """Lease the next query for 30 s (HUGE_LEASE_SECONDS); 204 when none is waiting. A second call
    before answering returns the same query with its remaining lease (the same lease_expires_at)."""
    # server.hotpath calls this function too (the same answers without FastAPI's routing)
    leased = await services.lease_query(server.db, server.dialect, server.broker, experiment=experiment,
                                        annotator_id=annotator_id, images=server.images)
    if leased is None:
        return Response(status_code=204)
    query, done = leased
    base = f"/api/v1/queries/{query.id}/images"
    return QueryPublic(query_id=query.id, goal_image_url=f"{base}/goal.png", left_image_url=f"{base}/left.png",
                       right_image_url=f"{base}/right.png", lease_expires_at=query.lease_expires_at,
                       progress=Progress(done=done, target=server.settings.labels_target))


@router.get("/queries/{query_id}/images/{which}.png", response_class=Response,
            responses={200: {"content": {"image/png": {}}}, 404: {"model": ErrorPublic}})
async def query_image(query_id: QueryIdDep, which: ImageKind, server: ServerDep) -> Response:
    """A query's goal, left or right image. (Images of recently leased queries are answered from
    memory before this route: server.images.ImageCache, server.hotpath.)"""
    png = await server.broker.image(query_id, which)
    if png is None:
        raise HTTPException(404, f"no {which} image for query {query_id!r} (unknown or expired)")
    return Response(png, media_type="image/png", headers={"Cache-Control": "private, max-age=3600"})


@router.post("/queries/{query_id}/label", status_code=201, response_model=LabelCreated,
             responses={400: BODY_NOT_TEXT, 401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 404: {"model": ErrorPublic},
                        409: {"model": ErrorPublic}, 410: {"model": ErrorPublic}, 413: {"model": ErrorPublic},
                        429: {"model": ErrorPublic}})
async def answer_query(query_id: QueryIdDep, body: LabelCreate, annotator_id: AnnotatorDep,
                       server: ServerDep) -> LabelCreated:
    """Answer left / right / unknown. Stored in SQL before the 201, published to the trainer after."""
    # server.hotpath calls this function too (the same answers without FastAPI's routing)
    try:
        label = await services.answer_query(server.db, server.dialect, server.outbox.delivery, query_id=query_id,
                                            annotator_id=annotator_id, choice=body.choice,
                                            response_ms=body.response_ms)
    except services.UnknownAnnotator:  # its row went after this process first saw it: look it up again
        forget_annotator(server.db, annotator_id)
        raise
    return LabelCreated(label_id=label.id)
