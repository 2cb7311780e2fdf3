"""Engine and sessions, and running the Alembic migrations programmatically (``huge db upgrade``)."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import psycopg
from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.orm import sessionmaker

ROOT = Path(__file__).resolve().parent.parent


def make_engine(url: str, *, pool_size: int = 40) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False}, pool_size=pool_size)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):  # foreign keys and concurrent readers
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.close()

        return engine
    # as many connections as the server has SQL threads, so no request waits for one. No
    # pre-ping: it was a round trip on every checkout (each request checks out once); after a
    # PostgreSQL restart the first statement on a stale connection fails, SQLAlchemy then
    # invalidates the whole pool, and only the requests in flight at that moment get a 500.
    return create_engine(url, pool_size=pool_size, max_overflow=0, pool_recycle=3600)


class DuplicateRow(Exception):
    """A unique constraint refused a row written through ``DirectStatements``."""


class DirectStatements:
    """Single self-committing statements on PostgreSQL straight through psycopg (autocommit), for
    the two statements of every label: the lease and the answer. Through a SQLAlchemy session the
    same statement cost about 490 us of CPU on this machine, here about 130 (BENCHMARKS.md).

    Connections are opened on demand, one per thread that is executing at the moment (so at most
    the server's SQL threads), and reused; psycopg prepares a statement after a few executions.
    A connection that broke (PostgreSQL restarted) is dropped together with every idle one, so only
    the statements in flight at that moment fail, as with SQLAlchemy's pool."""

    def __init__(self, url: str):
        self.dsn = make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)
        self._idle: list[Any] = []
        self._lock = threading.Lock()

    def one(self, sql: str, params: dict[str, Any]) -> tuple | None:
        """Execute ``sql`` (psycopg's %(name)s placeholders) and return its first row, or None (no
        row, or a statement that returns none)."""
        with self._lock:
            connection = self._idle.pop() if self._idle else None
        if connection is None:
            connection = psycopg.connect(self.dsn, autocommit=True, connect_timeout=10)
        try:
            cursor = connection.execute(sql, params)
            row = cursor.fetchone() if cursor.description else None
        except psycopg.errors.UniqueViolation as exc:
            self._put_back(connection)
            raise DuplicateRow(str(exc)) from None
        except BaseException:
            if connection.broken or connection.closed:
                connection.close()
                self.close()
            else:
                self._put_back(connection)
            raise
        self._put_back(connection)
        return row

    def _put_back(self, connection: Any) -> None:
        with self._lock:
            self._idle.append(connection)

    def close(self) -> None:
        """Close the idle connections (at shutdown; and after a broken one, so none is reused)."""
        with self._lock:
            idle, self._idle = self._idle, []
        for connection in idle:
            connection.close()


def session_factory(engine: Engine) -> sessionmaker:
    return sessionmaker(engine, expire_on_commit=False)


def _alembic_config(url: str):
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("script_location", str(ROOT / "migrations"))
    cfg.attributes["database_url"] = url
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    from alembic import command

    command.upgrade(_alembic_config(url), revision)


def downgrade(url: str, revision: str = "base") -> None:
    from alembic import command

    command.downgrade(_alembic_config(url), revision)


def current_revision(url: str) -> str | None:
    from alembic.runtime.migration import MigrationContext

    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()
