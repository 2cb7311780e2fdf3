"""Aggregates for the admin dashboard: label counts, annotators, demographics, per-annotator quality,
and the labels the broker has not had yet."""

from __future__ import annotations

import datetime as dt
import statistics
from collections import Counter, defaultdict

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from contract.broker import Broker
from server.models import Annotator, Experiment, Label, Query, now, utc
from server.services import active_experiments

DEMOGRAPHICS = ("country", "nationality", "gender", "age_group", "education", "ethnicity")
ACTIVE_MINUTES = 5
UNDELIVERED_AFTER_S = 60  # the outbox retries every couple of seconds: a label this old and unpublished is stuck


def dashboard_stats(session: Session, broker: Broker, *, hours: int = 24) -> dict:
    stamp = now()
    experiments = []
    for e in active_experiments(session, broker):
        count = session.scalar(select(func.count()).select_from(Label).join(Query).where(Query.experiment_id == e.id))
        experiments.append({"name": e.name, "env": e.env, "queue_depth": broker.queue_depth(e.name),
                            "labels": int(count or 0)})
    by_choice = dict(session.execute(select(Label.choice, func.count()).group_by(Label.choice)).all())
    since = stamp - dt.timedelta(hours=hours)
    per_hour: Counter[str] = Counter()
    for (created,) in session.execute(select(Label.created_at).where(Label.created_at >= since)):
        per_hour[utc(created).strftime("%Y-%m-%dT%H:00Z")] += 1
    hours_axis = [(stamp - dt.timedelta(hours=h)).strftime("%Y-%m-%dT%H:00Z") for h in range(hours - 1, -1, -1)]
    active_since = stamp - dt.timedelta(minutes=ACTIVE_MINUTES)
    return {
        "experiments": experiments,
        "labels": {"total": int(sum(by_choice.values())),
                   "by_choice": {c: int(by_choice.get(c, 0)) for c in ("left", "right", "unknown")},
                   "per_hour": [{"hour": h, "count": per_hour.get(h, 0)} for h in hours_axis]},
        "annotators": {
            "total": int(session.scalar(select(func.count()).select_from(Annotator)) or 0),
            "active_now": int(session.scalar(select(func.count()).select_from(Annotator)
                                             .where(Annotator.last_seen_at >= active_since)) or 0),
            "active_window_minutes": ACTIVE_MINUTES,
        },
        "per_annotator": per_annotator(session, estimates=trainer_estimates(broker, [e["name"] for e in experiments])),
        "outbox": undelivered(session, before=stamp - dt.timedelta(seconds=UNDELIVERED_AFTER_S)),
        "generated_at": stamp.isoformat(),
    }


def undelivered(session: Session, *, before: dt.datetime) -> dict:
    """Labels committed before ``before`` that the outbox has not marked as published to the broker
    (published_at NULL), so the trainer may not have them: above zero, the outbox keeps failing (the
    server's warnings say why). The trainer's own channel failures are in its summary.json, in a
    process this server cannot see."""
    count, oldest = session.execute(select(func.count(), func.min(Label.created_at))
                                    .where(Label.published_at.is_(None), Label.created_at < before)).one()
    return {"undelivered": int(count or 0), "undelivered_after_s": UNDELIVERED_AFTER_S,
            "oldest_undelivered_at": None if oldest is None else utc(oldest).isoformat()}


def trainer_estimates(broker: Broker, experiments: list[str]) -> dict[str, float]:
    """Each annotator's reliability as the trainers last estimated it (the goal selector's model,
    published through the broker); an annotator of several experiments gets the lowest estimate."""
    out: dict[str, float] = {}
    for name in experiments:
        for annotator, estimate in broker.reliability(name).items():
            out[annotator] = min(estimate, out.get(annotator, estimate))
    return out


def per_annotator(session: Session, limit: int = 200, *, estimates: dict[str, float] | None = None) -> list[dict]:
    rows = session.execute(select(Label.annotator_id, Label.choice, Label.response_ms, Query.oracle_choice)
                           .join(Query, Label.query_id == Query.id)).all()
    grouped: dict[str, list] = defaultdict(list)
    for row in rows:
        grouped[row.annotator_id].append(row)
    out = []
    for annotator_id, labels in grouped.items():
        times = [r.response_ms for r in labels if r.response_ms is not None]
        judged = [r for r in labels if r.oracle_choice and r.choice != "unknown"]
        out.append({
            "annotator_id": annotator_id, "labels": len(labels),
            "skip_rate": sum(r.choice == "unknown" for r in labels) / len(labels),
            "median_response_ms": statistics.median(times) if times else None,
            "oracle_agreement": (sum(r.choice == r.oracle_choice for r in judged) / len(judged)) if judged else None,
            "estimated_reliability": (estimates or {}).get(annotator_id),
        })
    out.sort(key=lambda r: -r["labels"])
    return out[:limit]


def demographics_tables(session: Session) -> dict:
    """The paper's tables: per field, counts and percentages over annotators who answered anything."""
    annotators = list(session.scalars(select(Annotator)))
    tables = {}
    for name in DEMOGRAPHICS:
        counts = Counter(getattr(a, name) or "(no answer)" for a in annotators)
        total = sum(counts.values()) or 1
        tables[name] = [{"value": v, "count": c, "percent": round(100 * c / total, 1)}
                        for v, c in counts.most_common()]
    return {"annotators": len(annotators), "tables": tables}


def export_rows(session: Session, *, experiment: Experiment, estimates: dict[str, float] | None = None) -> list[dict]:
    """Every label with its query's states, and its annotator's reliability as the trainer last
    estimated it in this experiment (None before any estimate)."""
    estimates = estimates or {}
    rows = session.execute(
        select(Label, Query).join(Query, Label.query_id == Query.id)
        .where(Query.experiment_id == experiment.id).order_by(Label.seq)
    ).all()
    return [{"label_id": label.id, "query_id": label.query_id, "annotator_id": label.annotator_id,
             "choice": label.choice, "response_ms": label.response_ms,
             "created_at": utc(label.created_at).isoformat(), "oracle_choice": query.oracle_choice,
             "estimated_reliability": estimates.get(label.annotator_id),
             "left_state": query.left_state, "right_state": query.right_state, "goal": query.goal}
            for label, query in rows]
