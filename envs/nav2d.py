"""Goal-conditioned 2-D point navigation on an ASCII map (FourRooms, Maze, any custom map).

State: the point's (x, y) in world units (see ``envs.layout`` for how map characters become
world units). Actions: 9 discrete moves, {-1, 0, 1}^2 times ``step_size`` (index 4 stays still).
Walls stop the point and it slides along them; it never passes through, whatever the step.
The episode truncates itself after ``max_episode_steps`` (the horizon scales with the map, so it
is not fixed at registration); it never terminates, as the trainer decides when to stop.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces

from envs.base import HuGEEnv
from envs.layout import World
from envs.render import draw_disc, draw_ring, grid_image

ACTIONS = np.array([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=np.float64)


class Nav2DEnv(HuGEEnv):
    """Point navigation on an ASCII map (the HuGE members: ``envs.base.HuGEEnv``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        layout: str,
        *,
        cell_size: float = 1.0,
        step_size: float | None = None,
        success_threshold: float | None = None,
        max_episode_steps: int | None = None,
        start_noise: float | None = None,
        goal_noise: float | None = None,
        image_size: int = 192,
        render_mode: str | None = "rgb_array",
    ):
        self.world = World.from_string(layout, cell_size=cell_size)
        cs = self.world.cell_size
        self.step_size = float(step_size) if step_size is not None else 0.25 * cs
        # Success when the shaped (geodesic) distance to the goal is below this.
        self.success_threshold = float(success_threshold) if success_threshold is not None else self.step_size
        # Start and goal are drawn uniformly within +- noise of the S and G cell centres.
        self.start_noise = 0.5 * cs if start_noise is None else float(start_noise)
        self.goal_noise = 0.5 * cs if goal_noise is None else float(goal_noise)
        shortest = self.world.geodesic(self.world.start_position, self.world.goal_position)
        self.shortest_path_steps = int(math.ceil(shortest / self.step_size))
        # Default horizon: 2.5x the straight-step count of the shortest path (at least 2x).
        self.max_episode_steps = int(max_episode_steps or max(20, math.ceil(2.5 * self.shortest_path_steps)))
        self.image_size = int(image_size)
        self.render_mode = render_mode
        # Two positions this close count as "not moving" for stuck detection.
        self.stuck_threshold = 0.5 * self.step_size

        x_max, y_max = self.world.extent
        box = spaces.Box(low=np.zeros(2, np.float32), high=np.array([x_max, y_max], np.float32), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._position = self.world.start_position.copy()
        self._goal = self.world.goal_position.copy()
        self._t = 0
        self._background: np.ndarray | None = None

    # ----- Gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._position = self._jitter(self.world.start_position, self.start_noise)
        self._goal = self._jitter(self.world.goal_position, self.goal_noise)
        self._t = 0
        return self._obs(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {len(ACTIONS) - 1}], got {action!r}")
        self._position = self.world.move(self._position, ACTIONS[int(action)] * self.step_size)
        self._t += 1
        info = self._info()
        reward = float(info["is_success"])
        truncated = self._t >= self.max_episode_steps
        return self._obs(), reward, False, truncated, info

    def render(self):
        return self.render_state(self._position, self._goal)

    # ----- HuGE extras -------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        return self._position.astype(np.float32)

    @property
    def goal(self) -> np.ndarray:
        return self._goal.astype(np.float32)

    @staticmethod
    def achieved_goal(states: np.ndarray) -> np.ndarray:
        """The goal-space part of states (..., state_dim): the position itself here."""
        return states

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        """Geodesic (wall-avoiding shortest path) distance in world units."""
        return float(self.goal_distances(np.asarray(state)[None], goal)[0])

    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        """Distance between two points of the goal space (here the goal space is the state space)."""
        return self.goal_distance(achieved, goal)

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Batched goal_distance: states (N, 2) -> (N,)."""
        return self.world.geodesics(np.asarray(states, np.float64)[:, :2], np.asarray(goal, np.float64)[:2])

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        return self.goal_distance(state, goal) < self.success_threshold

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """An RGB image (image_size, image_size, 3) of any state: walls, agent (blue), goal (green)."""
        if self._background is None:
            self._background = grid_image(self.world.walls, self.image_size)
        image = self._background.copy()
        scale = self.image_size / max(self.world.extent)
        radius = max(0.035 * self.image_size, 0.35 * self.world.cell_size * scale)
        if goal is not None:
            gx, gy = self._to_pixels(np.asarray(goal, np.float64))
            draw_disc(image, gx, gy, radius * 1.3, (46, 170, 70))
            draw_ring(image, gx, gy, radius * 1.3 + 2.5, 1.6, (20, 100, 40))
        px, py = self._to_pixels(np.asarray(state, np.float64))
        draw_disc(image, px, py, radius, (40, 90, 220))
        return image

    def _to_pixels(self, point: np.ndarray) -> tuple[float, float]:
        scale = self.image_size / max(self.world.extent)
        x_max, y_max = self.world.extent
        off_x = (self.image_size - x_max * scale) / 2
        off_y = (self.image_size - y_max * scale) / 2
        return off_x + point[0] * scale, off_y + (y_max - point[1]) * scale

    # ----- internals ---------------------------------------------------------------------------
    def _jitter(self, center: np.ndarray, noise: float) -> np.ndarray:
        if noise <= 0:
            return center.copy()
        for _ in range(100):
            candidate = center + self.np_random.uniform(-noise, noise, size=2)
            if self.world.is_free(candidate)[0]:
                return candidate
        return center.copy()

    def _obs(self) -> dict[str, np.ndarray]:
        pos = self._position.astype(np.float32)
        return {"observation": pos, "achieved_goal": pos.copy(), "desired_goal": self._goal.astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        # geodesic >= straight-line distance, so only a close point needs the (slower) geodesic
        close = np.linalg.norm(self._position - self._goal) < self.success_threshold
        return {"is_success": bool(close and self.is_success(self._position, self._goal))}
