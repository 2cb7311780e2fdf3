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
from collections import deque
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import httpx
import numpy as np
from pydantic import ValidationError

from contract.broker import RedisBroker
from contract.wire import Choice, RecordedLabel
from envs.base import HuGEEnvLike
from envs.task import signature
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

    def problem(self) -> str | None:
        """What the run's progress line should say about this source, or None while all is well."""
        return None

    def report_reliability(self, estimates: dict[str, float]) -> None:  # noqa: B027 - most sources have no one to tell
        """The goal selector's newest estimate of each annotator's reliability (the crowd's admin
        dashboard shows them); most sources have no one to tell."""
        return None

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:  # noqa: B027 - stateless sources keep nothing
        return None


def oracle_choice(env: HuGEEnvLike, query: Query, rng: np.random.Generator, *, noise_std: float = 0.0,
                  mistake_prob: float = 0.0, skip_prob: float = 0.0) -> Choice:
    """The synthetic human's answer: d_i = shaped_distance(s_i, g) + N(0, noise_std), the smaller d;
    flipped with ``mistake_prob``, "I don't know" with ``skip_prob``."""
    d = env.goal_distances(np.stack([query.left_state, query.right_state]), query.goal)
    d = d + rng.normal(0.0, noise_std, size=2) if noise_std > 0 else d
    right = bool(d[1] < d[0])
    if rng.random() < mistake_prob:
        right = not right
    choice = Choice.RIGHT if right else Choice.LEFT
    return Choice.UNKNOWN if rng.random() < skip_prob else choice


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
        return [Label(q.query_id, q.left_state, q.right_state, q.goal,
                      oracle_choice(self.env, q, self.rng, noise_std=self.noise_std, mistake_prob=self.mistake_prob,
                                    skip_prob=self.skip_prob))
                for q in queries]

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]


PROFILES = ("oracle", "adversarial", "lazy", "random")
"""Synthetic annotators: ``oracle`` answers as the synthetic human (with its noise, mistakes and
skips), ``adversarial`` the other side, ``lazy`` always the same side (drawn once), ``random`` a coin."""
TRUE_RELIABILITY = {"adversarial": 0.0, "lazy": 0.5, "random": 0.5}
"""How often each profile's answer is the noiseless oracle's, roughly (an oracle's: 1 - its mistakes
and noise); what an annotator's estimated reliability is ranked against."""


def annotator_table(selector, feedback: FeedbackSource | None, profiles: dict[str, str] | None = None) -> dict:
    """summary.json's ``annotators`` (each one's id, labels, estimated reliability with the interval
    around it, and its profile where it is synthetic, or ``profiles`` gives it: simulated annotators
    over HTTP) and, for those, ``reliability_ranking``: the Spearman correlation of the estimates
    with the profiles' true reliabilities, and the share of the non-oracle annotators found among as
    many lowest estimates. Empty when no label carried an annotator."""
    if not selector.label_counts:
        return {}
    estimates, intervals = selector.reliabilities(), selector.reliability_intervals()
    profiles = feedback.profiles if isinstance(feedback, SyntheticCrowdFeedback) else dict(profiles or {})
    rows = [{"id": a, "labels": n, "estimated_reliability": round(estimates[a], 4) if a in estimates else None,
             **({"reliability_interval": [round(x, 4) for x in intervals[a]]} if a in intervals else {}),
             **({"profile": profiles[a]} if a in profiles else {})}
            for a, n in sorted(selector.label_counts.items())]
    out: dict = {"annotators": rows}
    known = [r for r in rows if r["estimated_reliability"] is not None and "profile" in r]
    if known:
        truth = [TRUE_RELIABILITY.get(r["profile"], 1.0) for r in known]
        careless = sum(t < 1.0 for t in truth)
        lowest = sorted(range(len(known)), key=lambda i: known[i]["estimated_reliability"])[:careless]
        out["reliability_ranking"] = {
            "spearman": spearman([r["estimated_reliability"] for r in known], truth), "annotators": len(known),
            # of the annotators whose profile is not oracle, the share among the lowest estimates
            "careless_at_bottom": round(sum(truth[i] < 1.0 for i in lowest) / careless, 4) if careless else None}
    return out


