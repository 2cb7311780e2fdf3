"""BlockStacking and Bandu (PyBullet): a UR5 arm with a suction cup picks and places objects.

World units are metres. The objects lie on a table in front of a UR5 (its base at the far edge,
y = 0.55); the workspace is x, y in [-0.2, 0.2]. An action is a point (x, y) in [-1, 1]^2, scaled
to the workspace. Pick vs place is decided by whether an object is held (as in the paper):

- holding nothing: the arm moves over the point and the suction cup takes the topmost object whose
  centre is within ``pick_radius`` of it (nothing, if none is); the object is lifted under the cup.
- holding an object: the arm moves over the point and lowers the object onto whatever is below it
  there (the table or other objects), lets go, and the physics settles for 0.25 s: an object put
  half over the edge of another falls off.

State (``observation``): the suction cup's x, y, a held flag (1 while holding), then each object's
x, y, z and orientation quaternion (x, y, z, w). The positions and orientations are the whole
state: after every step the simulator is set from the (float32) observation, so ``render_state``
of a stored state is exactly the image seen live and a state can be restored anywhere. Goals live
in object-position space (x, y, z per object). The arm's joints are not part of the state: the
arm is drawn by inverse kinematics from a fixed home posture to the cup position, and it never
touches the objects (its collisions are off; the suction cup is modelled as the rigid attachment
of the picked object under the cup).

The task is a fixed build order (the order of ``SHAPES``); the shaped distance is staged like the
paper's: with k objects already on their targets (in order), the distance is that of the current
sub-task plus ``STAGE_BONUS`` for each later object, and 0 when all are placed. The current
sub-task's distance is cup to object plus object to its target (+ ``WRONG_HOLD`` while another
object is in the cup), or, once the object is in the cup, its x-y distance to its target.
Success: every object within 0.02 of its target.

The UR5 model comes from the ``example-robot-data`` package (a wheel on PyPI); pybullet's own data
gives nothing else (the table is drawn in code).
"""

from __future__ import annotations

import os
import site
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet as pb
from gymnasium import spaces

from envs.base import HuGEEnv

WORKSPACE = 0.2  # actions map [-1, 1]^2 to [-WORKSPACE, WORKSPACE]^2
BOUND = 0.6  # observation bounds for x and y (objects knocked off the stack stay on the table)
# observation bounds for an object's height (its centre: on the table, in a stack, or in the cup);
# the networks scale inputs by the bounds, so loose ones blur stacks 5 cm apart into one
Z_LOW, Z_HIGH = -0.02, 0.3
HOVER_Z = 0.26  # height of the suction cup when the arm is over a point
LIFT_GAP = 0.01  # between the cup and a held object
ROBOT_BASE = (0.0, 0.55, 0.0)
STAGE_BONUS = 1.5  # more than any one sub-task's distance (at most ~1.2 m), so stages never overlap
WRONG_HOLD = 0.3  # holding an object other than the next one: it has to be put down first
SETTLE_STEPS = 60  # 0.25 s at 240 Hz after each place
CUP_LENGTH = 0.05


@dataclass(frozen=True)
class Shape:
    """One object: its kind (box, cylinder, prism, star), half extents, colour, start and target."""

    name: str
    kind: str
    half: tuple[float, float, float]  # half extents of its bounding box (x, y, z)
    rgba: tuple[float, float, float, float]
    start: tuple[float, float]
    target: tuple[float, float, float]  # centre of its bounding box when the structure is built


def ur5_urdf() -> tuple[str, str]:
    """(search path, URDF path) of the UR5 shipped by ``example-robot-data``."""
    for base in [*site.getsitepackages(), site.getusersitepackages()]:
        share = os.path.join(base, "cmeel.prefix", "share")
        urdf = os.path.join(share, "example-robot-data", "robots", "ur_description", "urdf", "ur5_robot.urdf")
        if os.path.exists(urdf):
            return share, urdf
    raise RuntimeError("the UR5 model was not found: install the package 'example-robot-data' "
                       "(pip install -e . installs it)")


