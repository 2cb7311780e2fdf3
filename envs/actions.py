"""Random actions for any of the project's action spaces (Discrete indices or Box points)."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces


def random_action(space: spaces.Space, rng: np.random.Generator):
    """A uniformly random action of a Discrete or Box space (exploration, seeding, benchmarks)."""
    if isinstance(space, spaces.Discrete):
        return int(rng.integers(space.n))
    if isinstance(space, spaces.Box):
        return np.asarray(rng.uniform(space.low, space.high), np.float32)
    raise ValueError(f"random actions need a Discrete or a Box space, got {space}")
