"""One contract, two brokers: the Redis broker (real Redis) and the in-process one behave the same."""

import asyncio
import socket
import threading
import time
import uuid

import pytest

from contract.broker import Broker, Delivery, InProcessBroker, RedisBroker
from contract.wire import Choice, LabelPublic, QueryCreate
from tests.utils.services import REDIS_URL, delete_prefix, fresh_prefix, redis_or_fail

LEASE = 0.4


@pytest.fixture(params=["redis", "in_process"])
def make_broker(request):
    made = []
    if request.param == "redis":
        client = redis_or_fail()
        prefix = fresh_prefix()

        def factory(**kwargs) -> Broker:
            broker = RedisBroker(REDIS_URL, prefix=prefix, **{"lease_seconds": LEASE, **kwargs})
            made.append(broker)
            return broker

        yield factory
        delete_prefix(client, prefix)
    else:
        shared = {}

        def factory(**kwargs) -> Broker:
            if "broker" not in shared or kwargs:
                shared["broker"] = InProcessBroker(**{"lease_seconds": LEASE, **kwargs})
            return shared["broker"]

        yield factory


def query(experiment="exp-a", n=0) -> QueryCreate:
    return QueryCreate(query_id=str(uuid.uuid4()), experiment=experiment, left_state=[0.1 * n, 0.2],
                       right_state=[0.3, 0.4], goal=[0.8, 0.7], oracle_choice=Choice.LEFT)


def label(q: QueryCreate, choice=Choice.RIGHT) -> LabelPublic:
    return LabelPublic(label_id=str(uuid.uuid4()), query_id=q.query_id, choice=choice, response_ms=800)


def run(broker: Broker, call):
    """A coroutine call of the broker (the server's style: leasing, images) on an event loop of its
    own, as each server process has one; what it opened on that loop is closed after it."""
    async def once():
        try:
            return await call
        finally:
            await broker.aclose()

    return asyncio.run(once())


def lease(broker: Broker, experiment: str, consumer: str, **kwargs):
    return run(broker, broker.lease_query(experiment, consumer, **kwargs))


def test_queries_are_leased_in_order_and_completed(make_broker):
    broker = make_broker()
    qs = [query(n=i) for i in range(3)]
    for q in qs:
        broker.publish_query(q, {"goal": b"G", "left": b"L", "right": b"R"})
    assert broker.queue_depth("exp-a") == 3
    leased = [lease(broker, "exp-a", f"annotator-{i}") for i in range(3)]
    assert [lq.query.query_id for lq in leased] == [q.query_id for q in qs]
    assert leased[0].query == qs[0]
    assert lease(broker, "exp-a", "annotator-9") is None, "every query is leased"
    for lq in leased:
        broker.complete_query("exp-a", lq.entry_id)
    assert broker.queue_depth("exp-a") == 0
    assert lease(broker, "exp-a", "annotator-0") is None


def test_experiments_are_separate(make_broker):
    broker = make_broker()
    broker.publish_query(query("exp-a"), {})
    assert lease(broker, "exp-b", "x") is None
    assert broker.queue_depth("exp-b") == 0 and broker.queue_depth("exp-a") == 1


def test_an_expired_lease_returns_the_query_to_the_pool(make_broker):
    broker = make_broker()
    q = query()
    broker.publish_query(q, {})
    first = lease(broker, "exp-a", "slow-annotator")
    assert first is not None and lease(broker, "exp-a", "other") is None
    time.sleep(LEASE + 0.2)
    again = lease(broker, "exp-a", "other")
    assert again is not None and again.query.query_id == q.query_id
    broker.complete_query("exp-a", again.entry_id)
    time.sleep(LEASE + 0.2)
    assert lease(broker, "exp-a", "third") is None, "a completed query never comes back"


def test_concurrent_consumers_never_share_a_lease(make_broker):
    # leases long enough that none lapses while the threads drain the pool (a lapsed lease is
    # rightly offered again, which is another test's subject), however slow the machine is
    broker = make_broker(lease_seconds=30)
    for i in range(40):
        broker.publish_query(query(n=i), {})
    got, lock = [], threading.Lock()

    def worker(name):
        async def drain():  # each thread leases on an event loop of its own, as a server process does
            try:
                while (lq := await broker.lease_query("exp-a", name)) is not None:
                    with lock:
                        got.append(lq.query.query_id)
            finally:
                await broker.aclose()

        asyncio.run(drain())

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 40 and len(set(got)) == 40


