"""PusherWalls (MuJoCo): the Gymnasium contract, determinism, stored-state rendering, the walls,
and the shaped distance along the scripted expert."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env, pusher
from envs.pusher import GAPS, GOAL, START_PUCK, PusherWallsEnv, route_length, scripted_action


@pytest.fixture
def env():
    e = make_env("pusher")
    yield e
    e.close()


def test_passes_gymnasium_check_env(env):
    check_env(env, skip_render_check=True)


def test_same_seed_same_trajectory():
    a, b = PusherWallsEnv(), PusherWallsEnv()
    actions = np.random.default_rng(0).integers(0, 9, size=80)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    for act in actions:
        oa = a.step(int(act))[0]
        ob = b.step(int(act))[0]
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
    np.testing.assert_array_equal(oa["desired_goal"], ob["desired_goal"])
    a.close()
    b.close()


def test_render_state_of_a_stored_state_equals_the_live_image(env):
    obs, _ = env.reset(seed=1)
    stored, live = [], []
    for t in range(60):
        obs = env.step(scripted_action(obs["observation"], obs["desired_goal"]))[0]
        if t % 20 == 0:
            stored.append((obs["observation"].copy(), obs["desired_goal"].copy()))
            live.append(env.render())
    before = env.state.copy()
    for (state, goal), image in zip(stored, live, strict=True):
        assert image.shape == (env.image_size, env.image_size, 3) and image.shape[0] >= 128
        np.testing.assert_array_equal(env.render_state(state, goal), image)
    np.testing.assert_array_equal(env.state, before)  # rendering a stored state leaves the live env alone
    assert len({im.tobytes() for im in live}) == len(live)  # the images show the motion


def test_the_finger_cannot_pass_a_wall(env):
    obs, _ = env.reset(seed=0)
    for _ in range(60):  # straight right into wall 1 (the finger starts left of it, below its end)
        obs = env.step(1)[0]
    assert obs["observation"][0] < pusher.WALL_1_X - pusher.WALL_HALF_THICKNESS


def test_the_stop_rule_looks_at_the_puck_only(env):
    target = env.goal_state(GOAL)
    state = target.copy()
    state[0:2] = [-0.3, -0.15]  # the finger far from the target's finger, the puck on the target's puck
    assert env.reached(state, target, 0.03)
    state[2] += 0.05
    assert not env.reached(state, target, 0.03)


def test_shaped_distance_is_zero_at_the_goal_and_follows_the_gaps(env):
    goal = GOAL
    at_goal = np.array([0.22, -0.05, 0.22, 0.0])  # puck on the goal, finger touching it
    assert env.goal_distance(at_goal, goal) == pytest.approx(0.0)
    assert env.is_success(at_goal, goal)
    # the route is continuous where the puck crosses a gap, and longer than the straight line
    for gap in GAPS:
        before, after = gap - [1e-6, 0], gap + [1e-6, 0]
        assert route_length(before, goal)[0] == pytest.approx(route_length(after, goal)[0], abs=1e-5)
    assert route_length(START_PUCK, goal)[0] > np.linalg.norm(START_PUCK - goal) + 0.2


def test_the_scripted_expert_solves_it_and_the_distance_falls_along_its_way(env):
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        distances = [info["distance"]]
        for _ in range(env.max_episode_steps):
            obs, _, _, truncated, info = env.step(scripted_action(obs["observation"], obs["desired_goal"]))
            distances.append(info["distance"])
            if info["is_success"] or truncated:
                break
        assert info["is_success"], f"seed {seed}: the expert did not reach the goal"
        windows = [np.mean(distances[i:i + 20]) for i in range(0, len(distances) - 19, 20)]
        assert all(later < earlier for earlier, later in zip(windows, windows[1:], strict=False)), windows
        assert distances[-1] < 0.05 < distances[0]
