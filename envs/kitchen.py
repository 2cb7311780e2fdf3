"""Kitchen, the paper's task: a Franka arm opens the slide cabinet, then the microwave, then the
hinge cabinet, as the HuGE reference code defines it (``huge/envs/kitchen_env_sequential.py`` of
Improbable-AI/human-guided-exploration, on the D4RL kitchen in its ``end_effector`` control mode).

The scene and the robot are gymnasium-robotics' FrankaKitchen-v1 assets (the D4RL kitchen's, in the
same world frame) on the official ``mujoco`` bindings. At load time a mocap body is added and welded
to the hand (``panda0_link7``) and the arm's joint servos are switched off, so the weld alone moves
the arm, as in D4RL's end-effector model. Each of the 15 discrete actions runs ``FRAME_SKIP`` (16)
physics steps; before each one the mocap is put back on the hand and led ``MOCAP_LEAD`` metres
along the action's axis (the reference's 0.05 m per substep), so a move action pushes the hand
a few centimetres and its momentum carries over to the next step, as there.

Actions: 0-5 move +x, -x, +y, -y, +z, -z; 6-11 rotate +-roll, +-pitch, +-yaw; 12 close and 13 open
the gripper; 14 does nothing (the reference's Discrete(15)). The start is the reference's fixed
posture.

State: the reference's 13-D observation (slide, hinge and microwave joints; the three task flags;
the hand's quaternion and position), then the scene's 30 joint positions, so that a stored state
renders exactly. Goals live in the 13-D space (``achieved_goal`` is the state's first 13 numbers);
the task's goal is the reference's: the three joints at their targets, the flags 1, a zero
quaternion and the hand at the opened hinge door's key position.

Shaped distance (the reference's, so the paper's units): for the first task in the order not yet
done, |hand - that task's key position| + |joint - target| + 5 per later task; once all three are
done, that distance for the last task. Success: each joint within its threshold of its target
(slide 0.1 of 0.37, hinge 1.0 of 1.45, microwave 0.4 of -0.75).

Where this still differs from the reference, and why:

- A rotation action's target orientation is the hand's turned one radian about a world axis; the
  reference subtracts one from an angle of its ZYZ Euler angles (its "rpy"), which is not a
  rotation about a fixed axis. As there, each substep the mocap's quaternion leads the hand's by 5%
  of the way to the target. A move action puts the mocap's orientation on the hand's each substep;
  the reference pulls it 5% of the way back to the orientation at the step's start, a weak hold
  that was measured to make no difference to the moves here.
- The gripper keeps its last command (closed or open). The reference's move actions also send the
  gripper a zero command, which in D4RL's model leaves it half open; here a closed hand stays closed.
- The mocap target is kept inside the arm's workspace box (``WORKSPACE``), so that the hand never
  chases an unreachable point; the reference's end-effector mode does not clip.
- The state carries the scene's joint positions after the 13 reference numbers (the policy sees
  them too): the image a person labels must be the stored state's exactly, and the 13 numbers do not
  fix the arm's posture. The goal space, the distance and success are the reference's.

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

TASKS = ("slide_cabinet", "microwave", "hinge_cabinet")  # the reference's order (kitchenSeq task_config)
JOINTS = {"slide_cabinet": "slide_cabinet", "hinge_cabinet": "right_hinge_cabinet", "microwave": "microwave"}
OBS_JOINTS = ("slide_cabinet", "hinge_cabinet", "microwave")  # the order of the joints and flags in a state
GOAL_VALUE = {"slide_cabinet": 0.37, "hinge_cabinet": 1.45, "microwave": -0.75}
THRESHOLD = {"slide_cabinet": 0.1, "hinge_cabinet": 1.0, "microwave": 0.4}
KEY_POS = {"slide_cabinet": (-0.12, 0.65, 2.6), "hinge_cabinet": (-0.53, 0.65, 2.6), "microwave": (-0.63, 0.48, 1.8)}
FINAL_KEY_POS = {"slide_cabinet": (0.2, 0.65, 2.6), "hinge_cabinet": (-0.45, 0.53, 2.6),
                 "microwave": (-0.7, 0.38, 1.8)}
STAGE_BONUS = 5.0
FRAME_SKIP = 16
MOCAP_LEAD = 0.05  # metres ahead of the hand per substep, along a move action's axis
ROTATION_TARGET = 1.0  # radians: where a rotation action turns the hand toward (the reference's +-1 in rpy)
ROTATION_GAIN = 0.05  # the share of the way to that orientation the mocap leads the hand per substep
WORKSPACE = (np.array([-0.9, 0.0, 1.5]), np.array([0.7, 1.5, 3.25]))  # the D4RL kitchen's end-effector box
FINGER_OPEN = 0.04
GRIP_CLOSE, GRIP_OPEN, NO_OP = 12, 13, 14
NUM_ACTIONS = 15
GOAL_DIM = 13
QUAT, HAND = slice(6, 10), slice(10, 13)  # in a state or goal
MOVING = np.r_[0:3, 10:13]  # joints and hand position: what the stop rule compares
STATE_DIM = GOAL_DIM + 30
# the reference's start: D4RL's posture for the microwave-kettle tasks, objects closed
INIT_QPOS = np.array([
    1.48388023e-01, -1.76848573e00, 1.84390296e00, -2.47685760e00, 2.60252026e-01, 7.12533105e-01,
    1.59515394e00, 4.79267505e-02, 3.71350919e-02, -2.66279850e-04, -5.18043486e-05, 3.12877220e-05,
    -4.51199853e-05, -3.90842156e-06, -4.22629655e-05, 6.28065475e-05, 4.04984708e-05, 4.62730939e-04,
    -2.26906415e-04, -4.65501369e-04, -6.44129196e-03, -1.77048263e-03, 1.08009684e-03, -2.69397440e-01,
    3.50383255e-01, 1.61944683e00, 1.00618764e00, 4.06395120e-03, -6.62095997e-03, -2.68278933e-04])
MUJOCO_MAX = (3, 12)


def check_mujoco_version(version: str) -> None:
    parts = tuple(int(p) for p in version.split(".")[:2])
    if parts >= MUJOCO_MAX:
        raise RuntimeError(f"the kitchen needs mujoco < 3.12 (pinned: mujoco==3.11.0), found mujoco {version}: "
                           "FrankaKitchen-v1 (gymnasium-robotics 1.4.2) fails with later releases. "
                           "Run: pip install mujoco==3.11.0")


def kitchen_model() -> mujoco.MjModel:
    """FrankaKitchen-v1's scene with a mocap body welded to the hand and the arm's servos off."""
    # imported here, after the version check, so that a wrong mujoco gets its clear message first;
    # only this env needs gymnasium-robotics, which is slow to import
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv as FrankaKitchen

    kitchen = FrankaKitchen(tasks_to_complete=["microwave"], object_noise_ratio=0.0, robot_noise_ratio=0.0)
    path = kitchen.robot_env.fullpath
    kitchen.close()
    spec = mujoco.MjSpec.from_file(path)
    for body in spec.bodies:
        if body.name.startswith("panda0_"):
            body.gravcomp = 1.0  # as D4RL's end-effector model: the weld carries the arm, not against gravity
    spec.worldbody.add_body(name="hand_mocap", mocap=True)
    weld = spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1="hand_mocap", name2="panda0_link7",
                             objtype=mujoco.mjtObj.mjOBJ_BODY)
    # anchor 0, the hand's pose relative to the mocap the identity, torque scale 1 (the whole array:
    # the spec hands out a copy, so a slice assignment would be lost)
    weld.data = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1.0])
    model = spec.compile()
    model.actuator_gainprm[:7] = 0.0  # the arm's position servos off: only the weld moves it
    model.actuator_biasprm[:7] = 0.0
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    return model


class KitchenEnv(HuGEEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 12}
    # the reference's distance stays above 0 once all three tasks are done (the hand is still some
    # way from the last task's key position): success alone says solved
    solved_distance = float("inf")

    def __init__(self, *, max_episode_steps: int = 200, image_size: int = 192, start_noise: float = 0.0,
                 render_mode: str | None = None):
        check_mujoco_version(mujoco.__version__)
        self.model = kitchen_model()
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)
        self._plan = mujoco.MjData(self.model)  # the expert's copy of the physics, to try actions on
        self.max_episode_steps = int(max_episode_steps)
        self.start_noise = float(start_noise)
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.success_threshold = 0.05  # the stop rule's reach, over the joints and the hand position
        self.stuck_threshold = 0.005
        self._hand = self.model.body("panda0_link7").id
        self._ee_site = self.model.site("end_effector").id
        self._bar = self.model.site(HANDLES["hinge_cabinet"]).id
        self._joint_adr = np.array([self.model.jnt_qposadr[self.model.joint(JOINTS[t]).id] for t in OBS_JOINTS])
        self._hinge_adr = self._joint_adr[OBS_JOINTS.index("hinge_cabinet")]
        self._arm_limits = self.model.jnt_range[:7].T.copy()
        self._grip = FINGER_OPEN

        qpos_low, qpos_high = self._qpos_bounds()
        joint_low, joint_high = qpos_low[self._joint_adr], qpos_high[self._joint_adr]
        goal_low = np.concatenate([joint_low, np.zeros(3), -np.ones(4), WORKSPACE[0]]).astype(np.float32)
        goal_high = np.concatenate([joint_high, np.ones(3), np.ones(4), WORKSPACE[1]]).astype(np.float32)
        state_low = np.concatenate([goal_low, qpos_low]).astype(np.float32)
        state_high = np.concatenate([goal_high, qpos_high]).astype(np.float32)
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(state_low, state_high, dtype=np.float32),
            "achieved_goal": spaces.Box(goal_low, goal_high, dtype=np.float32),
            "desired_goal": spaces.Box(goal_low, goal_high, dtype=np.float32),
        })
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self._goal = task_goal()
        self._t = 0
        self._renderer = OffscreenRenderer(self.model, self.image_size)
        self._camera = mujoco.MjvCamera()
        self._camera.lookat[:] = [-0.38, 0.42, 2.15]  # the three cabinets, the hand and the microwave in view
        self._camera.distance, self._camera.azimuth, self._camera.elevation = 2.35, 92.0, -24.0
        self._reset_scene(INIT_QPOS)

    # ---- Gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        qpos = INIT_QPOS.copy()
        if self.start_noise:
            qpos[:7] = np.clip(qpos[:7] + self.np_random.uniform(-self.start_noise, self.start_noise, 7),
                               *self._arm_limits)
        self._reset_scene(qpos)
        self._t = 0
        state = self.state
        return self._obs(state), self._info(state)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {NUM_ACTIONS}), got {action!r}")
        self._grip = self._advance(self.data, int(action), self._grip)
        self._t += 1
        state = self.state  # built once per step: the observation, the reward and the info share it
        info = self._info(state)
        return self._obs(state), float(info["is_success"]), False, self._t >= self.max_episode_steps, info

    def render(self):
        return self.render_state(self.state)

    def close(self):
        self._renderer.close()

    # ---- the HuGE extras ----------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        return self._state_of(self.data)

    @property
    def goal(self) -> np.ndarray:
        return self._goal.copy()

    @staticmethod
    def achieved_goal(states: np.ndarray) -> np.ndarray:
        return np.asarray(states)[..., :GOAL_DIM]

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return shaped_distances(np.atleast_2d(np.asarray(states, np.float64))[:, :GOAL_DIM], goal)

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        return float(self.goal_distances(state, goal)[0])

    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        """The shaped distance of a goal-space point (a breadcrumb) to the goal."""
        return float(shaped_distances(np.atleast_2d(np.asarray(achieved, np.float64)), goal)[0])

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        return bool(np.all(tasks_done(np.asarray(state, np.float64)[None, :3], goal)))

    def reached(self, achieved: np.ndarray, target: np.ndarray, threshold: float) -> bool:
        """The stop rule: at the task's goal (its flags all 1) when the three tasks are done; at any
        other target (a visited state) when the joints and the hand position are within
        ``threshold`` (the quaternion and the flags follow from where they are)."""
        achieved, target = np.asarray(achieved, np.float64), np.asarray(target, np.float64)
        if np.all(target[3:6] == 1.0) and not np.any(target[QUAT]):
            return self.is_success(achieved, target)
        return bool(np.linalg.norm(achieved[MOVING] - target[MOVING]) < threshold)

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """A full state showing a goal: the start posture with the three joints at the goal's values."""
        qpos = INIT_QPOS.copy()
        qpos[self._joint_adr] = np.asarray(goal, np.float64)[:3]
        self._scratch.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self._scratch)
        return self._state_of(self._scratch)

    def expert_action(self, obs: dict[str, np.ndarray]) -> int:
        """The scripted expert for the env's current state (``obs`` is its observation): the rules
        of ``scripted_action`` for the slide cabinet and the microwave, then the hinge door pushed
        open by a short-horizon planner on a copy of the physics (``_plan_push``). It solves the
        task from the start in 402 steps (tests/envs/test_kitchen.py)."""
        if next_task(obs["observation"]) == "hinge_cabinet":
            return self._plan_push()
        return scripted_action(obs["observation"])

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """RGB image of any stored state (its joint positions); the live env is not disturbed."""
        s = self._scratch
        s.qpos[:] = np.asarray(state, np.float64)[GOAL_DIM:]
        mujoco.mj_kinematics(self.model, s)
        renderer = self._renderer.get()
        renderer.update_scene(s, camera=self._camera)
        return renderer.render().copy()

    # ---- internals ----------------------------------------------------------------------------------
    def _advance(self, d: mujoco.MjData, action: int, grip: float) -> float:
        """One action's physics on ``d`` (the live data, or the expert's copy of it) with the gripper
        at ``grip``; returns the gripper's command after it."""
        if action == GRIP_CLOSE:
            grip = 0.0
        elif action == GRIP_OPEN:
            grip = FINGER_OPEN
        m = self.model
        d.ctrl[7:9] = grip
        lead = np.zeros(3)
        if action < 6:
            lead[action // 2] = MOCAP_LEAD * (1 - 2 * (action % 2))
        # a rotation action's orientation: the hand's at the step's start turned by ROTATION_TARGET
        # about a world axis; each substep the mocap leads the hand ROTATION_GAIN of the way there
        # (the reference's quat_delta * 0.05). A move action leaves the orientation to the arm.
        target = None
        if 6 <= action < 12:
            target = d.xquat[self._hand].copy()
            axis = np.zeros(3)
            axis[(action - 6) // 2] = 1 - 2 * (action % 2)
            turn = np.zeros(4)
            mujoco.mju_axisAngle2Quat(turn, axis, ROTATION_TARGET)
            mujoco.mju_mulQuat(target, turn, d.xquat[self._hand].copy())
        for _ in range(FRAME_SKIP):
            # the mocap back on the hand, then led along the action (the reference's reset_mocap2body_xpos)
            d.mocap_pos[0] = np.clip(d.xpos[self._hand] + lead, *WORKSPACE)
            quat = d.xquat[self._hand]
            if target is None:
                d.mocap_quat[0] = quat
            else:
                aim = target if np.dot(target, quat) >= 0 else -target
                lead_quat = quat + ROTATION_GAIN * (aim - quat)
                d.mocap_quat[0] = lead_quat / np.linalg.norm(lead_quat)
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)  # positions (and so the state) of the configuration after the step
        return grip

    def _plan_push(self) -> int:
        """The hinge door, pushed open by a planner: each of PUSH_PLANS (a few actions each) is
        simulated on a copy of the live physics, scored PUSH_WEIGHT x the hinge's angle less the
        hand's distance from the spot beside the bar (PUSH_SPOT, from the bar's centre where it is
        now), and the best plan's first action taken (receding horizon)."""
        if self._grip:
            return GRIP_CLOSE  # a fist pushes the bar
        m, plan = self.model, self._plan
        best, best_score = NO_OP, -np.inf
        for actions in PUSH_PLANS:
            mujoco.mj_copyData(plan, m, self.data)
            grip = self._grip
            for action in actions:
                grip = self._advance(plan, int(action), grip)
            spot = plan.site_xpos[self._bar] + PUSH_SPOT
            score = PUSH_WEIGHT * plan.qpos[self._hinge_adr] - np.linalg.norm(plan.site_xpos[self._ee_site] - spot)
            if score > best_score:
                best, best_score = int(actions[0]), score
        return best

    def _reset_scene(self, qpos: np.ndarray) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)  # also clears the solver's warm start: same seed, same run
        d.qpos[:] = qpos
        mujoco.mj_normalizeQuat(m, d.qpos)  # the reference's start has the kettle's quaternion at norm 1.006
        self._grip = FINGER_OPEN
        d.ctrl[7:9] = self._grip
        mujoco.mj_forward(m, d)
        d.mocap_pos[0], d.mocap_quat[0] = d.xpos[self._hand], d.xquat[self._hand]

    def _state_of(self, data: mujoco.MjData) -> np.ndarray:
        joints = data.qpos[self._joint_adr]
        flags = tasks_done(joints[None], self._goal)[0].astype(np.float64)
        return np.concatenate([joints, flags, data.xquat[self._hand], data.site_xpos[self._ee_site],
                               data.qpos]).astype(np.float32)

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

    def _obs(self, state: np.ndarray) -> dict[str, np.ndarray]:
        return {"observation": state, "achieved_goal": state[:GOAL_DIM].copy(), "desired_goal": self.goal}

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        return {"distance": self.goal_distance(state, self._goal), "is_success": self.is_success(state, self._goal),
                "tasks_done": int(tasks_done(state[None, :3].astype(np.float64), self._goal)[0].sum())}


