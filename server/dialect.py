"""Where PostgreSQL and SQLite differ, in one place: the two statements of every label (the lease
and the answer) and the outbox's relaxed commit. The server picks one ``Dialect`` at startup
(``dialect_for``); the services call it without asking which database it is.

- ``PostgreSQL``: the lease and the answer are one self-committing statement each (CTEs), on
  psycopg's asyncio connections (``server.db.DirectStatements``), on the event loop: one round
  trip where BEGIN, the statements and COMMIT took four or five, with no SQLAlchemy session (a
  session around one statement cost 3.5x the statement's own CPU) and no worker-thread hop.
- ``SQLite`` (the embedded mode): the same steps one statement at a time, in a session
  transaction in a worker thread (``server.db.Db.run``).

The statements are built once, at import: building a statement per call and the ORM's unit of
work cost more CPU than the round trips.
"""

from __future__ import annotations

import datetime as dt
from abc import ABC, abstractmethod
from typing import Any, ClassVar, NamedTuple, cast

from psycopg.types.json import Json
from sqlalchemy import (
    JSON,
    Boolean,
    Table,
    and_,
    bindparam,
    case,
    exists,
    func,
    insert,
    literal_column,
    or_,
    select,
    text,
    update,
)
from sqlalchemy.dialects import sqlite
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.db import Db, DirectStatements, DuplicateRow
from server.models import Annotator, Label, Query, utc

_queries, _labels, _annotators = (cast(Table, m.__table__) for m in (Query, Label, Annotator))
QUERY_COLUMNS = ("id", "experiment_id", "left_state", "right_state", "goal", "oracle_choice", "image_keys",
                 "first_served_at", "leased_to", "lease_expires_at", "lease_entry_id")
"""The keys of the row a lease writes (``Dialect.lease_query``)."""
LABEL_COLUMNS = ("id", "query_id", "annotator_id", "choice", "response_ms", "created_at")
"""The keys of the row an answer writes (``Dialect.answer_query``)."""
LABELS_DONE = select(func.count()).select_from(_labels).where(_labels.c.annotator_id == bindparam("annotator_id"))
"""An annotator's label count (the progress the lease returns; ``/annotators/me``)."""


class Leased(NamedTuple):
    """What the lease statement returns."""

    done: int  # the annotator's label count
    lease_expires_at: dt.datetime | None  # UTC, as the query row now has it (None: not leased, see below)
    answered: bool  # someone has labelled the query already (its completion is still on its way to the broker)

    @property
    def superseded(self) -> bool:
        """Not written: the row holds a later lease, which the broker gave someone after this one
        lapsed (two lease statements committed in the other order than the broker gave them)."""
        return self.lease_expires_at is None and not self.answered


class Answered(NamedTuple):
    """What the answer statement returns: the new label's sequence number and its query's lease."""

    seq: int
    experiment_id: int
    lease_entry_id: str | None


class Dialect(ABC):
    """The database-specific half of the lease and the answer (``server.services`` does the rest)."""

    name: ClassVar[str]

    @abstractmethod
    async def lease_query(self, row: dict[str, Any], *, touch: bool, again: bool) -> Leased:
        """Write a lease from the broker: the query row (``QUERY_COLUMNS``) on its first serving,
        else only its lease fields; the annotator's last_seen_at when ``touch``. With ``again`` (the
        broker returned the annotator's open lease) a row already leased to it with this entry
        keeps its lease_expires_at: the expiry the first call gave. A lease whose expiry is not
        later than the row's is not written (``Leased.superseded``): under load a statement may
        commit after one for the lease the broker gave next, once this one had lapsed, and the row
        must keep that one, or its annotator's answer is refused. Returns the annotator's
        (``row["leased_to"]``) label count, the row's lease expiry, and whether anyone has answered
        this query already (then the caller completes it and leases another)."""

    @abstractmethod
    async def answer_query(self, values: dict[str, Any]) -> Answered | None:
        """Insert the label (``LABEL_COLUMNS``) only if its annotator holds an unexpired lease on
        its query and still has a row, committed durably. None when nothing was inserted (no such
        annotator or query, answered before, or no lease: the caller tells which); ``DuplicateRow``
        when a racing answer of the same annotator won."""

    @abstractmethod
    def relax_commit(self, session: Session) -> None:
        """Let this transaction's commit skip the WAL flush, for rows whose loss in a crash is
        harmless (publish marks), never for labels."""

    @abstractmethod
    async def warm(self) -> None:
        """Open the connections the statements use now (a server's start), not in the first burst."""

    @abstractmethod
    async def aclose(self) -> None:
        """Close what ``warm`` or the statements opened on the running event loop (shutdown)."""


