"""Greedy evaluation toward the task's true goal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trainer.explorer import at_target
from trainer.policy import GoalConditionedPolicy


@dataclass(frozen=True)
class EvalResult:
    success_rate: float
    final_distance: float  # mean over episodes
    final_distance_median: float
    final_states: np.ndarray  # (episodes, state_dim)
    env_steps: int


def evaluate(env, policy: GoalConditionedPolicy, *, episodes: int, horizon: int, seed: int,
             reach_threshold: float) -> EvalResult:
    """Greedy episodes toward the true goal; an episode ends when the agent is within
    ``reach_threshold`` (the agent's own stop rule, as in exploration: ``at_target``)
    or at the horizon. Success and distance are then judged by the env's shaped distance."""
    distances, successes, finals, steps = [], [], [], 0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        goal = obs["desired_goal"]
        for _ in range(horizon):
            obs, *_ = env.step(policy.act(obs["observation"], goal, None))
            steps += 1
            if at_target(env, obs["achieved_goal"], goal, reach_threshold):
                break
        state = obs["observation"]
        finals.append(state)
        distances.append(env.goal_distance(state, goal))
        successes.append(env.is_success(state, goal))
    return EvalResult(
        success_rate=float(np.mean(successes)),
        final_distance=float(np.mean(distances)),
        final_distance_median=float(np.median(distances)),
        final_states=np.asarray(finals),
        env_steps=steps,
    )
