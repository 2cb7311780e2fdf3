"""Gymnasium-Robotics goal envs under the HuGE contract: ``gym:PointMaze_*`` and ``gym:Fetch*``.

Both draw any stored state: the state the trainer keeps holds what a picture depends on (the
point's position for the maze; the observation followed by MuJoCo's joint positions, qpos, for
Fetch), and ``render_state`` restores it into a render-only copy of the env, which draws it from
a camera that shows the whole task. The maze's goal distance is the shortest path through its
own map; Fetch's is the distance between achieved and desired goal, the env's own measure; success
is each env's own rule.
"""

from __future__ import annotations

import atexit
import weakref
from typing import Any

import gymnasium as gym
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from envs.base import HuGEEnv
from envs.wrapped import TaskError, WrappedGoalEnv

IMAGE_SIZE = 256  # pixels, each side, of a query's picture
MAZE_GRID = 8  # distance-grid cells per maze cell (the shortest path's resolution: 1/8 of a cell)
FETCH_CAMERA = {"distance": 1.0, "azimuth": 180.0, "elevation": -55.0, "lookat": np.array([1.3, 0.75, 0.42])}  # the table top


def adapter_for(inner: gym.Env, env: gym.Env) -> HuGEEnv | None:
    """The adapter for a Gymnasium-Robotics env, or None for any other env."""
    module = type(inner).__module__
    if module.startswith("gymnasium_robotics.envs.maze.point_maze"):
        return PointMazeTask(env)
    if module.startswith("gymnasium_robotics.envs.fetch") and hasattr(inner, "model"):
        return FetchTask(env)
    return None  # any other env, other robotics ones included: the generic adapter


def _close(ref) -> None:
    env = ref()
    if env is not None:
        env.close()


class _RoboticsTask(WrappedGoalEnv):
    """What both adapters share: stepping the unwrapped env, a render-only copy made on first use."""

    def __init__(self, env: gym.Env):
        if getattr(env, "spec", None) is None:
            raise TaskError(f"{type(env.unwrapped).__name__} was made without Gymnasium's registry: name it --env "
                            "gym:ID (for example gym:FetchReach-v4), or give a factory that returns gym.make(ID)")
        self.spec_env = env
        self.env = env.unwrapped
        self.env_id = env.spec.id
        self.env_kwargs = dict(env.spec.kwargs)
        self.max_episode_steps = int(env.spec.max_episode_steps or 100)
        self.action_space = self.env.action_space
        self._painter: gym.Env | None = None

    def painter(self) -> Any:
        """The render-only copy (the same id and arguments, drawing offscreen)."""
        if self._painter is None:
            self._painter = gym.make(self.env_id, disable_env_checker=True, **self._paint_kwargs()).unwrapped
            self._painter.reset(seed=0)
            self._prepare(self._painter)
            self._painter.render()  # (its GL context is made now: closed at exit before the GL library goes)
            atexit.register(_close, weakref.ref(self._painter))
        return self._painter

    def _paint_kwargs(self) -> dict[str, Any]:
        return {**self.env_kwargs, "render_mode": "rgb_array", "width": IMAGE_SIZE, "height": IMAGE_SIZE}

    def _prepare(self, painter: Any) -> None:
        """Set the render-only copy up before its first picture (its camera, what it hides)."""

    def close(self) -> None:
        super().close()
        if self._painter is not None:
            self._painter.close()

    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(achieved) - goal))


