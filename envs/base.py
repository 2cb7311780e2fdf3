"""The env contract: what the HuGE trainer and the query renderer use beyond Gymnasium's API.

``HuGEEnv`` is the base class of every env this project ships. It names each method and attribute
the trainer calls, says what it means, and gives the optional ones their defaults. ``HuGEEnvLike``
is the same contract as a structural type, so that an env which does not derive from the class
can be used when it has every member; ``unwrap_huge_env`` is the one place that checks it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol, SupportsFloat, cast

import gymnasium as gym
import numpy as np


class HuGEEnv(gym.Env, ABC):
    """A goal-conditioned Gymnasium env that the HuGE trainer can run and render queries of.

    Observations are dicts ``{"observation", "achieved_goal", "desired_goal"}``. Below, a *state*
    is an ``observation`` vector (state_dim,) and a *goal* a ``desired_goal`` vector (goal_dim,).
    The trainer stores states and uses them later (relabelling, breadcrumbs, queries, plots), so
    every method takes its states and goals as arguments and leaves the live episode as it was.

    Attributes each env sets:

    - ``max_episode_steps`` (int): the episode's horizon; the trainer's ``horizon`` when its config
      gives none.
    - ``success_threshold`` (float): the distance that counts as "at the goal". The trainer passes it
      to ``reached`` as the reach threshold (exploration and evaluation episodes), calls a run
      solved when its mean final ``goal_distance`` is at most this, and draws it on the plots.
    - ``stuck_threshold`` (float): two states closer than this (Euclidean, whole state) count as
      not moving for the explorer's stuck test (``TrainConfig.stuck_threshold`` overrides it); twice
      it is the cell size of the visit counts of mode uniform.
    - ``inert_state_dims`` (tuple of state indices; default ``()``): dimensions that only record
      something no step depends on (the block tasks' cup x, y: where the last action pointed). A
      transition that changes nothing else counts as standing still and is never trained on.
    - ``reported_distance_offset`` (float; default 0): what the paper's own distance adds to
      ``goal_distance`` where ours is shifted so that the goal sits at 0 (the pusher's reach floor).
      Evaluation reports ``goal_distance + reported_distance_offset`` beside the paper's figures.
      Optional for envs that do not derive from this class (read with a default of 0).
    - ``solved_distance`` (float or None; default None): the mean final distance a solved run may
      have, where the env's distance does not fall to 0 at the goal (the kitchen's, as the
      reference defines it); None takes ``success_threshold``. Optional, as the offset.

    Methods: ``render_state``, ``achieved_goal``, ``goal_distance``, ``achieved_distance`` and
    ``is_success`` are required; ``goal_distances``, ``goal_state``, ``reached`` and
    ``expert_action`` have defaults.
    """

    max_episode_steps: int
    success_threshold: float
    stuck_threshold: float
    inert_state_dims: tuple[int, ...] = ()
    reported_distance_offset: float = 0.0
    solved_distance: float | None = None

    @abstractmethod
    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """An RGB image (H, W, 3) uint8 of any stored state, with ``goal`` drawn where it is given.
        Queries are rendered from buffer states, not from the live episode."""

    @abstractmethod
    def achieved_goal(self, states: np.ndarray) -> np.ndarray:
        """The goal-space part of states (..., state_dim) -> (..., goal_dim): what each state achieves.
        Breadcrumbs and hindsight goals are made with it."""

    @abstractmethod
    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float:
        """The task's shaped distance from a state to a goal (the paper's, appendix C; 0 at the goal).
        Used by the synthetic oracle, mode oracle, evaluation and the plots; never by HuGE's own
        choices, which come from the learned goal selector."""

    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``goal_distance`` of each of states (N, state_dim) to one goal -> (N,).
        Default: one ``goal_distance`` call per state; envs override it with a vectorised one."""
        return np.array([self.goal_distance(state, goal) for state in np.atleast_2d(states)], np.float64)

    @abstractmethod
    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        """A distance between two goal-space points, e.g. a breadcrumb and the task's goal (the
        metric ``explore/breadcrumb_distance``)."""

    @abstractmethod
    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        """Whether a state solves the task for ``goal`` (evaluation's success rate)."""

    def goal_state(self, goal: np.ndarray) -> np.ndarray:
        """A state (state_dim,) that shows ``goal`` achieved: rendered as the goal image of each query.
        Default: the goal itself, for envs whose goal space is their state space."""
        return np.asarray(goal, np.float32)

    def reached(self, achieved: np.ndarray, target: np.ndarray, threshold: float) -> bool:
        """The agent's stop rule: whether an achieved goal is at ``target`` (a breadcrumb or the task's
        goal, in goal space). Exploration's policy phase and evaluation episodes end when it holds;
        the trainer passes ``success_threshold`` as ``threshold``.
        Default: the Euclidean distance in goal space is below ``threshold``."""
        return bool(np.linalg.norm(achieved - target) < threshold)

    def expert_action(self, obs: dict[str, np.ndarray]) -> Any:
        """A scripted expert's action for an observation, or None when the env has no expert (the
        default). ``huge queries seed`` mixes it with random actions so that objects move."""
        return None


class HuGEEnvLike(Protocol):
    """``HuGEEnv``'s contract as a structural type, for envs that have its members without deriving
    from it (the optional ones included: only the base class gives defaults). Each member means what
    ``HuGEEnv`` says."""

    max_episode_steps: int
    success_threshold: float
    stuck_threshold: float
    inert_state_dims: tuple[int, ...]

    @property
    def observation_space(self) -> gym.spaces.Space: ...
    @property
    def action_space(self) -> gym.spaces.Space: ...
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]: ...
    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]: ...
    def close(self) -> None: ...
    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray: ...
    def achieved_goal(self, states: np.ndarray) -> np.ndarray: ...
    def goal_distance(self, state: np.ndarray, goal: np.ndarray) -> float: ...
    def goal_distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray: ...
    def achieved_distance(self, achieved: np.ndarray, goal: np.ndarray) -> float: ...
    def is_success(self, state: np.ndarray, goal: np.ndarray) -> bool: ...
    def goal_state(self, goal: np.ndarray) -> np.ndarray: ...
    def reached(self, achieved: np.ndarray, target: np.ndarray, threshold: float) -> bool: ...
    def expert_action(self, obs: dict[str, np.ndarray]) -> Any: ...


CONTRACT = tuple(name for name in (*HuGEEnvLike.__annotations__, *vars(HuGEEnvLike)) if not name.startswith("_"))
"""The names of the contract's members, in the order HuGEEnvLike lists them."""


def unwrap_huge_env(env: gym.Env) -> HuGEEnvLike:
    """The env under any Gymnasium wrappers (``env.unwrapped``), once checked against the contract."""
    inner = env.unwrapped
    missing = [name for name in CONTRACT if not hasattr(inner, name)]
    if missing:
        kind = f"{type(inner).__module__}.{type(inner).__qualname__}"
        raise TypeError(f"{kind} does not implement the HuGE env contract: it lacks {', '.join(missing)}. "
                        "The trainer needs a Gymnasium env with every member of envs.base.HuGEEnv: derive the "
                        "env from HuGEEnv (its docstrings say what each member means, and it gives the optional "
                        "ones defaults), or add the missing members")
    return cast(HuGEEnvLike, inner)
