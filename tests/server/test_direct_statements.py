"""DirectStatements: the lease and answer statements straight through psycopg's asyncio
connections, on the real PostgreSQL."""

import asyncio
import time

import psycopg
import pytest

from server.db import DirectStatements, DuplicateRow
from tests.utils.services import PG_ADMIN_DSN, fresh_postgres_database


@pytest.fixture
def direct():
    url, drop = fresh_postgres_database()
    statements = DirectStatements(url)
    with psycopg.connect(statements.dsn, autocommit=True) as setup:
        setup.execute("CREATE TABLE t (id int PRIMARY KEY, note text)")
    yield statements
    drop()


def test_statements_commit_by_themselves_reuse_connections_and_tell_duplicates(direct):
    async def run():
        assert await direct.one("INSERT INTO t VALUES (%(id)s, 'a') RETURNING id", {"id": 1}) == (1,)
        assert await direct.one("SELECT note FROM t WHERE id = %(id)s", {"id": 2}) is None
        assert len(direct._aio.idle) == 1, "one statement at a time: one connection, reused"
        with pytest.raises(DuplicateRow):
            await direct.one("INSERT INTO t VALUES (1, 'b')", {})
        assert await direct.one("SELECT count(*) FROM t", {}) == (1,)
        assert len(direct._aio.idle) == 1, "a duplicate leaves its connection usable"
        rows = await asyncio.gather(*(direct.one("SELECT pg_sleep(0.1), %(i)s", {"i": i}) for i in range(5)))
        assert [row[1] for row in rows] == list(range(5))
        idle = list(direct._aio.idle)
        assert len(idle) == 5 and all(connection.autocommit for connection in idle)
        await direct.aclose()
        assert direct._aio.idle == [] and all(connection.closed for connection in idle)

    asyncio.run(run())
    with psycopg.connect(direct.dsn) as other:  # committed: another connection sees the row
        assert other.execute("SELECT note FROM t").fetchall() == [("a",)]


def test_warming_up_opens_every_connection(direct):
    direct.max_async = 3

    async def run():
        await direct.warm()
        assert len(direct._aio.idle) == 3 and all(not connection.closed for connection in direct._aio.idle)
        await direct.aclose()

    asyncio.run(run())


def test_statements_are_bounded_and_cancelled_ones_drop_their_connection(direct):
    direct.max_async = 2

    async def run():
        started = time.monotonic()
        await asyncio.gather(*(direct.one("SELECT pg_sleep(0.2)", {}) for _ in range(4)))
        assert time.monotonic() - started >= 0.4, "two at a time: four 0.2 s statements take two rounds"
        assert len(direct._aio.idle) == 2
        # a statement cancelled midway (a client gone, a shutdown): its connection is not reused
        task = asyncio.ensure_future(direct.one("SELECT pg_sleep(5)", {}))
        await asyncio.sleep(0.3)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert len(direct._aio.idle) == 1
        await direct.aclose()

    asyncio.run(run())


def test_connections_killed_by_the_server_are_all_dropped_and_replaced(direct):
    """As after a PostgreSQL restart: the statement in flight fails, every idle connection is
    dropped with it (not left to fail one later request each), and the next statements open fresh ones."""

    async def run():
        await asyncio.gather(*(direct.one("SELECT pg_sleep(0.1)", {}) for _ in range(3)))
        assert len(direct._aio.idle) == 3
        pids = [connection.info.backend_pid for connection in direct._aio.idle]
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as admin:
            for pid in pids:
                admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
        with pytest.raises(psycopg.OperationalError):
            await direct.one("SELECT 1", {})
        assert direct._aio.idle == []
        assert await direct.one("SELECT 1", {}) == (1,)
        assert await direct.one("SELECT 1", {}) == (1,)
        assert len(direct._aio.idle) == 1 and direct._aio.idle[0].info.backend_pid not in pids
        await direct.aclose()

    asyncio.run(run())
