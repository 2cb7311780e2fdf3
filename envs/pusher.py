"""PusherWalls (MuJoCo): a round finger pushes a puck around two walls to a goal on a table.

World units are metres; the table is 0.8 x 0.4 m centred at the origin, seen from above (x to the
right, y up in images). The layout follows the paper's pusher (the reference's Sawyer push with
walls): two walls cut the table into three regions the puck must cross in turn. Wall 1 stands at
x = -0.12 from the bottom edge up to y = 0.05 (a 0.15 m gap above it), wall 2 at x = 0.12 from
the top edge down to y = -0.05 (a 0.15 m gap below it). The puck starts left of wall 1 and the
goal is right of wall 2, so the puck goes up, right over the end of wall 1, down the corridor,
right under the end of wall 2, and up to the goal.

State (``observation``): finger x, y and puck x, y. Goals live in the same space (as in GCSL's
pusher): the desired goal is the puck on its target with the finger just below it, so hindsight
goals and breadcrumbs can ask for finger positions too (that is what lets exploration reach the
puck); success and the shaped distance look at the puck only. The finger is driven by position actuators
on two slide joints; each of the 9 discrete actions (8 directions and stay) moves its target
``step_size`` along the axes it uses, and the physics runs until the step ends; velocities are
then zeroed, so the pushing is quasi-static and the four positions are the whole state
(``render_state`` of a stored state is exactly the image seen live). Success: the puck within
0.03 of the goal. Shaped distance (the paper's, shifted to be 0 at the goal):
max(|puck - finger|, 0.05) - 0.05 + the puck-to-goal length along the waypoints through the gaps.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from envs.base import HuGEEnv
from envs.offscreen import OffscreenRenderer

HALF_X, HALF_Y = 0.4, 0.2  # the table is [-HALF_X, HALF_X] x [-HALF_Y, HALF_Y]
HALF = np.array([HALF_X, HALF_Y])
WALL_1_X, WALL_1_Y = -0.12, (-HALF_Y, 0.05)  # from the bottom edge up; the gap is above it
WALL_2_X, WALL_2_Y = 0.12, (-0.05, HALF_Y)  # from the top edge down; the gap is below it
WALL_HALF_THICKNESS = 0.012
GAPS = np.array([[WALL_1_X, 0.125], [WALL_2_X, -0.125]])  # waypoints: the middle of each gap
FINGER_RADIUS, PUCK_RADIUS = 0.02, 0.03
ACTIONS = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
START_FINGER = np.array([-0.32, -0.15])
START_PUCK = np.array([-0.22, -0.05])
REACH_FLOOR = 0.05  # the paper's reach term is max(|puck - finger|, 0.05)
GOAL = np.array([0.22, 0.0])
# the scripted expert's stops for the puck: up beside wall 1, over its end, down the corridor, under wall 2
VIA_UP, VIA_OVER, VIA_DOWN, VIA_UNDER = (np.array(p) for p in ([-0.21, 0.12], [0.0, 0.12], [0.0, -0.12], [0.23, -0.12]))


def _mjcf(image_size: int) -> str:
    def box(name, cx, cy, sx, sy):
        return (f'<geom name="{name}" type="box" pos="{cx} {cy} 0.03" size="{sx} {sy} 0.03" '
                f'rgba="0.18 0.19 0.24 1"/>')

    def wall(name, x, y0, y1):
        return box(name, x, (y0 + y1) / 2, WALL_HALF_THICKNESS, (y1 - y0) / 2)

    border = "".join(box(f"border{i}", x, y, sx, sy) for i, (x, y, sx, sy) in enumerate([
        (0, HALF_Y + 0.01, HALF_X + 0.02, 0.01), (0, -HALF_Y - 0.01, HALF_X + 0.02, 0.01),
        (HALF_X + 0.01, 0, 0.01, HALF_Y + 0.02), (-HALF_X - 0.01, 0, 0.01, HALF_Y + 0.02)]))
    return f"""
