"""What the adapters of users' tasks share (``envs.task``, ``envs.robotics``): the error a task
that cannot be used raises, and a HuGE env that steps an env it wraps."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from envs.base import HuGEEnv

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


class TaskError(ValueError):
    """A task that cannot be used: one line that says what is wrong and what to do (CLI exit 2)."""


class WrappedGoalEnv(HuGEEnv):
    """A HuGE env around another Gymnasium goal env (``self.env``, unwrapped: the trainer keeps its
    own horizon): its steps and resets, with each observation dict made what the trainer stores
    (``_obs``: the three keys as float32 by default)."""

    env: gym.Env

    def _obs(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        return {k: np.asarray(obs[k], np.float32) for k in GOAL_KEYS}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._obs(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._obs(obs), reward, terminated, truncated, info

    def close(self) -> None:
        self.env.close()
