"""Pydantic schemas of the HTTP API, named by role (Create / Public / Update)."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field

from contract.wire import Choice

Short = Field(default=None, max_length=64)


class ErrorPublic(BaseModel):
    detail: str


class AnnotatorCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    prolific_pid: str | None = Short
    study_id: str | None = Short
    session_id: str | None = Short


class AnnotatorPublic(BaseModel):
    annotator_id: str


class AnnotatorMe(BaseModel):
    annotator_id: str
    done: int
    target: int
    completion_code: str | None


class DemographicsUpdate(BaseModel):
    """The paper's demographics; every field optional, 'prefer not to say' is a value like any other."""

    model_config = ConfigDict(extra="forbid")
    country: str | None = Short
    nationality: str | None = Short
    gender: str | None = Short
    age_group: str | None = Short
    education: str | None = Short
    ethnicity: str | None = Short


class ExperimentPublic(BaseModel):
    name: str
    env: str | None
    queue_depth: int


class ExperimentsPublic(BaseModel):
    data: list[ExperimentPublic]
    count: int


class Progress(BaseModel):
    done: int
    target: int


class QueryPublic(BaseModel):
    query_id: str
    goal_image_url: str
    left_image_url: str
    right_image_url: str
    lease_expires_at: dt.datetime
    progress: Progress


class LabelCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    choice: Choice
    response_ms: int | None = Field(default=None, ge=0, le=3_600_000)


class LabelCreated(BaseModel):
    label_id: str


class LabelRecord(BaseModel):
    seq: int
    label_id: str
    query_id: str
    annotator_id: str
    choice: Choice
    response_ms: int | None
    created_at: dt.datetime
    left_state: list[float]
    right_state: list[float]
    goal: list[float]


class LabelsPublic(BaseModel):
    data: list[LabelRecord]
    count: int
    next_after: int
    """Pass as ?after= to get the labels that follow."""
    latest_seq: int
    """The experiment's newest label sequence number (a new trainer starts its backfill there)."""


class AdminQueryPublic(BaseModel):
    query_id: str
    experiment: str
    left_state: list[float]
    right_state: list[float]
    goal: list[float]
    oracle_choice: Choice | None
