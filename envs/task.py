"""A user's own task: ``--env MODULE:ATTR`` (an env class or factory) or ``--env gym:ID`` (any
id in Gymnasium's registry, Gymnasium-Robotics' included), checked against the contract before
anything starts and adapted to the HuGE env contract (``envs.base``).

A task is a ``gymnasium.Env`` whose observations are dicts of ``observation``, ``achieved_goal``
and ``desired_goal`` (Box spaces). What it has of the contract is used; ``OutsideTask`` gives
the rest (the distance between achieved and desired goal; success below ``success_threshold``,
else from the env's ``compute_reward``; a horizon from its registration; finite input scales
where its spaces give none). Gymnasium-Robotics' Fetch and PointMaze envs get their own adapters
(``envs.robotics``): pictures of stored states, the maze's shortest-path distance.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import sys
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

from envs.base import CONTRACT, HuGEEnvLike
from envs.wrapped import GOAL_KEYS, TaskError, WrappedGoalEnv

FORMS = "a shipped name (huge envs), MODULE:ATTR (an env class or factory) or gym:ID (a Gymnasium id)"
_IMPORT_PATH = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")
PROBE_STEPS = 2000  # random steps that give a scale to inputs whose space has none


def is_outside(name: str) -> bool:
    """Whether ``name`` names a user's task (MODULE:ATTR or gym:ID) rather than a shipped env."""
    return name.startswith("gym:") or bool(_IMPORT_PATH.fullmatch(name))


def parse_env_kwargs(text: str | None) -> dict[str, Any]:
    """``--env-kwargs``: a JSON object (empty, or ``null``: no arguments)."""
    if not text or text.strip() == "null":
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TaskError(f"--env-kwargs must be a JSON object such as '{{\"size\": 5}}'; {exc.msg} at "
                        f"character {exc.pos} of {text!r}") from None
    if not isinstance(value, dict):
        raise TaskError(f"--env-kwargs must be a JSON object (keyword arguments), got {type(value).__name__}: {text!r}")
    return value


# Trainer defaults for the Gymnasium-Robotics tasks the adapters know (by id prefix); any other
# task trains with TrainConfig's own, overridden with --set or a YAML config as usual.
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    # 50-step episodes: a few random steps after the policy's, pairs from the newest trajectories
    "gym:Fetch": {"explore_steps": 5, "label_last_steps": 10, "label_last_trajectories": 50, "eval_every": 20,
                  "policy_updates_per_episode": 25},
    # 300-step episodes through a U-shaped corridor: longer random exploration, as the shipped maze
    "gym:PointMaze": {"explore_steps": 40, "label_last_steps": 50, "label_last_trajectories": 20,
                      "policy_updates_per_episode": 100, "eval_every": 25, "eval_episodes": 5},
}


def task_defaults(name: str) -> dict[str, Any]:
    """The trainer defaults of a user's task (see TASK_DEFAULTS)."""
    return next((dict(v) for prefix, v in TASK_DEFAULTS.items() if name.startswith(prefix)), {})


def load_task(name: str, kwargs: dict[str, Any] | None = None) -> HuGEEnvLike:
    """Construct the task ``name`` with ``kwargs`` and return it under the HuGE env contract."""
    kwargs = dict(kwargs or {})
    if name.startswith("gym:"):
        env = _from_registry(name.removeprefix("gym:"), kwargs)
    elif _IMPORT_PATH.fullmatch(name):
        env = _from_import_path(name, kwargs)
    else:
        raise TaskError(f"--env {name!r} is not {FORMS}")
    return adapt(env, name)


def _from_registry(env_id: str, kwargs: dict[str, Any]) -> gym.Env:
    if env_id not in gym.registry:
        try:  # Gymnasium-Robotics registers its ids when imported (and warns about envs not used here)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
        except ImportError:
            pass
    if env_id not in gym.registry:
        close = [i for i in gym.registry if env_id.lower().split("-")[0] in i.lower()][:5]
        hint = f" (did you mean {', '.join('gym:' + c for c in close)}?)" if close else ""
        raise TaskError(f"gym:{env_id} is not in Gymnasium's registry{hint}; import the module that registers "
                        "it with --env MODULE:ATTR instead, or check the id's spelling and version")
    try:
        return gym.make(env_id, disable_env_checker=True, **kwargs)
    except TypeError as exc:
        raise TaskError(f"gym:{env_id} does not take these --env-kwargs: {exc}") from None


