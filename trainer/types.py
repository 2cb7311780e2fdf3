"""Typed containers that travel between the trainer's components."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contract.wire import Choice


@dataclass(frozen=True)
class Trajectory:
    """One exploration episode as it is stored."""

    states: np.ndarray  # (L + 1, state_dim) float32
    actions: np.ndarray  # (L,) int64 indices, or (L, action_dim) float32 points
    breadcrumb: np.ndarray  # (goal_dim,) the goal the policy was commanded
    goal: np.ndarray  # (goal_dim,) the task's true goal
    policy_steps: int  # steps taken by the policy before random exploration
    reached_breadcrumb: bool
    stuck: bool
    env_steps: int | None = None
    """Every ``env.step`` the episode made, the steps trimmed when it got stuck included (None: as
    many as it stores)."""

    @property
    def length(self) -> int:
        """The steps stored (trimmed stuck steps are not)."""
        return int(len(self.actions))

    @property
    def steps_taken(self) -> int:
        return self.length if self.env_steps is None else int(self.env_steps)


@dataclass(frozen=True)
class PolicyBatch:
    """Hindsight-relabelled samples for GCSL: act like a[t1] to reach the state at t2 > t1."""

    observations: np.ndarray  # (B, state_dim)
    goals: np.ndarray  # (B, goal_dim)
    actions: np.ndarray  # (B,) or (B, action_dim)


@dataclass(frozen=True)
class Query:
    """A comparison to label: which of left / right is closer to goal?"""

    query_id: str
    left_state: np.ndarray  # (state_dim,)
    right_state: np.ndarray  # (state_dim,)
    goal: np.ndarray  # (goal_dim,)


@dataclass(frozen=True)
class Label:
    """An answer to a comparison query."""

    query_id: str
    left_state: np.ndarray
    right_state: np.ndarray
    goal: np.ndarray
    choice: Choice
    annotator: str | None = None
    """Who answered: a crowd annotator's id, a synthetic annotator's, or None (one oracle, a file)."""
