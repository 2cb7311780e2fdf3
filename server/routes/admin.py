"""Admin API (bearer token or the dashboard's session cookie; 429 after too many wrong tokens from one
address, ``server.deps.require_admin``)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response
from sqlalchemy.orm import Session

from contract.broker import Broker
from contract.wire import Choice
from server import services, stats
from server.deps import AdminDep, QueryIdDep, ServerDep
from server.models import Query
from server.routes.queries import Slug
from server.schemas import AdminQueryPublic, ErrorPublic

router = APIRouter(prefix="/api/v1/admin", tags=["admin"])


@router.get("/queries/{query_id}", response_model=AdminQueryPublic,
            responses={401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 429: {"model": ErrorPublic}, 404: {"model": ErrorPublic}})
async def admin_query(_: AdminDep, query_id: QueryIdDep, server: ServerDep) -> AdminQueryPublic:
    """A served query's states and goal (and the oracle's answer when the trainer supplied one)."""
    return await server.db.run(_admin_query, query_id=query_id)


def _admin_query(session: Session, *, query_id: str) -> AdminQueryPublic:
    query = session.get(Query, query_id)
    if query is None:
        raise services.NotFound(f"no query {query_id!r} (queries reach SQL when first served)")
    return AdminQueryPublic(query_id=query.id, experiment=query.experiment.name, left_state=query.left_state,
                            right_state=query.right_state, goal=query.goal,
                            oracle_choice=Choice(query.oracle_choice) if query.oracle_choice else None)


@router.get("/stats", responses={401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 429: {"model": ErrorPublic}})
async def admin_stats(_: AdminDep, server: ServerDep) -> dict:
    """Labels per experiment / hour / choice, annotators total and active now, per-annotator quality."""
    return await server.db.run(stats.dashboard_stats, broker=server.broker)


@router.get("/demographics", responses={401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 429: {"model": ErrorPublic}})
async def admin_demographics(_: AdminDep, server: ServerDep) -> dict:
    """Counts and percentages per demographics field (the paper's tables)."""
    return await server.db.run(stats.demographics_tables)


EXPORT_COLUMNS = ["label_id", "query_id", "annotator_id", "choice", "response_ms", "created_at", "oracle_choice",
                  "estimated_reliability", "left_state", "right_state", "goal"]


@router.get("/experiments/{experiment}/labels.{fmt}", response_class=Response,
            responses={200: {"content": {"text/csv": {}, "application/x-ndjson": {}}},
                       401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 429: {"model": ErrorPublic}, 404: {"model": ErrorPublic}})
async def export_labels(experiment: Slug, fmt: str, _: AdminDep, server: ServerDep) -> Response:
    """Every label of an experiment with its query's states, as CSV or JSONL."""
    if fmt not in ("csv", "jsonl"):
        raise HTTPException(404, "export formats are labels.csv and labels.jsonl")
    rows = await server.db.run(_export_rows, broker=server.broker, experiment=experiment)
    headers = {"Content-Disposition": f'attachment; filename="{experiment}-labels.{fmt}"'}
    if fmt == "jsonl":
        return Response("".join(json.dumps(r) + "\n" for r in rows), media_type="application/x-ndjson",
                        headers=headers)
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=EXPORT_COLUMNS)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in r.items()})
    return Response(out.getvalue(), media_type="text/csv", headers=headers)


def _export_rows(session: Session, broker: Broker, *, experiment: str) -> list[dict]:
    found = services.get_experiment(session, broker, name=experiment)
    return stats.export_rows(session, experiment=found, estimates=broker.reliability(found.name))


@router.get("/run/{name}.png", response_class=Response,
            responses={200: {"content": {"image/png": {}}}, 401: {"model": ErrorPublic}, 403: {"model": ErrorPublic}, 429: {"model": ErrorPublic},
                       404: {"model": ErrorPublic}})
def run_plot(name: str, request: Request, _: AdminDep) -> Response:
    """The embedded trainer's live plots (curves or heatmap), when this server runs beside it."""
    run_dir = request.app.state.server.settings.run_dir
    if name not in ("curves", "heatmap") or not run_dir:
        raise HTTPException(404, "no trainer plots on this server")
    path = Path(run_dir) / "run" / f"{name}.png"
    if not path.exists():
        raise HTTPException(404, f"{name}.png is not written yet (after the first evaluations)")
    return Response(path.read_bytes(), media_type="image/png", headers={"Cache-Control": "no-store"})