<mujoco model="pusher_walls">
  <option timestep="0.005" gravity="0 0 0"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="{image_size}" offheight="{image_size}"/>
    <headlight ambient="0.6 0.6 0.6" diffuse="0.4 0.4 0.4" specular="0 0 0"/></visual>
  <default><geom friction="0.3 0.005 0.0001" solref="0.005 1"/></default>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 -0.002" size="1 1 0.01" rgba="0.80 0.80 0.78 1" contype="0" conaffinity="0"/>
    <geom name="table" type="plane" size="{HALF_X + 0.02} {HALF_Y + 0.02} 0.01" rgba="0.95 0.94 0.91 1"
          contype="0" conaffinity="0"/>
    {border}
    {wall("wall_1", WALL_1_X, *WALL_1_Y)}
    {wall("wall_2", WALL_2_X, *WALL_2_Y)}
    <site name="goal" type="cylinder" pos="{GOAL[0]} {GOAL[1]} 0.001" size="{PUCK_RADIUS} 0.001"
          rgba="0.18 0.67 0.27 0.9"/>
    <body name="puck" pos="0 0 0.02">
      <joint name="puck_x" type="slide" axis="1 0 0" damping="8"/>
      <joint name="puck_y" type="slide" axis="0 1 0" damping="8"/>
      <geom name="puck" type="cylinder" size="{PUCK_RADIUS} 0.02" mass="0.2" rgba="0.90 0.50 0.10 1"/>
    </body>
    <body name="finger" pos="0 0 0.03">
      <joint name="finger_x" type="slide" axis="1 0 0" damping="20"/>
      <joint name="finger_y" type="slide" axis="0 1 0" damping="20"/>
      <geom name="finger" type="cylinder" size="{FINGER_RADIUS} 0.03" mass="0.5" rgba="0.16 0.39 0.86 1"/>
    </body>
    <camera name="top" pos="0 0 1.63" xyaxes="1 0 0 0 1 0" fovy="30"/>
  </worldbody>
  <actuator>
    <position name="finger_x" joint="finger_x" kp="300" ctrlrange="-{HALF_X} {HALF_X}" ctrllimited="true"/>
    <position name="finger_y" joint="finger_y" kp="300" ctrlrange="-{HALF_Y} {HALF_Y}" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def puck_target(goal: np.ndarray) -> np.ndarray:
    """The puck position a goal asks for: the last two numbers of a 4-d goal, or a 2-d point."""
    goal = np.asarray(goal, dtype=np.float64)
    return goal[2:4] if goal.shape[-1] == 4 else goal[:2]


def region(x: np.ndarray) -> np.ndarray:
    """0 left of wall 1, 1 in the corridor between the walls, 2 right of wall 2."""
    return (x >= WALL_1_X).astype(int) + (x >= WALL_2_X).astype(int)


