"""Greedy evaluation toward the task's true goal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.base import HuGEEnvLike
from trainer.policy import GoalConditionedPolicy


@dataclass(frozen=True)
class EvalResult:
    success_rate: float
    final_distance: float  # mean over episodes of the env's goal_distance
    final_distance_median: float
    final_states: np.ndarray  # (episodes, state_dim)
    env_steps: int
    reported_offset: float = 0.0  # the env's reported_distance_offset

    @property
    def reported_distance(self) -> float:
        """The mean final distance in the paper's units (goal_distance + the env's offset)."""
        return self.final_distance + self.reported_offset

    @property
    def reported_distance_median(self) -> float:
        return self.final_distance_median + self.reported_offset


@dataclass(frozen=True)
class EvalEpisode:
    final_state: np.ndarray
    distance: float
    success: bool
    env_steps: int


def evaluate_episode(env: HuGEEnvLike, policy: GoalConditionedPolicy, *, seed: int, horizon: int,
                     reach_threshold: float) -> EvalEpisode:
    """One greedy episode toward the true goal (the policy's ``greedy_actor``); it ends when the
    agent is there (the env's stop rule ``reached`` with ``reach_threshold``, as in exploration) or
    at the horizon. Success and distance are then judged by the env's shaped distance."""
    obs, _ = env.reset(seed=seed)
    goal = obs["desired_goal"]
    act = policy.greedy_actor()
    steps = 0
    for _ in range(horizon):
        obs, *_ = env.step(act(obs["observation"], goal))
        steps += 1
        if env.reached(obs["achieved_goal"], goal, reach_threshold):
            break
    state = obs["observation"]
    return EvalEpisode(state, float(env.goal_distance(state, goal)), bool(env.is_success(state, goal)), steps)


def summarize(episodes: list[EvalEpisode], *, reported_offset: float = 0.0) -> EvalResult:
    distances = [e.distance for e in episodes]
    return EvalResult(
        success_rate=float(np.mean([e.success for e in episodes])),
        final_distance=float(np.mean(distances)),
        final_distance_median=float(np.median(distances)),
        final_states=np.asarray([e.final_state for e in episodes]),
        env_steps=sum(e.env_steps for e in episodes),
        reported_offset=reported_offset,
    )


def reported_offset(env: HuGEEnvLike) -> float:
    """The env's ``reported_distance_offset`` (0 for an env that does not derive from HuGEEnv and has none)."""
    return float(getattr(env, "reported_distance_offset", 0.0))


def evaluate(env: HuGEEnvLike, policy: GoalConditionedPolicy, *, episodes: int, horizon: int, seed: int,
             reach_threshold: float) -> EvalResult:
    """``episodes`` greedy episodes, seeded ``seed``, ``seed + 1``, ..."""
    return summarize([evaluate_episode(env, policy, seed=seed + i, horizon=horizon, reach_threshold=reach_threshold)
                      for i in range(episodes)], reported_offset=reported_offset(env))


LAST_EVALUATIONS = 5
"""The paper protocol's final distance: the mean over a run's last this-many evaluations."""


def protocol_figures(history: list[dict], *, episodes_each: int, target: float) -> dict:
    """A run's figures under the robot table's protocol, from its evaluation rows (``eval/...``):
    the final distance (paper units) and success rate as means over the last ``LAST_EVALUATIONS``
    evaluations, and how steady the policy stayed once it first passed (success rate >= target):
    the share of the evaluations after that first one that passed too."""
    rows = [row for row in history if row.get("eval/reported_distance") is not None]
    last = rows[-LAST_EVALUATIONS:]
    passed = [row["eval/success_rate"] >= target for row in rows]
    first = passed.index(True) if True in passed else None
    later = passed[first + 1:] if first is not None else []
    return {
        "last_evaluations": {
            "evaluations": len(last), "episodes_each": episodes_each,
            "final_distance": float(np.mean([r["eval/reported_distance"] for r in last])) if last else None,
            "success_rate": float(np.mean([r["eval/success_rate"] for r in last])) if last else None,
        },
        "after_first_pass": {
            "first_pass_env_steps": rows[first]["time/env_steps"] if first is not None else None,
            "later_evaluations": len(later), "passed": int(sum(later)),
            "share": float(np.mean(later)) if later else None,
        },
    }