def spearman(a: list[float], b: list[float]) -> float | None:
    """Spearman's rank correlation (ties share their mean rank); None when either side is constant."""
    if len(a) < 2:
        return None

    def ranks(x):
        x = np.asarray(x, np.float64)
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for value in np.unique(x):  # ties: the mean of their ranks
            r[x == value] = r[x == value].mean()
        return r

    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return None
    return round(float(np.corrcoef(ra, rb)[0, 1]), 4)


def parse_crowd_mix(text: str) -> dict[str, float]:
    """"oracle:0.7,adversarial:0.3" -> {"oracle": 0.7, "adversarial": 0.3}; the fractions must sum to 1."""
    mix: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name, sep, value = part.partition(":")
        name = name.strip()
        if not sep or name not in PROFILES:
            raise ValueError(f"--crowd-mix expects PROFILE:FRACTION,... with profiles {', '.join(PROFILES)}; "
                             f"got {part!r}")
        try:
            fraction = float(value)
        except ValueError:
            raise ValueError(f"--crowd-mix: the fraction of {name!r} must be a number, got {value!r}") from None
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"--crowd-mix: the fraction of {name!r} must be in [0, 1], got {fraction:g}")
        mix[name] = mix.get(name, 0.0) + fraction
    if not mix or abs(sum(mix.values()) - 1.0) > 1e-6:
        raise ValueError(f"--crowd-mix fractions must sum to 1, got {sum(mix.values()):g} in {text!r}")
    return mix


def assign_profiles(count: int, mix: dict[str, float], rng: np.random.Generator) -> list[str]:
    """``count`` profiles in the mix's proportions (largest remainders), in a random order."""
    exact = {name: fraction * count for name, fraction in mix.items()}
    counts = {name: int(np.floor(v)) for name, v in exact.items()}
    for name in sorted(exact, key=lambda n: exact[n] - counts[n], reverse=True)[: count - sum(counts.values())]:
        counts[name] += 1
    profiles = [name for name in PROFILES for _ in range(counts.get(name, 0))]
    return [profiles[i] for i in rng.permutation(len(profiles))]


class SyntheticCrowdFeedback(FeedbackSource):
    """``annotators`` synthetic annotators, each drawn once with a profile of ``mix`` (PROFILES);
    each query is answered by one of them at random, and its label carries that annotator's id,
    as a crowd's labels carry the real one."""

    def __init__(self, env: HuGEEnvLike, *, annotators: int, mix: dict[str, float], noise_std: float = 0.0,
                 mistake_prob: float = 0.0, skip_prob: float = 0.0, seed: int = 0):
        if annotators < 1:
            raise ValueError(f"--annotators must be at least 1, got {annotators}")
        self.env = env
        self.noise_std, self.mistake_prob, self.skip_prob = noise_std, mistake_prob, skip_prob
        self.rng = np.random.default_rng(seed)
        self.profiles = {f"synthetic-{i:03d}": profile
                         for i, profile in enumerate(assign_profiles(annotators, mix, self.rng))}
        self.lazy_side = {a: Choice.LEFT if self.rng.random() < 0.5 else Choice.RIGHT for a in self.profiles}
        self.ids = list(self.profiles)

    def answer(self, annotator: str, query: Query) -> Choice:
        profile = self.profiles[annotator]
        if profile == "lazy":
            return self.lazy_side[annotator]
        if profile == "random":
            return Choice.RIGHT if self.rng.random() < 0.5 else Choice.LEFT
        choice = oracle_choice(self.env, query, self.rng, noise_std=self.noise_std, mistake_prob=self.mistake_prob,
                               skip_prob=self.skip_prob)
        if profile == "adversarial" and choice != Choice.UNKNOWN:
            return Choice.LEFT if choice == Choice.RIGHT else Choice.RIGHT
        return choice

    def request(self, queries: list[Query]) -> list[Label]:
        labels = []
        for q in queries:
            annotator = self.ids[int(self.rng.integers(len(self.ids)))]
            labels.append(Label(q.query_id, q.left_state, q.right_state, q.goal, self.answer(annotator, q), annotator))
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


