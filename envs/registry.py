"""The environments this project ships: Gymnasium ids, named layouts, and per-env HuGE defaults.

The HuGE hyper-parameters that depend on the task (horizon, exploration length, label schedule)
live here, next to the env, so the trainer's config has one place to take them from. An entry
holds only what differs from ``trainer.config.TrainConfig``'s own defaults.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from envs.base import HuGEEnvLike, unwrap_huge_env
from envs.layout import LayoutError, load_named_layout
from envs.nav2d import Nav2DEnv


@dataclass(frozen=True)
class EnvSpec:
    """How the CLI name of an env maps to a Gymnasium id, and its trainer defaults."""

    name: str
    gym_id: str
    description: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    train_defaults: dict[str, Any] = field(default_factory=dict)
    scaled_defaults: Callable[[dict[str, Any]], dict[str, Any]] | None = None
    """Defaults that depend on the run's own settings (a user's map): given the config fields set
    so far, returns fields to use where neither train_defaults nor the user set them."""

    def defaults_for(self, overrides: dict[str, Any]) -> dict[str, Any]:
        """What scaled_defaults derives from the user's settings, with train_defaults over it."""
        scaled = self.scaled_defaults(overrides) if self.scaled_defaults else {}
        return {**scaled, **self.train_defaults}


# Named 2-D layouts: the map is data (envs/layouts/*.txt), these are its units.
FOUR_ROOMS_KWARGS = {"cell_size": 0.05, "step_size": 0.05, "success_threshold": 0.05, "max_episode_steps": 70,
                     "start_noise": 0.0}
MAZE_KWARGS = {"cell_size": 1.0, "step_size": 0.25, "success_threshold": 0.5, "max_episode_steps": 250}

EXPLORE_SHARE_OF_HORIZON = 0.2
"""A user's map explores at random for this share of its episode: FourRooms explores 15 of its 70
steps, the maze 40 of its 250. A map's horizon grows with its shortest path (``envs.nav2d``), so a
fixed 15 steps were too few to move the frontier along a long corridor (a corridor map of 385-step
episodes had not reached its goal at 300k env steps; with 77 it passed at 160k: journal)."""


POLICY_UPDATES_PER_STEP = 0.35
"""A user's map makes this many GCSL updates per env step of an episode (horizon plus exploration),
GCSL's own unit (its ``policy_updates_per_step``): the maze makes 100 per 250 + 40 steps. A fixed 50
per episode were 0.09 per step on a spiral map of 448-step episodes, where the sampled policy fell
behind its own frontier (journal, 2026-12-18)."""


def nav2d_map_defaults(settings: dict[str, Any]) -> dict[str, Any]:
    """env nav2d: random exploration and GCSL updates scaled to the map's horizon (the run's
    ``horizon`` if set, else the map's own episode length)."""
    layout = settings.get("layout")
    if layout is None:
        return {}  # (make_env says that nav2d needs a map)
    # (None means "not set", as in TrainConfig.for_env; the map's own horizon comes from the env,
    # the one place its rule lives)
    horizon = settings.get("horizon") or Nav2DEnv(
        layout, **{**(settings.get("env_kwargs") or {}), "render_mode": None}).max_episode_steps
    explore = settings.get("explore_steps")
    if explore is None:
        explore = max(1, round(EXPLORE_SHARE_OF_HORIZON * horizon))
    return {"explore_steps": explore,
            "policy_updates_per_episode": max(1, round(POLICY_UPDATES_PER_STEP * (horizon + explore)))}


GREEDY_RETURN: dict[str, Any] = {"return_greedy_prob": 1.0}
"""The 2-D maps (FourRooms, the Maze, a user's map) go to the breadcrumb with the greedy actor's
actions, as the reference's 2-D mazes do. A sampled way strays over a long route: on the Maze and
the spiral it reached the breadcrumb in 24-54% of episodes, the greedy one in 90-98%, and the Maze
and the spiral then met the stability target; FourRooms was solved in 5,432 env steps and 120
labels against 13,605 and 280 (journal, 2026-12-25). Everywhere else the default samples
(``TrainConfig.return_greedy_prob``): the greedy way was worse on each other kind of task it was
probed on. On Bandu and the Pusher the greedy policy's action often moves nothing (stuck in
30-59% of the episodes against 9-27% sampled) and the evaluations lag the sampled runs' at the
same env steps (Bandu 4.81 / 3.30 against 3.86 / 2.02 at 18k, the Pusher 0.70 / 0.55 against
0.39 / 0.31 at 200-230k; journal, session 34); on FetchReach (a Gaussian policy) only 21% of the
evaluations after the first pass passed and the run ended at 0.75, where sampled runs end at 1.00."""

