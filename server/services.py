"""Database work of the service, as plain keyword-only functions; routes stay thin."""

from __future__ import annotations

import datetime as dt
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NoReturn, cast

from psycopg.types.json import Json
from sqlalchemy import JSON, Engine, Table, bindparam, func, insert, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from contract.broker import Broker, Delivery, LeasedQuery
from contract.wire import Choice, LabelPublic
from server.db import DirectStatements, DuplicateRow
from server.images import ImageCache
from server.models import Annotator, Experiment, Label, Query, new_id

if TYPE_CHECKING:
    from server.deps import Db

log = logging.getLogger(__name__)


class ServiceError(Exception):
    status_code = 400

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class NotFound(ServiceError):
    status_code = 404


class Conflict(ServiceError):
    status_code = 409


class Gone(ServiceError):
    status_code = 410


def now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def utc(value: dt.datetime) -> dt.datetime:
    """SQLite hands back naive datetimes; they are UTC."""
    return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value


def _aware(value: dt.datetime | None) -> dt.datetime | None:
    return None if value is None else utc(value)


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


def database_key(engine: Engine) -> str:
    """What the caches above know a database by."""
    return str(engine.url)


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
    session.execute(update(Annotator).where(Annotator.id == annotator_id).values(**values))
    session.commit()


# The hot paths (leasing, answering) run statements built once: building a statement per call and
# the ORM's unit of work cost more CPU than the SQL round trips. On PostgreSQL each is a single
# self-committing statement (CTEs) on the event loop, one round trip where BEGIN, the statements
# and COMMIT took four or five; SQLite (the embedded mode) runs them one by one on the session's
# Core connection.
_queries, _labels, _annotators = (cast(Table, m.__table__) for m in (Query, Label, Annotator))
_COUNT_LABELS = select(func.count()).select_from(_labels).where(_labels.c.annotator_id == bindparam("annotator_id"))
_TOUCH_ANNOTATOR = (update(_annotators).where(_annotators.c.id == bindparam("b_id"))
                    .values(last_seen_at=bindparam("b_stamp")))
_LEASE_OF = (select(_queries.c.experiment_id, _queries.c.leased_to, _queries.c.lease_expires_at,
                    _queries.c.lease_entry_id).where(_queries.c.id == bindparam("query_id")))
_INSERT_LABEL = insert(_labels).returning(_labels.c.seq)
_RELAXED = text("SET LOCAL synchronous_commit TO OFF")
_QUERY_COLUMNS = ("id", "experiment_id", "left_state", "right_state", "goal", "oracle_choice", "image_keys",
                  "first_served_at", "leased_to", "lease_expires_at", "lease_entry_id")
# The two statements of every label on PostgreSQL, in psycopg's placeholders: each runs alone and
# commits itself (``DirectStatements``). The lease: the query row (or only its lease fields),
# last_seen_at when due, the annotator's label count; a lease lost in a crash is harmless (see
# lease_next_pg), so the commit skips the WAL flush.
_PG_LEASE = f"""
WITH relaxed AS (SELECT set_config('synchronous_commit', 'off', true) AS setting),
upsert AS (
    INSERT INTO queries ({", ".join(_QUERY_COLUMNS)}) VALUES ({", ".join(f"%({c})s" for c in _QUERY_COLUMNS)})
    ON CONFLICT (id) DO UPDATE SET leased_to = EXCLUDED.leased_to, lease_expires_at = EXCLUDED.lease_expires_at,
                                   lease_entry_id = EXCLUDED.lease_entry_id
    RETURNING 1),
touch AS (UPDATE annotators SET last_seen_at = %(first_served_at)s WHERE id = %(leased_to)s AND %(touch)s RETURNING 1)
SELECT (SELECT count(*) FROM labels WHERE annotator_id = %(leased_to)s) AS done, (SELECT setting FROM relaxed)
"""
_JSON_COLUMNS = tuple(c for c in _QUERY_COLUMNS if isinstance(_queries.c[c].type, JSON))
# the answer: inserted only while this annotator holds the lease (a durable commit); no row back
# means not found, answered before, or the lease ran out, which ``answer`` then tells apart
_LABEL_COLUMNS = ("id", "query_id", "annotator_id", "choice", "response_ms", "created_at")
_PG_ANSWER = f"""
WITH lease AS (
    SELECT experiment_id, lease_entry_id FROM queries
    WHERE id = %(query_id)s AND leased_to = %(annotator_id)s AND lease_expires_at >= %(created_at)s),
answer AS (
    INSERT INTO labels ({", ".join(_LABEL_COLUMNS)}) SELECT {", ".join(f"%({c})s" for c in _LABEL_COLUMNS)} FROM lease
    RETURNING seq)
SELECT answer.seq, lease.experiment_id, lease.lease_entry_id FROM answer CROSS JOIN lease
"""


