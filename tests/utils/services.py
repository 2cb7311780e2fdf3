"""The real services on this machine for tests: Redis at 127.0.0.1:6379, a fresh key prefix per run."""

from __future__ import annotations

import os
import uuid

import pytest

REDIS_URL = os.environ.get("HUGE_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


def redis_or_fail():
    import redis

    client = redis.Redis.from_url(REDIS_URL)
    try:
        client.ping()
    except redis.ConnectionError as exc:  # the suite needs the real service: say how to start it
        pytest.fail(f"Redis is not reachable at {REDIS_URL} ({exc}); start it with "
                    "`redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save '' --appendonly no`")
    return client


def fresh_prefix() -> str:
    return f"huge-test-{uuid.uuid4().hex[:12]}"


def delete_prefix(client, prefix: str) -> None:
    for key in client.scan_iter(match=f"{prefix}:*", count=500):
        client.delete(key)


PG_ADMIN_DSN = os.environ.get("HUGE_TEST_PG_DSN", "postgresql://postgres@127.0.0.1:5432/postgres")


def fresh_postgres_database():
    """Create an empty database for one test run; returns (SQLAlchemy URL, drop callback)."""
    import psycopg

    name = f"huge_test_{uuid.uuid4().hex[:12]}"
    try:
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
    except psycopg.OperationalError as exc:
        pytest.fail(f"PostgreSQL is not reachable at {PG_ADMIN_DSN} ({exc}); start it with "
                    "`pg_ctlcluster --skip-systemctl-redirect $(ls /etc/postgresql) main start`")
    base = PG_ADMIN_DSN.rsplit("/", 1)[0].replace("postgresql://", "postgresql+psycopg://", 1)

    def drop() -> None:
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    return f"{base}/{name}", drop