def test_images_by_query_and_kind_with_a_ttl(make_broker):
    broker = make_broker(image_ttl_seconds=1)
    q = query()
    broker.publish_query(q, {"goal": b"\x89PNG goal", "left": b"\x89PNG left", "right": b"\x89PNG right"})
    assert run(broker, broker.image(q.query_id, "left")) == b"\x89PNG left"
    assert run(broker, broker.image(q.query_id, "goal")) == b"\x89PNG goal"
    assert run(broker, broker.image(str(uuid.uuid4()), "left")) is None
    with pytest.raises(ValueError):
        run(broker, broker.image(q.query_id, "middle"))
    # from two loops in turn, the first one's client left open (as the server's image route has it)
    for _ in range(2):
        assert asyncio.run(broker.image(q.query_id, "right")) == b"\x89PNG right"
    assert asyncio.run(broker.image(str(uuid.uuid4()), "left")) is None
    # all three at once (what the server fetches with a lease)
    assert run(broker, broker.images(q.query_id)) == {
        "goal": b"\x89PNG goal", "left": b"\x89PNG left", "right": b"\x89PNG right"}
    assert run(broker, broker.images(str(uuid.uuid4()))) == {}
    time.sleep(2.1)
    assert run(broker, broker.image(q.query_id, "left")) is None
    assert run(broker, broker.images(q.query_id)) == {}
    assert asyncio.run(broker.image(q.query_id, "left")) is None


def test_a_lease_brings_the_query_images_when_asked(make_broker):
    """What the server does: lease with the PNGs in one round trip, on one event loop after another
    (a client left open on each) or closing each loop's client after the call; a lease whose time
    ran out is claimed again with its images too."""
    broker = make_broker()
    pngs = {"goal": b"\x89PNG goal", "left": b"\x89PNG left", "right": b"\x89PNG right"}
    qs = [query(n=i) for i in range(4)]
    broker.publish_query(qs[0], pngs)
    broker.publish_query(qs[1], {"goal": pngs["goal"]})  # the others expired or were never stored
    broker.publish_query(qs[2], pngs)
    broker.publish_query(qs[3], pngs)
    first = lease(broker, "exp-a", "a", images=True)
    assert first is not None and first.query == qs[0] and dict(first.images) == pngs
    second = asyncio.run(broker.lease_query("exp-a", "b", images=True))
    assert second is not None and second.query == qs[1] and dict(second.images) == {"goal": pngs["goal"]}
    third = asyncio.run(broker.lease_query("exp-a", "c"))
    assert third is not None and third.query == qs[2] and dict(third.images) == {}
    slow = lease(broker, "exp-a", "slow")
    assert slow is not None and slow.query == qs[3] and dict(slow.images) == {}
    assert asyncio.run(broker.lease_query("exp-a", "d", images=True)) is None
    time.sleep(LEASE + 0.2)
    for leased in (first, second, third):
        broker.complete_query("exp-a", leased.entry_id)
    again = asyncio.run(broker.lease_query("exp-a", "e", images=True))
    assert again is not None and again.query == qs[3] and dict(again.images) == pngs


def test_a_lease_recreates_a_lost_consumer_group():
    """After a Redis flush or restart the stream and its group are gone; the next lease makes them again."""
    client = redis_or_fail()
    prefix = fresh_prefix()
    broker = RedisBroker(REDIS_URL, prefix=prefix, lease_seconds=LEASE)
    try:
        async def lease():
            return await broker.lease_query("exp-a", "a", images=True)

        broker.publish_query(query(), {})
        assert asyncio.run(lease()) is not None
        delete_prefix(client, prefix)  # the stream and its group with it; the broker still thinks it has the group
        q = query(n=1)
        broker.publish_query(q, {"left": b"\x89PNG left"})  # the stream again, without the group
        leased = asyncio.run(lease())
        assert leased is not None and leased.query == q and dict(leased.images) == {"left": b"\x89PNG left"}
    finally:
        delete_prefix(client, prefix)


