"""The database: engine and sessions, ``Db`` (a unit of work in a worker thread),
``DirectStatements`` (single statements on psycopg's asyncio connections), running the
Alembic migrations programmatically (``huge db upgrade``) and telling whether a database is at
their head (``/readyz``)."""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import anyio
import anyio.to_thread
import psycopg
from sqlalchemy import Engine, create_engine, event, make_url, text
from sqlalchemy.orm import Session, sessionmaker

ROOT = Path(__file__).resolve().parent.parent
T = TypeVar("T")


def make_engine(url: str, *, pool_size: int = 40) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False}, pool_size=pool_size)

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_connection, _record):  # foreign keys and concurrent readers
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


def session_factory(engine: Engine) -> sessionmaker:
    return sessionmaker(engine, expire_on_commit=False)


def database_key(engine: Engine) -> str:
    """What the per-process caches (``server.services``) know a database by: tests run several."""
    return str(engine.url)


class Db:
    """Runs one unit of database work in a worker thread, in a session of its own; at most
    ``threads`` at once (the engine's pool has as many connections, + 1 for the outbox thread).

    One threadpool call per request opens the session, does the work and closes it, so a request
    never holds a pooled connection while it waits for a thread (with a generator dependency the
    session was closed in a later threadpool call, and under load every thread could wait for a
    connection that only a queued close would return: a deadlock until the pool's 30 s timeout).
    On PostgreSQL the lease and the answer do not come here: ``server.dialect.PostgreSQL`` runs
    them on the event loop."""

    def __init__(self, sessions: sessionmaker, *, threads: int):
        self.sessions, self.threads = sessions, threads
        self.engine: Engine = sessions.kw["bind"]
        self.key = database_key(self.engine)
        self._limiter: tuple[asyncio.AbstractEventLoop, anyio.CapacityLimiter] | None = None

    async def run(self, work: Callable[..., T], /, **kwargs: Any) -> T:
        """``work(session, **kwargs)`` in a worker thread; the session is closed before it returns."""
        def unit() -> T:
            with self.sessions() as session:
                return work(session, **kwargs)

        return await anyio.to_thread.run_sync(unit, limiter=self._limiter_for_this_loop())

    def _limiter_for_this_loop(self) -> anyio.CapacityLimiter:
        """A limiter belongs to one event loop (a server process has one; tests start several)."""
        loop = asyncio.get_running_loop()
        if self._limiter is None or self._limiter[0] is not loop:
            self._limiter = (loop, anyio.CapacityLimiter(self.threads))
        return self._limiter[1]


class DuplicateRow(Exception):
    """A unique constraint refused a row written through ``DirectStatements``."""


