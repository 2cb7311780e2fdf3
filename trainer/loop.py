"""The HuGE training loop (paper Algorithms 1 and 2), one linear function in ``HuGE.train``.

Read ``train`` next to the paper: sample goal, pick breadcrumb, explore, relabel + train the
policy, collect feedback, train the goal selector. Everything else in this file is wiring,
evaluation and bookkeeping.
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from envs import make_env
from envs.nav2d import Nav2DEnv
from envs.task import check_renders
from trainer.breadcrumbs import BreadcrumbSampler, Mode
from trainer.buffer import ReplayBuffer
from trainer.config import TrainConfig
from trainer.evaluate import EvalResult, protocol_figures
from trainer.feedback import (
    TRUE_RELIABILITY,
    FeedbackSource,
    OracleFeedback,
    ReplayFeedback,
    SyntheticCrowdFeedback,
    annotator_table,
    make_crowd_feedback,
    parse_crowd_mix,
)
from trainer.goal_selector import GoalSelector
from trainer.heap import release_free_memory
from trainer.metrics import MetricsLogger
from trainer.plots import MapPlot, RunPlots, write_run_plots
from trainer.rollouts import Start, build_explorer, build_policy, make_rollouts, stuck_threshold
from trainer.types import Label, Query

log = logging.getLogger(__name__)
CHECKPOINT = "checkpoint.pt"


class ConfigError(ValueError):
    """A config the trainer cannot run, with what was expected."""


@dataclass
class Progress:
    env_steps: int
    max_env_steps: int
    episode: int
    success_rate: float | None
    final_distance: float | None
    labels: int
    feedback_problem: str | None = None
    """What the feedback source says is wrong (a crowd that has been silent too long), or None."""


@dataclass
class Counters:
    episode: int = 0
    env_steps: int = 0
    eval_env_steps: int = 0
    labels_used: int = 0  # every answer received, "I don't know" included (the humans' effort)
    labels_requested: int = 0
    queries_made: int = 0
    wall_seconds: float = 0.0
    env_steps_to_success: int | None = None
    labels_to_success: int | None = None
    seconds_to_success: float | None = None
    success_streak: int = 0
    timings: dict[str, float] = field(default_factory=dict)


QUERY_SELECTIONS = ("random", "disagreement")


def ensemble_size(cfg: TrainConfig) -> int:
    """The goal selector's nets: selector_ensemble, else 3 with disagreement selection (it needs two
    or more to disagree), else 1."""
    if cfg.query_selection not in QUERY_SELECTIONS:
        raise ConfigError(f"query_selection must be one of {', '.join(QUERY_SELECTIONS)}, got {cfg.query_selection!r}")
    size = cfg.selector_ensemble or (3 if cfg.query_selection == "disagreement" else 1)
    if cfg.query_selection == "disagreement" and size < 2:
        raise ConfigError(f"query_selection=disagreement needs selector_ensemble >= 2 (nets that can disagree), "
                          f"got {size}")
    return size


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class HuGE:
    """Owns the env, the components and the counters of one training run."""

    def __init__(self, config: TrainConfig, out_dir: Path, *, broker=None, server_token: str | None = None):
        self.cfg = cfg = config
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.device = resolve_device(cfg.device)
        self.rng = np.random.default_rng(cfg.seed)

        self.env = make_env(cfg.env, layout=cfg.layout, **cfg.env_kwargs)
        env = self.env
        if cfg.mode == Mode.HUGE and cfg.feedback == "crowd":
            check_renders(env, cfg.env)  # before anything starts: people are shown its states
        self.horizon = int(cfg.horizon or env.max_episode_steps)
        space = env.observation_space
        s_low, s_high = space["observation"].low, space["observation"].high
        g_low, g_high = space["desired_goal"].low, space["desired_goal"].high

        discrete = isinstance(env.action_space, gym.spaces.Discrete)
        self.buffer = ReplayBuffer(cfg.buffer_trajectories, self.horizon, len(s_low), len(g_low),
                                   env.achieved_goal, visit_bin=2 * stuck_threshold(env, cfg),
                                   action_shape=env.action_space.shape, action_dtype=np.int64 if discrete else np.float32,
                                   inert_dims=tuple(env.inert_state_dims))
        self.policy = build_policy(env, cfg, self.device)
        self.goal_selector = GoalSelector(
            s_low, s_high, g_low, g_high, hidden=cfg.selector_hidden, fourier=cfg.selector_fourier,
            fourier_scale=cfg.selector_fourier_scale, lr=cfg.selector_lr, grad_clip=cfg.grad_clip,
            batch_size=cfg.selector_batch, steps_per_update=cfg.selector_steps,
            holdout_fraction=cfg.holdout_fraction, reliability=cfg.reliability_model,
            ensemble=ensemble_size(cfg), flip_floor=cfg.selector_flip_floor, device=self.device)
        self.sampler = BreadcrumbSampler(cfg.mode, temperature=cfg.temperature,
                                         true_goal_prob=cfg.true_goal_prob, achieved_goal=env.achieved_goal)
        self.explorer = build_explorer(env, cfg)
        self.rollouts = make_rollouts(cfg, env, self.explorer)  # this process, or RolloutWorker actors on Ray
        self._broker = broker
        self._server_token = server_token
        self.feedback = self._make_feedback() if cfg.mode == Mode.HUGE else None
        if cfg.reliability_given:
            self.goal_selector.give_flips(self._true_flips())
        self.counters = Counters()
        self.history: list[dict[str, Any]] = []
        self.breadcrumbs: list[np.ndarray] = []
        self.goal: np.ndarray | None = None  # the task's goal of the newest episode (queries, heat map)
        self.last_eval: EvalResult | None = None
        self.stopped_by: str | None = None  # what ended the run: a budget's name, or "success"
        # the true profiles of simulated annotators answering over HTTP, where known (huge up --crowd)
        self.annotator_profiles: dict[str, str] | None = None
        self._recent: dict[str, list[float]] = {"policy_loss": [], "reached": [], "stuck": [], "crumb_dist": []}
        self._selector_metrics: dict[str, float] = {}
        self.metrics = MetricsLogger(self.out_dir)

    def _make_feedback(self) -> FeedbackSource:
        cfg, env = self.cfg, self.env
        if cfg.feedback == "oracle" and cfg.annotators:
            try:
                mix = parse_crowd_mix(cfg.crowd_mix)
                return SyntheticCrowdFeedback(env, annotators=cfg.annotators, mix=mix, noise_std=cfg.noise_std,
                                              mistake_prob=cfg.mistake_prob, skip_prob=cfg.skip_prob,
                                              seed=cfg.seed + 7919)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        if cfg.feedback == "oracle":
            return OracleFeedback(env, noise_std=cfg.noise_std, mistake_prob=cfg.mistake_prob,
                                  skip_prob=cfg.skip_prob, seed=cfg.seed + 7919)
        if cfg.feedback.startswith("replay:"):
            space = env.observation_space
            return ReplayFeedback(cfg.feedback.removeprefix("replay:"), state_dim=space["observation"].shape[0],
                                  goal_dim=space["desired_goal"].shape[0])
        if cfg.feedback == "crowd":
            try:
                return make_crowd_feedback(cfg, env, broker=self._broker, server_token=self._server_token)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        raise ConfigError(f"unknown feedback {cfg.feedback!r}; expected 'oracle', 'replay:FILE' or 'crowd'")

    def _true_flips(self) -> dict[str, float]:
        """Each synthetic annotator's true flip relative to a careful one, for reliability_given."""
        if not (self.cfg.reliability_model and isinstance(self.feedback, SyntheticCrowdFeedback)):
            raise ConfigError("reliability_given takes the true profiles of the synthetic crowd: it needs "
                              f"feedback 'oracle' with annotators > 0 and the reliability model on (got feedback "
                              f"{self.cfg.feedback!r}, annotators {self.cfg.annotators}, reliability_model "
                              f"{self.cfg.reliability_model}); set --annotators N, or leave reliability_given off")
        return {a: 1.0 - TRUE_RELIABILITY.get(profile, 1.0) for a, profile in self.feedback.profiles.items()}

    # =============================================================================================
    def train(self, on_progress: Callable[[Progress], None] | None = None) -> dict[str, Any]:
        """Run HuGE (``_train``), then stop the rollout workers, if any, whatever happened."""
        try:
            return self._train(on_progress)
        finally:
            self.rollouts.close()

    def _train(self, on_progress: Callable[[Progress], None] | None) -> dict[str, Any]:
        """Run HuGE until the env-step budget is spent (or success, with stop_on_success).

        Each pass of the loop is one round of episodes: one, or one per rollout worker."""
        cfg, env, rng, c = self.cfg, self.env, self.rng, self.counters
        started = time.perf_counter() - c.wall_seconds
        while self._stop_reason(started) is None:
            # ---- Algorithm 1, line 4: sample the task's goal g ~ p(g) --------------------------------
            with self._timed("rollout"):
                seeds = [int(rng.integers(2**31)) for _ in range(self.rollouts.size)]
                starts = [Start(seed, env.reset(seed=seed)[0]) for seed in seeds]
                goals = [start.obs["desired_goal"] for start in starts]
                self.goal = goals[-1]
                random_phase = c.episode < cfg.random_episodes

            # ---- Algorithm 2, line 2: pick a breadcrumb g_b among visited states ---------------------
            with self._timed("breadcrumbs"):
                breadcrumbs = [goal if random_phase else self.sampler.sample(
                    goal, self._candidates(), self._score, rng) for goal in goals]
                self.breadcrumbs.extend(np.asarray(b) for b in breadcrumbs)

            # ---- Algorithm 2, lines 4-9: go to g_b (until reached / stuck), then explore at random
            with self._timed("rollout"):
                trajectories = self.rollouts.explore(
                    starts, None if random_phase else self.policy, breadcrumbs,
                    policy_budget=self._policy_budget(), rng=rng)
                for trajectory, goal in zip(trajectories, goals, strict=True):
                    self.buffer.add(trajectory)  # relabelled in hindsight when sampled
                    c.env_steps += trajectory.steps_taken  # every env.step, trimmed ones too
                    c.episode += 1
                    self._track_exploration(trajectory, goal)
            episodes = len(trajectories)

            # ---- Algorithm 1, line 7: GCSL policy update on hindsight-relabelled data ----------------
            with self._timed("policy_update"):
                self.policy.set_lr(self._policy_lr())
                for _ in range(cfg.policy_updates_per_episode * episodes):
                    self._recent["policy_loss"].append(self.policy.update(self.buffer.sample(cfg.policy_batch, rng)))

            # ---- Algorithm 1, lines 8-9: collect comparisons, train the goal selector ----------------
            for _ in range(self._crossed(cfg.label_every, episodes) if self.feedback is not None else 0):
                with self._timed("feedback"):
                    labels = self.feedback.request(self._make_queries())
                with self._timed("goal_selector_update"):
                    self._ingest(labels)

            if self._crossed(cfg.eval_every, episodes):
                c.wall_seconds = time.perf_counter() - started
                with self._timed("eval"):
                    self._evaluate()
                release_free_memory()  # or the C heap grows without bound (trainer/heap.py)
            if self._crossed(cfg.checkpoint_every, episodes):
                c.wall_seconds = time.perf_counter() - started
                with self._timed("checkpoint"):
                    self.save_checkpoint()
            if on_progress is not None:
                on_progress(self._progress())

        c.wall_seconds = time.perf_counter() - started
        self.stopped_by = self._stop_reason(started, confirm=False)
        self.save_checkpoint()
        return self.finish()

    def _policy_lr(self) -> float:
        """policy_lr, or its linear decay toward policy_lr_final over policy_lr_decay_steps env steps
        from policy_lr_decay_start on."""
        cfg = self.cfg
        if cfg.policy_lr_final is None:
            return cfg.policy_lr
        start = cfg.policy_lr_decay_start
        span = cfg.policy_lr_decay_steps or cfg.max_env_steps - start
        progress = min(1.0, max(0.0, (self.counters.env_steps - start) / max(span, 1)))
        return cfg.policy_lr + (cfg.policy_lr_final - cfg.policy_lr) * progress

    def _crossed(self, every: int, episodes: int) -> int:
        """How many multiples of ``every`` the episode count passed in the last round (0 or 1 when
        rounds are single episodes: ``episode % every == 0``)."""
        c = self.counters
        return c.episode // every - (c.episode - episodes) // every

    # =============================================================================================
    def _candidates(self) -> np.ndarray:
        states = self.buffer.recent_states(self.cfg.candidate_trajectories)
        if len(states) > self.cfg.num_candidates:
            states = states[self.rng.choice(len(states), self.cfg.num_candidates, replace=False)]
        return states

    def _score(self, candidates: np.ndarray, goal: np.ndarray) -> np.ndarray:
        mode = self.cfg.mode
        if mode == Mode.HUGE:
            return self.goal_selector.distances(candidates, goal)
        if mode == Mode.ORACLE:
            return self.env.goal_distances(candidates, goal)
        return self.buffer.visit_counts(self.env.achieved_goal(candidates)).astype(np.float64)

    def _policy_budget(self) -> int:
        cfg = self.cfg
        frontier = self.horizon
        if cfg.frontier_start is not None:
            frontier = min(self.horizon, cfg.frontier_start + cfg.frontier_rate * (self.counters.episode // cfg.frontier_every))
        return max(frontier - cfg.explore_steps, 1)

    def _make_queries(self) -> list[Query]:
        """K pairs from the last k steps of the last m trajectories, against the task goal: at random,
        or (query_selection = disagreement, once the selector has labels) the K of query_candidates x K
        random pairs on which the selector's ensemble disagrees most."""
        cfg, rng = self.cfg, self.rng
        pool = self.buffer.recent_states(cfg.label_last_trajectories, cfg.label_last_steps)
        goal = np.asarray(self.goal, np.float32)
        if len(pool) < 2:
            return []
        chosen = None
        if cfg.query_selection == "disagreement" and self.goal_selector.num_labels:
            candidates = np.array([rng.choice(len(pool), size=2, replace=False)
                                   for _ in range(cfg.labels_per_batch * cfg.query_candidates)])
            spread = self.goal_selector.disagreement(pool[candidates[:, 0]], pool[candidates[:, 1]], goal)
            chosen = iter(candidates[np.argsort(-spread, kind="stable")[: cfg.labels_per_batch]])
        queries = []
        for _ in range(cfg.labels_per_batch):
            i, j = rng.choice(len(pool), size=2, replace=False) if chosen is None else next(chosen)
            queries.append(Query(str(uuid.UUID(int=int(rng.integers(2**63)) << 64 | self.counters.queries_made)),
                                 pool[i].copy(), pool[j].copy(), goal))
            self.counters.queries_made += 1
        self.counters.labels_requested += len(queries)
        return queries

    def _ingest(self, labels: list[Label]) -> None:
        if not labels:
            return
        self.counters.labels_used += len(labels)
        self.goal_selector.add(labels, self.rng)
        if self.goal_selector.num_labels:
            self._selector_metrics = self.goal_selector.update(self.rng)
            if self.goal_selector.annotators and self.feedback is not None:
                self.feedback.report_reliability(self.goal_selector.reliabilities())

    def _track_exploration(self, trajectory, goal) -> None:
        r = self._recent
        r["reached"].append(float(trajectory.reached_breadcrumb))
        r["stuck"].append(float(trajectory.stuck))
        r["crumb_dist"].append(self.env.achieved_distance(trajectory.breadcrumb, goal))  # both in goal space

    def _evaluate(self) -> None:
        cfg, c = self.cfg, self.counters
        result = self.rollouts.evaluate(self.policy, episodes=cfg.eval_episodes, horizon=self.horizon,
                                        seed=10_000_019 * (cfg.seed + 1) + 1_000 * len(self.history),
                                        reach_threshold=self.env.success_threshold)
        c.eval_env_steps += result.env_steps
        self.last_eval = result
        passed = result.success_rate >= cfg.success_rate_target
        c.success_streak = c.success_streak + 1 if passed else 0
        if passed and c.env_steps_to_success is None:
            c.env_steps_to_success = c.env_steps
            c.labels_to_success = c.labels_used
            c.seconds_to_success = round(c.wall_seconds, 2)
        mean = lambda k: float(np.mean(self._recent[k])) if self._recent[k] else None  # noqa: E731
        row = {
            "time/env_steps": c.env_steps, "time/episodes": c.episode, "time/wall_seconds": round(c.wall_seconds, 3),
            "eval/success_rate": result.success_rate, "eval/final_distance": result.final_distance,
            "eval/final_distance_median": result.final_distance_median,
            "eval/reported_distance": result.reported_distance,
            "labels/used": c.labels_used, "labels/answered": self.goal_selector.num_labels,
            "labels/skipped": self.goal_selector.skipped,
            "goal_selector/accuracy": self._selector_metrics.get("accuracy"),
            "losses/goal_selector": self._selector_metrics.get("loss"),
            "losses/policy": mean("policy_loss"), "explore/reached_breadcrumb": mean("reached"),
            "explore/stuck": mean("stuck"), "explore/breadcrumb_distance": mean("crumb_dist"),
        }
        self.history.append(row)
        self.metrics.eval_row(row)
        if cfg.plot_every and len(self.history) % cfg.plot_every == 0:
            write_run_plots(self.plot_record())
        for values in self._recent.values():
            values.clear()

    def _solved(self, result: EvalResult) -> bool:
        """The issue's bar: success rate >= target and mean final distance within the success threshold
        (or the env's ``solved_distance``, where its distance does not fall to 0 at the goal)."""
        limit = getattr(self.env, "solved_distance", None)
        return (result.success_rate >= self.cfg.success_rate_target
                and result.final_distance <= (self.env.success_threshold if limit is None else limit))

    def _stop_reason(self, started: float, *, confirm: bool = True) -> str | None:
        """Which budget is spent (or "success", with stop_on_success), or None to go on. ``confirm``
        runs stop_on_success's confirmation when its streak is long enough."""
        cfg, c = self.cfg, self.counters
        if c.env_steps >= cfg.max_env_steps:
            return "max_env_steps"
        if cfg.max_paper_env_steps is not None and c.episode * self.horizon >= cfg.max_paper_env_steps:
            return "max_paper_env_steps"
        if cfg.max_minutes is not None and time.perf_counter() - started >= 60 * cfg.max_minutes:
            return "max_minutes"
        if self.stopped_by == "success" or (confirm and self._should_stop()):
            self.stopped_by = "success"
            return "success"
        return None

    def _should_stop(self) -> bool:
        """With stop_on_success: after a streak of passing evaluations, confirm on 2x final_eval_episodes
        fresh episodes, with a margin above the target (a greedy policy can pass 10 episodes by luck and
        still loop on a few goals)."""
        cfg, c = self.cfg, self.counters
        if not cfg.stop_on_success or c.success_streak < cfg.success_patience:
            return False
        with self._timed("eval"):
            confirm = self.rollouts.evaluate(self.policy, episodes=2 * cfg.final_eval_episodes, horizon=self.horizon,
                                             seed=30_000_001 * (cfg.seed + 1) + 1_000 * len(self.history),
                                             reach_threshold=self.env.success_threshold)
        c.eval_env_steps += confirm.env_steps
        if confirm.success_rate >= max(cfg.success_rate_target, cfg.confirm_success_rate) and self._solved(confirm):
            return True
        c.success_streak = 0
        return False

    def _progress(self) -> Progress:
        e = self.last_eval
        return Progress(self.counters.env_steps, self.cfg.max_env_steps, self.counters.episode,
                        e.success_rate if e else None, e.final_distance if e else None, self.counters.labels_used,
                        self.feedback.problem() if self.feedback else None)

    class _Timer:
        def __init__(self, timings: dict[str, float], key: str):
            self.timings, self.key = timings, key
            self.t0 = 0.0

        def __enter__(self):
            self.t0 = time.perf_counter()

        def __exit__(self, *exc):
            self.timings[self.key] = self.timings.get(self.key, 0.0) + time.perf_counter() - self.t0

    def _timed(self, key: str) -> HuGE._Timer:
        return HuGE._Timer(self.counters.timings, key)

    # ---- end of run -----------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Final evaluation on fresh episodes, summary.json and plots."""
        cfg, c = self.cfg, self.counters
        final = self.rollouts.evaluate(self.policy, episodes=cfg.final_eval_episodes, horizon=self.horizon,
                                       seed=20_000_003 * (cfg.seed + 1), reach_threshold=self.env.success_threshold)
        c.eval_env_steps += final.env_steps
        summary = {
            "env": cfg.env, "mode": str(cfg.mode), "seed": cfg.seed, "feedback": cfg.feedback if self.feedback else None,
            "noise_std": cfg.noise_std if cfg.feedback == "oracle" else None,  # a crowd's noise is its own
            # the final distance in the paper's units (the env's goal_distance + reported_distance_offset);
            # "solved" judges the shaped one, whose goal is at 0
            "success_rate": final.success_rate, "final_distance": final.reported_distance,
            "final_distance_median": final.reported_distance_median,
            "shaped_final_distance": final.final_distance, "reported_distance_offset": final.reported_offset,
            "solved": self._solved(final),
            **protocol_figures(self.history, episodes_each=cfg.eval_episodes, target=cfg.success_rate_target),
            "env_steps": c.env_steps, "episodes": c.episode, "eval_env_steps": c.eval_env_steps,
            # the reference's count: max_path_length per episode whatever its real length
            "paper_env_steps": c.episode * self.horizon, "stopped_by": self.stopped_by,
            "env_steps_to_success": c.env_steps_to_success, "labels_to_success": c.labels_to_success,
            "seconds_to_success": c.seconds_to_success,
            "labels_used": c.labels_used, "labels_answered": self.goal_selector.num_labels,
            "labels_received": self.goal_selector.num_labels,
            "labels_skipped": self.goal_selector.skipped, "labels_requested": c.labels_requested,
            **(self.feedback.summary() if self.feedback else {}),
            **annotator_table(self.goal_selector, self.feedback, self.annotator_profiles),
            "wall_seconds": round(c.wall_seconds, 2),
            "time_breakdown_seconds": {k: round(v, 2) for k, v in sorted(c.timings.items())},
            "success_threshold": self.env.success_threshold, "max_env_steps": cfg.max_env_steps,
            "max_minutes": cfg.max_minutes,
            "device": str(self.device),
            "rollouts": self.rollouts.stats(),
            "config": cfg.to_dict(),
        }
        (self.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        self.metrics.close()
        write_run_plots(self.plot_record())
        return summary

    def plot_record(self) -> RunPlots:
        """What the run's plots draw, as of now (trainer/plots.py)."""
        cfg, env = self.cfg, self.env
        heat_map = None
        if isinstance(env, Nav2DEnv):  # the heat map is drawn over a 2-D map
            huge = cfg.mode == Mode.HUGE
            heat_map = MapPlot(
                world=env.world, goal=env.world.goal_position if self.goal is None else self.goal,
                distance=self.goal_selector.distances if huge else env.goal_distances,
                distance_label=("goal selector f(s, g) (lower = closer)" if huge
                                else "true shaped distance (this mode learns no selector)"),
                visited=self.buffer.recent_states(self.buffer.size),
                breadcrumbs=self.breadcrumbs[cfg.random_episodes:])
        return RunPlots(out_dir=self.out_dir, env=cfg.env, mode=str(cfg.mode), seed=cfg.seed, history=list(self.history),
                        success_threshold=env.success_threshold, env_steps=self.counters.env_steps,
                        labels_used=self.counters.labels_used, map=heat_map)

    # ---- checkpoints ----------------------------------------------------------------------------
    def save_checkpoint(self) -> None:
        state = {
            "config": self.cfg.to_dict(),
            "counters": self.counters.__dict__.copy(),
            "rng": self.rng.bit_generator.state,
            "policy": self.policy.state_dict(),
            "goal_selector": self.goal_selector.state_dict(),
            "buffer": self.buffer.state_dict(),
            "feedback": self.feedback.state_dict() if self.feedback else {},
            "history": self.history,
            "breadcrumbs": self.breadcrumbs,
            "selector_metrics": self._selector_metrics,
            "recent": self._recent,
        }
        tmp = self.out_dir / (CHECKPOINT + ".tmp")
        torch.save(state, tmp)
        tmp.replace(self.out_dir / CHECKPOINT)

    def load_checkpoint(self) -> None:
        state = torch.load(self.out_dir / CHECKPOINT, weights_only=False, map_location=self.device)
        self.counters = Counters(**state["counters"])
        self.rng.bit_generator.state = state["rng"]
        self.policy.load_state_dict(state["policy"])
        self.goal_selector.load_state_dict(state["goal_selector"])
        self.buffer.load_state_dict(state["buffer"])
        if self.feedback is not None:
            self.feedback.load_state_dict(state["feedback"])
        self.history = state["history"]
        self.breadcrumbs = state["breadcrumbs"]
        self._selector_metrics = state["selector_metrics"]
        self._recent = state["recent"]
        self.metrics.rewrite(self.history)  # drop rows logged after this checkpoint
        if self.feedback is not None:
            self._ingest(self.feedback.catch_up())  # labels answered while this trainer was down


def checkpoint_config(out_dir: Path) -> dict[str, Any] | None:
    path = Path(out_dir) / CHECKPOINT
    if not path.exists():
        return None
    return torch.load(path, weights_only=False, map_location="cpu")["config"]
