"""Database work of the service, as plain keyword-only functions; routes stay thin.

The two calls of every label, ``lease_query`` and ``answer_query``, are written once here; their
statements are the database's (``server.dialect``)."""

from __future__ import annotations

import datetime as dt
import time
from dataclasses import dataclass
from typing import Any, NoReturn

from sqlalchemy import BigInteger, func, literal, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from contract.broker import Broker, Delivery, LeasedQuery
from contract.wire import Choice
from server.db import Db, DuplicateRow, database_key
from server.dialect import LABELS_DONE, Dialect
from server.images import ImageCache
from server.models import Annotator, Experiment, Label, Query, new_id, now
from server.outbox import LabelDelivery, label_event
from server.schemas import UNKNOWN_ANNOTATOR


class ServiceError(Exception):
    status_code = 400

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class UnknownAnnotator(ServiceError):
    """A validly signed cookie for an annotator the database lacks (a reset with the same secret)."""

    status_code = 401

    def __init__(self) -> None:
        super().__init__(UNKNOWN_ANNOTATOR)


class NotFound(ServiceError):
    status_code = 404


class Conflict(ServiceError):
    status_code = 409


class Gone(ServiceError):
    status_code = 410


def ensure_experiment(session: Session, *, name: str, env: str | None = None) -> Experiment:
    experiment = session.scalar(select(Experiment).where(Experiment.name == name))
    if experiment is None:
        experiment = Experiment(name=name, env=env)
        session.add(experiment)
        try:
            session.commit()
        except IntegrityError:  # created concurrently by another process
            session.rollback()
            experiment = session.scalars(select(Experiment).where(Experiment.name == name)).one()
    return experiment


def get_experiment(session: Session, broker: Broker, *, name: str) -> Experiment:
    """The experiment's SQL row; created on first use when a trainer has announced it."""
    experiment = session.scalar(select(Experiment).where(Experiment.name == name))
    if experiment is None:
        announced = broker.experiments()
        if name not in announced:
            raise NotFound(f"no experiment named {name!r}")
        experiment = ensure_experiment(session, name=name, env=announced[name])
    return experiment


@dataclass(frozen=True)
class ExperimentRef:
    id: int
    name: str


# experiments are never renamed: cached per process, by database (tests run several) and name or id
_experiments: dict[tuple[str, str], ExperimentRef] = {}
_experiment_names: dict[tuple[str, int], str] = {}


def experiment_ref(session: Session, broker: Broker, *, name: str) -> ExperimentRef:
    """An experiment's id and name for the hot paths (leasing, answering), cached per process."""
    database = _database_key(session)
    ref = cached_experiment(database, name)
    if ref is None:
        row = get_experiment(session, broker, name=name)
        ref = _remember(database, ExperimentRef(row.id, row.name))
    return ref


def cached_experiment(database: str, name: str) -> ExperimentRef | None:
    return _experiments.get((database, name))


def cached_experiment_name(database: str, experiment_id: int) -> str | None:
    return _experiment_names.get((database, experiment_id))


def _remember(database: str, ref: ExperimentRef) -> ExperimentRef:
    _experiments[(database, ref.name)] = ref
    _experiment_names[(database, ref.id)] = ref.name
    return ref


def experiment_name(session: Session, *, experiment_id: int) -> str:
    database = _database_key(session)
    name = cached_experiment_name(database, experiment_id)
    if name is None:
        name = session.execute(select(Experiment.name).where(Experiment.id == experiment_id)).scalar_one()
        _remember(database, ExperimentRef(experiment_id, name))
    return name


def _database_key(session: Session) -> str:
    return database_key(session.get_bind().engine)


def active_experiments(session: Session, broker: Broker) -> list[Experiment]:
    known = set(session.scalars(select(Experiment.name)))
    for name, env in broker.experiments().items():
        if name not in known:
            ensure_experiment(session, name=name, env=env)
    return list(session.scalars(select(Experiment).where(Experiment.active).order_by(Experiment.name)))