def _sqlite_lease_upsert() -> Any:
    """INSERT a query row, or on conflict only renew its lease fields (the SQLite path of the lease)."""
    from sqlalchemy.dialects import sqlite

    stmt = sqlite.insert(_queries)
    return stmt.on_conflict_do_update(
        index_elements=[_queries.c.id],
        set_={c: stmt.excluded[c] for c in ("leased_to", "lease_expires_at", "lease_entry_id")})


_SQLITE_LEASE = _sqlite_lease_upsert()


def labels_done(session: Session, *, annotator_id: str) -> int:
    return int(session.connection().execute(_COUNT_LABELS, {"annotator_id": annotator_id}).scalar() or 0)


@dataclass(frozen=True)
class Lease:
    id: str  # the query's id
    lease_expires_at: dt.datetime


SEEN_EVERY_SECONDS = 30.0  # an annotator's last_seen_at is refreshed at most this often by leasing
_seen: dict[str, float] = {}


def lease_next(session: Session, broker: Broker, *, experiment: Experiment | ExperimentRef,
               annotator_id: str, images: ImageCache | None = None) -> tuple[Lease, int] | None:
    """Lease the next query to this annotator; its states go to SQL when first served. Returns the
    lease and how many labels this annotator has given (for the progress count). With ``images``
    the query's PNGs come with the lease (one round trip), for the image requests that follow.

    One transaction: an upsert (the query row on its first serving, the lease fields every
    time), at most every 30 s the annotator's last_seen_at, and the annotator's label count. This
    is the SQLite path (the embedded mode); on PostgreSQL ``lease_next_pg`` does the same in one
    statement."""
    if session.get_bind().dialect.name != "sqlite":
        raise RuntimeError("lease_next is the SQLite path; on PostgreSQL the server leases with lease_next_pg")
    leased = broker.lease_query(experiment.name, annotator_id, images=images is not None)
    if leased is None:
        return None
    row, lease, seen_at = _lease_row(leased, experiment=experiment, annotator_id=annotator_id,
                                     lease_seconds=broker.lease_seconds, images=images)
    connection = session.connection()
    connection.execute(_SQLITE_LEASE, row)
    if seen_at is not None:
        connection.execute(_TOUCH_ANNOTATOR, {"b_id": annotator_id, "b_stamp": row["first_served_at"]})
    done = labels_done(session, annotator_id=annotator_id)
    session.commit()
    _mark_seen(annotator_id, seen_at)
    return lease, done


async def lease_next_pg(direct: DirectStatements, broker: Broker, *, experiment: ExperimentRef, annotator_id: str,
                        images: ImageCache | None = None) -> tuple[Lease, int] | None:
    """``lease_next`` on PostgreSQL, on the event loop: the broker's lease (with the images) and one
    self-committing statement (``_PG_LEASE``). That commit need not wait for the WAL flush: a lease
    lost in a crash only means the query is offered again (the broker holds the lease); a query row
    lost that way makes its answer a 404 until it is served again (and any later durable commit,
    such as a label's, flushes the earlier WAL too)."""
    leased = await broker.lease_query_async(experiment.name, annotator_id, images=images is not None)
    if leased is None:
        return None
    row, lease, seen_at = _lease_row(leased, experiment=experiment, annotator_id=annotator_id,
                                     lease_seconds=broker.lease_seconds, images=images)
    params = {**row, **{c: Json(row[c]) for c in _JSON_COLUMNS}, "touch": seen_at is not None}
    result = await direct.one_async(_PG_LEASE, params)
    assert result is not None, "the lease statement returns one row"
    _mark_seen(annotator_id, seen_at)
    return lease, int(result[0])


