"""Replay buffer of whole trajectories in preallocated arrays, with the GCSL relabelling sampler."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from trainer.types import PolicyBatch, Trajectory


class ReplayBuffer:
    """A ring of trajectories. ``sample`` draws hindsight-relabelled (state, goal, action) triples."""

    def __init__(
        self,
        capacity: int,
        max_length: int,
        state_dim: int,
        goal_dim: int,
        achieved_goal: Callable[[np.ndarray], np.ndarray],
        visit_bin: float,
        action_shape: tuple[int, ...] = (),
        action_dtype: type = np.int64,
        inert_dims: tuple[int, ...] = (),
    ):
        self.capacity = capacity
        self.max_length = max_length
        self.achieved_goal = achieved_goal
        self.states = np.zeros((capacity, max_length + 1, state_dim), np.float32)
        self.goals = np.zeros((capacity, max_length + 1, goal_dim), np.float32)
        self.actions = np.zeros((capacity, max_length, *action_shape), action_dtype)
        # the state dimensions that say whether a step changed anything (all but the env's inert ones)
        self.moving_dims = np.setdiff1d(np.arange(state_dim), np.asarray(inert_dims, np.int64))
        self.lengths = np.zeros(capacity, np.int64)
        self.size = 0
        self.next = 0
        self.added = 0
        self.steps_taken = 0  # env steps of every trajectory offered, trimmed stuck steps included
        # LEXA-like density: visits per cell of a grid over the achieved-goal space
        self.visit_bin = visit_bin
        self.visits: dict[tuple[int, ...], int] = {}

    def add(self, trajectory: Trajectory) -> None:
        length = trajectory.length
        self.steps_taken += trajectory.steps_taken
        if length == 0:
            return
        i = self.next
        self.states[i, : length + 1] = trajectory.states
        self.goals[i, : length + 1] = self.achieved_goal(trajectory.states)
        self.actions[i, :length] = trajectory.actions
        self.lengths[i] = length
        self.next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.added += 1
        for key in map(tuple, np.floor(self.goals[i, : length + 1] / self.visit_bin).astype(np.int64)):
            self.visits[key] = self.visits.get(key, 0) + 1

    def sample(self, batch_size: int, rng: np.random.Generator, *, skip_still: bool = True) -> PolicyBatch:
        """Transitions uniformly over all stored steps; goal = achieved goal at a later t2 in (t1, L].

        With ``skip_still`` a transition that did not change the state (a "stay" action, a push
        into a wall, a pick that finds nothing) is never used: it cannot be an optimal step toward
        any other state, and training on it teaches the policy to stop short of its goal. The env's
        ``inert_state_dims`` (the block tasks' cup position, which only records where the last
        action pointed) are left out of that comparison; otherwise every failed pick would count
        as a step toward whatever the trajectory reached later, and the policy's pick point would
        regress toward the mean of those random points (56% of a block-stacking buffer).
        """
        lengths = self.lengths[: self.size]
        traj = rng.choice(self.size, size=batch_size, p=lengths / lengths.sum())
        length = lengths[traj]
        t1 = np.floor(rng.random(batch_size) * length).astype(np.int64)
        dims = self.moving_dims
        for _ in range(20 if skip_still else 0):
            still = np.all(self.states[traj, t1 + 1][:, dims] == self.states[traj, t1][:, dims], axis=1)
            if not still.any():
                break
            t1[still] = np.floor(rng.random(int(still.sum())) * length[still]).astype(np.int64)
        t2 = t1 + 1 + np.floor(rng.random(batch_size) * (length - t1)).astype(np.int64)
        return PolicyBatch(
            observations=self.states[traj, t1],
            goals=self.goals[traj, t2],
            actions=self.actions[traj, t1],
        )

    def recent_states(self, num_trajectories: int, last_steps: int | None = None) -> np.ndarray:
        """States of the newest trajectories (only their last ``last_steps`` if given). (N, state_dim)."""
        count = min(num_trajectories, self.size)
        out = []
        for k in range(1, count + 1):
            i = (self.next - k) % self.capacity
            length = self.lengths[i]
            first = 0 if last_steps is None else max(0, length + 1 - last_steps)
            out.append(self.states[i, first : length + 1])
        if not out:
            return np.zeros((0, self.states.shape[2]), np.float32)
        return np.concatenate(out)

    def visit_counts(self, goals: np.ndarray) -> np.ndarray:
        keys = map(tuple, np.floor(goals / self.visit_bin).astype(np.int64))
        return np.array([self.visits.get(k, 0) for k in keys])

    def state_dict(self) -> dict:
        n = self.size
        return {
            "states": self.states[:n].copy(), "goals": self.goals[:n].copy(),
            "actions": self.actions[:n].copy(), "lengths": self.lengths[:n].copy(),
            "size": self.size, "next": self.next, "added": self.added, "visits": dict(self.visits),
            "steps_taken": self.steps_taken,
        }

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        self.states[:n] = state["states"]
        self.goals[:n] = state["goals"]
        self.actions[:n] = state["actions"]
        self.lengths[:n] = state["lengths"]
        self.size, self.next, self.added = n, state["next"], state["added"]
        self.visits = dict(state["visits"])
        self.steps_taken = int(state.get("steps_taken", self.lengths[:n].sum()))  # older checkpoints: stored steps
