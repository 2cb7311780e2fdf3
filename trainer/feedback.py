"""Where comparison labels come from: a synthetic oracle, or a recorded labels file.

Every source answers ``request(queries)`` with the labels that have arrived since the last call
(an asynchronous source may return answers to older queries, or none yet).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import time
from abc import ABC, abstractmethod
from pathlib import Path

import httpx
import numpy as np
from pydantic import ValidationError

from contract.broker import RedisBroker
from contract.wire import Choice, RecordedLabel
from envs.base import HuGEEnvLike
from trainer.config import TrainConfig
from trainer.queries import publish
from trainer.types import Label, Query

log = logging.getLogger(__name__)


class LabelFileError(ValueError):
    """A labels file that cannot be used; the message names the file and the bad line."""


class FeedbackSource(ABC):
    @abstractmethod
    def request(self, queries: list[Query]) -> list[Label]:
        """Ask for labels of ``queries``; return every label that has arrived since the last call."""

    def catch_up(self) -> list[Label]:
        """Labels that arrived while the trainer was not asking (after a restart); most sources have none."""
        return []

    def summary(self) -> dict:
        """Figures for summary.json beyond the label counts."""
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:  # noqa: B027 - stateless sources keep nothing
        return None


class OracleFeedback(FeedbackSource):
    """A synthetic human: d_i = shaped_distance(s_i, g) + N(0, noise_std); answers the smaller d.

    With ``mistake_prob`` the answer is flipped; with ``skip_prob`` it is "I don't know".
    """

    def __init__(self, env: HuGEEnvLike, *, noise_std: float = 0.0, mistake_prob: float = 0.0, skip_prob: float = 0.0,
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


class LabelBackfill:
    """An experiment's labels read back from the server's SQL (``GET /api/v1/experiments/{e}/labels``).

    The safety net under the label stream: it finds labels whose broker event was lost (Redis
    flushed, or the trainer killed after acknowledging events it had not checkpointed). Each record
    carries its query's states, so labels to queries this trainer process never saw are usable.
    The cursor only moves past labels ``overlap_s`` older than the newest one seen, so a label whose
    transaction committed late (a lower sequence number, visible later) is still found; the
    re-read ones are dropped by label id."""

    PAGE = 1000

    def __init__(self, server_url: str, token: str, experiment: str, *, timeout_s: float = 5.0,
                 overlap_s: float = 10.0):
        self.url = f"/api/v1/experiments/{experiment}/labels"
        self.client = httpx.Client(base_url=server_url.rstrip("/"), timeout=timeout_s,
                                   headers={"Authorization": f"Bearer {token}"})
        self.overlap_s = overlap_s
        self.after: int | None = None  # None: a new run; it starts after the labels already there

    def _page(self, after: int, limit: int) -> dict:
        got = self.client.get(self.url, params={"after": after, "limit": limit})
        if got.status_code == 404:  # no annotator has seen the experiment yet
            return {"data": [], "next_after": after, "latest_seq": 0}
        if got.status_code in (401, 403):
            raise PermissionError(f"the server refused the label backfill ({got.status_code}): "
                                  "set HUGE_TRAINER_TOKEN (or HUGE_ADMIN_TOKEN) to the server's token")
        got.raise_for_status()
        return got.json()

    def fetch(self) -> list[dict]:
        """Labels after the cursor (some re-read; callers dedupe by ``label_id``)."""
        if self.after is None:
            self.after = int(self._page(0, 1)["latest_seq"])
            return []
        rows, after = [], self.after
        while True:
            page = self._page(after, self.PAGE)
            rows += page["data"]
            if len(page["data"]) < self.PAGE:
                break
            after = page["next_after"]
        if rows:
            stamps = [dt.datetime.fromisoformat(r["created_at"]) for r in rows]
            settled_before = max(stamps) - dt.timedelta(seconds=self.overlap_s)
            for row, stamp in zip(rows, stamps, strict=True):
                if stamp > settled_before:
                    break
                self.after = row["seq"]
        return rows


class CrowdFeedback(FeedbackSource):
    """Real people through the server: queries go out through the broker, labels come back on the
    experiment's label stream. Each request waits at most ``timeout_s`` for the new queries' answers,
    then returns whatever arrived (late answers to older queries included). "I don't know" answers
    are returned too (the goal selector counts them and does not train on them). Label events are
    deduplicated by label id and acknowledged once ingested. If the broker is unreachable, training
    goes on without labels: a warning is logged once and the next request tries again.

    With a ``backfill`` (the server's label API), every request also reads the labels committed to
    SQL since the last one, so each label is used exactly once even when Redis lost its event or the
    trainer restarted from a checkpoint (``catch_up``)."""

    def __init__(self, broker, env: HuGEEnvLike, *, experiment: str, env_name: str | None = None, timeout_s: float = 30.0,
                 consumer: str = "trainer", backfill: LabelBackfill | None = None):
        self.broker = broker
        self.env = env
        self.experiment = experiment
        self.env_name = env_name
        self.timeout_s = timeout_s
        self.consumer = consumer
        self.backfill = backfill
        self.pending: dict[str, Query] = {}
        self.seen: set[str] = set()
        self.unmatched = 0
        self.backfilled = 0  # labels that reached this trainer through the backfill, not the stream
        self.latencies_s: list[float] = []  # label committed to SQL -> ingested here
        self._warned: set[str] = set()

    def request(self, queries: list[Query]) -> list[Label]:
        labels = self._exchange(queries)
        return labels + self.catch_up()

    def _exchange(self, queries: list[Query]) -> list[Label]:
        labels: list[Label] = []  # kept if the broker fails half-way: these are already marked seen
        try:
            self.broker.announce_experiment(self.experiment, self.env_name)
            for q in queries:
                publish(self.broker, self.env, q, experiment=self.experiment)
                self.pending[q.query_id] = q
            waiting = {q.query_id for q in queries}
            deadline = time.monotonic() + self.timeout_s
            while True:
                remaining = deadline - time.monotonic()
                events = self.broker.read_labels(self.experiment, self.consumer, count=500,
                                                 block_seconds=max(0.0, min(remaining, 1.0)) if waiting else 0.0)
                self._ingest(events, waiting, labels)
                if not waiting or remaining <= 0 or (not events and not queries):
                    break
            self._warned.discard("broker")
        except Exception as exc:  # noqa: BLE001 - the broker is down: train on, warn once
            self._warn_once("broker", "label broker unreachable (%s); training goes on without labels", exc)
        return labels

    def catch_up(self) -> list[Label]:
        """Labels committed to SQL that the stream has not delivered (none without a backfill)."""
        if self.backfill is None:
            return []
        try:
            rows = self.backfill.fetch()
        except Exception as exc:  # noqa: BLE001 - the server is down: the next request tries again
            self._warn_once("backfill", "label backfill from the server failed (%s); will retry", exc)
            return []
        self._warned.discard("backfill")
        labels = []
        for row in rows:
            if row["label_id"] in self.seen:
                continue
            self.seen.add(row["label_id"])
            self.pending.pop(row["query_id"], None)
            self.backfilled += 1
            self._latency(row["created_at"])
            labels.append(Label(row["query_id"], np.asarray(row["left_state"], np.float32),
                                np.asarray(row["right_state"], np.float32), np.asarray(row["goal"], np.float32),
                                Choice(row["choice"])))
        return labels

    def _ingest(self, events, waiting: set[str], labels: list[Label]) -> None:
        for event in events:
            wire = event.label
            if wire.label_id in self.seen:
                continue
            waiting.discard(wire.query_id)
            query = self.pending.pop(wire.query_id, None)
            if query is None:  # an answer to a query this process does not know (published before a restart)
                if self.backfill is None:
                    self.seen.add(wire.label_id)
                    self.unmatched += 1
                continue  # the backfill brings it, with its states
            self.seen.add(wire.label_id)
            self._latency(wire.created_at)
            labels.append(Label(query.query_id, query.left_state, query.right_state, query.goal, wire.choice))
        if events:
            self.broker.ack_labels(self.experiment, [e.entry_id for e in events])

    def _latency(self, created_at) -> None:
        if isinstance(created_at, str):
            created_at = dt.datetime.fromisoformat(created_at)
        if created_at is not None:
            self.latencies_s.append((dt.datetime.now(dt.UTC) - created_at).total_seconds())

    def summary(self) -> dict:
        ms = np.asarray(self.latencies_s) * 1000.0
        latency = ({"label_latency_ms_p50": round(float(np.percentile(ms, 50)), 1),
                    "label_latency_ms_p99": round(float(np.percentile(ms, 99)), 1)} if len(ms) else {})
        return {"labels_backfilled": self.backfilled, "labels_unmatched": self.unmatched, **latency}

    def _warn_once(self, what: str, message: str, *args) -> None:
        if what not in self._warned:
            log.warning(message, *args)
            self._warned.add(what)

    def state_dict(self) -> dict:
        return {"seen": sorted(self.seen), "unmatched": self.unmatched, "backfilled": self.backfilled,
                "backfill_after": self.backfill.after if self.backfill else None,
                "pending": {k: (q.left_state, q.right_state, q.goal) for k, q in self.pending.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.seen = set(state["seen"])
        self.unmatched = state["unmatched"]
        self.backfilled = state.get("backfilled", 0)
        if self.backfill is not None:
            saved = state.get("backfill_after")
            self.backfill.after = 0 if saved is None else saved  # never read before the checkpoint: read all
        self.pending = {k: Query(k, *v) for k, v in state["pending"].items()}


def make_crowd_feedback(cfg: TrainConfig, env: HuGEEnvLike, *, broker=None, server_token: str | None = None) -> CrowdFeedback:
    """The crowd source of a TrainConfig: its broker (Redis unless one is given), and the label
    backfill when ``cfg.server_url`` is set (token: argument, HUGE_TRAINER_TOKEN or HUGE_ADMIN_TOKEN)."""
    experiment = cfg.experiment or f"{cfg.env.replace('_', '-')}-s{cfg.seed}"
    backfill = None
    if cfg.server_url:
        token = server_token or os.environ.get("HUGE_TRAINER_TOKEN") or os.environ.get("HUGE_ADMIN_TOKEN")
        if not token:
            raise ValueError(f"--server-url {cfg.server_url} needs a token for the label backfill: set "
                             "HUGE_TRAINER_TOKEN (or HUGE_ADMIN_TOKEN) to the server's token")
        backfill = LabelBackfill(cfg.server_url, token, experiment)
    broker = broker or RedisBroker(cfg.redis_url, prefix=cfg.key_prefix)
    return CrowdFeedback(broker, env, experiment=experiment, env_name=cfg.env, timeout_s=cfg.label_timeout_s,
                         backfill=backfill)
