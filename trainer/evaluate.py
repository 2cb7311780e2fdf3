"""Greedy evaluation toward the task's true goal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.base import HuGEEnvLike
from trainer.policy import GoalConditionedPolicy


@dataclass(frozen=True)
class EvalResult:
    success_rate: float
    final_distance: float  # mean over episodes
    final_distance_median: float
    final_states: np.ndarray  # (episodes, state_dim)
    env_steps: int


@dataclass(frozen=True)
class EvalEpisode:
    final_state: np.ndarray
    distance: float
    success: bool
    env_steps: int


def evaluate_episode(env: HuGEEnvLike, policy: GoalConditionedPolicy, *, seed: int, horizon: int,
                     reach_threshold: float) -> EvalEpisode:
    """One greedy episode toward the true goal; it ends when the agent is there (the env's stop rule
    ``reached`` with ``reach_threshold``, as in exploration) or at the horizon. Success and distance
    are then judged by the env's shaped distance."""
    obs, _ = env.reset(seed=seed)
    goal = obs["desired_goal"]
    steps = 0
    for _ in range(horizon):
        obs, *_ = env.step(policy.act(obs["observation"], goal, None))
        steps += 1
        if env.reached(obs["achieved_goal"], goal, reach_threshold):
            break
    state = obs["observation"]
    return EvalEpisode(state, float(env.goal_distance(state, goal)), bool(env.is_success(state, goal)), steps)


def summarize(episodes: list[EvalEpisode]) -> EvalResult:
    distances = [e.distance for e in episodes]
    return EvalResult(
        success_rate=float(np.mean([e.success for e in episodes])),
        final_distance=float(np.mean(distances)),
        final_distance_median=float(np.median(distances)),
        final_states=np.asarray([e.final_state for e in episodes]),
        env_steps=sum(e.env_steps for e in episodes),
    )


def evaluate(env: HuGEEnvLike, policy: GoalConditionedPolicy, *, episodes: int, horizon: int, seed: int,
             reach_threshold: float) -> EvalResult:
    """``episodes`` greedy episodes, seeded ``seed``, ``seed + 1``, ..."""
    return summarize([evaluate_episode(env, policy, seed=seed + i, horizon=horizon, reach_threshold=reach_threshold)
                      for i in range(episodes)])
