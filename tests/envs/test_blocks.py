"""BlockStacking and Bandu (PyBullet, UR5 + suction): the Gymnasium contract, determinism,
stored-state rendering, pick and place physics, and the staged distance along the scripted expert."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env
from envs.blocks import STAGE_BONUS, WORKSPACE, BanduEnv, BlockStackingEnv, scripted_action

ENVS = {"block_stacking": BlockStackingEnv, "bandu": BanduEnv}


@pytest.fixture(params=sorted(ENVS))
def env(request):
    e = make_env(request.param)
    yield e
    e.close()


def act(point):
    return (np.asarray(point, np.float64) / WORKSPACE).astype(np.float32)


def test_passes_gymnasium_check_env(env):
    check_env(env, skip_render_check=True)


def test_every_observation_lies_in_the_declared_space(env):
    """The networks scale inputs by the space's bounds, which are tight in height: built structures,
    held objects and objects dropped anywhere must still lie inside them."""
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=0)
    top = 0.0
    for t in range(120):
        action = env.expert_action(obs) if t % 2 else rng.uniform(-1, 1, 2).astype(np.float32)
        obs, _, _, truncated, _ = env.step(action)
        assert env.observation_space.contains(obs), f"step {t}: {obs}"
        top = max(top, float(env.positions(obs["observation"])[0, :, 2].max()))
        if truncated:
            obs, _ = env.reset(seed=t)
    assert env.observation_space.contains(env.reset(seed=0)[0])
    built = env.goal_state(env.goal)
    assert env.observation_space["observation"].contains(built)
    assert top > 0.1  # held objects (and stacks) were seen


@pytest.mark.parametrize("name", sorted(ENVS))
def test_same_seed_same_trajectory(name):
    a, b = ENVS[name](), ENVS[name]()
    rng = np.random.default_rng(0)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    for t in range(30):
        # a mix of expert and random points, so objects are also dropped in odd places
        action = a.expert_action(oa) if t % 3 else rng.uniform(-1, 1, 2).astype(np.float32)
        oa = a.step(action)[0]
        ob = b.step(action)[0]
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
    a.close()
    b.close()


def test_render_state_of_a_stored_state_equals_the_live_image(env):
    obs, _ = env.reset(seed=1)
    stored, live = [], []
    for _ in range(4):
        obs = env.step(env.expert_action(obs))[0]
        stored.append(obs["observation"].copy())
        live.append(env.render())
    before = env.state.copy()
    for state, image in zip(stored, live, strict=True):
        assert image.shape == (env.image_size, env.image_size, 3) and 128 <= image.shape[0] <= 256
        np.testing.assert_array_equal(env.render_state(state), image)
    np.testing.assert_array_equal(env.state, before)  # rendering a stored state leaves the live env alone
    assert len({im.tobytes() for im in live}) == len(live)  # the images show the objects moving


def test_pick_takes_the_nearest_object_only_when_close_and_place_lets_physics_decide():
    env = BlockStackingEnv(start_noise=0.0)
    obs, _ = env.reset(seed=0)
    red = env.positions(obs["observation"])[0, 0]
    obs = env.step(act([0.19, -0.19]))[0]  # nothing there: the cup moves, nothing is held
    assert obs["observation"][2] == 0.0 and env.held_index(obs["observation"]) is None
    obs = env.step(act(red[:2] + [0.02, 0.0]))[0]  # close enough: the red block comes up
    assert env.held_index(obs["observation"]) == 0
    assert env.positions(obs["observation"])[0, 0, 2] > 0.15
    green = env.positions(obs["observation"])[0, 1]
    # half over the edge of the green block: it does not stay up there
    obs = env.step(act(green[:2] + [0.045, 0.0]))[0]
    assert env.positions(obs["observation"])[0, 0, 2] < 0.04
    obs = env.step(act(env.positions(obs["observation"])[0, 0, :2]))[0]  # pick it again
    obs = env.step(act(green[:2]))[0]  # right on top: it stays
    pos = env.positions(obs["observation"])[0]
    assert pos[0, 2] == pytest.approx(pos[1, 2] + 0.05, abs=0.005)
    assert np.linalg.norm(pos[0, :2] - green[:2]) < 0.005
    env.close()


def test_distance_is_zero_at_the_goal_staged_and_falls_along_the_expert(env):
    goal = env.goal
    at_goal = env.goal_state(goal)
    assert env.goal_distance(at_goal, goal) == pytest.approx(0.0)
    assert env.is_success(at_goal, goal)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        assert info["distance"] > STAGE_BONUS * (env.n - 1)  # every stage still to do
        distances = [info["distance"]]
        for _ in range(env.max_episode_steps):
            obs, _, _, truncated, info = env.step(scripted_action(env, obs["observation"], obs["desired_goal"]))
            distances.append(info["distance"])
            if info["is_success"] or truncated:
                break
        assert info["is_success"], f"seed {seed}: the expert did not finish ({distances})"
        assert distances[-1] == pytest.approx(0.0)
        assert np.all(np.diff(distances) < 0), distances
        assert len(distances) - 1 == 2 * env.n  # one pick and one place per object


def test_bad_actions_are_refused(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite point"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match="finite point"):
        env.step(np.zeros(3, np.float32))


def test_picking_the_next_object_lowers_the_distance_and_a_wrong_one_does_not():
    env = BlockStackingEnv(start_noise=0.0)
    obs, info = env.reset(seed=0)
    pos = env.positions(obs["observation"])[0]
    right = env.step(act(pos[0, :2]))[0]["observation"]  # red, the first of the build order
    env.reset(seed=0)
    wrong = env.step(act(pos[2, :2]))[0]["observation"]  # blue
    assert env.held_index(right) == 0 and env.held_index(wrong) == 2
    assert env.goal_distance(right, env.goal) < info["distance"] < env.goal_distance(wrong, env.goal)


def test_the_expert_puts_a_wrong_object_down_where_nothing_is():
    """Red on its target, green under blue at the first dump spot, blue in the cup: no endless loop."""
    env = BlockStackingEnv(start_noise=0.0)
    env.reset(seed=0)
    state = env.state
    state[3:10] = [*env.targets[0], 0, 0, 0, 1]
    state[10:17] = [-0.15, 0.15, 0.025, 0, 0, 0, 1]
    state[17:24] = [0.0, 0.12, 0.26 - 0.01 - 0.025, 0, 0, 0, 1]  # blue hanging under the cup
    state[0:3] = [0.0, 0.12, 1.0]
    env._state = state.astype(np.float32)
    env._write(env._state)
    obs = env._obs()
    for _ in range(8):
        obs, _, _, _, info = env.step(env.expert_action(obs))
        if info["is_success"]:
            break
    assert info["is_success"]


@pytest.mark.parametrize("name", sorted(ENVS))
def test_a_run_does_not_depend_on_what_the_simulator_did_before(name):
    """Same seed and actions give the same states in a fresh env and in one with a history (the
    trainer's evaluation and a resumed run rely on this)."""
    def run(env, warm_up):
        rng = np.random.default_rng(1)
        if warm_up:
            env.reset(seed=9)
            for _ in range(40):
                env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        rng = np.random.default_rng(2)
        obs, _ = env.reset(seed=5)
        states = []
        for t in range(120):
            action = env.expert_action(obs) if t % 3 else rng.uniform(-1, 1, 2).astype(np.float32)
            obs, _, _, truncated, _ = env.step(action)
            states.append(obs["observation"])
            if truncated:
                obs, _ = env.reset(seed=t)
        env.close()
        return np.array(states)

    np.testing.assert_array_equal(run(ENVS[name](), False), run(ENVS[name](), True))
