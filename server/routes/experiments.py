"""Experiments and the trainer's label backfill."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy.orm import Session

from contract.broker import Broker
from contract.wire import Choice
from server import services
from server.deps import ServerDep, TrainerDep
from server.models import utc
from server.routes.queries import Slug
from server.schemas import (
    BIGINT_MAX,
    ErrorPublic,
    ExperimentPublic,
    ExperimentsPublic,
    LabelRecord,
    LabelsPublic,
)

router = APIRouter(prefix="/api/v1/experiments", tags=["experiments"])


@router.get("", response_model=ExperimentsPublic)
async def list_experiments(server: ServerDep) -> ExperimentsPublic:
    """Active experiments with their queue depth."""
    return await server.db.run(_experiments, broker=server.broker)


def _experiments(session: Session, broker: Broker) -> ExperimentsPublic:
    data = [ExperimentPublic(name=e.name, env=e.env, queue_depth=broker.queue_depth(e.name))
            for e in services.active_experiments(session, broker)]
    return ExperimentsPublic(data=data, count=len(data))


@router.get("/{experiment}/labels", response_model=LabelsPublic,
            responses={401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 404: {"model": ErrorPublic},
                       429: {"model": ErrorPublic, "description": "too many wrong tokens from this address (Retry-After)"}})
async def backfill_labels(experiment: Slug, _: TrainerDep, server: ServerDep,
                          after: Annotated[int, Query(ge=0, le=BIGINT_MAX)] = 0,
                          limit: Annotated[int, Query(ge=1, le=5000)] = 1000) -> LabelsPublic:
    """Labels with sequence number > after, oldest first, each with its query's states and goal:
    the trainer's backfill after a restart or a broker outage (admin or trainer token)."""
    return await server.db.run(_backfill, broker=server.broker, experiment=experiment, after=after, limit=limit)


def _backfill(session: Session, broker: Broker, *, experiment: str, after: int, limit: int) -> LabelsPublic:
    exp = services.get_experiment(session, broker, name=experiment)
    rows = services.labels_after(session, experiment=exp, after=after, limit=limit)
    data = [LabelRecord(seq=label.seq, label_id=label.id, query_id=label.query_id, annotator_id=label.annotator_id,
                        choice=Choice(label.choice), response_ms=label.response_ms,
                        created_at=utc(label.created_at), left_state=query.left_state,
                        right_state=query.right_state, goal=query.goal) for label, query in rows]
    return LabelsPublic(data=data, count=len(data), next_after=data[-1].seq if data else after,
                        latest_seq=services.latest_label_seq(session, experiment=exp))
