"""SQLAlchemy 2.0 models: the labelled dataset's source of truth. Alembic owns the schema."""

from __future__ import annotations

import datetime as dt
import uuid

from sqlalchemy import (
    JSON,
    CheckConstraint,
    DateTime,
    ForeignKey,
    Integer,
    String,
    UniqueConstraint,
    func,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def new_id() -> str:
    return str(uuid.uuid4())


def now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def utc(value: dt.datetime) -> dt.datetime:
    """SQLite hands back naive datetimes; they are UTC."""
    return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value


class Base(DeclarativeBase):
    pass


class Experiment(Base):
    __tablename__ = "experiments"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)  # URL-safe slug
    env: Mapped[str | None] = mapped_column(String(255))  # a shipped env, MODULE:ATTR or gym:ID
    active: Mapped[bool] = mapped_column(default=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), server_default=func.now())

    queries: Mapped[list[Query]] = relationship(back_populates="experiment")


class Query(Base):
    """A comparison; its states are written when first served, so SQL holds the whole dataset."""

    __tablename__ = "queries"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"), index=True)
    left_state: Mapped[list[float]] = mapped_column(JSON)
    right_state: Mapped[list[float]] = mapped_column(JSON)
    goal: Mapped[list[float]] = mapped_column(JSON)
    oracle_choice: Mapped[str | None] = mapped_column(String(8))
    image_keys: Mapped[dict[str, str] | None] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), server_default=func.now())
    first_served_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    # the current lease: who may answer, until when, and the broker's entry to complete
    leased_to: Mapped[str | None] = mapped_column(String(36))
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    lease_entry_id: Mapped[str | None] = mapped_column(String(64))

    experiment: Mapped[Experiment] = relationship(back_populates="queries")


class Annotator(Base):
    """An anonymous person: a random id in a signed cookie, optional study ids and demographics."""

    __tablename__ = "annotators"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), server_default=func.now())
    last_seen_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    prolific_pid: Mapped[str | None] = mapped_column(String(64))
    study_id: Mapped[str | None] = mapped_column(String(64))
    session_id: Mapped[str | None] = mapped_column(String(64))
    country: Mapped[str | None] = mapped_column(String(64))
    nationality: Mapped[str | None] = mapped_column(String(64))
    gender: Mapped[str | None] = mapped_column(String(64))
    age_group: Mapped[str | None] = mapped_column(String(64))
    education: Mapped[str | None] = mapped_column(String(64))
    ethnicity: Mapped[str | None] = mapped_column(String(64))


class Label(Base):
    """One answer; append-only, at most one per (query, annotator)."""

    __tablename__ = "labels"
    __table_args__ = (
        UniqueConstraint("query_id", "annotator_id", name="uq_labels_query_annotator"),
        CheckConstraint("choice IN ('left', 'right', 'unknown')", name="ck_labels_choice"),
    )

    # a monotonically increasing sequence number: the backfill cursor (?after=ID)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(36), unique=True, default=new_id)
    query_id: Mapped[str] = mapped_column(ForeignKey("queries.id", ondelete="CASCADE"), index=True)
    annotator_id: Mapped[str] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), index=True)
    choice: Mapped[str] = mapped_column(String(8))
    response_ms: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), server_default=func.now(), index=True)
    published_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    """When the label event reached the broker; NULL = still to publish (the outbox)."""