def route_length(points: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Length of the way from each point (N, 2) to the goal through the gaps between the regions."""
    points = np.atleast_2d(points)
    goal = np.asarray(goal, dtype=np.float64)
    rp, rg = region(points[:, 0]), int(region(np.array([goal[0]]))[0])
    out = np.empty(len(points))
    for i, (p, r) in enumerate(zip(points, rp, strict=True)):
        if r == rg:
            out[i] = np.linalg.norm(p - goal)
            continue
        gaps = GAPS[r:rg] if r < rg else GAPS[rg:r][::-1]
        way = np.vstack([p, gaps, goal])
        out[i] = np.linalg.norm(np.diff(way, axis=0), axis=1).sum()
    return out


def _direction_action(vector: np.ndarray) -> int:
    """The discrete action whose direction is closest to ``vector`` (0 = stay for a zero vector)."""
    if np.linalg.norm(vector) < 1e-9:
        return 0
    dirs = ACTIONS[1:] / np.linalg.norm(ACTIONS[1:], axis=1, keepdims=True)
    return 1 + int(np.argmax(dirs @ (vector / np.linalg.norm(vector))))


def _puck_stop(puck: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Where the scripted expert pushes the puck next (for the default layout, goal right of wall 2)."""
    x, y = puck
    r = int(region(np.array([x]))[0])
    if r == 0:
        return VIA_UP if y < 0.11 else VIA_OVER
    if r == 1:
        if y > 0.0 and x < -0.03:
            return VIA_OVER
        return VIA_DOWN if y > -0.11 else VIA_UNDER
    return VIA_UNDER if (y < -0.09 and x < 0.2) else goal


def scripted_action(state: np.ndarray, goal: np.ndarray) -> int:
    """A scripted expert: get behind the puck (as seen from its next stop), then push.

    The puck's stops run up beside wall 1, over its end, down the corridor, under the end of
    wall 2, then to the goal. The finger goes round the puck (never through it) to the pushing
    spot, then pushes along the line to the stop, correcting sideways drift by re-aiming every step."""
    finger, puck = np.asarray(state[0:2], np.float64), np.asarray(state[2:4], np.float64)
    target = _puck_stop(puck, puck_target(goal))
    to_target = target - puck
    if np.linalg.norm(to_target) < 0.01:
        return 0
    u = to_target / np.linalg.norm(to_target)
    contact = PUCK_RADIUS + FINGER_RADIUS
    spot = puck - u * (contact + 0.004)
    offset = finger - spot
    if np.linalg.norm(offset) < 0.012:  # in place: push (aim the finger's line through the puck's centre)
        aim = u + 2.0 * ((puck - finger) / np.linalg.norm(puck - finger) - u)
        return _direction_action(aim)
    # go to the pushing spot; if the puck is in the way, go round it on the nearer side
    rel = finger - puck
    ahead = float(rel @ u)
    if ahead > -0.5 * contact and np.linalg.norm(rel) < contact + 0.03:
        perp = np.array([-u[1], u[0]])
        side = perp if rel @ perp >= 0 else -perp
        waypoint = puck + side * (contact + 0.015) - u * (contact + 0.004)
        return _direction_action(waypoint - finger)
    return _direction_action(spot - finger)


class PusherWallsEnv(HuGEEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    reported_distance_offset = REACH_FLOOR  # the paper's distance keeps the reach term's floor

    def __init__(self, *, max_episode_steps: int = 150, step_size: float = 0.02, image_size: int = 192,
                 start_noise: float = 0.01, goal_noise: float = 0.01, render_mode: str | None = None):
        self.model = mujoco.MjModel.from_xml_string(_mjcf(image_size))
        self.data = mujoco.MjData(self.model)
        self.step_size = float(step_size)
        self.max_episode_steps = int(max_episode_steps)
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.start_noise, self.goal_noise = float(start_noise), float(goal_noise)
        self.success_threshold = 0.03
        self.stuck_threshold = 0.5 * self.step_size
        self.substeps = 20  # 0.1 s of physics per env step
        self._goal_site = self.model.site("goal").id
        low = -np.tile(HALF, 2).astype(np.float32)
        state_box = spaces.Box(low, -low, dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": state_box, "achieved_goal": state_box,
                                              "desired_goal": state_box})
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._goal = self.goal_state(GOAL).astype(np.float64)
        self._t = 0
        self._renderer = OffscreenRenderer(self.model, self.image_size)
        self._set_state(np.concatenate([START_FINGER, START_PUCK]))

    # ---- Gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        finger = START_FINGER + rng.uniform(-self.start_noise, self.start_noise, 2)
        puck = START_PUCK + rng.uniform(-self.start_noise, self.start_noise, 2)
        self._goal = self.goal_state(GOAL + rng.uniform(-self.goal_noise, self.goal_noise, 2)).astype(np.float64)
        self._set_state(np.concatenate([finger, puck]))
        self._t = 0
        return self._obs(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.action_space.n}), got {action!r}")
        finger = self.data.qpos[2:4]
        self.data.ctrl[:] = np.clip(finger + ACTIONS[int(action)] * self.step_size, -HALF, HALF)
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self.data.qvel[:] = 0.0  # quasi-static: the positions are the state
        mujoco.mj_forward(self.model, self.data)
        self._t += 1
        state = self.state
        terminated = False
        truncated = self._t >= self.max_episode_steps
        reward = float(self.is_success(state, self._goal))
        return self._obs(), reward, terminated, truncated, self._info()

    def expert_action(self, obs: dict[str, np.ndarray]) -> int:
        """The scripted expert's action for an observation of this env."""
        return scripted_action(obs["observation"], obs["desired_goal"])

    def render(self):
        return self.render_state(self.state, self._goal)

    def close(self):
        self._renderer.close()

    # ---- the HuGE extras ----------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        q = self.data.qpos  # puck_x, puck_y, finger_x, finger_y (body order in the model)
        return np.array([q[2], q[3], q[0], q[1]], dtype=np.float32)

    @property
    def goal(self) -> np.ndarray:
        return self._goal.astype(np.float32)

    @staticmethod
    def achieved_goal(states: np.ndarray) -> np.ndarray:
        return np.asarray(states)

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        states = np.atleast_2d(np.asarray(states, dtype=np.float64))
        # the paper's max(|puck - finger|, 0.05), less the 0.05, so that the goal itself is at 0
        # (reported_distance_offset adds it back beside the paper's figures)
        reach = np.maximum(np.linalg.norm(states[:, 2:4] - states[:, 0:2], axis=1), REACH_FLOOR) - REACH_FLOOR
        return reach + route_length(states[:, 2:4], puck_target(goal))

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        return float(self.goal_distances(state, goal)[0])

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """A full goal from a puck target (x, y): the finger just below the puck; a 4-d goal as it is."""
        goal = np.asarray(goal, np.float64)
        if len(goal) == 4:
            return goal.astype(np.float32)
        return np.concatenate([goal - [0.0, PUCK_RADIUS + FINGER_RADIUS + 0.005], goal]).astype(np.float32)

    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        """Distance between the pucks of two goal-space points, along the gaps."""
        return float(route_length(puck_target(achieved), puck_target(goal))[0])

    def reached(self, achieved: np.ndarray, target: np.ndarray, threshold: float) -> bool:
        """The puck within ``threshold`` of the target's puck. (Goals carry a finger position too, but
        only the puck is the task; a policy that had to place the finger as well would spend its
        phase there and rarely hand over to exploration.)"""
        puck = np.asarray(achieved, np.float64)[2:4]
        return bool(np.linalg.norm(puck - puck_target(target)) < threshold)

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        return bool(np.linalg.norm(np.asarray(state, np.float64)[2:4] - puck_target(goal)) < self.success_threshold)

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """Top-down RGB image (image_size square) of any stored state; the live env is not disturbed."""
        saved_qpos, saved_ctrl = self.data.qpos.copy(), self.data.ctrl.copy()
        saved_site = self.model.site_pos[self._goal_site].copy()
        try:
            self._write_positions(np.asarray(state, dtype=np.float64))
            goal = self._goal if goal is None else np.asarray(goal, dtype=np.float64)
            self.model.site_pos[self._goal_site][:2] = puck_target(goal)
            mujoco.mj_forward(self.model, self.data)
            renderer = self._renderer.get()
            renderer.update_scene(self.data, camera="top")
            return renderer.render().copy()
        finally:
            self.data.qpos[:] = saved_qpos
            self.data.ctrl[:] = saved_ctrl
            self.model.site_pos[self._goal_site] = saved_site
            mujoco.mj_forward(self.model, self.data)

    # ---- internals ----------------------------------------------------------------------------------
    def _write_positions(self, state: np.ndarray) -> None:
        self.data.qpos[:] = [state[2], state[3], state[0], state[1]]
        self.data.qvel[:] = 0.0

    def _set_state(self, state: np.ndarray) -> None:
        self._write_positions(state)
        self.data.ctrl[:] = state[0:2]
        self.model.site_pos[self._goal_site][:2] = puck_target(self._goal)
        mujoco.mj_forward(self.model, self.data)

    def _obs(self) -> dict[str, np.ndarray]:
        state = self.state
        return {"observation": state, "achieved_goal": state.copy(), "desired_goal": self.goal}

    def _info(self) -> dict[str, Any]:
        state = self.state
        return {"distance": self.goal_distance(state, self._goal), "is_success": self.is_success(state, self._goal)}