# The reference settings of the block tasks: 2 random steps, a frontier from 4 (+2 every 200
# episodes), a goal-selector update every episode (the true goal 10% of the time, as by default).
PICK_PLACE_DEFAULTS: dict[str, Any] = {
    "explore_steps": 2,
    "frontier_start": 4,
    "frontier_rate": 2,
    "frontier_every": 200,
    "label_every": 1,
    "label_last_steps": 5,
    "label_last_trajectories": 50,
    "policy_updates_per_episode": 20,
    "stuck_window": 2,
    "eval_every": 50,
    "checkpoint_every": 200,
}

ENVS: dict[str, EnvSpec] = {
    "four_rooms": EnvSpec(
        name="four_rooms",
        gym_id="huge/FourRooms-v0",
        description="2-D point, four rooms; start bottom-right, goal top-right, the long way round",
        train_defaults={
            # half the generic rate: at 5e-4 the greedy policy of a noisy-label run (sigma 0.5) could
            # learn the route and then lose it again (seed 3 flipped between success 0 and 1 for 60k
            # steps); at 2.5e-4 all 5 seeds are solved (BENCHMARKS.md, noise table)
            "policy_lr": 2.5e-4,
            **GREEDY_RETURN,
        },
    ),
    "maze": EnvSpec(
        name="maze",
        gym_id="huge/Maze-v0",
        description="2-D point in a 7x7-room maze; ~130 steps on the shortest path, horizon 250",
        train_defaults={
            # longer random exploration and more policy steps per (longer) episode than FourRooms:
            # the frontier has ~130 steps of winding corridor to cover
            "explore_steps": 40,
            "policy_updates_per_episode": 100,
            "label_last_steps": 50,
            # pairs among the newest trajectories keep the selector sharp at the frontier
            "label_last_trajectories": 20,
            "eval_every": 25,
            **GREEDY_RETURN,
        },
    ),
    "pusher": EnvSpec(
        name="pusher",
        gym_id="huge/PusherWalls-v0",
        description="MuJoCo: a finger pushes a puck around two walls to a goal (horizon 150)",
        train_defaults={
            # the reference settings for the pusher: 20 random steps, a goal-selector update every
            # episode, pairs from the last steps of recent trajectories
            "explore_steps": 20,
            "label_every": 1,
            "label_last_steps": 20,
            "label_last_trajectories": 50,
            "policy_updates_per_episode": 100,
            "eval_every": 20,
            "eval_episodes": 5,
            # the policy's rate: constant for 400k env steps (where three of four seeds learn the task),
            # then down to 1e-4 over 500k more, which keeps the greedy policy from flipping in and out
            # of solving it; a decay from the first step slowed seed 0 down (BENCHMARKS.md)
            "policy_lr_final": 1e-4,
            "policy_lr_decay_start": 400_000,
            "policy_lr_decay_steps": 500_000,
        },
    ),
    "kitchen": EnvSpec(
        name="kitchen",
        gym_id="huge/Kitchen-v0",
        description="MuJoCo, the paper's kitchen: a Franka opens the slide cabinet, the microwave, the hinge cabinet",
        train_defaults={
            # the reference's kitchenSeq settings: horizon 200 (the env's), 20 random steps, a frontier
            # from 40 (+5 every 10 episodes), sticky random actions 0.2, labels from the last 50 steps of
            # the last 50 trajectories, breadcrumbs from the last 10 trajectories
            "explore_steps": 20,
            "frontier_start": 40,
            "frontier_rate": 5,
            "frontier_every": 10,
            "sticky_prob": 0.2,
            "label_last_steps": 50,
            "label_last_trajectories": 50,
            "candidate_trajectories": 10,
            "policy_updates_per_episode": 100,
            # the start is fixed and the greedy policy deterministic, so every evaluation episode is
            # the same one: one per evaluation, every 50 episodes (the reference's eval_freq)
            "eval_every": 50,
            "eval_episodes": 1,
            "final_eval_episodes": 1,
            "checkpoint_every": 20,
        },
    ),
    "block_stacking": EnvSpec(
        name="block_stacking",
        gym_id="huge/BlockStacking-v0",
        description="PyBullet: a UR5 with a suction cup stacks red, green, blue at a spot (horizon 10)",
        # half the generic policy rate, as on FourRooms: at 5e-4 the one post-fix seed stacked all
        # three once and lost it (1.67 after an hour); at 2.5e-4 seeds 0, 1 and 3 were solved within
        # the hour and seed 2 ended at 17/20. Since failed picks are no longer trained on (the cup's
        # x, y are inert_state_dims), seeds 0-2 are solved in 19-24 min with half a core each. With
        # tight height bounds, seed 3 (it had stacked in the wrong order) is solved in 20 min, and
        # seed 1 then stacked in the wrong order. Fourier scale 3 on the policy's inputs: stacks 5 cm
        # apart differ by 0.3 in scaled units, which scale 1 barely turns into different features;
        # seed 1 is then solved in 16 min (BENCHMARKS.md, robots:block_stacking)
        train_defaults={**PICK_PLACE_DEFAULTS, "policy_lr": 2.5e-4, "policy_fourier_scale": 3.0},
    ),
    "bandu": EnvSpec(
        name="bandu",
        gym_id="huge/Bandu-v0",
        description="PyBullet: the UR5 builds a tower of a block, a cylinder, a star and a roof (horizon 12)",
        train_defaults=PICK_PLACE_DEFAULTS,
    ),
    "nav2d": EnvSpec(
        name="nav2d",
        gym_id="huge/Nav2D-v0",
        description="2-D point on any ASCII map given with --layout FILE",
        train_defaults=GREEDY_RETURN,
        scaled_defaults=nav2d_map_defaults,
    ),
}