def create_annotator(session: Session, **study_ids: str | None) -> Annotator:
    annotator = Annotator(**study_ids, last_seen_at=now())
    session.add(annotator)
    session.commit()
    return annotator


def set_demographics(session: Session, *, annotator_id: str, values: dict[str, str | None]) -> None:
    stmt = update(Annotator).where(Annotator.id == annotator_id).values(**values).returning(Annotator.id)
    if session.scalar(stmt) is None:
        raise UnknownAnnotator()
    session.commit()


def labels_done(session: Session, *, annotator_id: str) -> int:
    return int(session.connection().execute(LABELS_DONE, {"annotator_id": annotator_id}).scalar() or 0)


@dataclass(frozen=True)
class Lease:
    id: str  # the query's id
    lease_expires_at: dt.datetime


SEEN_EVERY_SECONDS = 30.0  # an annotator's last_seen_at is refreshed at most this often by leasing
SEEN_MAX = 100_000  # annotators whose last refresh is remembered per process (about 10 MB at most)
ANSWERED_RETRIES = 5  # leases per call that may bring queries answered (not yet completed in the broker) or superseded
_seen: dict[str, float] = {}


async def lease_query(db: Db, dialect: Dialect, broker: Broker, *, experiment: str, annotator_id: str,
                      images: ImageCache | None = None) -> tuple[Lease, int] | None:
    """Lease the next query to this annotator; its states go to SQL when first served. Returns the
    lease and how many labels this annotator has given (for the progress count); None when no
    query is waiting. With ``images`` (and the cache on) the query's PNGs come with the broker's
    lease (one round trip), for the image requests that follow. A second call before answering
    returns the same query with its remaining lease: the broker's open lease, whose expiry the
    query row keeps as the first call wrote it.

    The experiment (cached after its first use), the broker's lease on the event loop, then the
    dialect's lease statement: the query row on its first serving, the lease fields every time,
    at most every 30 s the annotator's last_seen_at, and the annotator's label count. A query
    someone has answered already (its completion still on its way to the broker: the outbox
    delivers it after the 201, and meanwhile its lease may lapse there) is completed by the
    broker's next lease, which brings another: a query takes one label. A lease whose statement
    commits after that of the lease the broker gave next (this one lapsed meanwhile) is not
    written: the row keeps the later lease, and this annotator gets another query."""
    if images is not None and images.max_bytes <= 0:  # the cache is off: no PNGs with the lease
        images = None
    ref = cached_experiment(db.key, experiment)
    if ref is None:
        ref = await db.run(experiment_ref, broker=broker, name=experiment)
    answered: str | None = None
    for _ in range(ANSWERED_RETRIES):
        # the lease's clock starts before the broker's does: the expiry we give is never later than
        # the moment the broker offers the query to someone else
        started = now()
        leased = await broker.lease_query(ref.name, annotator_id, images=images is not None, answered=answered)
        if leased is None:
            return None
        row, seen_at = _lease_row(leased, experiment=ref, annotator_id=annotator_id,
                                  lease_seconds=broker.lease_seconds, images=images, started=started)
        written = await dialect.lease_query(row, touch=seen_at is not None, again=leased.lease_left is not None)
        if seen_at is not None:
            if len(_seen) >= SEEN_MAX:  # anyone may start a session; the refresh rides in the lease's statement
                _seen.clear()
            _seen[annotator_id] = seen_at
        if not written.answered and written.lease_expires_at is not None:
            return Lease(leased.query.query_id, written.lease_expires_at), written.done
        # answered: completed by the next lease; superseded (a lapsed lease, since given to someone
        # else, whose statement committed after theirs): the broker has taken it from this annotator
        answered = leased.entry_id if written.answered else None
    return None  # (only answered or superseded queries came back: their completions are on their way; ask again)