def test_labels_are_delivered_at_least_once_until_acked(make_broker):
    broker = make_broker()
    q = query()
    labels = [label(q, c) for c in (Choice.LEFT, Choice.RIGHT, Choice.UNKNOWN)]
    for lab in labels:
        broker.publish_label("exp-a", lab)
    first = broker.read_labels("exp-a", "trainer-1")
    assert [e.label for e in first] == labels
    # not acked: the same consumer gets them again (e.g. after a crash), nothing is lost
    again = broker.read_labels("exp-a", "trainer-1")
    assert [e.label.label_id for e in again] == [lab.label_id for lab in labels]
    broker.ack_labels("exp-a", [e.entry_id for e in again])
    assert broker.read_labels("exp-a", "trainer-1") == []
    new = label(q)
    broker.publish_label("exp-a", new)
    assert [e.label for e in broker.read_labels("exp-a", "trainer-1")] == [new]


def test_a_blocking_read_wakes_up_on_a_new_label(make_broker):
    broker = make_broker()
    broker.read_labels("exp-a", "trainer-1")  # creates the reader
    q = query()
    lab = label(q)
    threading.Timer(0.2, lambda: broker.publish_label("exp-a", lab)).start()
    started = time.monotonic()
    events = broker.read_labels("exp-a", "trainer-1", block_seconds=3.0)
    assert [e.label for e in events] == [lab]
    assert time.monotonic() - started < 2.5
    t0 = time.monotonic()
    broker.ack_labels("exp-a", [e.entry_id for e in events])
    assert broker.read_labels("exp-a", "trainer-1", block_seconds=0.3) == []
    assert time.monotonic() - t0 >= 0.25


def test_ping(make_broker):
    assert make_broker().ping()


def test_redis_broker_reports_an_unreachable_server():
    assert not RedisBroker("redis://127.0.0.1:1/0").ping()


def test_a_hung_redis_fails_calls_within_two_socket_timeouts():
    """A Redis that accepts connections and never answers: each call gives up after one retry
    (redis-py's default of 10 retries with backoff would hold a server thread for minutes)."""
    import redis

    with socket.socket() as hung:
        hung.bind(("127.0.0.1", 0))
        hung.listen(16)
        broker = RedisBroker(f"redis://127.0.0.1:{hung.getsockname()[1]}/0", socket_timeout=0.2)
        t0 = time.monotonic()
        with pytest.raises(redis.TimeoutError):
            broker.redis.get("anything")
        assert time.monotonic() - t0 < 1.5

        async def call_async():
            try:
                await broker.image("q", "goal")
            finally:
                await broker.aclose()

        t0 = time.monotonic()
        with pytest.raises(redis.TimeoutError):
            asyncio.run(call_async())
        assert time.monotonic() - t0 < 1.5


def test_experiments_are_announced(make_broker):
    broker = make_broker()
    broker.announce_experiment("exp-a", "four_rooms")
    broker.announce_experiment("exp-b", None)
    assert broker.experiments() == {"exp-a": "four_rooms", "exp-b": None}


def test_deliver_completes_the_queries_and_publishes_their_labels_in_one_go(make_broker):
    broker = make_broker()
    qs = [query(n=i) for i in range(3)] + [query("exp-b")]
    for q in qs:
        broker.publish_query(q, {"goal": b"G", "left": b"L", "right": b"R"})
    leased = [lease(broker, q.experiment, f"annotator-{i}") for i, q in enumerate(qs)]
    labels = [label(q) for q in qs]
    deliveries = [Delivery(q.experiment, lq.entry_id, lab) for q, lq, lab in zip(qs, leased, labels, strict=True)]
    deliveries.append(Delivery("exp-a", None, label(query())))  # nothing to complete (e.g. a replayed label)
    assert broker.deliver(deliveries) == [True] * 5
    assert broker.queue_depth("exp-a") == 0 and broker.queue_depth("exp-b") == 0
    assert lease(broker, "exp-a", "annotator-9") is None
    got_a = [e.label for e in broker.read_labels("exp-a", "trainer")]
    assert got_a == labels[:3] + [deliveries[-1].label]
    assert [e.label for e in broker.read_labels("exp-b", "trainer")] == [labels[3]]
    assert broker.deliver([]) == []