def _lease_row(leased: LeasedQuery, *, experiment: Experiment | ExperimentRef, annotator_id: str,
               lease_seconds: float, images: ImageCache | None) -> tuple[dict[str, Any], Lease, float | None]:
    """The query row of a lease just taken (its PNGs kept in ``images``), the lease, and the
    moment to remember as this annotator's last_seen_at refresh (None: not due)."""
    q = leased.query
    if images is not None:
        images.put(q.query_id, leased.images)
    stamp = now()
    expires = stamp + dt.timedelta(seconds=lease_seconds)
    row = {"id": q.query_id, "experiment_id": experiment.id, "left_state": q.left_state, "right_state": q.right_state,
           "goal": q.goal, "oracle_choice": q.oracle_choice.value if q.oracle_choice else None,
           "image_keys": {k: f"{q.query_id}:{k}" for k in ("goal", "left", "right")}, "first_served_at": stamp,
           "leased_to": annotator_id, "lease_expires_at": expires, "lease_entry_id": leased.entry_id}
    monotonic = time.monotonic()
    due = monotonic - _seen.get(annotator_id, -1e9) >= SEEN_EVERY_SECONDS
    return row, Lease(q.query_id, expires), monotonic if due else None


def _mark_seen(annotator_id: str, seen_at: float | None) -> None:
    if seen_at is not None:
        _seen[annotator_id] = seen_at


async def serve_next(db: Db, broker: Broker, *, experiment: str, annotator_id: str,
                     images: ImageCache | None = None) -> tuple[Lease, int] | None:
    """The next-query request: the experiment (cached after its first use), then the lease, on
    PostgreSQL on the event loop, on SQLite in a worker thread."""
    if images is not None and images.max_bytes <= 0:  # the cache is off: no PNGs with the lease
        images = None
    ref = cached_experiment(db.key, experiment)
    if ref is None:
        ref = await db.run(experiment_ref, broker=broker, name=experiment)
    if db.direct is None:
        return await db.run(lease_next, broker=broker, experiment=ref, annotator_id=annotator_id, images=images)
    return await lease_next_pg(db.direct, broker, experiment=ref, annotator_id=annotator_id, images=images)


def _relaxed_commit(session: Session) -> None:
    """This transaction's commit does not wait for the WAL flush (PostgreSQL): for rows whose loss
    in a crash is harmless (leases, publish marks), never for labels."""
    connection = session.connection()
    if connection.dialect.name == "postgresql":
        connection.execute(_RELAXED)


