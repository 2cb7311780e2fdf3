"""Pydantic schemas of the HTTP API, named by role (Create / Public / Update)."""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any, cast

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationInfo,
    field_validator,
)
from pydantic_core import PydanticCustomError

from contract.wire import Choice

BIGINT_MAX = 2**63 - 1
"""The largest SQL BIGINT: no integer parameter goes beyond it (most are bounded far lower)."""

QUERY_ID_PATTERN = r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}"
"""A query id as the trainer makes them, ``str(uuid.UUID(...))``: any other spelling names no query."""
QUERY_ID = re.compile(QUERY_ID_PATTERN)

CONTROL_CHARACTERS = re.compile(r"[\x00-\x1f\x7f-\x9f]")
"""C0 and C1 controls, NUL among them (PostgreSQL text cannot hold it). Lone surrogates (JSON's
"\\ud800") pydantic refuses itself, as not a valid string."""


def _printable(value: str, info: ValidationInfo) -> str:
    if found := CONTROL_CHARACTERS.search(value):
        raise PydanticCustomError(
            "control_character",
            "{field} must not contain control characters; found U+{code} at position {position} (send printable text)",
            {"field": info.field_name or "the value", "code": f"{ord(found[0]):04X}", "position": found.start()})
    return value


PRINTABLE = AfterValidator(_printable)
Text = Annotated[str, PRINTABLE]
"""Any string a request sends (body or query parameter): control characters are a 422 naming the field."""
ShortText = Annotated[str, StringConstraints(max_length=64), PRINTABLE]
"""``Text`` that fits the 64-character columns."""


class ErrorPublic(BaseModel):
    detail: str


BODY_NOT_TEXT = {"model": ErrorPublic, "description": "the body could not be read as text (not UTF-8)"}
"""The 400 of every route with a JSON body, written by FastAPI before the body is validated."""


UNKNOWN_ANNOTATOR = ("unknown annotator session (this server has no such annotator, e.g. after a database reset); "
                     "start a new one with POST /api/v1/annotators")
"""The 401's detail for a validly signed cookie whose annotator the database lacks."""


class AnnotatorCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    prolific_pid: ShortText | None = None
    study_id: ShortText | None = None
    session_id: ShortText | None = None


class AnnotatorPublic(BaseModel):
    annotator_id: str


class AnnotatorMe(BaseModel):
    annotator_id: str
    done: int
    target: int
    completion_code: str | None


PREFER_NOT = "Prefer not to say"
OTHER = "Other"
COUNTRIES = ("Argentina", "Australia", "Brazil", "Canada", "China", "Colombia", "Egypt", "France", "Germany",
             "India", "Indonesia", "Iran", "Italy", "Japan", "Kenya", "Mexico", "Netherlands", "Nigeria",
             "Pakistan", "Philippines", "Poland", "Portugal", "Russia", "South Africa", "South Korea", "Spain",
             "Sweden", "Switzerland", "Turkey", "Ukraine", "United Kingdom", "United States", "Venezuela",
             "Vietnam", OTHER)
DEMOGRAPHIC_OPTIONS: dict[str, tuple[str, ...]] = {
    "country": (*COUNTRIES, PREFER_NOT),
    "nationality": (*COUNTRIES, PREFER_NOT),
    "gender": ("Woman", "Man", "Non-binary", OTHER, PREFER_NOT),
    "age_group": ("18-24", "25-34", "35-44", "45-54", "55-64", "65 or older", PREFER_NOT),
    "education": ("Primary school", "High school", "Bachelor's degree", "Master's degree", "Doctorate", OTHER,
                  PREFER_NOT),
    "ethnicity": ("Asian", "Black", "Hispanic or Latino", "Middle Eastern or North African", "White", "Mixed", OTHER,
                  PREFER_NOT),
}
"""The demographics form's options per field, in the form's order: the one list of them. The
labelling page's form is rendered from it (``server.routes.pages``), and ``DemographicsUpdate``
stores what the form can send, so the form and the stored values cannot drift apart."""
_OPTION_OF = {field: {option.casefold(): option for option in options} for field, options in DEMOGRAPHIC_OPTIONS.items()}


class DemographicsUpdate(BaseModel):
    """The paper's demographics; every field optional, 'prefer not to say' is a value like any other.

    A value is one of the form's options (``DEMOGRAPHIC_OPTIONS``, matched ignoring case and
    surrounding spaces, stored as the form spells it); anything else sent through the API is
    stored as "Other", so the paper's tables count only the form's answers; "" (the form's "no
    answer") as no answer. Control characters and over 64 characters are a 422."""

    model_config = ConfigDict(extra="forbid")
    country: ShortText | None = None
    nationality: ShortText | None = None
    gender: ShortText | None = None
    age_group: ShortText | None = None
    education: ShortText | None = None
    ethnicity: ShortText | None = None

    @field_validator("*")
    @classmethod
    def _one_of_the_options(cls, value: Any, info: ValidationInfo) -> str | None:
        if value is None or not value.strip():
            return None
        return _OPTION_OF[cast(str, info.field_name)].get(value.strip().casefold(), OTHER)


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