def _make_named(layout_name: str, defaults: dict[str, Any]):
    def factory(**kwargs):
        return Nav2DEnv(load_named_layout(layout_name), **{**defaults, **kwargs})

    return factory


def register_all() -> None:
    if "huge/Nav2D-v0" in gym.registry:
        return
    gym.register(id="huge/Nav2D-v0", entry_point="envs.nav2d:Nav2DEnv")
    gym.register(id="huge/FourRooms-v0", entry_point=_make_named("four_rooms", FOUR_ROOMS_KWARGS))
    gym.register(id="huge/Maze-v0", entry_point=_make_named("maze", MAZE_KWARGS))
    gym.register(id="huge/PusherWalls-v0", entry_point="envs.pusher:PusherWallsEnv")
    gym.register(id="huge/Kitchen-v0", entry_point="envs.kitchen:KitchenEnv")
    gym.register(id="huge/BlockStacking-v0", entry_point="envs.blocks:BlockStackingEnv")
    gym.register(id="huge/Bandu-v0", entry_point="envs.blocks:BanduEnv", kwargs={"max_episode_steps": 12})


def make_env(name: str, *, layout: str | None = None, **kwargs) -> HuGEEnvLike:
    """Make an env by its CLI name (``four_rooms``, ``maze``, ``nav2d``, ...): the raw env, without
    Gymnasium's wrappers, checked against the HuGE env contract (``envs.base``); or a user's task,
    ``MODULE:ATTR`` or ``gym:ID`` (``envs.task``), with ``kwargs`` its constructor's arguments."""
    if name not in ENVS:
        from envs.task import FORMS, is_outside, load_task

        if is_outside(name):
            if layout is not None:
                raise LayoutError(f"--layout is only for env 'nav2d'; {name!r} has its own map")
            return load_task(name, kwargs)
        raise KeyError(f"unknown env {name!r}; expected {FORMS}: one of {', '.join(ENVS)}")
    if name == "nav2d":
        if layout is None:
            raise LayoutError("env 'nav2d' needs a map: pass --layout FILE (an ASCII map)")
        kwargs["layout"] = layout
    elif layout is not None:
        raise LayoutError(f"--layout is only for env 'nav2d'; {name!r} has its own map")
    return unwrap_huge_env(gym.make(ENVS[name].gym_id, disable_env_checker=True, **kwargs))