class PublishedMarks:
    """Labels published since the last flush, whose published_at is still NULL in SQL.

    Marking each label in its own transaction cost three round trips per label; instead the
    server's outbox thread marks them all in one UPDATE every couple of seconds (``flush_marks``).
    A mark lost in a crash only means the outbox publishes that label once more after its grace
    period (readers dedupe by label id)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seqs: list[int] = []

    def add(self, seq: int) -> None:
        with self._lock:
            self._seqs.append(seq)

    def take(self) -> list[int]:
        with self._lock:
            seqs, self._seqs = self._seqs, []
        return seqs

    def put_back(self, seqs: list[int]) -> None:
        with self._lock:
            self._seqs[:0] = seqs


MARKS_PER_STATEMENT = 5000  # one bound parameter each; PostgreSQL takes at most 65,535 per statement


def flush_marks(session: Session, marks: PublishedMarks) -> int:
    """Set published_at on every label published since the last flush (one relaxed transaction)."""
    seqs = marks.take()
    if not seqs:
        return 0
    try:
        _relaxed_commit(session)
        stamp = now()
        for start in range(0, len(seqs), MARKS_PER_STATEMENT):
            session.execute(update(Label).where(Label.seq.in_(seqs[start:start + MARKS_PER_STATEMENT]),
                                                Label.published_at.is_(None)).values(published_at=stamp))
        session.commit()
    except Exception:
        marks.put_back(seqs)
        raise
    return len(seqs)



def record_label(session: Session, *, query_id: str, annotator_id: str, choice: Choice,
                 response_ms: int | None, delivery: LabelDelivery) -> Label:
    """Commit the label to SQL (the source of truth) and hand it to ``delivery``, which completes
    the query in the broker and publishes the label after the 201 is sent; a publish that fails is
    retried by ``publish_pending`` (the rows with published_at NULL are the outbox).

    One transaction: read the lease, insert, commit. This is the SQLite path (the embedded mode);
    on PostgreSQL ``answer`` does the same in one durably committed statement. A second answer by
    the same annotator fails on the unique (query, annotator) constraint: 409."""
    label, values = _new_label(query_id=query_id, annotator_id=annotator_id, choice=choice, response_ms=response_ms)
    try:
        connection = session.connection()
        lease = connection.execute(_LEASE_OF, {"query_id": query_id}).one_or_none()
        expires = None if lease is None else _aware(lease.lease_expires_at)
        if lease is None or lease.leased_to != annotator_id or expires is None or expires < label.created_at:
            _refuse_answer(session, query_id=query_id, annotator_id=annotator_id)
        label.seq = connection.execute(_INSERT_LABEL, values).scalar_one()
        session.commit()
    except IntegrityError as exc:
        session.rollback()
        if not _unique_violation(exc):
            raise
        raise Conflict("you have already answered this query") from None
    name = experiment_name(session, experiment_id=lease.experiment_id)
    delivery.put(label.seq, Delivery(name, lease.lease_entry_id, _event(label)))
    return label


async def answer(db: Db, delivery: LabelDelivery, *, query_id: str, annotator_id: str, choice: Choice,
                 response_ms: int | None) -> Label:
    """The answer request: ``record_label``, on PostgreSQL as one statement on the event loop
    (``_PG_ANSWER``: inserted only while this annotator holds the lease), on SQLite in a worker
    thread. When the statement takes nothing, a worker thread finds out why (404, 409 or 410)."""
    if db.direct is None:
        return await db.run(record_label, query_id=query_id, annotator_id=annotator_id, choice=choice,
                            response_ms=response_ms, delivery=delivery)
    label, values = _new_label(query_id=query_id, annotator_id=annotator_id, choice=choice, response_ms=response_ms)
    try:
        found = await db.direct.one_async(_PG_ANSWER, values)
    except DuplicateRow:
        raise Conflict("you have already answered this query") from None
    if found is None:
        await db.run(_refuse_answer, query_id=query_id, annotator_id=annotator_id)
    label.seq, experiment_id, entry_id = found
    name = cached_experiment_name(db.key, experiment_id)
    if name is None:
        name = await db.run(experiment_name, experiment_id=experiment_id)
    delivery.put(label.seq, Delivery(name, entry_id, _event(label)))
    return label


def _new_label(*, query_id: str, annotator_id: str, choice: Choice,
               response_ms: int | None) -> tuple[Label, dict[str, Any]]:
    """A label (not added to any session: inserted by Core or psycopg) and its row's values."""
    label = Label(id=new_id(), query_id=query_id, annotator_id=annotator_id, choice=choice.value,
                  response_ms=response_ms, created_at=now())
    values = {"id": label.id, "query_id": query_id, "annotator_id": annotator_id, "choice": label.choice,
              "response_ms": response_ms, "created_at": label.created_at}
    return label, values


