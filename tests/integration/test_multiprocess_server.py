"""Several server processes behind one address (`huge serve --workers 2`) on PostgreSQL + Redis:
no query is leased to two annotators, and no label is lost or delivered twice."""

import asyncio
import time

import pytest
from sqlalchemy import create_engine, text

from contract.broker import RedisBroker
from huge.bench.common import wait_ready
from huge.bench.server import _seed, run_level
from tests.utils.live_server import prepare_service
from tests.utils.services import REDIS_URL, delete_prefix, redis_or_fail


@pytest.mark.slow
def test_two_server_processes_never_lease_a_query_twice_nor_lose_a_label():
    import subprocess
    import sys

    client = redis_or_fail()
    setup = prepare_service("mp", redis_url=REDIS_URL, admin_token="mp-admin-token-0123456789abc")
    url, prefix, port, base, env, drop = setup.database_url, setup.prefix, setup.port, setup.base, setup.env, setup.drop
    server = subprocess.Popen([sys.executable, "-m", "huge.cli", "serve", "--port", str(port), "--workers", "2"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    broker = RedisBroker(REDIS_URL, prefix=prefix)
    try:
        wait_ready(base)
        broker.announce_experiment("mp", "four_rooms")
        _seed(broker, "mp", 400, b"\x89PNG-fake")  # fewer queries than the annotators can answer: they compete
        result = asyncio.run(run_level(base, "mp", concurrency=40, seconds=8))
        assert result.labels > 50, result.errors
        assert len(result.leased) == len(set(result.leased)), "a query was leased to two annotators"
        assert not {k: v for k, v in result.errors.items() if not k.startswith("next 204")}, result.errors
        time.sleep(3)  # the outbox of either process publishes anything left behind
        engine = create_engine(url)
        with engine.connect() as conn:
            rows = [r[0] for r in conn.execute(text("SELECT id FROM labels"))]
            per_query = conn.execute(text("SELECT max(n) FROM (SELECT count(*) n FROM labels GROUP BY query_id) t"))
            most = per_query.scalar()
        engine.dispose()
        assert set(result.label_ids) == set(rows) and len(rows) == len(result.label_ids)
        assert most == 1
        events = broker.read_labels("mp", "trainer", count=100_000)
        assert {e.label.label_id for e in events} == set(rows)
    finally:
        server.terminate()
        server.wait(timeout=20)
        delete_prefix(client, prefix)
        drop()
