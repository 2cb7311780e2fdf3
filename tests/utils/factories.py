"""Small factories for tests: tiny trainer configs, trajectories with traceable states."""

from __future__ import annotations

import numpy as np

from trainer.config import TrainConfig
from trainer.types import Trajectory

TINY_MAP = """
#######
#S....#
#.###.#
#....G#
#######
"""


def tiny_config(**overrides) -> TrainConfig:
    """A FourRooms config small enough to run a few hundred steps in a second or two."""
    values = dict(max_env_steps=800, policy_hidden=(32, 32), selector_hidden=(16, 16), policy_updates_per_episode=5,
                  selector_steps=5, eval_every=5, eval_episodes=2, final_eval_episodes=2, checkpoint_every=5,
                  random_episodes=3)
    values.update(overrides)
    env = values.pop("env", "four_rooms")
    return TrainConfig.for_env(env, **values)


def traceable_trajectory(index: int, length: int) -> Trajectory:
    """States encode (trajectory index, time step) so a sample can be traced back to its source."""
    t = np.arange(length + 1, dtype=np.float32)
    states = np.stack([np.full(length + 1, index, np.float32), t], axis=1)
    return Trajectory(states=states, actions=np.arange(length) % 9, breadcrumb=states[-1], goal=states[-1],
                      policy_steps=length, reached_breadcrumb=False, stuck=False)
