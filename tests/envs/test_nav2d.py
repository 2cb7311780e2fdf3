import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.layout import LayoutError, World, load_named_layout
from envs.nav2d import Nav2DEnv
from tests.utils.factories import TINY_MAP

HUGE_IDS = sorted(i for i in gym.registry if i.startswith("huge/"))


def make(env_id):
    kwargs = {"layout": TINY_MAP} if env_id == "huge/Nav2D-v0" else {}
    return gym.make(env_id, **kwargs)


def test_importing_envs_registers_every_env():
    assert {"huge/Nav2D-v0", "huge/FourRooms-v0", "huge/Maze-v0"} <= set(HUGE_IDS)
    assert set(envs.ENVS) >= {"four_rooms", "maze", "nav2d"}


@pytest.mark.parametrize("env_id", HUGE_IDS)
def test_gymnasium_check_env(env_id):
    check_env(make(env_id).unwrapped, skip_render_check=False)


@pytest.mark.parametrize("env_id", HUGE_IDS)
def test_same_seed_same_episode(env_id):
    def rollout(seed):
        env = make(env_id)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs["observation"].copy(), obs["desired_goal"].copy()]
        for _ in range(60):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            out += [obs["observation"].copy(), np.array([reward, terminated, truncated], np.float32)]
        return np.concatenate(out)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_four_rooms_forces_the_long_way_round():
    env = gym.make("huge/FourRooms-v0").unwrapped
    world = env.world
    start, goal = world.start_position, world.goal_position
    assert start[0] > 0.5 and start[1] < 0.5, "start in the bottom-right room"
    assert goal[0] > 0.5 and goal[1] > 0.5, "goal in the top-right room"
    assert not world.line_of_sight(start[None], goal)[0]
    geodesic = world.geodesic(start, goal)
    assert 1.45 < geodesic < 1.8, geodesic  # the paper: start-to-goal is about 1.6
    # passing through the bottom-left and top-left rooms is longer than 3 straight room hops
    assert geodesic > 2.5 * np.linalg.norm(start - goal)


def test_maze_needs_a_long_horizon():
    env = gym.make("huge/Maze-v0").unwrapped
    assert env.max_episode_steps == 250
    assert env.shortest_path_steps >= 100  # ~130 steps along the shortest path
    assert env.world.geodesic(env.world.start_position, env.world.goal_position) > 25  # maze cells


@pytest.mark.parametrize("step", [0.01, 0.05, 0.3, 1.0, 25.0])
def test_walls_never_let_the_agent_through(step):
    env = Nav2DEnv(load_named_layout("four_rooms"), cell_size=0.05, step_size=step)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(400):
        before = env.state.astype(np.float64)
        env.step(int(rng.integers(9)))
        after = env.state.astype(np.float64)
        assert env.world.is_free(after)[0], f"agent inside a wall at {after}"
        # it stays in the component it was in: still connected to the goal
        assert np.isfinite(env.world.geodesic(after, env.world.goal_position))
        # a move along one axis, or a move that did not slide, never crosses a wall
        if np.count_nonzero(after - before) == 1:
            assert env.world.line_of_sight(before[None], after)[0]


def test_a_huge_step_into_a_thin_wall_stops_at_it():
    layout = "#######\n#S.#.G#\n#..#..#\n#.....#\n#######"
    world = World.from_string(layout, cell_size=1.0)
    p = world.move(world.start_position, np.array([100.0, 0.0]))
    assert p[0] < 3.0 and p[0] > 2.99  # the wall occupies x in [3, 4]
    # diagonal into a corner where two wall cells meet: no squeezing through
    world2 = World.from_string("#####\n#S#.#\n#.#G#\n#...#\n#####", cell_size=1.0)
    q = world2.move(world2.start_position, np.array([5.0, 5.0]))
    assert world2.is_free(q)[0] and q[0] < 2.0


def test_sliding_along_a_wall():
    world = World.from_string("######\n#S...#\n#...G#\n######", cell_size=1.0)
    start = world.start_position  # (1.5, 2.5); the wall above is at y = 3
    p = world.move(start, np.array([1.0, 1.0]))
    assert p[0] == pytest.approx(2.5) and p[1] == pytest.approx(3.0, abs=1e-3) and p[1] < 3.0


def test_geodesic_is_euclidean_in_sight_and_longer_behind_walls():
    world = gym.make("huge/FourRooms-v0").unwrapped.world
    a, b = np.array([0.7, 0.2]), np.array([0.9, 0.4])
    assert world.geodesic(a, b) == pytest.approx(np.linalg.norm(a - b))
    c = np.array([0.7, 0.7])  # top-right room, behind the wall
    assert world.geodesic(a, c) > np.linalg.norm(a - c) + 0.5
    assert world.geodesic(a, c) == pytest.approx(world.geodesic(c, a), rel=0.05)


