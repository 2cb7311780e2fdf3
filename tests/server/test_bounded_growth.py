"""Bounded growth (issue 23): the label stream is trimmed below what its readers acknowledged, the
outbox retries failed publishes however busy it is, /readyz waits for the migrations, and a failed
migration never prints the database's password. Against the real PostgreSQL and Redis."""

from __future__ import annotations

import datetime as dt
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from contract import keys
from contract.broker import Broker, Delivery, InProcessBroker, RedisBroker
from contract.wire import Choice, LabelPublic
from server import db
from server.app import create_app
from server.dialect import dialect_for
from server.models import Annotator, Experiment, Label, Query, now
from server.outbox import Outbox
from server.settings import Settings
from tests.utils.services import (
    REDIS_URL,
    delete_prefix,
    fresh_postgres_database,
    fresh_prefix,
    redis_or_fail,
)

ROOT = Path(__file__).resolve().parents[2]


def wire_label() -> LabelPublic:
    return LabelPublic(label_id=str(uuid.uuid4()), query_id=str(uuid.uuid4()), choice=Choice.LEFT, response_ms=700,
                       created_at=now())


# ==================================================================================================
# The label stream


@pytest.fixture(params=["redis", "in_process"])
def broker(request):
    if request.param == "in_process":
        yield InProcessBroker()
        return
    client = redis_or_fail()
    prefix = fresh_prefix()
    yield RedisBroker(REDIS_URL, prefix=prefix)
    delete_prefix(client, prefix)


def kept(broker: Broker, experiment: str) -> int:
    """Label events the broker still holds for the experiment."""
    if isinstance(broker, RedisBroker):
        return int(broker.redis.xlen(keys.label_stream(broker.prefix, experiment)))
    return len(broker._labels[experiment].entries)  # noqa: SLF001 - the in-process log has no public length


def test_acked_labels_leave_the_stream_and_every_unacked_one_is_still_read(broker):
    labels = [wire_label() for _ in range(300)]
    for label in labels:
        broker.publish_label("exp", label)
    first = broker.read_labels("exp", "trainer", count=200)
    assert [e.label for e in first] == labels[:200]
    broker.ack_labels("exp", [e.entry_id for e in first[:100] + first[150:]])  # 100..149 stay pending
    assert kept(broker, "exp") == 200, "trimmed up to the first entry not acked, no further"

    again = broker.read_labels("exp", "trainer", count=500)  # the trainer's at-least-once: pending first
    assert [e.label for e in again] == labels[100:150]
    broker.ack_labels("exp", [e.entry_id for e in again])
    assert kept(broker, "exp") == 100, "only the never-delivered ones are left"
    rest = broker.read_labels("exp", "trainer", count=500)
    assert [e.label for e in rest] == labels[200:]
    broker.ack_labels("exp", [e.entry_id for e in rest])
    assert kept(broker, "exp") == 0
    assert broker.read_labels("exp", "trainer") == []
    late = wire_label()
    broker.publish_label("exp", late)
    assert [e.label for e in broker.read_labels("exp", "trainer")] == [late]


def test_the_stream_keeps_what_any_consumer_group_still_needs():
    """Trimmed to the smallest id a group still needs: another group's first pending entry holds it."""
    client = redis_or_fail()
    prefix = fresh_prefix()
    broker = RedisBroker(REDIS_URL, prefix=prefix)
    stream = keys.label_stream(prefix, "exp")
    try:
        labels = [wire_label() for _ in range(300)]
        for label in labels[:10]:
            broker.publish_label("exp", label)
        client.xgroup_create(stream, "audit", id="0")
        for label in labels[10:]:
            broker.publish_label("exp", label)
        audit = client.xreadgroup("audit", "reader", {stream: ">"}, count=50)[0][1]
        client.xack(stream, "audit", *[entry_id for entry_id, _ in audit[:20]])  # 20..49 pending in "audit"
        events = broker.read_labels("exp", "trainer", count=500)
        broker.ack_labels("exp", [e.entry_id for e in events])
        assert kept(broker, "exp") == 280
        still = client.xreadgroup("audit", "reader", {stream: "0"}, count=100)[0][1]
        assert [LabelPublic.model_validate_json(f[b"label"]) for _, f in still] == labels[20:50]
    finally:
        delete_prefix(client, prefix)


# ==================================================================================================
# The outbox


@pytest.fixture
def database():
    url, drop = fresh_postgres_database()
    db.upgrade(url)
    engine = db.make_engine(url, pool_size=4)
    try:
        yield db.session_factory(engine)
    finally:
        engine.dispose()
        drop()


def committed_label(sessions, *, age_seconds: float = 0.0) -> Label:
    """A label committed to SQL whose event is not published yet (published_at NULL)."""
    with sessions() as session:
        experiment = session.scalar(select(Experiment).where(Experiment.name == "exp"))
        if experiment is None:
            experiment = Experiment(name="exp", env="four_rooms")
            session.add(experiment)
            session.flush()
        query = Query(id=str(uuid.uuid4()), experiment_id=experiment.id, left_state=[0.1, 0.2],
                      right_state=[0.3, 0.4], goal=[0.8, 0.7])
        annotator = Annotator(id=str(uuid.uuid4()))
        session.add_all([query, annotator])
        session.flush()
        label = Label(id=str(uuid.uuid4()), query_id=query.id, annotator_id=annotator.id, choice="left",
                      response_ms=700, created_at=now() - dt.timedelta(seconds=age_seconds))
        session.add(label)
        session.commit()
        return label