def _prism_mesh(half) -> tuple[list, list]:
    """A triangular prism (a roof): triangle in the x-z plane, extruded along y."""
    hx, hy, hz = half
    tri = [(-hx, -hz), (hx, -hz), (0.0, hz)]
    vertices = [(x, y, z) for y in (-hy, hy) for x, z in tri]
    indices = [0, 2, 1, 3, 4, 5, 0, 1, 4, 0, 4, 3, 1, 2, 5, 1, 5, 4, 2, 0, 3, 2, 3, 5]
    return vertices, indices


def _star_mesh(half, points: int = 5, inner: float = 0.45) -> tuple[list, list]:
    """A flat five-pointed star, extruded along z."""
    hx, _, hz = half
    ring = []
    for i in range(2 * points):
        r = hx if i % 2 == 0 else hx * inner
        a = np.pi / 2 + i * np.pi / points
        ring.append((r * np.cos(a), r * np.sin(a)))
    n = len(ring)
    vertices = [(0.0, 0.0, -hz), (0.0, 0.0, hz)] + [(x, y, z) for z in (-hz, hz) for x, y in ring]
    indices = []
    for i in range(n):
        j = (i + 1) % n
        b0, b1, t0, t1 = 2 + i, 2 + j, 2 + n + i, 2 + n + j
        indices += [0, b1, b0, 1, t0, t1, b0, b1, t1, b0, t1, t0]
    return vertices, indices