def test_success_threshold_and_render():
    env = gym.make("huge/FourRooms-v0").unwrapped
    obs, _ = env.reset(seed=0)
    goal = obs["desired_goal"]
    assert env.is_success(goal + np.array([0.02, 0.0], np.float32), goal)
    assert not env.is_success(goal + np.array([0.06, 0.0], np.float32), goal)
    image = env.render_state(obs["observation"], goal)
    assert image.dtype == np.uint8 and image.shape[0] >= 128 and image.shape == (image.shape[0], image.shape[0], 3)
    px, py = env._to_pixels(obs["observation"].astype(np.float64))
    r, g, b = image[int(py), int(px)]
    assert b > 150 and r < 120, "the agent is drawn in blue at its position"
    gx, gy = env._to_pixels(goal.astype(np.float64))
    r, g, b = image[int(gy), int(gx)]
    assert g > 120 and r < 120, "the goal is drawn in green"


def test_custom_map_horizon_scales_with_it():
    env = Nav2DEnv(TINY_MAP)
    assert env.max_episode_steps >= 2 * env.shortest_path_steps
    big = "\n".join(["#" * 40] + ["#S" + "." * 36 + "G#"] + ["#" * 40])
    env_big = Nav2DEnv(big)
    assert env_big.max_episode_steps >= 2 * env_big.shortest_path_steps > env.max_episode_steps


@pytest.mark.parametrize(
    "layout, message",
    [
        ("####\n#S.G#\n####", "row 2 has 5 characters but row 1 has 4"),
        ("#####\n#S.x#\n#..G#\n#####", "row 2 contains 'x'"),
        ("#####\n#...#\n#..G#\n#####", "exactly one 'S'"),
        ("#####\n#SG.#\n#..G#\n#####", "exactly one 'G' (goal); found 2"),
        ("#####\n#S#G#\n#####", "cannot be reached"),
        ("", "empty"),
    ],
)
def test_malformed_layouts_say_what_is_wrong(layout, message):
    with pytest.raises(LayoutError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Nav2DEnv(layout)


def test_observations_stay_out_of_walls_after_float32_rounding():
    env = gym.make("huge/Maze-v0").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(3000):
        obs, *_ = env.step(int(rng.integers(9)))
        assert env.world.is_free(obs["observation"].astype(np.float64))[0]
    assert np.isfinite(env.goal_distance(obs["observation"], obs["desired_goal"]))


@pytest.mark.parametrize("name", ["corridor", "spiral", "rooms_grid"])
def test_the_example_maps_load_and_their_goal_is_reachable(name):
    """The three maps of issue 21's stability check (examples/maps/): no default was tuned on them."""
    from pathlib import Path

    env = Nav2DEnv((Path(__file__).resolve().parents[2] / "examples" / "maps" / f"{name}.txt").read_text())
    obs, _ = env.reset(seed=0)
    distance = env.goal_distance(obs["observation"], obs["desired_goal"])
    assert 20 < distance < 60 and np.isfinite(distance)
    assert env.render_state(obs["observation"], obs["desired_goal"]).shape == (192, 192, 3)


def test_a_users_map_explores_for_a_fifth_of_its_horizon():
    """The random exploration and the GCSL updates of env nav2d scale with the map's episode length
    (a long corridor needs longer walks than FourRooms to move its frontier); what the user sets
    still wins."""
    from pathlib import Path

    from trainer.config import TrainConfig

    corridor = Path("examples/maps/corridor.txt").read_text()
    horizon = Nav2DEnv(corridor).max_episode_steps
    assert horizon > 300  # a long map: the fixed 15 steps would be 4% of it
    assert TrainConfig.for_env("nav2d", layout=corridor).explore_steps == round(0.2 * horizon)
    assert TrainConfig.for_env("nav2d", layout=corridor, horizon=100).explore_steps == 20
    assert TrainConfig.for_env("nav2d", layout=corridor, env_kwargs={"max_episode_steps": 50}).explore_steps == 10
    assert TrainConfig.for_env("nav2d", layout=corridor, explore_steps=3).explore_steps == 3
    # and so do its GCSL updates, per step of an episode as on the maze (100 per 250 + 40 steps)
    updates = lambda **settings: TrainConfig.for_env("nav2d", layout=corridor, **settings).policy_updates_per_episode  # noqa: E731
    assert updates() == round(0.35 * (horizon + round(0.2 * horizon)))
    assert updates(horizon=100) == 42 and updates(horizon=100, explore_steps=0) == 35
    assert updates(policy_updates_per_episode=7) == 7
    # the shipped maps keep their own settings
    assert TrainConfig.for_env("four_rooms").explore_steps == 15 and TrainConfig.for_env("maze").explore_steps == 40


def test_the_maps_go_to_the_breadcrumb_greedily_and_every_other_task_samples():
    """return_greedy_prob: 1 on the 2-D maps (the shipped ones and a user's), 0 on the robots and on
    a user's own task (where the greedy way was probed, it was worse); what the user sets wins."""
    from trainer.config import TrainConfig

    for env, settings in [("four_rooms", {}), ("maze", {}), ("nav2d", {"layout": TINY_MAP})]:
        assert TrainConfig.for_env(env, **settings).return_greedy_prob == 1.0, env
    for env in ["pusher", "kitchen", "block_stacking", "bandu", "examples.reacher:ReacherEnv", "gym:FetchReach-v4"]:
        assert TrainConfig.for_env(env).return_greedy_prob == 0.0, env
    assert TrainConfig.for_env("four_rooms", return_greedy_prob=0.25).return_greedy_prob == 0.25
