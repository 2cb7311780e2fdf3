"""Faults during a run of simulated annotators: the server restarts, Redis is flushed.

Every label that got a 201 must be in SQL afterwards, and reach a label-stream reader or the
backfill API exactly once after deduplication by label id.
"""

import asyncio
import time

import httpx
import pytest

from contract.broker import RedisBroker
from huge.bench.common import wait_ready
from huge.bench.server import LevelResult, _annotator, _Client, _seed
from tests.utils.live_server import prepare_service, start_serve
from tests.utils.services import redis_or_fail

FAULT_REDIS = "redis://127.0.0.1:6379/13"  # a database of its own: this test flushes it
TOKEN = "fault-test-admin-token-0123456789"


@pytest.mark.slow
def test_labels_survive_a_server_restart_and_a_redis_flush():
    redis_or_fail()
    setup = prepare_service("fault", redis_url=FAULT_REDIS, admin_token=TOKEN)
    url, prefix, port, base, env, drop = setup.database_url, setup.prefix, setup.port, setup.base, setup.env, setup.drop
    broker = RedisBroker(FAULT_REDIS, prefix=prefix)
    broker.redis.flushdb()
    server = start_serve(env, port)
    try:
        wait_ready(base)
        broker.announce_experiment("faults", "four_rooms")
        _seed(broker, "faults", 3000, b"\x89PNG-fake")
        result = LevelResult(concurrency=20, seconds=12)

        async def annotators():
            stop_at = time.perf_counter() + 12

            async def keep_going(i):  # an annotator whose session died with the server starts a new one
                while time.perf_counter() < stop_at:
                    await _annotator(_Client(base, timeout=10), "faults", stop_at, result, i)
                    await asyncio.sleep(0.2)

            await asyncio.gather(*(keep_going(i) for i in range(20)))

        def faults():
            nonlocal server
            time.sleep(3)
            server.kill()  # the server dies mid-run ...
            server.wait()
            time.sleep(1)
            server = start_serve(env, port)  # ... and comes back
            wait_ready(base)
            time.sleep(2)
            broker.redis.flushdb()  # Redis loses everything: queries, images, label events
            broker._groups.clear()
            _seed(broker, "faults", 1500, b"\x89PNG-fake")
            broker.announce_experiment("faults", "four_rooms")

        async def main():
            await asyncio.gather(annotators(), asyncio.to_thread(faults))

        asyncio.run(main())
        time.sleep(3)  # the outbox flushes labels whose publish failed
        created = set(result.label_ids)
        assert len(created) == len(result.label_ids) and len(created) > 20, result.errors

        from sqlalchemy import create_engine, text

        engine = create_engine(url)
        with engine.connect() as conn:
            rows = [r[0] for r in conn.execute(text("SELECT id FROM labels"))]
        engine.dispose()
        assert created <= set(rows), "a label that got a 201 is missing from SQL"
        assert len(rows) == len(set(rows))

        streamed = [e.label.label_id for e in broker.read_labels("faults", "trainer", count=100_000)]
        backfill, after = [], 0
        while True:
            page = httpx.get(f"{base}/api/v1/experiments/faults/labels", params={"after": after, "limit": 1000},
                             headers={"Authorization": f"Bearer {TOKEN}"}).json()
            backfill += [r["label_id"] for r in page["data"]]
            if not page["data"]:
                break
            after = page["next_after"]
        delivered = set(streamed) | set(backfill)
        assert created <= delivered
        assert len(backfill) == len(set(backfill)) == len(rows), "the backfill returns each label exactly once"
    finally:
        server.kill()
        server.wait()
        broker.redis.flushdb()
        drop()