class PostgreSQL(Dialect):
    """Each statement alone and self-committing on an autocommit asyncio psycopg connection."""

    name = "PostgreSQL"
    # The lease: the query row (or only its lease fields), last_seen_at when due, the annotator's
    # label count. A lease lost in a crash only means the query is offered again (the broker holds
    # the lease); a query row lost that way makes its answer a 404 until it is served again (and any
    # later durable commit, such as a label's, flushes the earlier WAL too): so this commit skips
    # the WAL flush. The open lease asked for again keeps its expiry; an answered query (its
    # completion still on its way to the broker) keeps its last lease, so nobody else may answer it;
    # a lease that commits after a later one (see Dialect.lease_query) is not written.
    LEASE = f"""
WITH relaxed AS (SELECT set_config('synchronous_commit', 'off', true) AS setting),
upsert AS (
    INSERT INTO queries ({", ".join(QUERY_COLUMNS)}) VALUES ({", ".join(f"%({c})s" for c in QUERY_COLUMNS)})
    ON CONFLICT (id) DO UPDATE SET leased_to = EXCLUDED.leased_to, lease_entry_id = EXCLUDED.lease_entry_id,
        lease_expires_at = CASE WHEN %(again)s AND queries.leased_to = EXCLUDED.leased_to
                                     AND queries.lease_entry_id = EXCLUDED.lease_entry_id
                                THEN queries.lease_expires_at ELSE EXCLUDED.lease_expires_at END
        WHERE NOT EXISTS (SELECT FROM labels WHERE labels.query_id = EXCLUDED.id)
          AND (queries.lease_expires_at IS NULL OR EXCLUDED.lease_expires_at > queries.lease_expires_at
               OR (%(again)s AND queries.leased_to = EXCLUDED.leased_to
                   AND queries.lease_entry_id = EXCLUDED.lease_entry_id))
    RETURNING lease_expires_at),
touch AS (UPDATE annotators SET last_seen_at = %(first_served_at)s WHERE id = %(leased_to)s AND %(touch)s RETURNING 1)
SELECT (SELECT count(*) FROM labels WHERE annotator_id = %(leased_to)s) AS done, (SELECT lease_expires_at FROM upsert),
       EXISTS (SELECT FROM labels WHERE query_id = %(id)s), (SELECT setting FROM relaxed)
"""
    JSON_COLUMNS = tuple(c for c in QUERY_COLUMNS if isinstance(_queries.c[c].type, JSON))
    # The answer: inserted only while this annotator holds the lease (a durable commit). The
    # annotator's row is looked up as the foreign key would: a lease taken by an annotator whose row
    # has since gone (a reset under a running server) takes nothing instead of failing the statement.
    ANSWER = f"""
WITH lease AS (
    SELECT experiment_id, lease_entry_id FROM queries
    WHERE id = %(query_id)s AND leased_to = %(annotator_id)s AND lease_expires_at >= %(created_at)s
      AND EXISTS (SELECT FROM annotators WHERE id = %(annotator_id)s)),
answer AS (
    INSERT INTO labels ({", ".join(LABEL_COLUMNS)}) SELECT {", ".join(f"%({c})s" for c in LABEL_COLUMNS)} FROM lease
    RETURNING seq)
SELECT answer.seq, lease.experiment_id, lease.lease_entry_id FROM answer CROSS JOIN lease
"""
    RELAXED = text("SET LOCAL synchronous_commit TO OFF")

    def __init__(self, direct: DirectStatements):
        self.direct = direct

    async def lease_query(self, row: dict[str, Any], *, touch: bool, again: bool) -> Leased:
        params = {**row, **{c: Json(row[c]) for c in self.JSON_COLUMNS}, "touch": touch, "again": again}
        result = await self.direct.one(self.LEASE, params)
        assert result is not None, "the lease statement returns one row"
        return Leased(int(result[0]), result[1] and result[1].astimezone(dt.UTC), bool(result[2]))

    async def answer_query(self, values: dict[str, Any]) -> Answered | None:
        found = await self.direct.one(self.ANSWER, values)  # DuplicateRow on the unique (query, annotator)
        return None if found is None else Answered(*found)

    def relax_commit(self, session: Session) -> None:
        session.connection().execute(self.RELAXED)

    async def warm(self) -> None:
        await self.direct.warm()

    async def aclose(self) -> None:
        await self.direct.aclose()


