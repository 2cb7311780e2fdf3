"""Committed labels on their way to the broker: the delivery queue, the published_at marks, and
the outbox thread that runs both and publishes whatever failed.

SQL is the source of truth: the answer's 201 waits for the label's commit only. Rows with
``published_at IS NULL`` are the outbox. Per server process one thread (``Outbox``) delivers the
labels its requests committed, in batches (``LabelDelivery``: one Redis round trip per batch),
writes the published_at marks of those in one UPDATE every couple of seconds (``PublishedMarks``),
and on the same timer, however busy its queue, publishes the labels whose delivery failed, or that
were still queued when their process died (``Outbox.publish_pending``). Delivery is at least once;
readers deduplicate by label id.
"""

from __future__ import annotations

import datetime as dt
import logging
import queue
import threading
import time

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from contract.broker import Broker, Delivery
from contract.wire import Choice, LabelPublic
from server.dialect import Dialect
from server.models import Experiment, Label, Query, now, utc

log = logging.getLogger(__name__)


def label_event(label: Label) -> LabelPublic:
    """A committed label as its event on the experiment's label stream."""
    return LabelPublic(label_id=label.id, query_id=label.query_id, choice=Choice(label.choice),
                       response_ms=label.response_ms, annotator_id=label.annotator_id,
                       created_at=None if label.created_at is None else utc(label.created_at))


class PublishedMarks:
    """Labels published since the last flush, whose published_at is still NULL in SQL.

    Marking each label in its own transaction cost three round trips per label; instead the
    server's outbox thread marks them all in one UPDATE every couple of seconds
    (``Outbox.flush_marks``). A mark lost in a crash only means the outbox publishes that label
    once more after its grace period (readers dedupe by label id)."""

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