def task_goal() -> np.ndarray:
    """The reference's goal: joints at their targets, flags 1, a zero quaternion, the hand at the
    last task's final key position."""
    goal = np.zeros(GOAL_DIM)
    goal[:3] = [GOAL_VALUE[t] for t in OBS_JOINTS]
    goal[3:6] = 1.0
    goal[HAND] = FINAL_KEY_POS[TASKS[-1]]
    return goal.astype(np.float32)


def tasks_done(joints: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(N, 3) joints in OBS_JOINTS order -> (N, 3) bool: each joint within its threshold of the goal's value."""
    targets = np.asarray(goal, np.float64)[:3]
    limits = np.array([THRESHOLD[t] for t in OBS_JOINTS])
    return np.abs(np.asarray(joints, np.float64) - targets) < limits


def shaped_distances(points: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The reference's shaped distance of (N, 13) goal-space points: for the first task (in TASKS'
    order) not done, |hand - its key position| + |joint - target| + STAGE_BONUS per later task; when
    all are done, that distance for the last task."""
    targets = np.asarray(goal, np.float64)[:3]
    done = tasks_done(points[:, :3], goal)
    out = np.empty(len(points))
    for i, point in enumerate(points):
        stage = next((k for k, task in enumerate(TASKS) if not done[i, OBS_JOINTS.index(task)]), len(TASKS) - 1)
        task = TASKS[stage]
        j = OBS_JOINTS.index(task)
        out[i] = (np.linalg.norm(point[HAND] - KEY_POS[task]) + abs(point[j] - targets[j])
                  + STAGE_BONUS * (len(TASKS) - stage - 1) * (not done[i, j]))
    return out


HANDLES = {"slide_cabinet": "slide_site", "microwave": "microhandle_site", "hinge_cabinet": "hinge_site2"}
AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
EXPERT_FINISH = {"slide_cabinet": 0.33, "microwave": -0.6, "hinge_cabinet": 0.9}  # joint values it works to
_HANDLE_TABLES: dict[str, tuple[np.ndarray, np.ndarray]] = {}
PUSH_HORIZON = 4  # actions per plan the hinge's planner tries
_STEPS = np.array([*range(6), NO_OP])  # the six moves and staying
PUSH_PLANS = np.concatenate([np.repeat(_STEPS[:, None], PUSH_HORIZON, axis=1),  # each held throughout,
                             np.random.default_rng(0).choice(_STEPS, size=(12, PUSH_HORIZON))])  # and 12 mixed
PUSH_SPOT = np.array([-0.05, 0.0, -0.15])  # beside the bar's lower end, from its centre: a +x push opens the door
PUSH_WEIGHT = 3.0  # the plan's score per radian of the hinge, against metres of the hand from PUSH_SPOT


def handle_position(task: str, joint: float) -> np.ndarray:
    """Where a task's handle is when its joint has this value (interpolated from a table made once)."""
    if not _HANDLE_TABLES:
        model = kitchen_model()
        data = mujoco.MjData(model)
        for name, site in HANDLES.items():
            joint_id = model.joint(JOINTS[name]).id
            values = np.linspace(*model.jnt_range[joint_id], 101)
            xyz = []
            for v in values:
                data.qpos[:] = INIT_QPOS
                data.qpos[model.jnt_qposadr[joint_id]] = v
                mujoco.mj_kinematics(model, data)
                xyz.append(data.site_xpos[model.site(site).id].copy())
            _HANDLE_TABLES[name] = (values, np.asarray(xyz))
    values, xyz = _HANDLE_TABLES[task]
    return np.array([np.interp(joint, values, xyz[:, c]) for c in range(3)])


def toward(error: np.ndarray, tolerance: float = 0.015) -> int:
    """The move action along the axis of the largest error (NO_OP when within ``tolerance``)."""
    if np.abs(error).max() < tolerance:
        return NO_OP
    return int(np.argmax(AXES @ error))


def scripted_action(state: np.ndarray) -> int:
    """The expert's rules, a function of the state only: the slide cabinet is pushed open from its
    handle's left; the microwave's handle is grasped (or hooked by a finger) from the front and
    pulled along its opening arc (the handle one step further along, from a table of handle
    positions). They open the slide cabinet and the microwave in about 370 steps. For the hinge
    cabinet the same grasp does not hold (the journal's probes): ``KitchenEnv.expert_action``
    pushes that door open with a planner instead, which needs the live physics."""
    state = np.asarray(state, np.float64)
    joints, hand = state[:3], state[HAND]
    fingers = state[GOAL_DIM + 7:GOAL_DIM + 9]
    closed = fingers.sum() < 0.06
    task = next_task(state)
    if task is None:
        return GRIP_OPEN if closed else NO_OP
    joint = joints[OBS_JOINTS.index(task)]
    handle = handle_position(task, joint)
    if task == "slide_cabinet":
        if closed:
            return GRIP_OPEN
        spot = handle + [-0.07, 0.0, 0.0]
        if abs(hand[1] - handle[1]) < 0.03 and abs(hand[2] - handle[2]) < 0.03 and spot[0] - 0.03 < hand[0] < handle[0]:
            return toward(np.array([1.0, handle[1] - hand[1], handle[2] - hand[2]]), 0.0)  # push right
        return _approach(hand, spot)
    grasp = handle + [0.0, -0.01, 0.0]
    off = grasp - hand
    if closed and np.linalg.norm(off) < 0.09:  # holding it (or hooked on it): pull along the arc
        ahead = handle_position(task, joint + 0.2 * np.sign(GOAL_VALUE[task] - joint)) + [0.0, -0.01, 0.0]
        return toward(ahead - hand, 0.0)
    if closed:
        return GRIP_OPEN
    if abs(off[0]) < 0.012 and abs(off[2]) < 0.03 and off[1] < 0.05:  # as deep as the fingers go
        return GRIP_CLOSE
    return _approach(hand, grasp)


def next_task(state: np.ndarray) -> str | None:
    """The first task in TASKS' order the expert has not finished (None when all are)."""
    joints = np.asarray(state, np.float64)[:3]
    return next((t for t in TASKS if not _finished(t, joints[OBS_JOINTS.index(t)])), None)


def _finished(task: str, joint: float) -> bool:
    return (joint >= EXPERT_FINISH[task]) if GOAL_VALUE[task] > 0 else (joint <= EXPERT_FINISH[task])


def _approach(hand: np.ndarray, spot: np.ndarray) -> int:
    """Toward ``spot`` from in front of it: to its height and side 0.12 m in front, then in (backing
    off first when the hand is deep in the scene elsewhere). In the last stretch one axis at a
    time, x first: the open fingers have about 2 cm to spare on each side of a handle."""
    front = spot + [0.0, -0.12, 0.0]
    off = spot - hand
    inside = hand[1] > front[1] + 0.02
    if inside and np.abs(off[[0, 2]]).max() > 0.05:
        return toward(np.array([0.0, front[1] - hand[1], 0.0]) + 0.3 * (front - hand), 0.0)  # back off first
    if not inside and np.abs(off[[0, 2]]).max() > 0.015:
        return toward(np.array([off[0], 0.0, off[2]]), 0.0)
    if abs(off[0]) > 0.008:
        return toward(np.array([off[0], 0.0, 0.0]), 0.0)
    if abs(off[2]) > 0.03:
        return toward(np.array([0.0, 0.0, off[2]]), 0.0)
    return toward(np.array([0.0, off[1], 0.0]), 0.0)