class ChannelFailures:
    """The crowd channel's failed calls, counted per kind: ``publish`` (queries to the broker),
    ``read`` (the label stream), ``ack`` (acknowledging label events), ``backfill`` (the server's
    label API).

    Each failure is logged at warning level with its cause. A long outage must not flood the log,
    so a repeat of the same kind and exception type is logged at most once every ``every_s``
    seconds, with how many there were since; the first success after failures is logged too, so
    the log shows where an outage ended."""

    KINDS = ("publish", "read", "ack", "backfill")

    def __init__(self, *, every_s: float = 60.0, clock: Callable[[], float] = time.monotonic):
        self.every_s, self.clock = every_s, clock
        self.counts = dict.fromkeys(self.KINDS, 0)
        self.failing: dict[str, tuple[int, str]] = {}  # kind -> (failures since its last success, last cause)
        self._logged: dict[str, tuple[str, float, int]] = {}  # kind -> (exception type, when logged, not logged since)

    def failed(self, kind: str, what: str, exc: BaseException, advice: str) -> None:
        """Count a failed ``what`` (e.g. "reading labels from the broker") and log it with ``exc``."""
        self.counts[kind] += 1
        cause = f"{type(exc).__name__}: {exc}"
        self.failing[kind] = (self.failing.get(kind, (0, ""))[0] + 1, cause)
        now, logged = self.clock(), self._logged.get(kind)
        if logged is None or logged[0] != type(exc).__name__:
            log.warning("crowd channel: %s failed (%s); %s", what, cause, advice)
            self._logged[kind] = (type(exc).__name__, now, 0)
        elif now - logged[1] >= self.every_s:
            log.warning("crowd channel: %s failed again, %d times in the last %.0f s (%s); %s", what, logged[2] + 1,
                        now - logged[1], cause, advice)
            self._logged[kind] = (logged[0], now, 0)
        else:
            self._logged[kind] = (logged[0], logged[1], logged[2] + 1)

    def succeeded(self, kind: str) -> None:
        if kind in self.failing:
            failures, cause = self.failing.pop(kind)
            self._logged.pop(kind, None)
            log.warning("crowd channel: %s works again after %d failed calls (the last: %s)", kind, failures, cause)


