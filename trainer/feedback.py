"""Where comparison labels come from: a synthetic oracle, or a recorded labels file.

Every source answers ``request(queries)`` with the labels that have arrived since the last call
(an asynchronous source may return answers to older queries, or none yet).
"""

from __future__ import annotations

import json
import logging
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from huge.wire import Choice, RecordedLabel
from trainer.types import Label, Query

log = logging.getLogger(__name__)


class LabelFileError(ValueError):
    """A labels file that cannot be used; the message names the file and the bad line."""


class FeedbackSource(ABC):
    @abstractmethod
    def request(self, queries: list[Query]) -> list[Label]:
        """Ask for labels of ``queries``; return every label that has arrived since the last call."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:  # noqa: B027 - stateless sources keep nothing
        return None


class OracleFeedback(FeedbackSource):
    """A synthetic human: d_i = shaped_distance(s_i, g) + N(0, noise_std); answers the smaller d.

    With ``mistake_prob`` the answer is flipped; with ``skip_prob`` it is "I don't know".
    """

    def __init__(self, env, *, noise_std: float = 0.0, mistake_prob: float = 0.0, skip_prob: float = 0.0,
                 seed: int = 0):
        self.env = env
        self.noise_std = noise_std
        self.mistake_prob = mistake_prob
        self.skip_prob = skip_prob
        self.rng = np.random.default_rng(seed)

    def request(self, queries: list[Query]) -> list[Label]:
        labels = []
        for q in queries:
            d = self.env.goal_distances(np.stack([q.left_state, q.right_state]), q.goal)
            d = d + self.rng.normal(0.0, self.noise_std, size=2) if self.noise_std > 0 else d
            right = bool(d[1] < d[0])
            if self.rng.random() < self.mistake_prob:
                right = not right
            choice = Choice.RIGHT if right else Choice.LEFT
            if self.rng.random() < self.skip_prob:
                choice = Choice.UNKNOWN
            labels.append(Label(q.query_id, q.left_state, q.right_state, q.goal, choice))
        return labels

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]


class ReplayFeedback(FeedbackSource):
    """Replays a recorded labels dataset (JSONL, one ``RecordedLabel`` per line), in file order.

    Each request returns as many recorded labels as queries were asked, until the file runs out.
    """

    def __init__(self, path: str | Path, *, state_dim: int, goal_dim: int):
        self.path = Path(path)
        self.rows = load_label_file(self.path, state_dim=state_dim, goal_dim=goal_dim)
        self.cursor = 0

    def request(self, queries: list[Query]) -> list[Label]:
        rows = self.rows[self.cursor : self.cursor + len(queries)]
        self.cursor += len(rows)
        return [
            Label(f"replay-{self.cursor - len(rows) + i}", np.asarray(r.left_state, np.float32),
                  np.asarray(r.right_state, np.float32), np.asarray(r.goal, np.float32), r.choice)
            for i, r in enumerate(rows)
        ]

    def state_dict(self) -> dict:
        return {"cursor": self.cursor}

    def load_state_dict(self, state: dict) -> None:
        self.cursor = state["cursor"]


def load_label_file(path: Path, *, state_dim: int, goal_dim: int) -> list[RecordedLabel]:
    if not path.exists():
        raise LabelFileError(f"labels file {path} does not exist")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}, line {number}"
        try:
            row = RecordedLabel.model_validate(json.loads(line))
        except json.JSONDecodeError as exc:
            raise LabelFileError(f"{where}: not valid JSON ({exc.msg}); expected one JSON object per line") from None
        except ValidationError as exc:
            problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'row'}: {e['msg']}" for e in exc.errors())
            raise LabelFileError(
                f"{where}: {problems}. Expected {{\"left_state\": [...], \"right_state\": [...], "
                "\"goal\": [...], \"choice\": \"left\" | \"right\" | \"unknown\"}"
            ) from None
        for name, value, dim in (("left_state", row.left_state, state_dim), ("right_state", row.right_state, state_dim),
                                 ("goal", row.goal, goal_dim)):
            if len(value) != dim:
                raise LabelFileError(f"{where}: {name} has {len(value)} numbers but this env needs {dim}")
        rows.append(row)
    if not rows:
        raise LabelFileError(f"labels file {path} has no labels")
    return rows


class CrowdFeedback(FeedbackSource):
    """Real people through the server: queries go out through the broker, labels come back on the
    experiment's label stream. Each request waits at most ``timeout_s`` for the new queries' answers,
    then returns whatever arrived (late answers to older queries included). "I don't know" answers
    are returned too (the goal selector counts them and does not train on them). Label events are
    deduplicated by label id and acknowledged once ingested. If the broker is unreachable, training
    goes on without labels: a warning is logged once and the next request tries again."""

    def __init__(self, broker, env, *, experiment: str, env_name: str | None = None, timeout_s: float = 30.0,
                 consumer: str = "trainer"):
        self.broker = broker
        self.env = env
        self.experiment = experiment
        self.env_name = env_name
        self.timeout_s = timeout_s
        self.consumer = consumer
        self.pending: dict[str, Query] = {}
        self.seen: set[str] = set()
        self.unmatched = 0
        self.latencies_s: list[float] = []  # label committed to SQL -> ingested here
        self._announced = False
        self._warned = False

    def request(self, queries: list[Query]) -> list[Label]:
        import time

        from trainer.queries import publish

        try:
            if not self._announced:
                self.broker.announce_experiment(self.experiment, self.env_name)
                self._announced = True
            for q in queries:
                publish(self.broker, self.env, q, experiment=self.experiment)
                self.pending[q.query_id] = q
            waiting = {q.query_id for q in queries}
            labels: list[Label] = []
            deadline = time.monotonic() + self.timeout_s
            while True:
                remaining = deadline - time.monotonic()
                events = self.broker.read_labels(self.experiment, self.consumer, count=500,
                                                 block_seconds=max(0.0, min(remaining, 1.0)) if waiting else 0.0)
                labels += self._ingest(events, waiting)
                if not waiting or remaining <= 0 or (not events and not queries):
                    break
            self._warned = False
            return labels
        except Exception as exc:  # noqa: BLE001 - the broker is down: train on, warn once
            if not self._warned:
                log.warning("label broker unreachable (%s); training goes on without labels", exc)
                self._warned = True
            return []

    def _ingest(self, events, waiting: set[str]) -> list[Label]:
        import datetime as dt

        labels = []
        for event in events:
            wire = event.label
            if wire.label_id in self.seen:
                continue
            self.seen.add(wire.label_id)
            if wire.created_at is not None:
                self.latencies_s.append((dt.datetime.now(dt.UTC) - wire.created_at).total_seconds())
            query = self.pending.pop(wire.query_id, None)
            waiting.discard(wire.query_id)
            if query is None:
                self.unmatched += 1  # an answer to a query this trainer no longer knows
                continue
            labels.append(Label(query.query_id, query.left_state, query.right_state, query.goal, wire.choice))
        if events:
            self.broker.ack_labels(self.experiment, [e.entry_id for e in events])
        return labels

    def state_dict(self) -> dict:
        return {"seen": sorted(self.seen), "unmatched": self.unmatched,
                "pending": {k: (q.left_state, q.right_state, q.goal) for k, q in self.pending.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.seen = set(state["seen"])
        self.unmatched = state["unmatched"]
        self.pending = {k: Query(k, *v) for k, v in state["pending"].items()}
