"""CrowdFeedback through a broker (in-process here; the Redis broker passes the same contract)."""

import asyncio
import threading
import time
import uuid

import numpy as np

from contract.broker import InProcessBroker
from contract.wire import Choice, LabelPublic
from envs import make_env
from trainer.feedback import CrowdFeedback
from trainer.types import Query


def make_queries(n):
    goal = np.array([0.8, 0.7], np.float32)
    return [Query(str(uuid.uuid4()), np.array([0.1 * i, 0.2], np.float32), np.array([0.3, 0.4], np.float32), goal)
            for i in range(n)]


def answer(broker, experiment, query_id, choice=Choice.LEFT, label_id=None):
    broker.publish_label(experiment, LabelPublic(label_id=label_id or str(uuid.uuid4()), query_id=query_id,
                                                 choice=choice))


def test_with_no_annotators_a_request_waits_at_most_the_timeout_and_late_labels_are_used_later():
    broker = InProcessBroker()
    crowd = CrowdFeedback(broker, make_env("four_rooms"), experiment="exp", timeout_s=0.5)
    first = make_queries(3)
    started = time.monotonic()
    assert crowd.request(first) == []
    assert 0.45 <= time.monotonic() - started < 2.0
    assert broker.queue_depth("exp") == 3 and asyncio.run(broker.image(first[0].query_id, "left")).startswith(b"\x89PNG")
    # the answers come in after the trainer moved on ...
    for q in first:
        answer(broker, "exp", q.query_id, Choice.RIGHT)
    # ... and arrive with the next request
    labels = crowd.request(make_queries(1))
    assert sorted(label.query_id for label in labels) == sorted(q.query_id for q in first)
    assert all(label.choice == Choice.RIGHT for label in labels)
    np.testing.assert_array_equal(labels[0].goal, first[0].goal)


def test_returns_as_soon_as_the_batch_is_answered():
    broker = InProcessBroker()
    crowd = CrowdFeedback(broker, make_env("four_rooms"), experiment="exp", timeout_s=10)
    queries = make_queries(2)

    def annotate():
        time.sleep(0.3)
        for q in queries:
            answer(broker, "exp", q.query_id, Choice.UNKNOWN)

    threading.Thread(target=annotate).start()
    started = time.monotonic()
    labels = crowd.request(queries)
    assert len(labels) == 2 and time.monotonic() - started < 5
    assert {label.choice for label in labels} == {Choice.UNKNOWN}


def test_duplicate_label_events_are_dropped():
    broker = InProcessBroker()
    crowd = CrowdFeedback(broker, make_env("four_rooms"), experiment="exp", timeout_s=0.2)
    (q,) = make_queries(1)
    crowd.request([q])
    answer(broker, "exp", q.query_id, label_id="same-label")
    answer(broker, "exp", q.query_id, label_id="same-label")  # at-least-once delivery: a repeat
    labels = crowd.request([])
    assert len(labels) == 1


def test_an_unreachable_broker_means_no_labels_not_a_crash(caplog):
    from contract.broker import RedisBroker

    crowd = CrowdFeedback(RedisBroker("redis://127.0.0.1:1/0"), make_env("four_rooms"), experiment="exp",
                          timeout_s=0.1)
    assert crowd.request(make_queries(2)) == []
    assert crowd.request(make_queries(2)) == []
    assert sum("unreachable" in r.message for r in caplog.records) == 1, "warns once"


def test_unanswered_queries_are_remembered_up_to_a_bound(monkeypatch):
    """A slow crowd does not grow the trainer's memory without end: the oldest unanswered query is
    forgotten (and counted), a newer one's label still pairs with its states."""
    import trainer.feedback

    monkeypatch.setattr(trainer.feedback, "PENDING_KEPT", 3)
    broker = InProcessBroker()
    crowd = CrowdFeedback(broker, make_env("four_rooms"), experiment="exp", timeout_s=0.0)
    queries = make_queries(5)
    assert crowd.request(queries) == []
    assert list(crowd.pending) == [q.query_id for q in queries[2:]]
    assert crowd.summary()["queries_forgotten"] == 2
    answer(broker, "exp", queries[4].query_id)
    (label,) = crowd.request([])
    np.testing.assert_array_equal(label.left_state, queries[4].left_state)
