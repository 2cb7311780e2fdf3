"""Kitchen (MuJoCo, gymnasium-robotics ``FrankaKitchen-v1``): a Franka arm opens the slide cabinet,
then the microwave, then the hinge cabinet.

The scene, the robot and its joint-position servo are gymnasium-robotics' (its ``KitchenEnv``,
observation and object noise off). This env replaces the 9-d joint-velocity action with 15
discrete end-effector actions: stay, +-x, +-y, +-z, the four xy diagonals, forward-up,
forward-down (``STEP`` metres each), close and open the gripper. Each is turned into joint
velocities by damped-least-squares inverse kinematics on the arm's 7 joints (position and the
starting hand orientation), run for one robot step (0.08 s) and 0.4 s more for the joint servo to
settle; then all velocities are zeroed, so the joint positions are the whole state. (The scene is
recompiled with gravity compensation on the arm, and the gripper's gain is raised so that a closed
hand holds a handle.)

State (``observation``): end-effector x, y, z; the slide, microwave and (right) hinge joints; the
three task flags (1 when a joint is within ``DONE`` of its target); then the scene's 30 joint
positions (robot and objects, so a stored state renders exactly). Goals live in (end-effector
x, y, z, slide, microwave, hinge); the task's goal has the three joints at their targets and the
hand at the opened hinge door's handle. Staged shaped distance (paper appendix C): for the first
task not done, |hand - its handle| + |joint - target|, plus ``STAGE_BONUS`` per later task; 0 when
all three are done. Success: all three within ``DONE`` of their targets.

gymnasium-robotics 1.4.2 needs ``mujoco < 3.12`` (3.11.0 is pinned): later releases fail inside
its joint lookups.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from envs.base import HuGEEnv
from envs.offscreen import OffscreenRenderer

TASKS = ("slide cabinet", "microwave", "hinge cabinet")
JOINTS = {"slide cabinet": "slide_cabinet", "microwave": "microwave", "hinge cabinet": "right_hinge_cabinet"}
TARGETS = np.array([0.37, -0.75, 1.45])  # FrankaKitchen-v1's goals for these joints
HANDLES = {"slide cabinet": "slide_site", "microwave": "microhandle_site", "hinge cabinet": "hinge_site2"}
DONE = 0.3  # FrankaKitchen-v1's completion threshold
STAGE_BONUS = 3.0  # more than any one stage's distance
STEP = 0.03
SETTLE_SUBSTEPS = 200  # after each robot step, before the velocities are zeroed
MAX_JOINT_STEP = 0.1  # radians per step, per joint
NULL_SPACE_GAIN = 0.2
IK_DAMPING = 0.05
IK_ITERATIONS = 3
GRIP_GAIN = 3000.0
FINGER_OPEN = 0.04
GRIP_CLOSED_BELOW = 0.06  # finger opening (sum of both) below which the hand counts as closed
LIMIT_MARGIN = 0.02  # radians kept from each joint limit
DIRECTIONS = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
                       [1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0], [0, 1, 1], [0, 1, -1]], dtype=np.float64)
GRIP_CLOSE, GRIP_OPEN = 13, 14
NUM_ACTIONS = 15
STATE_DIM = 3 + 3 + 3 + 30
HAND_LOW, HAND_HIGH = np.array([-1.4, -0.7, 1.0]), np.array([0.9, 1.1, 3.0])  # the arm's reach, with room
MUJOCO_MAX = (3, 12)


def check_mujoco_version(version: str) -> None:
    parts = tuple(int(p) for p in version.split(".")[:2])
    if parts >= MUJOCO_MAX:
        raise RuntimeError(f"the kitchen needs mujoco < 3.12 (pinned: mujoco==3.11.0), found mujoco {version}: "
                           "FrankaKitchen-v1 (gymnasium-robotics 1.4.2) fails with later releases. "
                           "Run: pip install mujoco==3.11.0")


class KitchenEnv(HuGEEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 12}

    def __init__(self, *, max_episode_steps: int = 280, image_size: int = 192, start_noise: float = 0.02,
                 render_mode: str | None = None):
        check_mujoco_version(mujoco.__version__)
        # imported here, after the version check, so that a wrong mujoco gets its clear message first;
        # only this env needs gymnasium-robotics, which is slow to import
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv as FrankaKitchen

        kitchen = FrankaKitchen(tasks_to_complete=list(TASKS), object_noise_ratio=0.0, robot_noise_ratio=0.0)
        robot = kitchen.robot_env
        self._position_bounds = robot.robot_pos_bound[:9].copy()
        self._frame_skip, self._timestep = robot.frame_skip, robot.model.opt.timestep
        # the same scene, recompiled with gravity compensation on the arm so that its joint servo
        # holds a pose instead of sagging; this env drives it through MuJoCo directly
        spec = mujoco.MjSpec.from_file(robot.fullpath)
        for body in spec.bodies:
            if body.name.startswith("panda0_"):
                body.gravcomp = 1.0
        self.model = spec.compile()
        # a firmer grip (kp 500 -> GRIP_GAIN; force still capped at 70 N) so that a closed hand holds a handle
        self.model.actuator_gainprm[7:9, 0] = GRIP_GAIN
        self.model.actuator_biasprm[7:9, 1] = -GRIP_GAIN
        self.data = mujoco.MjData(self.model)
        kitchen.close()
        self.model.vis.quality.shadowsize = 0
        self.model.vis.quality.offsamples = 0
        self.max_episode_steps = int(max_episode_steps)
        self.start_noise = float(start_noise)
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.success_threshold = DONE
        self.stuck_threshold = 0.5 * STEP
        self._ee_site = self.model.site("end_effector").id
        self._arm_limits = self.model.jnt_range[:7].T.copy()
        self._joint_adr = np.array([self.model.jnt_qposadr[self.model.joint(JOINTS[t]).id] for t in TASKS])
        self._scratch = mujoco.MjData(self.model)
        self._handle_tables = self._tabulate_handles()

        self._init_qpos = self.model.key_qpos[0].copy() if self.model.nkey else self.model.qpos0.copy()
        self._set_qpos(self._init_qpos)
        self._hand_rotation = self.data.site_xmat[self._ee_site].reshape(3, 3).copy()

        # tight bounds: the networks scale their inputs from these to [-1, 1]
        joint_low, joint_high = self.model.jnt_range[[self.model.joint(JOINTS[t]).id for t in TASKS]].T
        qpos_low, qpos_high = self._qpos_bounds()
        state_low = np.concatenate([HAND_LOW, joint_low, np.zeros(3), qpos_low]).astype(np.float32)
        state_high = np.concatenate([HAND_HIGH, joint_high, np.ones(3), qpos_high]).astype(np.float32)
        goal_low, goal_high = state_low[:6], state_high[:6]
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(state_low, state_high, dtype=np.float32),
            "achieved_goal": spaces.Box(goal_low, goal_high, dtype=np.float32),
            "desired_goal": spaces.Box(goal_low, goal_high, dtype=np.float32),
        })
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self._goal = self._task_goal()
        self._t = 0
        self._renderer = OffscreenRenderer(self.model, self.image_size)
        self._camera = mujoco.MjvCamera()
        self._camera.lookat[:] = [-0.38, 0.42, 2.15]  # the three cabinets, the hand and the microwave in view
        self._camera.distance, self._camera.azimuth, self._camera.elevation = 2.35, 92.0, -24.0

    # ---- Gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        qpos = self._init_qpos.copy()
        qpos[:7] += self.np_random.uniform(-self.start_noise, self.start_noise, 7)  # the arm's joints
        qpos[:7] = np.clip(qpos[:7], *self._arm_limits)
        mujoco.mj_resetData(self.model, self.data)  # also clears the solver's warm start: same seed, same run
        self._set_qpos(qpos)
        self._t = 0
        return self._obs(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {NUM_ACTIONS}), got {action!r}")
        action = int(action)
        target = self.data.qpos[:9].copy()
        if action < len(DIRECTIONS):
            target[:7] += self._ik_step(DIRECTIONS[action] * STEP)
            target[7:] = gripper_command(self.data.qpos[7:9])  # a closed hand keeps squeezing
        else:
            target[7:] = 0.0 if action == GRIP_CLOSE else FINGER_OPEN
        self.data.ctrl[:9] = np.clip(target, self._position_bounds[:, 0], self._position_bounds[:, 1])
        # one robot step (0.08 s), then as long again for the servo to arrive
        mujoco.mj_step(self.model, self.data, nstep=self._frame_skip + SETTLE_SUBSTEPS)
        self.data.qvel[:] = 0.0  # quasi-static: the joint positions are the state
        self._set_qpos(self.data.qpos.copy())
        self._t += 1
        reward = float(self.is_success(self.state, self._goal))
        return self._obs(), reward, False, self._t >= self.max_episode_steps, self._info()

    def render(self):
        return self.render_state(self.state)

    def close(self):
        self._renderer.close()

    # ---- the HuGE extras ----------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        qpos = self.data.qpos
        joints = qpos[self._joint_adr]
        flags = (np.abs(joints - TARGETS) < DONE).astype(np.float64)
        return np.concatenate([self.data.site_xpos[self._ee_site], joints, flags, qpos]).astype(np.float32)

    @property
    def goal(self) -> np.ndarray:
        return self._goal.copy()

    @staticmethod
    def achieved_goal(states: np.ndarray) -> np.ndarray:
        return np.asarray(states)[..., :6]

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        states = np.atleast_2d(np.asarray(states, np.float64))
        targets = np.asarray(goal, np.float64)[3:6]
        joints = states[:, 3:6]
        done = np.abs(joints - targets) < DONE
        k = np.argmin(np.concatenate([done, np.zeros((len(states), 1), bool)], axis=1), axis=1)
        out = np.zeros(len(states))
        for i, stage in enumerate(k):
            if stage == len(TASKS):
                continue
            handle = self.handle_position(stage, joints[i, stage])
            out[i] = (np.linalg.norm(states[i, :3] - handle) + abs(joints[i, stage] - targets[stage])
                      + STAGE_BONUS * (len(TASKS) - stage - 1))
        return out

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        return float(self.goal_distances(state, goal)[0])

    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        """The staged distance of a goal-space point (hand and joints) to the goal."""
        a = np.asarray(achieved, np.float64)
        state = np.concatenate([a[:6], np.zeros(STATE_DIM - 6)])
        return self.goal_distance(state, goal)

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """A full state showing a goal: the start posture with the three joints at the goal's values."""
        qpos = self._init_qpos.copy()
        qpos[self._joint_adr] = np.asarray(goal, np.float64)[3:6]
        self._scratch.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self._scratch)
        joints = qpos[self._joint_adr]
        flags = (np.abs(joints - TARGETS) < DONE).astype(np.float64)
        return np.concatenate([self._scratch.site_xpos[self._ee_site], joints, flags, qpos]).astype(np.float32)

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        joints = np.asarray(state, np.float64)[3:6]
        return bool(np.all(np.abs(joints - np.asarray(goal, np.float64)[3:6]) < DONE))

    def handle_position(self, stage: int, joint: float) -> np.ndarray:
        """Where a task's handle is when its joint has this value (interpolated from a table)."""
        values, xyz = self._handle_tables[stage]
        return np.array([np.interp(joint, values, xyz[:, c]) for c in range(3)])

    def expert_action(self, obs: dict[str, np.ndarray]) -> int:
        return scripted_action(self, obs["observation"], obs["desired_goal"])

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """RGB image of any stored state; the live env is not disturbed."""
        saved = self.data.qpos.copy()
        try:
            self._set_qpos(np.asarray(state, np.float64)[9:])
            renderer = self._renderer.get()
            renderer.update_scene(self.data, camera=self._camera)
            return renderer.render().copy()
        finally:
            self._set_qpos(saved)

    # ---- internals ----------------------------------------------------------------------------------
    def _task_goal(self) -> np.ndarray:
        hand = self.handle_position(2, TARGETS[2]) + [0.0, -0.06, 0.0]
        return np.concatenate([hand, TARGETS]).astype(np.float32)

    def _qpos_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Each qpos entry's range: a limited joint's own, +-1 for quaternions, +-2 m for free positions."""
        m = self.model
        low, high = np.full(m.nq, -2.0), np.full(m.nq, 2.0)
        for j in range(m.njnt):
            adr = m.jnt_qposadr[j]
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                low[adr + 3:adr + 7], high[adr + 3:adr + 7] = -1.0, 1.0
            elif m.jnt_limited[j]:
                low[adr], high[adr] = m.jnt_range[j] + [-0.01, 0.01]
        return low, high

    def _tabulate_handles(self) -> list[tuple[np.ndarray, np.ndarray]]:
        tables = []
        for task, adr in zip(TASKS, (self.model.jnt_qposadr[self.model.joint(JOINTS[t]).id] for t in TASKS),
                             strict=True):
            lo, hi = self.model.jnt_range[self.model.joint(JOINTS[task]).id]
            values = np.linspace(lo, hi, 101)
            xyz = []
            for v in values:
                self._scratch.qpos[:] = self.model.qpos0
                self._scratch.qpos[adr] = v
                mujoco.mj_kinematics(self.model, self._scratch)
                xyz.append(self._scratch.site_xpos[self.model.site(HANDLES[task]).id].copy())
            tables.append((values, np.asarray(xyz)))
        return tables

    def _ik_step(self, dx: np.ndarray) -> np.ndarray:
        """The arm's joint change that moves the hand by ``dx`` with its orientation held, by a few
        damped-least-squares iterations on a scratch copy of the scene.

        Joints at a limit that a step would push further are locked (their Jacobian column
        removed) and the step is solved again, so the other joints make the move; in the arm's
        null space the joints drift back toward the home posture."""
        m, d, s = self.model, self.data, self._scratch
        goal = d.site_xpos[self._ee_site] + dx
        s.qpos[:] = d.qpos
        (low, high) = self._arm_limits
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(IK_ITERATIONS):
            mujoco.mj_kinematics(m, s)
            mujoco.mj_comPos(m, s)
            mujoco.mj_jacSite(m, s, jacp, jacr, self._ee_site)
            jac = np.vstack([jacp[:, :7], jacr[:, :7]])
            current = s.site_xmat[self._ee_site].reshape(3, 3)
            rot_error = 0.5 * sum(np.cross(current[:, i], self._hand_rotation[:, i]) for i in range(3))
            error = np.concatenate([goal - s.site_xpos[self._ee_site], rot_error])
            q = s.qpos[:7].copy()
            free = np.ones(7, bool)
            for _ in range(7):  # each pass locks at least one more joint, so this ends with dq for `free`
                j = jac * free
                pinv = j.T @ np.linalg.inv(j @ j.T + IK_DAMPING**2 * np.eye(6))
                home = NULL_SPACE_GAIN * (self._init_qpos[:7] - q) * free
                dq = pinv @ error + (np.eye(7) - pinv @ j) @ home
                blocked = free & ((((q + dq) < low + LIMIT_MARGIN) & (dq < 0)) | (((q + dq) > high - LIMIT_MARGIN) & (dq > 0)))
                if not blocked.any():
                    break
                free &= ~blocked
            s.qpos[:7] = np.clip(q + dq * free, low, high)
        dq = s.qpos[:7] - d.qpos[:7]
        peak = np.abs(dq).max()
        return dq * (MAX_JOINT_STEP / peak) if peak > MAX_JOINT_STEP else dq

    def _set_qpos(self, qpos: np.ndarray) -> None:
        """Set the scene's joints; the servo targets are the arm's joints and the gripper's command
        (closed or open, read from the finger positions, so that a closed hand keeps squeezing)."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.data.ctrl[:9] = self.data.qpos[:9]
        self.data.ctrl[7:9] = gripper_command(self.data.qpos[7:9])

    def _obs(self) -> dict[str, np.ndarray]:
        state = self.state
        return {"observation": state, "achieved_goal": state[:6].copy(), "desired_goal": self.goal}

    def _info(self) -> dict[str, Any]:
        state = self.state
        return {"distance": self.goal_distance(state, self._goal), "is_success": self.is_success(state, self._goal)}



