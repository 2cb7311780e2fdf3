"""Admin API (bearer token or the dashboard's session cookie)."""

from __future__ import annotations

from fastapi import APIRouter

from huge.wire import Choice
from server import services
from server.deps import AdminDep, SessionDep
from server.models import Query
from server.schemas import AdminQueryPublic, ErrorPublic

router = APIRouter(prefix="/api/v1/admin", tags=["admin"])


@router.get("/queries/{query_id}", response_model=AdminQueryPublic,
            responses={401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 404: {"model": ErrorPublic}})
def admin_query(query_id: str, _: AdminDep, session: SessionDep) -> AdminQueryPublic:
    """A served query's states and goal (and the oracle's answer when the trainer supplied one)."""
    query = session.get(Query, query_id)
    if query is None:
        raise services.NotFound(f"no query {query_id!r} (queries reach SQL when first served)")
    return AdminQueryPublic(query_id=query.id, experiment=query.experiment.name, left_state=query.left_state,
                            right_state=query.right_state, goal=query.goal,
                            oracle_choice=Choice(query.oracle_choice) if query.oracle_choice else None)