class SlowFlakyBroker(InProcessBroker):
    """Each delivery takes a while (a busy Redis: the queue always holds the next labels), and the
    first publish of one chosen label fails."""

    def __init__(self, failing: str):
        super().__init__()
        self.failing, self.failed_at, self.published_at = failing, None, None
        self.others_at: list[float] = []  # when each other label was delivered

    def deliver(self, deliveries):
        time.sleep(0.02)
        published = []
        for d in deliveries:
            if d.label.label_id != self.failing:
                self.others_at.append(time.monotonic())
            if d.label.label_id == self.failing and self.failed_at is None:
                self.failed_at = time.monotonic()
                published.append(False)
                continue
            if d.label.label_id == self.failing:
                self.published_at = time.monotonic()
            published.extend(super().deliver([d]))
        return published


def test_the_outbox_retries_a_failed_publish_while_new_labels_keep_coming(database):
    label = committed_label(database, age_seconds=60)  # past the grace already
    broker = SlowFlakyBroker(label.id)
    dialect = dialect_for(db.Db(database, threads=1), connections=1)
    interval = 0.4
    outbox = Outbox(database, broker, dialect, interval_seconds=interval)
    outbox.delivery.put(label.seq, Delivery("exp", None, LabelPublic(
        label_id=label.id, query_id=label.query_id, choice=Choice.LEFT, response_ms=700, created_at=label.created_at)))
    stop = threading.Event()

    def keep_answering() -> None:  # other labels, one every 2 ms: the delivery queue is never empty
        seq = 10**9
        while not stop.is_set():
            seq += 1
            outbox.delivery.put(seq, Delivery("exp", None, wire_label()))
            time.sleep(0.002)

    feeder = threading.Thread(target=keep_answering, daemon=True)
    feeder.start()
    outbox.start()
    try:
        deadline = time.monotonic() + 10
        while broker.published_at is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert broker.failed_at is not None, "the delivery tried it first"
        assert broker.published_at is not None, "the outbox never retried it while labels kept coming"
        assert broker.published_at - broker.failed_at < 2 * interval + 0.3, "by the next round or the one after"
        # the premise, checked: other labels went out between the failure and the retry (a pending()
        # count read afterwards can be 0 on a loaded machine, where the feeder falls behind)
        assert any(broker.failed_at < t < broker.published_at for t in broker.others_at), "labels kept coming"
    finally:
        stop.set()
        feeder.join()
        outbox.stop()
    with database() as session:
        assert session.get(Label, label.seq).published_at is not None


def test_the_outbox_leaves_the_labels_still_queued_here_to_the_queue(database):
    """A backlog older than the grace is not published twice: only labels created before the
    oldest one still queued in this process are the outbox's."""
    older = committed_label(database, age_seconds=60)
    queued = committed_label(database, age_seconds=30)
    outbox = Outbox(database, InProcessBroker(), dialect_for(db.Db(database, threads=1), connections=1))
    with database() as session:
        assert outbox.publish_pending(session, before=queued.created_at) == 1
    with database() as session:
        assert session.get(Label, older.seq).published_at is not None
        assert session.get(Label, queued.seq).published_at is None


# ==================================================================================================
# Readiness and migrations


def settings_for(url: str, prefix: str) -> Settings:
    return Settings(_env_file=None, env="test", database_url=url, redis_url=REDIS_URL, key_prefix=prefix,
                    admin_token="admin-token-for-tests-0123456789", secret_key="secret-for-tests-0123456789abcdef",
                    allowed_hosts=["testserver"])


def test_readyz_is_503_until_the_database_is_migrated():
    client = redis_or_fail()
    url, drop = fresh_postgres_database()
    prefix = fresh_prefix()
    try:
        with TestClient(create_app(settings_for(url, prefix)), base_url="http://testserver") as http:
            never = http.get("/readyz")
            assert never.status_code == 503
            body = never.json()
            assert body["status"] == "not ready" and body["sql"] and body["broker"]
            assert body["schema"] == {"revision": None, "expected": "0002"}
            assert "never migrated" in body["detail"] and "huge db upgrade" in body["detail"]

            db.upgrade(url)
            ready = http.get("/readyz")
            assert ready.status_code == 200
            assert ready.json() == {"status": "ready", "sql": True, "broker": True}

            db.downgrade(url, "base")  # the version table is there, and empty
            assert http.get("/readyz").json()["schema"] == {"revision": None, "expected": "0002"}
    finally:
        delete_prefix(client, prefix)
        drop()


PASSWORD = "s3cret-Pw-91"


@pytest.mark.parametrize("url", [
    f"postgresql+psycopg://alice:{PASSWORD}@127.0.0.1:1/huge",  # nothing listens there
    f"postgresql+psycopg://postgres:{PASSWORD}@127.0.0.1:5432/no_such_database_{uuid.uuid4().hex[:8]}",
    f"postgresql+psycopg://alice:{PASSWORD}@127.0.0.1:notaport/huge",  # not a URL SQLAlchemy parses
], ids=["unreachable", "no-such-database", "bad-port"])
def test_a_failed_migration_never_prints_the_password(url):
    env = {**os.environ, "HUGE_DATABASE_URL": url, "COLUMNS": "400"}
    done = subprocess.run([sys.executable, "-m", "huge.cli", "db", "upgrade"], capture_output=True, text=True,
                          timeout=120, cwd=ROOT, env=env)  # `huge db upgrade` of this checkout
    said = done.stdout + done.stderr
    assert done.returncode != 0
    assert "cannot migrate" in said and ("alice:***@" in said or "postgres:***@" in said), said
    assert PASSWORD not in "".join(said.split()), said  # not even wrapped over two lines
    assert "Traceback" not in said, said
