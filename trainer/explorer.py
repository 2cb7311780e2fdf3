"""One exploration episode (paper Algorithm 2): go to the breadcrumb, then explore at random."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from envs.actions import random_action
from envs.base import HuGEEnvLike
from trainer.policy import GoalConditionedPolicy
from trainer.types import Trajectory


def is_stuck(states: list[np.ndarray], window: int, threshold: float) -> bool:
    """True when the newest state is within ``threshold`` of each of the ``window`` states before it.

    The test is one Euclidean norm per step (the reference code took a single matrix norm over
    the whole window, which hides a single large move among many small ones).
    """
    if len(states) <= window:
        return False
    newest = states[-1]
    return all(np.linalg.norm(newest - states[-1 - j]) < threshold for j in range(1, window + 1))


class Explorer:
    """Runs the policy toward a breadcrumb until reached / stuck / budget, then random actions.

    On the way, each step takes the greedy action (the policy's ``greedy_actor`` of its last
    weights, fresh per episode) with probability ``greedy_prob`` and samples from the policy otherwise."""

    def __init__(self, env: HuGEEnvLike, *, explore_steps: int, sticky_prob: float, stuck_window: int,
                 stuck_threshold: float, reach_threshold: float, greedy_prob: float):
        if not 0.0 <= greedy_prob <= 1.0:
            raise ValueError(f"return_greedy_prob must be in [0, 1] (a share of the steps), got {greedy_prob}")
        self.env = env
        self.greedy_prob = greedy_prob
        self.explore_steps = explore_steps
        self.sticky_prob = sticky_prob
        self.stuck_window = stuck_window
        self.stuck_threshold = stuck_threshold
        self.reach_threshold = reach_threshold
        self.action_dtype = np.int64 if isinstance(env.action_space, spaces.Discrete) else np.float32

    def rollout(self, obs: dict, policy: GoalConditionedPolicy | None, breadcrumb: np.ndarray, *,
                policy_budget: int, rng: np.random.Generator) -> Trajectory:
        """Starts from ``obs`` of a freshly reset env. policy=None: random for the whole budget."""
        env = self.env
        goal = obs["desired_goal"]
        states = [obs["observation"]]
        actions: list = []
        reached = stuck = False
        trimmed = 0
        if policy is not None:
            # the last weights, as a sampled step's (and a rollout worker's copy, which has no average)
            greedy = policy.greedy_actor(averaged=False) if self.greedy_prob > 0 else None
            while len(actions) < policy_budget:
                # (no draw at 0 or 1, so that those runs' random streams are what they were)
                if greedy is not None and (self.greedy_prob >= 1.0 or rng.random() < self.greedy_prob):
                    actions.append(greedy(states[-1], breadcrumb))
                else:
                    actions.append(policy.act(states[-1], breadcrumb, rng))
                obs, *_ = env.step(actions[-1])
                states.append(obs["observation"])
                if env.reached(obs["achieved_goal"], breadcrumb, self.reach_threshold):
                    reached = True
                    break
                if is_stuck(states, self.stuck_window, self.stuck_threshold):
                    # drop the redundant stuck steps; keep the true current state as the last one
                    stuck = True
                    trimmed = self.stuck_window
                    del actions[-self.stuck_window :]
                    del states[-self.stuck_window :]
                    states[-1] = obs["observation"]
                    break
        policy_steps = len(actions)
        random_steps = self.explore_steps if policy is not None else policy_budget
        action = random_action(env.action_space, rng)
        for _ in range(random_steps):
            if rng.random() >= self.sticky_prob:
                action = random_action(env.action_space, rng)
            obs, *_ = env.step(action)
            actions.append(action)
            states.append(obs["observation"])
        return Trajectory(
            states=np.asarray(states, np.float32),
            actions=np.asarray(actions, self.action_dtype).reshape(len(actions), *env.action_space.shape),
            breadcrumb=np.asarray(breadcrumb, np.float32),
            goal=np.asarray(goal, np.float32),
            policy_steps=policy_steps,
            reached_breadcrumb=reached,
            stuck=stuck,
            env_steps=len(actions) + trimmed,
        )
