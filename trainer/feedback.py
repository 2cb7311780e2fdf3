"""Where comparison labels come from: a synthetic oracle, or a recorded labels file.

Every source answers ``request(queries)`` with the labels that have arrived since the last call
(an asynchronous source may return answers to older queries, or none yet).
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from huge.wire import Choice, RecordedLabel
from trainer.types import Label, Query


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
