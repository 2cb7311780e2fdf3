"""Every Redis key and stream name, in one place. ``prefix`` separates deployments and test runs."""

from __future__ import annotations

from enum import StrEnum

QUERY_GROUP = "server"  # the consumer group whose pending entries are the leases
LABEL_GROUP = "trainer"  # the trainer's consumer group on the label stream


class ImageKind(StrEnum):
    GOAL = "goal"
    LEFT = "left"
    RIGHT = "right"


def experiments_hash(prefix: str) -> str:
    """name -> env of every experiment a trainer (or `huge queries seed`) has announced."""
    return f"{prefix}:experiments"


def query_stream(prefix: str, experiment: str) -> str:
    return f"{prefix}:exp:{experiment}:queries"


def lease_expiries(prefix: str, experiment: str) -> str:
    """Sorted set of the query stream's leased entries, scored by when each lease lapses (ms): the
    lease script finds the first lapsed one without scanning the pending entries."""
    return f"{prefix}:exp:{experiment}:leases"


def label_stream(prefix: str, experiment: str) -> str:
    return f"{prefix}:exp:{experiment}:labels"


def image_key_head(prefix: str) -> str:
    """What every image key starts with; the lease script appends ``{query_id}:{which}``."""
    return f"{prefix}:img:"


def image_key(prefix: str, query_id: str, which: ImageKind | str) -> str:
    return f"{image_key_head(prefix)}{query_id}:{ImageKind(which)}"


def rate_limit_head(prefix: str) -> str:
    """What every rate-limit key starts with; the ``limits`` library appends
    ``{rule}/{client}/{amount}/{multiples}/{granularity}`` (``server.security.RateLimits``)."""
    return f"{prefix}:limits"


def admin_session(prefix: str, session_id: str) -> str:
    """A live admin (dashboard) session; deleted at logout, expires with its cookie."""
    return f"{prefix}:admin-session:{session_id}"


def reliability_hash(prefix: str, experiment: str) -> str:
    """annotator id -> the trainer's estimate of that annotator's reliability in this experiment."""
    return f"{prefix}:reliability:{experiment}"