def _from_import_path(name: str, kwargs: dict[str, Any]) -> gym.Env:
    module_name, attr = name.split(":", 1)
    if os.getcwd() not in sys.path and "" not in sys.path:  # as `python -m` would: the folder it runs in
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise TaskError(f"--env {name}: module {module_name!r} does not import ({exc}); is it on PYTHONPATH "
                        "(run from the folder that holds it) or installed?") from None
    target: Any = module
    for part in attr.split("."):
        if not hasattr(target, part):
            found = [n for n in dir(module) if not n.startswith("_") and isinstance(getattr(module, n), type)
                     and issubclass(getattr(module, n), gym.Env)]
            hint = f"; its env classes: {', '.join(found)}" if found else ""
            raise TaskError(f"--env {name}: module {module_name!r} has no attribute {attr!r}{hint}")
        target = getattr(target, part)
    if isinstance(target, gym.Env):
        raise TaskError(f"--env {name} is an env instance; name its class or a factory function instead, so "
                        "that each rollout worker can make its own")
    if not callable(target):
        raise TaskError(f"--env {name} is not an env class or a factory returning one (found {type(target).__name__})")
    try:
        env = target(**kwargs)
    except TypeError as exc:
        raise TaskError(f"--env {name} could not be constructed with --env-kwargs {json.dumps(kwargs)}: {exc}") from None
    if not isinstance(env, gym.Env):
        raise TaskError(f"--env {name} returned a {type(env).__name__}, not a gymnasium.Env")
    return env


def _goal_spaces(env: gym.Env, name: str) -> gym.spaces.Dict:
    space = env.observation_space
    if not isinstance(space, gym.spaces.Dict) or any(k not in space.spaces for k in GOAL_KEYS):
        found = list(space.spaces) if isinstance(space, gym.spaces.Dict) else type(space).__name__
        raise TaskError(f"--env {name}: observations must be a Dict of {', '.join(GOAL_KEYS)} (a goal-conditioned "
                        f"task, as Gymnasium-Robotics' GoalEnv), found {found}")
    for key in GOAL_KEYS:
        sub = space.spaces[key]
        if not isinstance(sub, gym.spaces.Box) or len(sub.shape) != 1:
            raise TaskError(f"--env {name}: observation[{key!r}] must be a 1-d Box, found {sub}")
    if space["achieved_goal"].shape != space["desired_goal"].shape:
        raise TaskError(f"--env {name}: achieved_goal {space['achieved_goal'].shape} and desired_goal "
                        f"{space['desired_goal'].shape} must have the same shape")
    action = env.action_space
    if not (isinstance(action, gym.spaces.Discrete) or (isinstance(action, gym.spaces.Box) and len(action.shape) == 1)):
        raise TaskError(f"--env {name}: the trainer needs a Discrete or a 1-d Box action space, found {action}")
    if isinstance(action, gym.spaces.Box) and not (np.all(np.isfinite(action.low)) and np.all(np.isfinite(action.high))):
        raise TaskError(f"--env {name}: a Box action space needs finite bounds (the policy squashes its actions into "
                        f"them), found {action}")
    return space


def adapt(env: gym.Env, name: str) -> HuGEEnvLike:
    """The task under the HuGE contract: the env itself when it has every member and finite spaces,
    a Gymnasium-Robotics adapter for Fetch and PointMaze, else ``OutsideTask`` around it."""
    inner = env.unwrapped
    _goal_spaces(inner, name)
    from envs import robotics

    special = robotics.adapter_for(inner, env)
    if special is not None:
        return special
    finite = all(np.all(np.isfinite(inner.observation_space[k].low)) and np.all(np.isfinite(inner.observation_space[k].high))
                 for k in GOAL_KEYS)
    if finite and all(hasattr(inner, member) for member in CONTRACT):
        return inner  # type: ignore[return-value]
    return OutsideTask(env, name)


