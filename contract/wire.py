"""Wire types shared by the trainer and the server: the only module both sides import.

Pydantic models live at the edges (HTTP, broker); inside the trainer the same facts travel as
frozen dataclasses (``trainer.types``).
"""

from __future__ import annotations

import datetime as dt
from enum import StrEnum

from pydantic import BaseModel, Field


class Choice(StrEnum):
    """An annotator's answer to "which state is closer to the goal?"."""

    LEFT = "left"
    RIGHT = "right"
    UNKNOWN = "unknown"  # "I don't know": stored and counted, never trained on


class QueryCreate(BaseModel):
    """A comparison query as the trainer publishes it."""

    query_id: str
    experiment: str
    left_state: list[float]
    right_state: list[float]
    goal: list[float]
    oracle_choice: Choice | None = Field(default=None, description="the synthetic oracle's answer, for agreement statistics only")


class LabelPublic(BaseModel):
    """One answer to a query, as the trainer reads it back."""

    label_id: str
    query_id: str
    choice: Choice
    response_ms: int | None = None
    annotator_id: str | None = None
    created_at: dt.datetime | None = Field(default=None, description="when the label was committed to SQL")


class RecordedLabel(BaseModel):
    """One row of a labels JSONL file (``--feedback replay:FILE``): a self-contained comparison."""

    left_state: list[float]
    right_state: list[float]
    goal: list[float]
    choice: Choice