class PickPlaceEnv(HuGEEnv):
    """The shared pick-and-place world; subclasses give the objects and their build order."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}
    SHAPES: tuple[Shape, ...] = ()
    SPOT: tuple[float, float] = (0.1, -0.05)

    def __init__(self, *, max_episode_steps: int = 10, image_size: int = 192, start_noise: float = 0.01,
                 pick_radius: float = 0.04, render_mode: str | None = None):
        self.max_episode_steps = int(max_episode_steps)
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.start_noise = float(start_noise)
        self.pick_radius = float(pick_radius)
        self.success_threshold = 0.02
        self.stuck_threshold = 0.05
        # the cup's x, y only record where the last action pointed; no step depends on them, so a
        # pick that finds nothing changes nothing else and the trainer treats it as standing still
        self.inert_state_dims = (0, 1)
        self.n = len(self.SHAPES)
        self.targets = np.array([s.target for s in self.SHAPES], np.float64)
        self._client = pb.connect(pb.DIRECT)
        self._build_world()

        state_low = np.concatenate([[-BOUND, -BOUND, 0.0], np.tile([-BOUND, -BOUND, Z_LOW, -1, -1, -1, -1], self.n)])
        state_high = np.concatenate([[BOUND, BOUND, 1.0], np.tile([BOUND, BOUND, Z_HIGH, 1, 1, 1, 1], self.n)])
        goal_low = np.tile([-BOUND, -BOUND, Z_LOW], self.n)
        goal_high = np.tile([BOUND, BOUND, Z_HIGH], self.n)
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(state_low.astype(np.float32), state_high.astype(np.float32), dtype=np.float32),
            "achieved_goal": spaces.Box(goal_low.astype(np.float32), goal_high.astype(np.float32), dtype=np.float32),
            "desired_goal": spaces.Box(goal_low.astype(np.float32), goal_high.astype(np.float32), dtype=np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._goal = self.targets.reshape(-1).astype(np.float32)
        self._t = 0
        self._state = self._initial_state(np.zeros((self.n, 2)))
        self._write(self._state)

    # ---- the world ----------------------------------------------------------------------------------
    def _call(self, fn, *args, **kwargs):
        return fn(*args, **kwargs, physicsClientId=self._client)

    def _build_world(self) -> None:
        share, urdf = ur5_urdf()
        self._call(pb.setAdditionalSearchPath, share)
        self._call(pb.setGravity, 0, 0, -9.81)
        # the same placement settles the same way whatever happened before (pair order, no warm start)
        self._call(pb.setPhysicsEngineParameter, deterministicOverlappingPairs=1, warmStartingFactor=0.0)
        table = self._call(pb.createCollisionShape, pb.GEOM_BOX, halfExtents=[BOUND, BOUND, 0.02])
        table_vis = self._call(pb.createVisualShape, pb.GEOM_BOX, halfExtents=[BOUND, BOUND, 0.02],
                               rgbaColor=[0.86, 0.80, 0.70, 1])
        self._call(pb.createMultiBody, 0, table, table_vis, [0, 0, -0.02])
        spot_vis = self._call(pb.createVisualShape, pb.GEOM_BOX, halfExtents=[0.04, 0.04, 0.0005],
                              rgbaColor=[0.97, 0.97, 0.95, 1])
        self._call(pb.createMultiBody, 0, -1, spot_vis, [*self.SPOT, 0.0005])
        self.robot = self._call(pb.loadURDF, urdf, ROBOT_BASE, self._call(pb.getQuaternionFromEuler, [0, 0, -np.pi / 2]),
                                useFixedBase=True)
        joints = [self._call(pb.getJointInfo, self.robot, j) for j in range(self._call(pb.getNumJoints, self.robot))]
        self._arm_joints = [j[0] for j in joints if j[2] != pb.JOINT_FIXED]
        self._ee_link = next(j[0] for j in joints if j[12] == b"ee_link")
        for link in range(-1, len(joints)):
            self._call(pb.setCollisionFilterGroupMask, self.robot, link, 0, 0)
        self._home = [0.0, -1.6, 1.6, -1.57, -1.57, 0.0]
        self._down = self._call(pb.getQuaternionFromEuler, [0, np.pi / 2, 0])
        cup_vis = self._call(pb.createVisualShape, pb.GEOM_CYLINDER, radius=0.018, length=CUP_LENGTH,
                             rgbaColor=[0.25, 0.25, 0.28, 1])
        self._cup = self._call(pb.createMultiBody, 0, -1, cup_vis, [0, 0, HOVER_Z + CUP_LENGTH / 2])
        self.bodies = [self._make_body(s) for s in self.SHAPES]
        self._view = self._call(pb.computeViewMatrix, [0.0, -0.40, 0.60], [0.0, 0.05, 0.04], [0, 0, 1])
        self._proj = self._call(pb.computeProjectionMatrixFOV, 46, 1.0, 0.05, 3.0)

    def _make_body(self, shape: Shape) -> int:
        if shape.kind == "box":
            col = self._call(pb.createCollisionShape, pb.GEOM_BOX, halfExtents=shape.half)
            vis = self._call(pb.createVisualShape, pb.GEOM_BOX, halfExtents=shape.half, rgbaColor=shape.rgba)
        elif shape.kind == "cylinder":
            col = self._call(pb.createCollisionShape, pb.GEOM_CYLINDER, radius=shape.half[0], height=2 * shape.half[2])
            vis = self._call(pb.createVisualShape, pb.GEOM_CYLINDER, radius=shape.half[0], length=2 * shape.half[2],
                             rgbaColor=shape.rgba)
        else:
            vertices, indices = (_prism_mesh if shape.kind == "prism" else _star_mesh)(shape.half)
            col = self._call(pb.createCollisionShape, pb.GEOM_MESH, vertices=vertices)  # its convex hull
            vis = self._call(pb.createVisualShape, pb.GEOM_MESH, vertices=vertices, indices=indices,
                             rgbaColor=shape.rgba)
        body = self._call(pb.createMultiBody, 0.1, col, vis, [*shape.start, shape.half[2]])
        self._call(pb.changeDynamics, body, -1, lateralFriction=0.8, rollingFriction=0.001, spinningFriction=0.001)
        return body

    # ---- Gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._state = self._initial_state(self.np_random.uniform(-self.start_noise, self.start_noise, (self.n, 2)))
        self._write(self._state)
        self._t = 0
        return self._obs(), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (2,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite point (x, y) in [-1, 1]^2, got {action!r}")
        point = np.clip(action, -1.0, 1.0) * WORKSPACE
        state = self._state.copy()
        held = self.held_index(state)
        state = self._pick(state, point) if held is None else self._place(state, held, point)
        self._state = state.astype(np.float32)
        self._write(self._state)
        self._t += 1
        reward = float(self.is_success(self._state, self._goal))
        return self._obs(), reward, False, self._t >= self.max_episode_steps, self._info()

    def render(self):
        return self.render_state(self._state)

    def close(self):
        if self._client is not None and pb.isConnected(self._client):
            pb.disconnect(self._client)
        self._client = None

    # ---- the HuGE extras ----------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        return self._state.copy()

    @property
    def goal(self) -> np.ndarray:
        return self._goal.copy()

    def positions(self, states: np.ndarray) -> np.ndarray:
        """(N, n, 3) object positions of states (N, state_dim)."""
        states = np.atleast_2d(np.asarray(states, np.float64))
        return states[:, 3:].reshape(len(states), self.n, 7)[:, :, :3]

    def achieved_goal(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states)
        flat = self.positions(states).reshape(len(np.atleast_2d(states)), -1).astype(np.float32)
        return flat[0] if states.ndim == 1 else flat

    def placed(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(N, n) bool: each object within the success threshold of its target."""
        targets = np.asarray(goal, np.float64).reshape(self.n, 3)
        return np.linalg.norm(self.positions(states) - targets, axis=2) < self.success_threshold

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The staged shaped distance: current sub-task's distance + a bonus per later object."""
        states = np.atleast_2d(np.asarray(states, np.float64))
        targets = np.asarray(goal, np.float64).reshape(self.n, 3)
        pos = self.positions(states)
        done = self.placed(states, goal)
        out = np.zeros(len(states))
        for i in range(len(states)):
            k = int(np.argmin(np.append(done[i], False)))  # objects placed in order before the first miss
            if k == self.n:
                continue
            held = self.held_index(states[i])
            if held == k:  # in the cup: only how far it is to carry counts (not the height it hangs at)
                stage = np.linalg.norm(pos[i, k, :2] - targets[k, :2])
            else:  # the cup still has to reach it (and put down whatever else it holds first)
                stage = (np.linalg.norm(states[i, 0:2] - pos[i, k, :2]) + np.linalg.norm(pos[i, k] - targets[k])
                         + (WRONG_HOLD if held is not None else 0.0))
            out[i] = stage + STAGE_BONUS * (self.n - k - 1)
        return out

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        return float(self.goal_distances(state, goal)[0])

    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        """Distance between two object configurations (the mean object displacement)."""
        a = np.asarray(achieved, np.float64).reshape(self.n, 3)
        return float(np.linalg.norm(a - np.asarray(goal, np.float64).reshape(self.n, 3), axis=1).mean())

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """A full state showing a goal: the objects upright at the goal positions, the cup over the spot."""
        pos = np.asarray(goal, np.float64).reshape(self.n, 3)
        objects = np.concatenate([pos, np.tile([0.0, 0.0, 0.0, 1.0], (self.n, 1))], axis=1)
        return np.concatenate([[self.SPOT[0], self.SPOT[1] + 0.12, 0.0], objects.reshape(-1)]).astype(np.float32)

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        return bool(self.placed(state, goal).all())

    def held_index(self, state: np.ndarray) -> int | None:
        """The held object (the one hanging under the cup), or None."""
        state = np.asarray(state, np.float64)
        if state[2] < 0.5:
            return None
        return int(np.argmax(self.positions(state)[0, :, 2]))

    def expert_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return scripted_action(self, obs["observation"], obs["desired_goal"])

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """RGB image (image_size square) of any stored state; the live env is not disturbed."""
        try:
            self._write(np.asarray(state, np.float32))
            self._pose_arm(np.asarray(state, np.float64)[0:2])
            _, _, rgb, _, _ = self._call(pb.getCameraImage, self.image_size, self.image_size, self._view, self._proj,
                                         renderer=pb.ER_TINY_RENDERER, shadow=0,
                                         lightDirection=[0.4, -0.6, 1.0])
            return np.asarray(rgb, np.uint8).reshape(self.image_size, self.image_size, 4)[:, :, :3].copy()
        finally:
            self._write(self._state)

    # ---- internals ----------------------------------------------------------------------------------
    def _initial_state(self, noise: np.ndarray) -> np.ndarray:
        objects = [[s.start[0] + dx, s.start[1] + dy, s.half[2], 0, 0, 0, 1]
                   for s, (dx, dy) in zip(self.SHAPES, noise, strict=True)]
        return np.concatenate([[0.0, 0.12, 0.0], np.asarray(objects).reshape(-1)]).astype(np.float32)

    def _write(self, state: np.ndarray) -> None:
        """Set every object's pose from a state (and zero its velocity)."""
        objects = np.asarray(state, np.float64)[3:].reshape(self.n, 7)
        for body, o in zip(self.bodies, objects, strict=True):
            self._call(pb.resetBasePositionAndOrientation, body, o[:3].tolist(), o[3:].tolist())
            self._call(pb.resetBaseVelocity, body, [0, 0, 0], [0, 0, 0])
        self._call(pb.resetBasePositionAndOrientation, self._cup,
                   [float(state[0]), float(state[1]), HOVER_Z + CUP_LENGTH / 2], [0, 0, 0, 1])

    def _pose_arm(self, cup_xy: np.ndarray) -> None:
        """The arm's joints by inverse kinematics from the home posture, flange above the cup."""
        for j, q in zip(self._arm_joints, self._home, strict=True):
            self._call(pb.resetJointState, self.robot, j, q)
        target = [float(cup_xy[0]), float(cup_xy[1]), HOVER_Z + CUP_LENGTH]
        q = self._call(pb.calculateInverseKinematics, self.robot, self._ee_link, target, self._down,
                       restPoses=self._home, maxNumIterations=100, residualThreshold=1e-4)
        for j, v in zip(self._arm_joints, q, strict=True):
            self._call(pb.resetJointState, self.robot, j, v)

    def _pick(self, state: np.ndarray, point: np.ndarray) -> np.ndarray:
        state[0:2] = point
        pos = self.positions(state)[0]
        near = np.linalg.norm(pos[:, :2] - point, axis=1) < self.pick_radius
        if near.any():
            i = int(np.flatnonzero(near)[np.argmax(pos[near, 2])])  # the topmost one there
            half_z = self.SHAPES[i].half[2]
            base = 3 + 7 * i
            state[base:base + 7] = [point[0], point[1], HOVER_Z - LIFT_GAP - half_z, 0, 0, 0, 1]
            state[2] = 1.0
        return state

    def _place(self, state: np.ndarray, held: int, point: np.ndarray) -> np.ndarray:
        """Lower the held object onto whatever is under ``point``, let go, and let it settle."""
        state[0:2] = point
        state[2] = 0.0
        shape = self.SHAPES[held]
        support = 0.0
        for i, body in enumerate(self.bodies):
            if i == held:
                continue
            (lo, hi) = self._call(pb.getAABB, body)
            overlap_x = abs(point[0] - (lo[0] + hi[0]) / 2) < shape.half[0] + (hi[0] - lo[0]) / 2
            overlap_y = abs(point[1] - (lo[1] + hi[1]) / 2) < shape.half[1] + (hi[1] - lo[1]) / 2
            if overlap_x and overlap_y:
                support = max(support, hi[2])
        base = 3 + 7 * held
        state[base:base + 7] = [point[0], point[1], support + shape.half[2] + 0.002, 0, 0, 0, 1]
        self._write(state)
        for _ in range(SETTLE_STEPS):
            self._call(pb.stepSimulation)
        for i, body in enumerate(self.bodies):
            p, q = self._call(pb.getBasePositionAndOrientation, body)
            state[3 + 7 * i:3 + 7 * i + 7] = [*p, *q]
        return state

    def _obs(self) -> dict[str, np.ndarray]:
        state = self.state
        return {"observation": state, "achieved_goal": self.achieved_goal(state), "desired_goal": self.goal}

    def _info(self) -> dict[str, Any]:
        return {"distance": self.goal_distance(self._state, self._goal),
                "is_success": self.is_success(self._state, self._goal)}


