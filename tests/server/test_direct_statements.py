"""DirectStatements: the lease and answer statements straight through psycopg, on the real PostgreSQL."""

import threading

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
