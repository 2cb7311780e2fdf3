"""DirectStatements: the lease and answer statements straight through psycopg, on the real PostgreSQL."""

import asyncio
import threading
import time

import psycopg
import pytest

from server.db import DirectStatements, DuplicateRow
from tests.utils.services import PG_ADMIN_DSN, fresh_postgres_database


@pytest.fixture
def direct():
    url, drop = fresh_postgres_database()
    statements = DirectStatements(url)
    statements.one("CREATE TABLE t (id int PRIMARY KEY, note text)", {})
    yield statements
    statements.close()
    drop()


def test_statements_commit_by_themselves_and_reuse_one_connection(direct):
    assert direct.one("INSERT INTO t VALUES (%(id)s, %(note)s) RETURNING id", {"id": 1, "note": "a"}) == (1,)
    assert direct.one("SELECT note FROM t WHERE id = %(id)s", {"id": 2}) is None
    with psycopg.connect(direct.dsn) as other:  # committed: another connection sees the row
        assert other.execute("SELECT note FROM t").fetchall() == [("a",)]
    assert len(direct._idle) == 1 and direct._idle[0].autocommit


def test_a_duplicate_is_its_own_error_and_the_connection_stays_usable(direct):
    direct.one("INSERT INTO t VALUES (1, 'a')", {})
    with pytest.raises(DuplicateRow):
        direct.one("INSERT INTO t VALUES (1, 'b')", {})
    assert direct.one("SELECT count(*) FROM t", {}) == (1,)
    assert len(direct._idle) == 1


def test_connections_killed_by_the_server_are_dropped_and_replaced(direct):
    """As after a PostgreSQL restart: the statement in flight fails, every idle connection is
    dropped, and the next statements open fresh ones."""
    ready, go = threading.Barrier(3), threading.Barrier(3)

    def hold_one():  # two connections in the pool
        ready.wait()
        direct.one("SELECT pg_sleep(0.2)", {})
        go.wait()

    threads = [threading.Thread(target=hold_one) for _ in range(2)]
    for thread in threads:
        thread.start()
    ready.wait()
    go.wait()
    for thread in threads:
        thread.join()
    assert len(direct._idle) == 2
    pids = [connection.info.backend_pid for connection in direct._idle]
    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as admin:
        for pid in pids:
            admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
    with pytest.raises(psycopg.OperationalError):
        direct.one("SELECT 1", {})
    assert direct._idle == []
    assert direct.one("SELECT 1", {}) == (1,)
    assert direct._idle[0].info.backend_pid not in pids


def test_asyncio_statements_commit_reuse_and_tell_duplicates(direct):
    async def run():
        assert await direct.one_async("INSERT INTO t VALUES (%(id)s, 'a') RETURNING id", {"id": 1}) == (1,)
        with pytest.raises(DuplicateRow):
            await direct.one_async("INSERT INTO t VALUES (1, 'b')", {})
        assert await direct.one_async("SELECT count(*) FROM t", {}) == (1,)
        rows = await asyncio.gather(*(direct.one_async("SELECT pg_sleep(0.1), %(i)s", {"i": i}) for i in range(5)))
        assert [row[1] for row in rows] == list(range(5))
        idle = list(direct._aio.idle)
        assert len(idle) == 5 and all(connection.autocommit for connection in idle)
        await direct.aclose()
        assert direct._aio.idle == [] and all(connection.closed for connection in idle)

    asyncio.run(run())
    with psycopg.connect(direct.dsn) as other:  # committed: another connection sees the row
        assert other.execute("SELECT note FROM t").fetchall() == [("a",)]


def test_asyncio_statements_are_bounded_and_drop_broken_or_cancelled_connections(direct):
    direct.max_async = 2

    async def run():
        started = time.monotonic()
        await asyncio.gather(*(direct.one_async("SELECT pg_sleep(0.2)", {}) for _ in range(4)))
        assert time.monotonic() - started >= 0.4, "two at a time: four 0.2 s statements take two rounds"
        assert len(direct._aio.idle) == 2
        # a statement cancelled midway (a client gone, a shutdown): its connection is not reused
        task = asyncio.ensure_future(direct.one_async("SELECT pg_sleep(5)", {}))
        await asyncio.sleep(0.3)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert len(direct._aio.idle) == 1
        # PostgreSQL restarted: the statement in flight fails, the idle connections go, fresh ones follow
        pids = [connection.info.backend_pid for connection in direct._aio.idle]
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as admin:
            for pid in pids:
                admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
        with pytest.raises(psycopg.OperationalError):
            await direct.one_async("SELECT 1", {})
        assert direct._aio.idle == []
        assert await direct.one_async("SELECT 1", {}) == (1,)
        assert direct._aio.idle[0].info.backend_pid not in pids

    asyncio.run(run())