class PointMazeTask(_RoboticsTask):
    """PointMaze: a state is the observation (x, y, vx, vy), a goal (x, y). The distance is the
    shortest path through the maze's open cells (on a grid of ``MAZE_GRID`` per cell, 8-connected:
    at most about 10% longer than the true one), the straight line where the segment to the goal
    stays in open cells (then the distance agrees with the env's success rule); success is
    the env's own rule (within 0.45 of the goal)."""

    SUCCESS = 0.45  # PointMazeEnv's info["success"]

    def __init__(self, env: gym.Env):
        super().__init__(env)
        maze = self.env.maze
        self.maze = maze
        self.scale = float(maze.maze_size_scaling)
        half_x, half_y = maze.map_width / 2 * self.scale, maze.map_length / 2 * self.scale
        state = gym.spaces.Box(np.array([-half_x, -half_y, -5, -5], np.float32), np.array([half_x, half_y, 5, 5], np.float32))
        goal = gym.spaces.Box(np.array([-half_x, -half_y], np.float32), np.array([half_x, half_y], np.float32))
        self.observation_space = gym.spaces.Dict({"observation": state, "achieved_goal": goal, "desired_goal": goal})
        self.success_threshold = self.SUCCESS
        self.stuck_threshold = 0.01 * self.scale
        self.inert_state_dims = ()
        self._open = np.array([[cell != 1 for cell in row] for row in maze.maze_map])
        self._fine_open = np.kron(self._open, np.ones((MAZE_GRID, MAZE_GRID), bool))
        self._graph = self._grid_graph()
        self._fields: dict[tuple[int, int], np.ndarray] = {}

    # ---- the contract ---------------------------------------------------------------------------
    def achieved_goal(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states)[..., :2]

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        return bool(np.linalg.norm(np.asarray(state)[:2] - goal) <= self.SUCCESS)

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        return np.array([goal[0], goal[1], 0.0, 0.0], np.float32)

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        return float(self.goal_distances(np.asarray(state)[None], goal)[0])

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(states)[:, :2].astype(np.float64)
        goal = np.asarray(goal, np.float64)
        field = self._field(self._fine_cell(goal[None])[0])
        rows, cols = self._fine_cell(xy).T
        path = field[rows, cols] + np.linalg.norm(xy - self._fine_center(rows, cols), axis=1)
        straight = np.linalg.norm(xy - goal, axis=1)
        return np.where(self._in_sight(xy, goal) | ~np.isfinite(path), straight, np.maximum(path, straight))

    def _in_sight(self, xy: np.ndarray, goal: np.ndarray, samples: int = 48) -> np.ndarray:
        """Whether the straight segment from each point to the goal stays in open cells (checked at
        ``samples`` points along it): there the distance is the straight line."""
        t = np.linspace(0.0, 1.0, samples)[None, :, None]
        points = (xy[:, None, :] * (1 - t) + goal[None, None, :] * t).reshape(-1, 2)
        rows, cols = self._coarse_cell(points).T
        return self._open[rows, cols].reshape(len(xy), samples).all(axis=1)

    # the distance grid: fine cells (row, col) from the maze's top-left, as the maze's own rowcol
    def _fine_cell(self, xy: np.ndarray) -> np.ndarray:
        size = self.scale / MAZE_GRID
        col = np.floor((xy[:, 0] + self.maze.x_map_center) / size).astype(int)
        row = np.floor((self.maze.y_map_center - xy[:, 1]) / size).astype(int)
        rows, cols = self._fine_open.shape
        return np.stack([np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1)], axis=1)

    def _coarse_cell(self, xy: np.ndarray) -> np.ndarray:
        return self._fine_cell(xy) // MAZE_GRID

    def _fine_center(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        size = self.scale / MAZE_GRID
        return np.stack([(cols + 0.5) * size - self.maze.x_map_center, self.maze.y_map_center - (rows + 0.5) * size], 1)

    def _grid_graph(self):
        open_ = self._fine_open
        rows, cols = open_.shape
        index = np.arange(rows * cols).reshape(rows, cols)
        size = self.scale / MAZE_GRID
        src, dst, weight = [], [], []
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            a = open_[r0:r1, c0:c1] & open_[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
            if dr and dc:  # a diagonal step may not cut a wall's corner
                a &= open_[r0 + dr:r1 + dr, c0:c1] & open_[r0:r1, c0 + dc:c1 + dc]
            src.append(index[r0:r1, c0:c1][a])
            dst.append(index[r0 + dr:r1 + dr, c0 + dc:c1 + dc][a])
            weight.append(np.full(int(a.sum()), size * np.hypot(dr, dc)))
        s, d, w = np.concatenate(src), np.concatenate(dst), np.concatenate(weight)
        return coo_matrix((w, (s, d)), shape=(rows * cols, rows * cols)).tocsr()

    def _field(self, cell: np.ndarray) -> np.ndarray:
        key = (int(cell[0]), int(cell[1]))
        field = self._fields.get(key)
        if field is None:
            if len(self._fields) > 512:
                self._fields.clear()
            rows, cols = self._fine_open.shape
            field = dijkstra(self._graph, directed=False, indices=key[0] * cols + key[1]).reshape(rows, cols)
            self._fields[key] = field
        return field

    # ---- pictures -------------------------------------------------------------------------------
    def _paint_kwargs(self) -> dict[str, Any]:
        return {**super()._paint_kwargs(), "maze_map": self.maze.maze_map}

    def _prepare(self, painter: Any) -> None:  # the maze seen from straight above, all of it in the picture
        painter.point_env.mujoco_renderer.default_cam_config = self.camera()

    def camera(self) -> dict[str, Any]:
        span = max(self.maze.map_width, self.maze.map_length) * self.scale
        return {"distance": 0.9 * span, "elevation": -90.0, "azimuth": 90.0, "lookat": np.zeros(3)}

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        painter = self.painter()
        if goal is not None:
            painter.goal = np.asarray(goal, np.float64)
            painter.update_target_site_pos()
        data = painter.point_env.data
        data.qpos[:2] = np.asarray(state, np.float64)[:2]
        data.qvel[:2] = np.asarray(state, np.float64)[2:4]
        import mujoco

        mujoco.mj_forward(painter.point_env.model, data)
        return np.ascontiguousarray(painter.point_env.render())


def hide_mocap_marks(model: Any) -> None:
    """Make the geoms of mocap bodies invisible: Fetch draws its hand's mocap target as long green
    lines across the scene, which are no part of the task and would only confuse a person."""
    for geom in range(model.ngeom):
        if model.body_mocapid[model.geom_bodyid[geom]] >= 0:
            model.geom_rgba[geom, 3] = 0.0


class FetchTask(_RoboticsTask):
    """Fetch Reach, Push, Slide and PickAndPlace: a state is the env's observation followed by MuJoCo's
    joint positions (qpos), so that any stored state can be drawn; the achieved goal is the gripper's
    position (Reach) or the object's (the others), as the env's own; the distance is the Euclidean
    one between achieved and desired goal (the env's measure, for lack of a shaped one); success the
    env's own (within ``distance_threshold``, 5 cm)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.obs_dim = self.env.observation_space["observation"].shape[0]
        self.nq = int(self.env.model.nq)
        self.has_object = bool(self.env.has_object)
        self.success_threshold = float(self.env.distance_threshold)
        self.stuck_threshold = 1e-3
        self.inert_state_dims = ()
        self._reset_state: np.ndarray | None = None
        low, high = self._probe()
        goal_low, goal_high = low[self._ag], high[self._ag]
        goal = gym.spaces.Box(goal_low, goal_high, dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"observation": gym.spaces.Box(low, high, dtype=np.float32),
                                                  "achieved_goal": goal, "desired_goal": goal})

    @property
    def _ag(self) -> slice:
        return slice(3, 6) if self.has_object else slice(0, 3)

    def _probe(self, steps: int = 1000) -> tuple[np.ndarray, np.ndarray]:
        """The scale of each state dimension (the env's spaces are unbounded): the range seen over
        random steps, widened by half of it on each side, and by the task's goal region."""
        rng = np.random.default_rng(0)
        states, goals = [], []
        obs, _ = self.reset(seed=0)
        for t in range(steps):
            states.append(obs["observation"])
            goals.append(obs["desired_goal"])
            obs, *_ = self.step(rng.uniform(-1, 1, self.action_space.shape))
            if (t + 1) % self.max_episode_steps == 0:
                obs, _ = self.reset()
        stacked, goals_ = np.stack(states), np.stack(goals)
        low, high = stacked.min(0), stacked.max(0)
        low[self._ag] = np.minimum(low[self._ag], goals_.min(0))
        high[self._ag] = np.maximum(high[self._ag], goals_.max(0))
        margin = np.maximum((high - low) / 2, 1e-2)
        return (low - margin).astype(np.float32), (high + margin).astype(np.float32)

    def _obs(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        state = np.concatenate([np.asarray(obs["observation"], np.float32), self.env.data.qpos.astype(np.float32)])
        return {"observation": state, "achieved_goal": np.asarray(obs["achieved_goal"], np.float32),
                "desired_goal": np.asarray(obs["desired_goal"], np.float32)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        out, info = super().reset(seed=seed, options=options)
        if self._reset_state is None:
            self._reset_state = out["observation"].copy()
        return out, info

    def achieved_goal(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states)[..., self._ag]

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(state)[self._ag] - goal))

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.atleast_2d(states)[:, self._ag] - goal, axis=1).astype(np.float64)

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        return bool(self.env._is_success(np.asarray(state, np.float64)[self._ag], np.asarray(goal, np.float64)))

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """The robot at rest as after a reset, the object (if any) at the goal; the goal's marker
        shows it for Reach."""
        if self._reset_state is None:
            self.reset(seed=0)
        state = self._reset_state.copy()
        if self.has_object:
            address = self.env.model.jnt_qposadr[self.env._model_names.joint_name2id["object0:joint"]]
            state[self.obs_dim + address:self.obs_dim + address + 3] = goal
            state[3:6] = goal
        return state

    def _paint_kwargs(self) -> dict[str, Any]:
        return {**super()._paint_kwargs(), "default_camera_config": FETCH_CAMERA}

    def _prepare(self, painter: Any) -> None:
        hide_mocap_marks(painter.model)

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        painter = self.painter()
        if goal is not None:
            painter.goal = np.asarray(goal, np.float64)
        painter.data.qpos[:] = np.asarray(state, np.float64)[self.obs_dim:self.obs_dim + self.nq]
        painter.data.qvel[:] = 0.0
        import mujoco

        mujoco.mj_forward(painter.model, painter.data)
        return np.ascontiguousarray(painter.render())  # (its render callback places the goal's marker)
