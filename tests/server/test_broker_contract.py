"""One contract, two brokers: the Redis broker (real Redis) and the in-process one behave the same."""

import asyncio
import itertools
import socket
import threading
import time
import uuid

import pytest

from contract import keys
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


def lease_each(broker: Broker, experiment: str, consumers: list[str]) -> list:
    """One lease per consumer in turn, on one event loop: many leases well within one lease's time."""
    async def each():
        return [await broker.lease_query(experiment, consumer) for consumer in consumers]

    return run(broker, each())


PNGS = {"goal": b"\x89PNG goal", "left": b"\x89PNG left", "right": b"\x89PNG right"}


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


def test_reliability_estimates_are_kept_per_experiment_and_updated(make_broker):
    broker = make_broker()
    assert broker.reliability("exp-a") == {}
    broker.publish_reliability("exp-a", {"ann-1": 0.9, "ann-2": 0.1})
    broker.publish_reliability("exp-a", {"ann-2": 0.2})
    broker.publish_reliability("exp-b", {"ann-1": 0.5})
    assert broker.reliability("exp-a") == {"ann-1": 0.9, "ann-2": 0.2}
    assert broker.reliability("exp-b") == {"ann-1": 0.5}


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
            try:  # a consumer per lease: one consumer asking again would get its open lease back
                for n in itertools.count():
                    if (lq := await broker.lease_query("exp-a", f"{name}-{n}")) is None:
                        break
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


def test_lapsed_leases_are_found_wherever_they_sit_among_the_pending(make_broker):
    """Issue 23: with 30 queries, 25 leases lapsed and 12 of those leased again, newcomers got 204
    while most of the pool was free (the lease script looked at the first 10 pending entries
    only). Every query free or lapsed goes to a newcomer, each to one."""
    broker = make_broker(lease_seconds=1.0)  # the 32 leases after the lapse run well within one
    qs = [query(n=i) for i in range(30)]
    for q in qs:
        broker.publish_query(q, {})
    assert all(lease_each(broker, "exp-a", [f"gone-{i}" for i in range(25)]))
    time.sleep(1.2)  # the 25 leases lapse
    again = lease_each(broker, "exp-a", [f"other-{i}" for i in range(12)])
    newcomers = lease_each(broker, "exp-a", [f"new-{i}" for i in range(20)])
    free = 30 - 12  # 5 never leased and 13 lapsed
    assert all(again) and all(newcomers[:free]) and newcomers[free:] == [None] * (20 - free)
    handed = [leased.query.query_id for leased in again + newcomers[:free]]
    assert sorted(handed) == sorted(q.query_id for q in qs)


def test_a_query_whose_images_expired_leaves_the_pool_for_the_next_one(make_broker):
    """A query is shown with its images: one whose PNGs expired (their TTL), lapsed or never
    delivered, is not leased but dropped, and the same call leases the next live one."""
    broker = make_broker(image_ttl_seconds=1)
    lapsed, waiting = query(n=0), query(n=1)
    broker.publish_query(lapsed, PNGS)
    broker.publish_query(waiting, PNGS)
    assert lease(broker, "exp-a", "gone").query == lapsed
    time.sleep(1.2)  # its lease (0.4 s) lapsed, and both queries' images expired
    live, bare = query(n=2), query(n=3)
    broker.publish_query(live, PNGS)
    broker.publish_query(bare, {})  # published without images: it has none to lose
    got = lease(broker, "exp-a", "a", images=True)
    assert got is not None and got.query == live and dict(got.images) == PNGS
    assert broker.queue_depth("exp-a") == 2, "the two dead queries left the pool"
    assert lease(broker, "exp-a", "b").query == bare
    assert lease(broker, "exp-a", "c") is None


def test_a_query_whose_image_keys_are_gone_is_skipped_when_leased_without_images():
    """The same check when the PNGs do not come with the lease (the server's cache off): one key
    gone is enough, and an open lease whose images went is dropped, not offered again."""
    client = redis_or_fail()
    prefix = fresh_prefix()
    broker = RedisBroker(REDIS_URL, prefix=prefix, lease_seconds=LEASE)
    try:
        dead, live = query(n=0), query(n=1)
        broker.publish_query(dead, PNGS)
        broker.publish_query(live, PNGS)
        client.delete(keys.image_key(prefix, dead.query_id, "left"))
        got = lease(broker, "exp-a", "a")
        assert got is not None and got.query == live and broker.queue_depth("exp-a") == 1
        client.delete(*[keys.image_key(prefix, live.query_id, which) for which in PNGS])
        assert lease(broker, "exp-a", "a") is None and broker.queue_depth("exp-a") == 0
    finally:
        delete_prefix(client, prefix)


def test_one_open_lease_per_consumer(make_broker):
    """A consumer asking again before it answers gets the same entry and what is left of its lease,
    not extended; once that lapsed the query is anyone's. ``answered`` completes an entry first."""
    broker = make_broker(lease_seconds=1.0)
    qs = [query(n=i) for i in range(3)]
    for q in qs:
        broker.publish_query(q, PNGS)
    first = lease(broker, "exp-a", "a", images=True)
    assert first is not None and first.query == qs[0] and first.lease_left is None
    time.sleep(0.7)
    again = lease(broker, "exp-a", "a", images=True)
    assert again is not None and again.entry_id == first.entry_id and again.query == qs[0]
    assert dict(again.images) == PNGS and 0 < again.lease_left <= 0.31, again.lease_left
    assert lease(broker, "exp-a", "b").query == qs[1]  # b's lease runs 0.5 s past the next steps
    time.sleep(0.5)  # past the first lease's end (had the second call extended it, not yet)
    taken = lease(broker, "exp-a", "c")
    assert taken is not None and taken.query == qs[0] and taken.lease_left is None
    assert lease(broker, "exp-a", "a").query == qs[2], "a's open lease went with its lapse"
    # c answered, and the completion has not reached the broker yet: completed first, nothing else is free
    assert lease(broker, "exp-a", "c", answered=taken.entry_id) is None
    assert broker.queue_depth("exp-a") == 2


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