def _upsert_renewing_the_lease() -> Any:
    """INSERT a query row, or on conflict only renew its lease fields (the expiry kept when the
    annotator's open lease is asked for ``again``; nothing when the query has a label, so that
    no second annotator holds a lease on it); returns the row's lease expiry."""
    stmt = sqlite.insert(_queries)
    kept = and_(bindparam("again", type_=Boolean), _queries.c.leased_to == stmt.excluded.leased_to,
                _queries.c.lease_entry_id == stmt.excluded.lease_entry_id)
    newer = or_(_queries.c.lease_expires_at.is_(None), stmt.excluded.lease_expires_at > _queries.c.lease_expires_at)
    return stmt.on_conflict_do_update(
        index_elements=[_queries.c.id],
        set_={"leased_to": stmt.excluded.leased_to, "lease_entry_id": stmt.excluded.lease_entry_id,
              "lease_expires_at": case((kept, _queries.c.lease_expires_at), else_=stmt.excluded.lease_expires_at)},
        # an answered query keeps its last lease; a lease the broker has given since wins over this one
        # (the row being leased: `excluded.id` as text, which SQLAlchemy would otherwise turn into a
        # second `queries` in the subquery's FROM, making the test "has any query a label")
        where=and_(~exists(select(literal_column("1")).select_from(_labels)
                           .where(_labels.c.query_id == literal_column("excluded.id"))), or_(kept, newer)),
    ).returning(_queries.c.lease_expires_at)


class SQLite(Dialect):
    """The statements one by one in a session transaction, in a worker thread (``Db.run``)."""

    name = "SQLite"
    LEASE = _upsert_renewing_the_lease()
    TOUCH_ANNOTATOR = (update(_annotators).where(_annotators.c.id == bindparam("b_id"))
                       .values(last_seen_at=bindparam("b_stamp")))
    LEASE_OF = (select(_queries.c.experiment_id, _queries.c.leased_to, _queries.c.lease_expires_at,
                       _queries.c.lease_entry_id).where(_queries.c.id == bindparam("query_id")))
    INSERT_LABEL = insert(_labels).returning(_labels.c.seq)
    ANSWERED = select(exists().where(_labels.c.query_id == bindparam("b_query")))

    def __init__(self, db: Db):
        self.db = db

    async def lease_query(self, row: dict[str, Any], *, touch: bool, again: bool) -> Leased:
        return await self.db.run(self._lease, row=row, touch=touch, again=again)

    async def answer_query(self, values: dict[str, Any]) -> Answered | None:
        return await self.db.run(self._answer, values=values)

    def relax_commit(self, session: Session) -> None:
        return None  # no per-transaction setting: the commit stays as the engine makes it

    async def warm(self) -> None:
        return None  # the sessions connect on demand (a file, no server)

    async def aclose(self) -> None:
        return None  # nothing opened outside the engine, which the app disposes of

    @classmethod
    def _lease(cls, session: Session, *, row: dict[str, Any], touch: bool, again: bool) -> Leased:
        connection = session.connection()
        expires = connection.execute(cls.LEASE, {**row, "again": again}).scalar()  # None: answered, not leased
        if touch:
            connection.execute(cls.TOUCH_ANNOTATOR, {"b_id": row["leased_to"], "b_stamp": row["first_served_at"]})
        done = int(connection.execute(LABELS_DONE, {"annotator_id": row["leased_to"]}).scalar() or 0)
        answered = bool(connection.execute(cls.ANSWERED, {"b_query": row["id"]}).scalar())
        session.commit()
        return Leased(done, expires and utc(expires), answered)

    @classmethod
    def _answer(cls, session: Session, *, values: dict[str, Any]) -> Answered | None:
        connection = session.connection()
        lease = connection.execute(cls.LEASE_OF, {"query_id": values["query_id"]}).one_or_none()
        if lease is None or lease.leased_to != values["annotator_id"] or not _unexpired(lease.lease_expires_at,
                                                                                        values["created_at"]):
            return None
        try:
            seq = connection.execute(cls.INSERT_LABEL, values).scalar_one()
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            if "FOREIGN KEY constraint failed" in str(exc.orig):  # the annotator's row has gone
                return None
            if "UNIQUE constraint failed" not in str(exc.orig):
                raise
            raise DuplicateRow(str(exc.orig)) from None
        return Answered(seq, lease.experiment_id, lease.lease_entry_id)


def _unexpired(expires: dt.datetime | None, at: dt.datetime) -> bool:
    return expires is not None and utc(expires) >= at


def dialect_for(db: Db, *, connections: int) -> Dialect:
    """The dialect of ``db``'s engine, chosen once at startup; on PostgreSQL with at most
    ``connections`` asyncio connections for the statements (as many as ``db`` has threads)."""
    if db.engine.dialect.name == "postgresql":
        url = db.engine.url.render_as_string(hide_password=False)
        return PostgreSQL(DirectStatements(url, max_async=connections))
    return SQLite(db)
