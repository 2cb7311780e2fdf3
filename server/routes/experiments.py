"""Experiments and the trainer's label backfill."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from huge.wire import Choice
from server import services
from server.deps import AdminDep, BrokerDep, SessionDep
from server.routes.queries import Slug
from server.schemas import (
    ErrorPublic,
    ExperimentPublic,
    ExperimentsPublic,
    LabelRecord,
    LabelsPublic,
)

router = APIRouter(prefix="/api/v1/experiments", tags=["experiments"])


@router.get("", response_model=ExperimentsPublic)
def list_experiments(session: SessionDep, broker: BrokerDep) -> ExperimentsPublic:
    """Active experiments with their queue depth."""
    data = [ExperimentPublic(name=e.name, env=e.env, queue_depth=broker.queue_depth(e.name))
            for e in services.active_experiments(session, broker)]
    return ExperimentsPublic(data=data, count=len(data))


@router.get("/{experiment}/labels", response_model=LabelsPublic,
            responses={401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 404: {"model": ErrorPublic}})
def backfill_labels(experiment: Slug, _: AdminDep, session: SessionDep, broker: BrokerDep,
                    after: Annotated[int, Query(ge=0)] = 0,
                    limit: Annotated[int, Query(ge=1, le=5000)] = 1000) -> LabelsPublic:
    """Labels with sequence number > after, oldest first (the trainer's backfill after a restart)."""
    exp = services.get_experiment(session, broker, name=experiment)
    rows = services.labels_after(session, experiment=exp, after=after, limit=limit)
    data = [LabelRecord(seq=r.seq, label_id=r.id, query_id=r.query_id, annotator_id=r.annotator_id,
                        choice=Choice(r.choice), response_ms=r.response_ms, created_at=r.created_at) for r in rows]
    return LabelsPublic(data=data, count=len(data), next_after=data[-1].seq if data else after)