class DirectStatements:
    """Single self-committing statements on PostgreSQL straight through psycopg (autocommit), for
    the two statements of every label: the lease and the answer. Through a SQLAlchemy session the
    same statement cost about 490 us of CPU on this machine, here about 130 (BENCHMARKS.md).

    They run on the event loop (psycopg's asyncio connections): a worker-thread hop per request
    cost more CPU than the statement. Connections are opened at startup (``warm``) or on
    demand, at most ``max_async`` per loop, and reused; psycopg prepares a statement after a few
    executions. A connection that broke (PostgreSQL restarted) is dropped together with every idle
    one, so only the statements in flight at that moment fail; a connection whose statement was
    cancelled is dropped too (its state is unknown)."""

    def __init__(self, url: str, *, max_async: int = 16):
        self.dsn = make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)
        self.max_async = max_async
        self._aio: _AsyncConnections | None = None

    async def one(self, sql: str, params: dict[str, Any]) -> tuple | None:
        """Execute ``sql`` (psycopg's %(name)s placeholders) and return its first row, or None (no
        row, or a statement that returns none)."""
        aio = self._connections_for_this_loop()
        async with aio.slots:
            connection = aio.idle.pop() if aio.idle else await self._connect()
            try:
                cursor = await connection.execute(sql, params)
                row = await cursor.fetchone() if cursor.description else None
            except psycopg.errors.UniqueViolation as exc:
                aio.idle.append(connection)
                raise DuplicateRow(str(exc)) from None
            except BaseException:  # a broken connection, or a cancelled task
                broken = connection.broken  # read before closing: a closed connection is never "broken"
                await _close_quietly(connection)
                if broken:  # the server restarted: every idle connection is dead too
                    await self.aclose()
                raise
            aio.idle.append(connection)
            return row

    async def warm(self) -> None:
        """Open every connection now (a server's start) rather than in the first burst of
        requests, where connecting made the first second's answers wait several times longer."""
        aio = self._connections_for_this_loop()
        missing = self.max_async - len(aio.idle)
        opened = await asyncio.gather(*(self._connect() for _ in range(missing)), return_exceptions=True)
        aio.idle.extend(c for c in opened if not isinstance(c, BaseException))
        if failed := next((c for c in opened if isinstance(c, BaseException)), None):
            raise failed

    async def _connect(self) -> Any:
        return await psycopg.AsyncConnection.connect(self.dsn, autocommit=True, connect_timeout=10)

    def _connections_for_this_loop(self) -> _AsyncConnections:
        """Asyncio connections belong to one event loop (a server process has one; tests start several)."""
        loop = asyncio.get_running_loop()
        if self._aio is None or self._aio.loop is not loop:
            self._aio = _AsyncConnections(loop, asyncio.Semaphore(self.max_async))
        return self._aio

    async def aclose(self) -> None:
        """Close the idle connections of the running loop (at shutdown; after a broken one)."""
        if self._aio is None or self._aio.loop is not asyncio.get_running_loop():
            return
        idle, self._aio.idle = self._aio.idle, []
        for connection in idle:
            await _close_quietly(connection)


class _AsyncConnections:
    def __init__(self, loop: asyncio.AbstractEventLoop, slots: asyncio.Semaphore):
        self.loop, self.slots = loop, slots
        self.idle: list[Any] = []


async def _close_quietly(connection: Any) -> None:
    with contextlib.suppress(Exception):  # dropping a connection that may be broken already
        await connection.close()


# Alembic is imported where the migrations run, not with this module: the running server (each of
# its worker processes) never migrates, and alembic with its dependencies takes about 0.3 s to import.
def _alembic_config(url: str):
    from alembic.config import Config  # only for migrations (see above)

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("script_location", str(ROOT / "migrations"))
    cfg.attributes["database_url"] = url
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    from alembic import command  # only for migrations (see above)

    command.upgrade(_alembic_config(url), revision)


def downgrade(url: str, revision: str = "base") -> None:
    from alembic import command  # only for migrations (see above)

    command.downgrade(_alembic_config(url), revision)


def current_revision(url: str) -> str | None:
    from alembic.runtime.migration import MigrationContext  # only for migrations (see above)

    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


@functools.cache
def migration_heads() -> frozenset[str]:
    """The revisions this version's migrations end at (Alembic's heads), read once per process:
    a server's first ``/readyz`` imports Alembic's script reader, in a worker thread."""
    from alembic.script import ScriptDirectory  # (see above: not with this module)

    return frozenset(ScriptDirectory.from_config(_alembic_config("")).get_heads())


def schema_revisions(session: Session) -> frozenset[str] | None:
    """The revisions the database's schema is at (Alembic's version table; empty: never migrated),
    or None when the database does not answer. One plain statement when the table is there."""
    try:
        return frozenset(session.scalars(text("SELECT version_num FROM alembic_version")))
    except Exception:  # noqa: BLE001 - no version table, or no database: the next statement tells which
        with contextlib.suppress(Exception):
            session.rollback()
    try:
        session.execute(text("SELECT 1"))
    except Exception:  # noqa: BLE001 - any failure means the database does not answer
        return None
    return frozenset()