class LabelDelivery:
    """Committed labels on their way to the broker, delivered by one background thread per server
    process (``run``): the answer's 201 only waits for SQL, and each batch of labels that arrived
    meanwhile costs one Redis round trip (complete the queries, publish the events) instead of two
    per label inside the request. Published labels get their published_at mark through ``marks``;
    a label whose publish failed, or that was still queued when the process died, is published
    by the outbox (``publish_pending``) after its grace period, and readers dedupe by label id."""

    def __init__(self, broker: Broker, marks: PublishedMarks, *, batch: int = 500):
        self.broker, self.marks, self.batch = broker, marks, batch
        self._queue: queue.SimpleQueue[tuple[int, Delivery]] = queue.SimpleQueue()

    def put(self, seq: int, delivery: Delivery) -> None:
        self._queue.put((seq, delivery))

    def run(self, *, timeout: float) -> int:
        """Deliver what is queued (waiting up to ``timeout`` for the first); returns how many were published."""
        try:
            items = [self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()]
        except queue.Empty:
            return 0
        while len(items) < self.batch:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                break
        try:
            published = self.broker.deliver([d for _, d in items])
        except Exception:  # noqa: BLE001 - the labels are safe in SQL; the outbox publishes them later
            log.warning("delivering %d labels to the broker failed; they stay in the outbox", len(items), exc_info=True)
            return 0
        for (seq, _), ok in zip(items, published, strict=True):
            if ok:
                self.marks.add(seq)
        return sum(published)

    def pending(self) -> int:
        return self._queue.qsize()


def _refuse_answer(session: Session, *, query_id: str, annotator_id: str) -> NoReturn:
    """Why an answer was not taken: no such query (404), answered already (409), or no lease (410)."""
    if session.scalar(select(Query.id).where(Query.id == query_id)) is None:
        raise NotFound(f"no query {query_id!r}")
    if session.scalar(select(Label.id).where(Label.query_id == query_id, Label.annotator_id == annotator_id)):
        raise Conflict("you have already answered this query")
    raise Gone("the lease on this query has expired; ask for the next query")


def _unique_violation(exc: IntegrityError) -> bool:
    """A unique constraint (not, say, a foreign key) refused the row: PostgreSQL 23505 or SQLite's UNIQUE."""
    return getattr(exc.orig, "sqlstate", None) == "23505" or "UNIQUE constraint failed" in str(exc.orig)


def _event(label: Label) -> LabelPublic:
    return LabelPublic(label_id=label.id, query_id=label.query_id, choice=Choice(label.choice),
                       response_ms=label.response_ms, annotator_id=label.annotator_id,
                       created_at=_aware(label.created_at))


def publish_pending(session: Session, broker: Broker, *, limit: int = 500, grace_seconds: float = 10.0) -> int:
    """Publish labels whose delivery failed (the outbox), completing their queries too; returns how
    many went out.

    Only labels older than ``grace_seconds`` are taken, so a label still on its way through a
    delivery thread is not raced; on PostgreSQL the rows are locked (SKIP LOCKED), so two server
    processes never publish the same label twice."""
    stmt = (
        select(Label, Experiment.name, Query.lease_entry_id).join(Query, Label.query_id == Query.id)
        .join(Experiment, Query.experiment_id == Experiment.id)
        .where(Label.published_at.is_(None), Label.created_at < now() - dt.timedelta(seconds=grace_seconds))
        .order_by(Label.seq).limit(limit)
    )
    if session.get_bind().dialect.name == "postgresql":
        stmt = stmt.with_for_update(of=Label, skip_locked=True)
    rows = session.execute(stmt).all()
    if not rows:
        return 0
    try:
        published = broker.deliver([Delivery(name, entry_id, _event(label)) for label, name, entry_id in rows])
        seqs = [label.seq for (label, _, _), ok in zip(rows, published, strict=True) if ok]
        if seqs:
            session.execute(update(Label).where(Label.seq.in_(seqs)).values(published_at=now()))
    finally:
        session.commit()  # once, so the batch's row locks hold until every label went out (or failed)
    return len(seqs)


def labels_after(session: Session, *, experiment: Experiment, after: int, limit: int) -> list[tuple[Label, Query]]:
    return [(label, query) for label, query in session.execute(
        select(Label, Query).join(Query, Label.query_id == Query.id)
        .where(Query.experiment_id == experiment.id, Label.seq > after).order_by(Label.seq).limit(limit)
    )]


def latest_label_seq(session: Session, *, experiment: Experiment) -> int:
    return int(session.scalar(select(func.max(Label.seq)).join(Query, Label.query_id == Query.id)
                              .where(Query.experiment_id == experiment.id)) or 0)