class LabelDelivery:
    """Committed labels on their way to the broker, delivered by the outbox thread (``run``): the
    answer's 201 only waits for SQL, and each batch of labels that arrived meanwhile costs one
    Redis round trip (complete the queries, publish the events) instead of two per label inside
    the request. Published labels get their published_at mark through ``marks``; a label whose
    publish failed, or that was still queued when the process died, is published by the outbox
    (``Outbox.publish_pending``) after its grace period, and readers dedupe by label id."""

    def __init__(self, broker: Broker, marks: PublishedMarks, *, batch: int = 500):
        self.broker, self.marks, self.batch = broker, marks, batch
        self._queue: queue.SimpleQueue[tuple[int, Delivery]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._queued: dict[int, dt.datetime] = {}  # seq -> created_at of each label put and not yet delivered

    def put(self, seq: int, delivery: Delivery) -> None:
        if delivery.label.created_at is not None:
            with self._lock:
                self._queued[seq] = delivery.label.created_at
        self._queue.put((seq, delivery))

    def oldest_queued(self) -> dt.datetime | None:
        """When the oldest label still queued here was created (None: none is): the outbox leaves
        the labels from then on to this queue."""
        with self._lock:
            return min(self._queued.values(), default=None)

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
        finally:
            with self._lock:
                for seq, _ in items:
                    self._queued.pop(seq, None)
        for (seq, _), ok in zip(items, published, strict=True):
            if ok:
                self.marks.add(seq)
        return sum(published)

    def pending(self) -> int:
        return self._queue.qsize()


MARKS_PER_STATEMENT = 5000  # one bound parameter each; PostgreSQL takes at most 65,535 per statement
GRACE_SECONDS = 10.0  # a label's age before another process's outbox may publish it (its delivery may be on its way)


class Outbox:
    """One server process's outbox thread (``start``, ``stop``) with its ``delivery`` queue and
    published ``marks``."""

    def __init__(self, sessions: sessionmaker, broker: Broker, dialect: Dialect, *, interval_seconds: float = 2.0,
                 grace_seconds: float = GRACE_SECONDS):
        self.sessions, self.broker, self.dialect, self.interval_seconds = sessions, broker, dialect, interval_seconds
        self.grace_seconds = grace_seconds
        self.marks = PublishedMarks()
        self.delivery = LabelDelivery(broker, self.marks)
        # one thread per start: an app's lifespan may run nested (a test's second client), and each
        # lifespan's end stops the thread its own start began
        self._running: list[tuple[threading.Thread, threading.Event]] = []

    def start(self) -> None:
        stop = threading.Event()
        thread = threading.Thread(target=self.run, args=(stop,), name="outbox", daemon=True)
        thread.start()
        self._running.append((thread, stop))

    def stop(self, *, timeout: float = 30) -> None:
        """Stop the thread once it delivered what is queued (waiting at most ``timeout``)."""
        if not self._running:
            return
        thread, stop = self._running.pop()
        stop.set()
        thread.join(timeout=timeout)
        if thread.is_alive():
            log.warning("the outbox thread is still delivering %d labels at shutdown; the next start's outbox "
                        "publishes what it leaves", self.delivery.pending())

    def run(self, stop: threading.Event) -> None:
        """Deliver committed labels as they come; every ``interval_seconds``, whatever is queued,
        write the published_at marks and publish the labels whose delivery failed.

        The outbox takes only labels older than the oldest one still queued here, which this
        queue delivers itself: a backlog older than the grace is not published twice. (It used
        to wait for an empty queue instead, which under steady load never came: a failed
        publish then waited for the load to stop.)"""
        next_flush = time.monotonic() + self.interval_seconds
        while not stop.is_set():
            try:
                self.delivery.run(timeout=0.2)
                if time.monotonic() >= next_flush:
                    next_flush = time.monotonic() + self.interval_seconds
                    self._mark_published()
                    with self.sessions() as session:
                        sent = self.publish_pending(session, before=self.delivery.oldest_queued())
                    if sent:
                        log.info("published %d labels from the outbox", sent)
            except Exception:  # noqa: BLE001 - broker or SQL down, or a bug: log it, keep the thread alive
                log.warning("the outbox round failed; trying again", exc_info=True)
                stop.wait(1.0)
        while self.delivery.run(timeout=0) or self.delivery.pending():  # what was queued at shutdown
            pass
        self._mark_published()

    def _mark_published(self) -> None:
        try:
            with self.sessions() as session:
                self.flush_marks(session)
        except Exception as exc:  # noqa: BLE001 - SQL down: the marks wait for the next round
            # (a mark that never lands only means one more publish, which readers dedupe)
            log.warning("marking published labels failed (%s: %s); trying again next round", type(exc).__name__, exc)

    def flush_marks(self, session: Session) -> int:
        """Set published_at on every label published since the last flush (one relaxed transaction)."""
        seqs = self.marks.take()
        if not seqs:
            return 0
        try:
            self.dialect.relax_commit(session)
            stamp = now()
            for start in range(0, len(seqs), MARKS_PER_STATEMENT):
                session.execute(update(Label).where(Label.seq.in_(seqs[start:start + MARKS_PER_STATEMENT]),
                                                    Label.published_at.is_(None)).values(published_at=stamp))
            session.commit()
        except Exception:
            self.marks.put_back(seqs)
            raise
        return len(seqs)

    def publish_pending(self, session: Session, *, limit: int = 500, before: dt.datetime | None = None) -> int:
        """Publish labels whose delivery failed (the outbox), completing their queries too; returns
        how many went out.

        Only labels older than ``grace_seconds`` are taken, so a label still on its way through a
        delivery thread is not raced, and only those created ``before`` (the oldest label still in
        this process's delivery queue); the rows are locked (SKIP LOCKED), so two server processes
        never publish the same label twice (SQLite has no row locks: SQLAlchemy leaves the clause
        out there, and the embedded mode has one process)."""
        cutoff = now() - dt.timedelta(seconds=self.grace_seconds)
        if before is not None:
            cutoff = min(cutoff, before)
        stmt = (
            select(Label, Experiment.name, Query.lease_entry_id).join(Query, Label.query_id == Query.id)
            .join(Experiment, Query.experiment_id == Experiment.id)
            .where(Label.published_at.is_(None), Label.created_at < cutoff)
            .order_by(Label.seq).limit(limit).with_for_update(of=Label, skip_locked=True)
        )
        rows = session.execute(stmt).all()
        if not rows:
            return 0
        try:
            published = self.broker.deliver([Delivery(name, entry_id, label_event(label))
                                             for label, name, entry_id in rows])
            seqs = [label.seq for (label, _, _), ok in zip(rows, published, strict=True) if ok]
            if seqs:
                session.execute(update(Label).where(Label.seq.in_(seqs)).values(published_at=now()))
        finally:
            session.commit()  # once, so the batch's row locks hold until every label went out (or failed)
        return len(seqs)
