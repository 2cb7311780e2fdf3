"""A two-joint arm on a table reaches for a cup with its fingertip: a task of one's own for HuGE
Crowd (docs/own-task.md walks through it).

It is a plain Gymnasium env: nothing here comes from the project, which reads what it needs by
name. The observation is the arm's two joint angles; the goal is a point on the table, where the
fingertip should be. ``achieved_goal`` (the fingertip) is in each observation dict, as any
goal-conditioned Gymnasium env gives it; ``render_state`` draws a stored state for the people who
label; ``success_threshold`` says how close counts as there.

    huge train --env examples.reacher:ReacherEnv --max-env-steps 20000 --stop-on-success
    huge up --env examples.reacher:ReacherEnv
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from PIL import Image, ImageDraw

LINKS = (0.6, 0.5)  # upper arm and forearm lengths (table units)
STEP = 0.08  # radians a joint turns per step
ACTIONS = ((STEP, 0.0), (-STEP, 0.0), (0.0, STEP), (0.0, -STEP), (0.0, 0.0))  # a joint one way, or stay


def fingertip(angles: np.ndarray) -> np.ndarray:
    """Where the fingertip is for joint angles (..., 2): (..., 2) on the table."""
    a, b = angles[..., 0], angles[..., 0] + angles[..., 1]
    return np.stack([LINKS[0] * np.cos(a) + LINKS[1] * np.cos(b), LINKS[0] * np.sin(a) + LINKS[1] * np.sin(b)], -1)


class ReacherEnv(gym.Env):
    """The arm starts stretched out to the right; the cup stands up and to the left of its shoulder,
    so the elbow has to bend on the way. Five actions: turn the shoulder or the elbow either way, or
    stay. ``cup`` moves the cup (table units, within reach)."""

    max_episode_steps = 60
    success_threshold = 0.08  # the fingertip within 8 cm of the cup

    def __init__(self, cup: tuple[float, float] = (-0.45, 0.7)):
        self.cup = np.asarray(cup, np.float32)
        if np.linalg.norm(self.cup) > sum(LINKS):
            raise ValueError(f"the cup at {cup} is out of the arm's reach ({sum(LINKS)})")
        reach = sum(LINKS)
        self.observation_space = gym.spaces.Dict({
            "observation": gym.spaces.Box(-np.pi, np.pi, (2,), np.float32),
            "achieved_goal": gym.spaces.Box(-reach, reach, (2,), np.float32),
            "desired_goal": gym.spaces.Box(-reach, reach, (2,), np.float32),
        })
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.angles = np.zeros(2, np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        return {"observation": self.angles.copy(), "achieved_goal": fingertip(self.angles).astype(np.float32),
                "desired_goal": self.cup.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.angles = np.zeros(2, np.float32)
        return self._obs(), {}

    def step(self, action):
        turned = self.angles + np.asarray(ACTIONS[int(action)], np.float32)
        self.angles = np.clip(turned, -np.pi, np.pi).astype(np.float32)  # the joints stop at half a turn
        distance = float(np.linalg.norm(fingertip(self.angles) - self.cup))
        return self._obs(), -distance, False, False, {"is_success": distance < self.success_threshold}

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """Joint angles that put the fingertip on ``goal`` (elbow up): the goal's picture shows the arm
        there. Optional: without it the picture shows the start, with the cup."""
        x, y = float(goal[0]), float(goal[1])
        cos_elbow = (x * x + y * y - LINKS[0] ** 2 - LINKS[1] ** 2) / (2 * LINKS[0] * LINKS[1])
        elbow = float(np.arccos(np.clip(cos_elbow, -1.0, 1.0)))
        shoulder = np.arctan2(y, x) - np.arctan2(LINKS[1] * np.sin(elbow), LINKS[0] + LINKS[1] * np.cos(elbow))
        return np.array([shoulder, elbow], np.float32)

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """The table from above: the arm in these joint angles, and the cup where ``goal`` is."""
        size, scale = 256, 100.0
        image = Image.new("RGB", (size, size), (236, 232, 222))
        draw = ImageDraw.Draw(image)

        def px(point) -> tuple[float, float]:
            return size / 2 + scale * float(point[0]), size / 2 - scale * float(point[1])

        if goal is not None:
            x, y = px(goal)
            draw.ellipse((x - 10, y - 10, x + 10, y + 10), fill=(200, 40, 40), outline=(120, 20, 20), width=2)
        angles = np.asarray(state, np.float32)
        elbow = np.array([LINKS[0] * np.cos(angles[0]), LINKS[0] * np.sin(angles[0])])
        joints = [px((0.0, 0.0)), px(elbow), px(fingertip(angles))]
        draw.line(joints, fill=(40, 70, 140), width=9, joint="curve")
        for x, y in joints[:2]:
            draw.ellipse((x - 7, y - 7, x + 7, y + 7), fill=(30, 30, 30))
        x, y = joints[2]
        draw.ellipse((x - 5, y - 5, x + 5, y + 5), fill=(250, 200, 40), outline=(30, 30, 30))
        return np.asarray(image)