def _lease_row(leased: LeasedQuery, *, experiment: ExperimentRef, annotator_id: str, lease_seconds: float,
               images: ImageCache | None, started: dt.datetime) -> tuple[dict[str, Any], float | None]:
    """The query row of a lease from the broker (its PNGs kept in ``images``) and the moment to
    remember as this annotator's last_seen_at refresh (None: not due)."""
    q = leased.query
    if images is not None:
        images.put(q.query_id, leased.images)
    stamp = now()
    expires = started + dt.timedelta(seconds=lease_seconds if leased.lease_left is None else leased.lease_left)
    row = {"id": q.query_id, "experiment_id": experiment.id, "left_state": q.left_state, "right_state": q.right_state,
           "goal": q.goal, "oracle_choice": q.oracle_choice.value if q.oracle_choice else None,
           "image_keys": {k: f"{q.query_id}:{k}" for k in ("goal", "left", "right")}, "first_served_at": stamp,
           "leased_to": annotator_id, "lease_expires_at": expires, "lease_entry_id": leased.entry_id}
    monotonic = time.monotonic()
    due = monotonic - _seen.get(annotator_id, -1e9) >= SEEN_EVERY_SECONDS
    return row, monotonic if due else None


async def answer_query(db: Db, dialect: Dialect, delivery: LabelDelivery, *, query_id: str, annotator_id: str,
                       choice: Choice, response_ms: int | None) -> Label:
    """Commit the label to SQL (the source of truth) and hand it to ``delivery``, which completes
    the query in the broker and publishes the label after the 201 is sent (a publish that fails
    is retried by the outbox: the rows with published_at NULL).

    The dialect's answer statement inserts the label only while this annotator holds an unexpired
    lease on the query and the annotator's row exists; when it takes nothing, a worker thread finds
    out why (401, 404, 409 or 410). A second answer racing the first fails on the unique (query,
    annotator) constraint: 409."""
    label = Label(id=new_id(), query_id=query_id, annotator_id=annotator_id, choice=choice.value,
                  response_ms=response_ms, created_at=now())  # not added to any session: the dialect inserts it
    values = {"id": label.id, "query_id": query_id, "annotator_id": annotator_id, "choice": label.choice,
              "response_ms": response_ms, "created_at": label.created_at}
    try:
        answered = await dialect.answer_query(values)
    except DuplicateRow:
        raise Conflict("you have already answered this query") from None
    if answered is None:
        await db.run(_refuse_answer, query_id=query_id, annotator_id=annotator_id)
    label.seq = answered.seq
    name = cached_experiment_name(db.key, answered.experiment_id)
    if name is None:
        name = await db.run(experiment_name, experiment_id=answered.experiment_id)
    delivery.put(label.seq, Delivery(name, answered.lease_entry_id, label_event(label)))
    return label


def _refuse_answer(session: Session, *, query_id: str, annotator_id: str) -> NoReturn:
    """Why an answer was not taken: no such annotator (401), no such query (404), answered already
    (409), or no lease (410)."""
    if session.scalar(select(Annotator.id).where(Annotator.id == annotator_id)) is None:
        raise UnknownAnnotator()
    if session.scalar(select(Query.id).where(Query.id == query_id)) is None:
        raise NotFound(f"no query {query_id!r}")
    if session.scalar(select(Label.id).where(Label.query_id == query_id, Label.annotator_id == annotator_id)):
        raise Conflict("you have already answered this query")
    raise Gone("the lease on this query has expired; ask for the next query")


def labels_after(session: Session, *, experiment: Experiment, after: int, limit: int) -> list[tuple[Label, Query]]:
    """The labels with seq > after, the cursor bound as a BIGINT: bound with the type of the
    INTEGER seq column it went out cast ``::INTEGER``, so a cursor past 2**31 - 1 failed the
    statement (a 500) where it should find nothing."""
    return [(label, query) for label, query in session.execute(
        select(Label, Query).join(Query, Label.query_id == Query.id)
        .where(Query.experiment_id == experiment.id, Label.seq > literal(after, BigInteger))
        .order_by(Label.seq).limit(limit)
    )]


def latest_label_seq(session: Session, *, experiment: Experiment) -> int:
    return int(session.scalar(select(func.max(Label.seq)).join(Query, Label.query_id == Query.id)
                              .where(Query.experiment_id == experiment.id)) or 0)