def gripper_command(fingers: np.ndarray) -> np.ndarray:
    """The gripper's servo target from its finger positions: closed (0) if they are closer together
    than fully open, else open; the positions are the state, so this is too."""
    closed = float(np.sum(fingers)) < GRIP_CLOSED_BELOW
    return np.full(2, 0.0 if closed else FINGER_OPEN)


def _toward(vector: np.ndarray, tolerance: float = 0.012) -> int:
    """The hand-move action whose direction is closest to ``vector`` (0 = stay when within tolerance)."""
    if np.linalg.norm(vector) < tolerance:
        return 0
    dirs = DIRECTIONS[1:] / np.linalg.norm(DIRECTIONS[1:], axis=1, keepdims=True)
    return 1 + int(np.argmax(dirs @ (vector / np.linalg.norm(vector))))


EXPERT_FINISH = 0.2  # the expert keeps at a task until its joint is this close to the target
FRONT = np.array([0.0, -0.12, 0.0])  # approach points are this far in front of a handle
PUSH_FROM = np.array([-0.05, 0.0, 0.0])  # the slide cabinet is pushed open from the handle's left


def scripted_action(env: KitchenEnv, state: np.ndarray, goal: np.ndarray) -> int:
    """A scripted expert, a function of the state only: the slide cabinet is pushed open by its
    handle; the microwave and hinge-cabinet handles are grasped from the front and pulled along
    their opening arcs (the handle position one step further along, from the env's handle table)."""
    state = np.asarray(state, np.float64)
    hand, joints, fingers = state[:3], state[3:6], state[9 + 7:9 + 9]
    targets = np.asarray(goal, np.float64)[3:6]
    unfinished = np.abs(joints - targets) >= EXPERT_FINISH
    closed = fingers.sum() < GRIP_CLOSED_BELOW
    if not unfinished.any():
        return GRIP_OPEN if closed else _toward(np.asarray(goal, np.float64)[:3] - hand)
    k = int(np.argmax(unfinished))
    handle = env.handle_position(k, joints[k])
    front = handle + FRONT
    if k == 0:  # push the slide to the right, from the handle's left side
        spot = handle + PUSH_FROM
        aligned = abs(hand[1] - handle[1]) < 0.04 and abs(hand[2] - handle[2]) < 0.04 and hand[0] < handle[0]
        if aligned and hand[0] > spot[0] - 0.02:
            return _toward(np.array([1.0, handle[1] - hand[1], handle[2] - hand[2]]))
        return _waypoint(hand, spot + FRONT, spot)
    grasp = handle + np.array([0.0, -0.003, 0.0])
    at_grasp = np.all(np.abs(hand - grasp) < [0.012, 0.015, 0.05])
    if closed and np.all(np.abs(hand - grasp) < [0.03, 0.03, 0.06]):  # holding it: pull along the arc
        step = np.sign(targets[k] - joints[k]) * 0.15
        return _toward(env.handle_position(k, joints[k] + step) + [0.0, -0.003, 0.0] - hand, tolerance=0.0)
    if closed:
        return GRIP_OPEN
    if at_grasp:
        return GRIP_CLOSE
    return _waypoint(hand, front, grasp)


def _waypoint(hand: np.ndarray, front: np.ndarray, spot: np.ndarray) -> int:
    """Go to ``spot`` through the approach point ``front`` in front of it (backing off first if the
    hand is deep in the scene elsewhere)."""
    in_corridor = (abs(hand[0] - spot[0]) < 0.03 and abs(hand[2] - spot[2]) < 0.05
                   and front[1] - 0.02 <= hand[1] <= spot[1] + 0.01)
    if in_corridor:
        off = spot - hand  # one axis at a time: the open fingers have ~1.3 cm to spare around a handle in x
        if abs(off[0]) > 0.008:
            return _toward(np.array([off[0], 0.0, 0.0]), tolerance=0.0)
        if abs(off[2]) > 0.04:
            return _toward(np.array([0.0, 0.0, off[2]]), tolerance=0.0)
        return _toward(np.array([0.0, off[1], 0.0]), tolerance=0.0)
    if hand[1] > front[1] + 0.02 and np.linalg.norm((hand - front)[[0, 2]]) > 0.05:
        return _toward(np.array([0.0, front[1] - hand[1], 0.0]) + 0.3 * (front - hand))  # back off first
    return _toward(front - hand, tolerance=0.0)