def scripted_action(env: PickPlaceEnv, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """A scripted expert: pick the next object of the build order and put it on its target;
    a wrong object in the cup is first put down on a free spot (one clear of every other object)."""
    state = np.asarray(state, np.float64)
    targets = np.asarray(goal, np.float64).reshape(env.n, 3)
    done = env.placed(state, goal)[0]
    k = int(np.argmin(np.append(done, False)))
    held = env.held_index(state)
    if held == k:
        point = targets[k, :2]
    elif held is not None:  # a wrong object in the cup: put it down where nothing else is
        point = _free_spot(env, state, targets)
    elif k == env.n:
        point = state[0:2]
    else:
        point = env.positions(state)[0, k, :2]
    return (np.clip(point / WORKSPACE, -1, 1)).astype(np.float32)


DUMP_SPOTS = np.array([[-0.15, 0.15], [-0.15, -0.15], [0.15, 0.15], [0.0, -0.17], [-0.17, 0.0], [0.17, -0.17]])


def _free_spot(env: PickPlaceEnv, state: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The first spot on the table clear of every object not in the cup and of the build spot."""
    pos = env.positions(state)[0]
    held = env.held_index(state)
    others = np.array([p[:2] for i, p in enumerate(pos) if i != held] + [targets[0, :2]])
    for spot in DUMP_SPOTS:
        if np.linalg.norm(others - spot, axis=1).min() > 2 * env.pick_radius:
            return spot
    return DUMP_SPOTS[0]


RED, GREEN, BLUE = (0.85, 0.15, 0.15, 1), (0.15, 0.70, 0.25, 1), (0.15, 0.35, 0.90, 1)


class BlockStackingEnv(PickPlaceEnv):
    """Stack red, green, blue (5 cm cubes) at the green spot."""

    SPOT = (0.1, -0.05)
    SHAPES = (
        Shape("red", "box", (0.025, 0.025, 0.025), RED, (-0.12, -0.12), (0.1, -0.05, 0.025)),
        Shape("green", "box", (0.025, 0.025, 0.025), GREEN, (-0.12, 0.04), (0.1, -0.05, 0.075)),
        Shape("blue", "box", (0.025, 0.025, 0.025), BLUE, (0.02, 0.13), (0.1, -0.05, 0.125)),
    )


class BanduEnv(PickPlaceEnv):
    """Build a small castle tower at the spot: a block, a cylinder on it, a star on that, a roof on top."""

    SPOT = (0.1, -0.05)
    SHAPES = (
        Shape("block", "box", (0.03, 0.03, 0.02), (0.85, 0.55, 0.15, 1), (-0.13, -0.12), (0.1, -0.05, 0.02)),
        Shape("cylinder", "cylinder", (0.025, 0.025, 0.03), (0.15, 0.35, 0.90, 1), (-0.13, 0.04),
              (0.1, -0.05, 0.07)),
        Shape("star", "star", (0.035, 0.035, 0.01), (0.95, 0.80, 0.10, 1), (0.02, 0.13), (0.1, -0.05, 0.11)),
        Shape("roof", "prism", (0.03, 0.03, 0.02), (0.80, 0.15, 0.15, 1), (0.14, 0.12), (0.1, -0.05, 0.14)),
    )