def redacted(url: str) -> str:
    """``url`` without its password (a Redis URL may carry one)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username or ''}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"


PENDING_KEPT = 20_000  # unanswered queries remembered (their states, to pair with a late label)
LATENCIES_KEPT = 10_000  # the latest labels' latencies, for summary.json's percentiles


class CrowdFeedback(FeedbackSource):
    """Real people through the server: queries go out through the broker, labels come back on the
    experiment's label stream. Each request waits at most ``timeout_s`` for the new queries' answers,
    then returns whatever arrived (late answers to older queries included). "I don't know" answers
    are returned too (the goal selector counts them and does not train on them). Label events are
    deduplicated by label id and acknowledged once ingested.

    A failed call to the broker or the server does not stop training: it is counted per kind and
    logged with its cause (``ChannelFailures``; summary.json's ``channel_failures``), it ends that
    request's exchange, and the next request tries again. Once no label has come for
    ``silence_s`` seconds while queries wait (or while calls fail), ``problem()`` says so for the
    progress line, naming where the labels should come from (``crowd_url``, the labelling page, or
    else ``broker_name``), and a warning is logged.

    With a ``backfill`` (the server's label API), every request also reads the labels committed to
    SQL since the last one, so each label is used exactly once even when Redis lost its event or the
    trainer restarted from a checkpoint (``catch_up``).

    What it keeps is bounded by the run's labels: the ids seen (as many as the goal selector's
    training pairs), the last ``PENDING_KEPT`` unanswered queries (an older one's late label still
    arrives through the backfill, with its states; without one it counts as unmatched) and the
    last ``LATENCIES_KEPT`` latencies."""

    def __init__(self, broker, env: HuGEEnvLike, *, experiment: str, env_name: str | None = None, timeout_s: float = 30.0,
                 consumer: str = "trainer", backfill: LabelBackfill | None = None, silence_s: float = 600.0,
                 crowd_url: str | None = None, broker_name: str = "the label broker"):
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
        self.forgotten = 0  # queries dropped from ``pending`` unanswered (PENDING_KEPT)
        self.backfilled = 0  # labels that reached this trainer through the backfill, not the stream
        self.latencies_s: deque[float] = deque(maxlen=LATENCIES_KEPT)  # label committed to SQL -> ingested here
        self.failures = ChannelFailures()
        self.silence_s = silence_s
        self.crowd_url, self.broker_name = crowd_url, broker_name
        self._heard_at: float | None = None  # the last label's arrival (or the first request), time.monotonic()
        self._silence_logged = False

    def request(self, queries: list[Query]) -> list[Label]:
        if self._heard_at is None:
            self._heard_at = time.monotonic()
        labels = self._exchange(queries) + self.catch_up()
        problem = self.problem()
        if problem is not None and not self._silence_logged:
            log.warning("crowd channel: %s", problem)
        self._silence_logged = problem is not None
        return labels

    def _exchange(self, queries: list[Query]) -> list[Label]:
        """Publish ``queries``, then read labels until they are answered or ``timeout_s`` has passed.
        A failed call ends the exchange (the next request starts again from the top): when one
        broker call fails the next one nearly always fails the same way."""
        labels: list[Label] = []  # kept if a read fails half-way: these are already marked seen
        broker = self.broker_name
        advice = "training goes on without these labels, and the next request tries again"
        try:
            self.broker.announce_experiment(self.experiment, self.env_name)
            for q in queries:
                publish(self.broker, self.env, q, experiment=self.experiment)
                self.pending[q.query_id] = q
                self._forget_beyond(PENDING_KEPT)
        except Exception as exc:  # noqa: BLE001 - whatever failed: count it, log it, train on
            what = f"publishing {len(queries)} queries to {broker}" if queries else f"announcing the experiment to {broker}"
            self.failures.failed("publish", what, exc, "is it unreachable? Training goes on without labels, and the "
                                                       "next request tries again")
            return labels
        self.failures.succeeded("publish")
        waiting = {q.query_id for q in queries}
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                events = self.broker.read_labels(self.experiment, self.consumer, count=500,
                                                 block_seconds=max(0.0, min(remaining, 1.0)) if waiting else 0.0)
            except Exception as exc:  # noqa: BLE001
                self.failures.failed("read", f"reading labels from {broker}", exc, advice)
                return labels
            self.failures.succeeded("read")
            self._ingest(events, waiting, labels)
            if events:
                try:
                    self.broker.ack_labels(self.experiment, [e.entry_id for e in events])
                except Exception as exc:  # noqa: BLE001 - unacknowledged events are read again (and dropped by id)
                    self.failures.failed("ack", f"acknowledging {len(events)} label events on {broker}", exc, advice)
                    return labels
                self.failures.succeeded("ack")
            if not waiting or remaining <= 0 or (not events and not queries):
                return labels

    def catch_up(self) -> list[Label]:
        """Labels committed to SQL that the stream has not delivered (none without a backfill)."""
        if self.backfill is None:
            return []
        try:
            rows = self.backfill.fetch()
        except Exception as exc:  # noqa: BLE001 - the server is down or refuses: the next request tries again
            self.failures.failed("backfill", f"reading labels back from {self.backfill.client.base_url}", exc,
                                 "is the crowd server reachable, and the token right? The next request tries again")
            return []
        self.failures.succeeded("backfill")
        labels = []
        for row in rows:
            if row["label_id"] in self.seen:
                continue
            self.seen.add(row["label_id"])
            self.pending.pop(row["query_id"], None)
            self.backfilled += 1
            self._heard()
            self._latency(row["created_at"])
            labels.append(Label(row["query_id"], np.asarray(row["left_state"], np.float32),
                                np.asarray(row["right_state"], np.float32), np.asarray(row["goal"], np.float32),
                                Choice(row["choice"]), row.get("annotator_id")))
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
            self._heard()
            self._latency(wire.created_at)
            labels.append(Label(query.query_id, query.left_state, query.right_state, query.goal, wire.choice,
                                wire.annotator_id))

    def report_reliability(self, estimates: dict[str, float]) -> None:
        """To the broker, for the server's dashboard and export; a failure counts as a failed publish."""
        try:
            self.broker.publish_reliability(self.experiment, estimates)
        except Exception as exc:  # noqa: BLE001 - whatever failed: count it, log it, train on
            self.failures.failed("publish", f"publishing {len(estimates)} reliability estimates to "
                                            f"{self.broker_name}", exc, "the dashboard shows the last ones it got")

    def _forget_beyond(self, kept: int) -> None:
        """The oldest unanswered queries are forgotten here once more than ``kept`` wait."""
        while len(self.pending) > kept:
            del self.pending[next(iter(self.pending))]
            self.forgotten += 1

    def _heard(self) -> None:
        self._heard_at = time.monotonic()

    def _latency(self, created_at) -> None:
        if isinstance(created_at, str):
            created_at = dt.datetime.fromisoformat(created_at)
        if created_at is not None:
            self.latencies_s.append((dt.datetime.now(dt.UTC) - created_at).total_seconds())

    def summary(self) -> dict:
        ms = np.asarray(self.latencies_s) * 1000.0
        latency = ({"label_latency_ms_p50": round(float(np.percentile(ms, 50)), 1),
                    "label_latency_ms_p99": round(float(np.percentile(ms, 99)), 1)} if len(ms) else {})
        return {"labels_backfilled": self.backfilled, "labels_unmatched": self.unmatched,
                "queries_forgotten": self.forgotten,
                "channel_failures": dict(self.failures.counts), **latency}

    def problem(self) -> str | None:
        """Once no label has come for ``silence_s`` while queries wait or calls fail: how long, how
        many wait, what fails, and where the labels should come from."""
        if self._heard_at is None:
            return None
        silent = time.monotonic() - self._heard_at
        if silent < self.silence_s or not (self.pending or self.failures.failing):
            return None
        waiting = f" while {len(self.pending)} queries wait" if self.pending else ""
        where = f"crowd: {self.crowd_url}" if self.crowd_url else f"labels come through {self.broker_name}"
        failing = "".join(f"; {kind} failed {n} times ({cause})" for kind, (n, cause) in self.failures.failing.items())
        return f"no label for {_duration(silent)}{waiting} — is the crowd server reachable? ({where}){failing}"

    def state_dict(self) -> dict:
        return {"seen": sorted(self.seen), "unmatched": self.unmatched, "backfilled": self.backfilled,
                "forgotten": self.forgotten,
                "backfill_after": self.backfill.after if self.backfill else None,
                "channel_failures": dict(self.failures.counts),
                "pending": {k: (q.left_state, q.right_state, q.goal) for k, q in self.pending.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.seen = set(state["seen"])
        self.unmatched = state["unmatched"]
        self.backfilled = state.get("backfilled", 0)
        self.failures.counts.update(state.get("channel_failures", {}))
        if self.backfill is not None:
            saved = state.get("backfill_after")
            self.backfill.after = 0 if saved is None else saved  # never read before the checkpoint: read all
        self.pending = {k: Query(k, *v) for k, v in state["pending"].items()}
        self.forgotten = state.get("forgotten", 0)
        self._forget_beyond(PENDING_KEPT)


def make_crowd_feedback(cfg: TrainConfig, env: HuGEEnvLike, *, broker=None, server_token: str | None = None) -> CrowdFeedback:
    """The crowd source of a TrainConfig: its broker (Redis unless one is given), and the label
    backfill when ``cfg.server_url`` is set (token: argument, HUGE_TRAINER_TOKEN or HUGE_ADMIN_TOKEN)."""
    experiment = cfg.experiment or f"{signature(cfg.env)}-s{cfg.seed}"
    backfill = None
    if cfg.server_url:
        token = server_token or os.environ.get("HUGE_TRAINER_TOKEN") or os.environ.get("HUGE_ADMIN_TOKEN")
        if not token:
            raise ValueError(f"--server-url {cfg.server_url} needs a token for the label backfill: set "
                             "HUGE_TRAINER_TOKEN (or HUGE_ADMIN_TOKEN) to the server's token")
        backfill = LabelBackfill(cfg.server_url, token, experiment)
    broker_name = "the label broker"
    if broker is None:
        broker = RedisBroker(cfg.redis_url, prefix=cfg.key_prefix)
        broker_name = f"the label broker at {redacted(cfg.redis_url)} (key prefix {cfg.key_prefix!r})"
    return CrowdFeedback(broker, env, experiment=experiment, env_name=cfg.env, timeout_s=cfg.label_timeout_s,
                         backfill=backfill, silence_s=cfg.label_silence_s, broker_name=broker_name,
                         crowd_url=f"{cfg.server_url.rstrip('/')}/e/{experiment}" if cfg.server_url else None)