def probe_bounds(env: gym.Env, steps: int = PROBE_STEPS, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per key of the observation dict: [low, high] seen over ``steps`` random-action steps (episodes
    reset at the env's horizon or its end), widened by half the range seen on each side (and at
    least 1e-3): a scale for inputs whose space gives none."""
    seen: dict[str, list[np.ndarray]] = {k: [] for k in GOAL_KEYS}
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    horizon = getattr(getattr(env, "spec", None), "max_episode_steps", None) or 100
    t = 0
    for _ in range(steps):
        for k in GOAL_KEYS:
            seen[k].append(np.asarray(obs[k], np.float64))
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        t += 1
        if terminated or truncated or t >= horizon:
            obs, _ = env.reset()
            t = 0
    out = {}
    for k, values in seen.items():
        stacked = np.stack(values + [np.asarray(obs[k], np.float64)])
        low, high = stacked.min(axis=0), stacked.max(axis=0)
        margin = np.maximum((high - low) / 2, 1e-3)
        out[k] = (low - margin, high + margin)
    return out


def finite_space(space: gym.spaces.Box, probed: tuple[np.ndarray, np.ndarray]) -> gym.spaces.Box:
    """``space`` with its infinite bounds replaced by the probed ones."""
    low = np.where(np.isfinite(space.low), space.low, probed[0]).astype(np.float32)
    high = np.where(np.isfinite(space.high), space.high, probed[1]).astype(np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


class OutsideTask(WrappedGoalEnv):
    """A user's Gymnasium goal env under the HuGE contract: the env's own members where it has them
    (``render_state``, ``goal_distance``, ``is_success``, ``success_threshold``, ...), defaults for
    the others:

    - ``goal_distance``: the Euclidean distance between the state's achieved goal and the goal;
    - ``is_success``: that distance below ``success_threshold`` (the env's ``success_threshold`` or
      ``distance_threshold``); with neither, the env's ``compute_reward`` at least what it gives at
      the goal itself (a sparse reward's success), else a twentieth of the goal space's span;
    - ``achieved_goal``: the env's, else the state carries it: a state is then the observation with
      the achieved goal after it;
    - the horizon: the env's ``max_episode_steps``, else its registration's, else 100;
    - observation bounds that are infinite get the scale seen over random steps (``probe_bounds``).

    Steps go to the unwrapped env (the trainer keeps its own horizon)."""

    def __init__(self, env: gym.Env, name: str):
        self.name = name
        self.env = env.unwrapped
        self.spec_env = env
        space = _goal_spaces(self.env, name)
        self.carries_achieved = not self._has("achieved_goal")
        bounds = self._bounds(space)
        obs_space = bounds["observation"]
        if self.carries_achieved:
            ag = bounds["achieved_goal"]
            obs_space = gym.spaces.Box(np.concatenate([obs_space.low, ag.low]), np.concatenate([obs_space.high, ag.high]),
                                       dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"observation": obs_space, "achieved_goal": bounds["achieved_goal"],
                                                  "desired_goal": bounds["desired_goal"]})
        self.action_space = self.env.action_space
        self.goal_dim = space["desired_goal"].shape[0]
        registered = getattr(getattr(env, "spec", None), "max_episode_steps", None)
        self.max_episode_steps = int(getattr(self.env, "max_episode_steps", None) or registered or 100)
        span = float(np.mean(bounds["desired_goal"].high - bounds["desired_goal"].low))
        self._threshold = getattr(self.env, "success_threshold", None) or getattr(self.env, "distance_threshold", None)
        self.success_threshold = float(self._threshold or span / 20)
        state_span = float(np.mean(obs_space.high - obs_space.low))
        self.stuck_threshold = float(getattr(self.env, "stuck_threshold", None) or state_span / 1000)
        self.inert_state_dims = tuple(getattr(self.env, "inert_state_dims", ()))
        self._start: np.ndarray | None = None
        if not self._has("goal_state") and obs_space.shape != space["desired_goal"].shape:
            # the goal's picture shows the start (reset now, before training seeds the env)
            self._start = self._obs(self.env.reset(seed=0)[0])["observation"]

    def _has(self, method: str) -> bool:
        """Whether the env has this contract method (an attribute of that name that is a value, as
        ``self.achieved_goal = ...`` often is, does not count)."""
        return callable(getattr(self.env, method, None))

    def _bounds(self, space: gym.spaces.Dict) -> dict[str, gym.spaces.Box]:
        infinite = any(not (np.all(np.isfinite(space[k].low)) and np.all(np.isfinite(space[k].high))) for k in GOAL_KEYS)
        probed = probe_bounds(self.env) if infinite else {}
        return {k: finite_space(space[k], probed[k]) if infinite else
                gym.spaces.Box(space[k].low.astype(np.float32), space[k].high.astype(np.float32), dtype=np.float32)
                for k in GOAL_KEYS}

    # ---- Gymnasium (WrappedGoalEnv steps the env) ---------------------------------------------
    def _obs(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        state = np.asarray(obs["observation"], np.float32)
        if self.carries_achieved:
            state = np.concatenate([state, np.asarray(obs["achieved_goal"], np.float32)])
        return {"observation": state, "achieved_goal": np.asarray(obs["achieved_goal"], np.float32),
                "desired_goal": np.asarray(obs["desired_goal"], np.float32)}

    # ---- the HuGE contract ----------------------------------------------------------------------
    def _own(self, state: np.ndarray) -> np.ndarray:
        """The env's own observation part of a state."""
        return state[..., :-self.goal_dim] if self.carries_achieved else state

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        if not self._has("render_state"):
            raise TaskError(_no_pictures(self.name))
        return self.env.render_state(self._own(np.asarray(state)), goal)

    def achieved_goal(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states)
        if self.carries_achieved:
            return states[..., -self.goal_dim:]
        return np.asarray(self.env.achieved_goal(states), np.float32)

    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        if self._has("goal_distance"):
            return float(self.env.goal_distance(self._own(np.asarray(state)), goal))
        return float(np.linalg.norm(self.achieved_goal(state) - goal))

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        if self._has("goal_distances"):
            return np.asarray(self.env.goal_distances(self._own(np.asarray(states)), goal), np.float64)
        if self._has("goal_distance"):
            return super().goal_distances(states, goal)
        return np.linalg.norm(self.achieved_goal(np.atleast_2d(states)) - goal, axis=-1).astype(np.float64)

    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        if self._has("achieved_distance"):
            return float(self.env.achieved_distance(achieved, goal))
        return float(np.linalg.norm(np.asarray(achieved) - goal))

    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        if self._has("is_success"):
            return bool(self.env.is_success(self._own(np.asarray(state)), goal))
        close = self.goal_distance(state, goal) < self.success_threshold
        if self._threshold is None and self._has("compute_reward"):  # a sparse reward's success, or close
            achieved = self.achieved_goal(state)
            return close or bool(self.env.compute_reward(achieved, goal, {}) >= self.env.compute_reward(goal, goal, {}))
        return close

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """The env's ``goal_state``; else the goal itself where states are goals; else the state of
        a reset (the goal's picture is then the start, with the goal drawn)."""
        if self._has("goal_state"):
            own = np.asarray(self.env.goal_state(goal), np.float32)
            return np.concatenate([own, np.asarray(goal, np.float32)]) if self.carries_achieved else own
        if self.observation_space["observation"].shape == np.shape(goal):
            return super().goal_state(goal)
        assert self._start is not None  # (kept at construction)
        return self._start.copy()

    def reached(self, achieved: np.ndarray, target: np.ndarray, threshold: float) -> bool:
        if self._has("reached"):
            return bool(self.env.reached(achieved, target, threshold))
        return super().reached(achieved, target, threshold)

    def expert_action(self, obs: dict[str, np.ndarray]) -> Any:
        return self.env.expert_action(obs) if self._has("expert_action") else None


def check_renders(env: HuGEEnvLike, name: str) -> None:
    """Crowd feedback shows people pictures: a task without ``render_state`` is refused before
    anything starts."""
    inner = env.env if isinstance(env, OutsideTask) else env
    if not callable(getattr(inner, "render_state", None)):
        raise TaskError(_no_pictures(name))


def _no_pictures(name: str) -> str:
    return (f"--env {name} has no render_state(state, goal), which crowd feedback needs to show people its states; "
            "add it (see docs/own-task.md), or train with --feedback oracle or replay:FILE, which need no pictures")


def signature(name: str) -> str:
    """A URL-safe slug of a task's name, for default experiment and run names."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")[:48] or "task"

