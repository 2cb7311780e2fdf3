"""Kitchen (FrankaKitchen-v1 scene, end-effector actions through IK): the Gymnasium contract,
determinism, stored-state rendering, the version guard, and the staged distance along the expert."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env
from envs.kitchen import STAGE_BONUS, TARGETS, KitchenEnv, check_mujoco_version, scripted_action


@pytest.fixture(scope="module")
def env():
    e = make_env("kitchen")
    yield e
    e.close()


def test_passes_gymnasium_check_env(env):
    check_env(env, skip_render_check=True)


def test_same_seed_same_trajectory():
    a, b = KitchenEnv(), KitchenEnv()
    actions = np.random.default_rng(0).integers(0, a.action_space.n, size=40)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    for act in actions:
        oa = a.step(int(act))[0]
        ob = b.step(int(act))[0]
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
    other, _ = a.reset(seed=4)
    assert not np.array_equal(other["observation"], a.reset(seed=3)[0]["observation"])  # the seed matters
    a.close()
    b.close()


def test_hand_actions_move_the_hand_where_they_say(env):
    obs, _ = env.reset(seed=0)
    start = obs["observation"][:3].copy()
    for _ in range(4):
        obs = env.step(1)[0]  # +x
    moved = obs["observation"][:3] - start
    assert 0.08 < moved[0] < 0.13 and np.abs(moved[1:]).max() < 0.02
    for _ in range(3):
        obs = env.step(14)[0]  # open the gripper: the hand stays put
    np.testing.assert_allclose(obs["observation"][:3], start + moved, atol=0.005)


def test_render_state_of_a_stored_state_equals_the_live_image(env):
    obs, _ = env.reset(seed=1)
    stored, live = [], []
    for t in range(30):
        obs = env.step(scripted_action(env, obs["observation"], obs["desired_goal"]))[0]
        if t % 10 == 9:
            stored.append(obs["observation"].copy())
            live.append(env.render())
    before = env.state.copy()
    for state, image in zip(stored, live, strict=True):
        assert image.shape == (env.image_size, env.image_size, 3) and 128 <= image.shape[0] <= 256
        np.testing.assert_array_equal(env.render_state(state), image)
    np.testing.assert_array_equal(env.state, before)
    assert len({im.tobytes() for im in live}) == len(live)


def test_a_newer_mujoco_is_refused_with_what_to_do():
    check_mujoco_version("3.11.0")
    with pytest.raises(RuntimeError, match=r"mujoco < 3\.12.*pip install mujoco==3\.11\.0"):
        check_mujoco_version("3.12.1")


def test_distance_is_zero_at_the_goal_and_falls_along_the_expert(env):
    goal = env.goal
    np.testing.assert_allclose(goal[3:], TARGETS)
    assert env.goal_distance(env.goal_state(goal), goal) == pytest.approx(0.0)
    obs, info = env.reset(seed=0)
    assert info["distance"] > 2 * STAGE_BONUS  # all three tasks to do
    distances = [info["distance"]]
    for _ in range(env.max_episode_steps):
        obs, _, _, truncated, info = env.step(scripted_action(env, obs["observation"], obs["desired_goal"]))
        distances.append(info["distance"])
        if info["is_success"] or truncated:
            break
    assert info["is_success"], f"the expert did not open all three: joints {obs['observation'][3:6]}"
    assert distances[-1] == 0.0
    windows = [np.mean(distances[i:i + 20]) for i in range(0, len(distances) - 19, 20)]
    assert all(later < earlier for earlier, later in zip(windows, windows[1:], strict=False)), windows
