"""Kitchen, the paper's task (FrankaKitchen-v1's scene, the hand moved through a mocap weld): the
Gymnasium contract, determinism, stored-state rendering, the version guard, the reference's
distance and success, and the scripted expert."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env
from envs.kitchen import (
    FINAL_KEY_POS,
    GOAL_DIM,
    KEY_POS,
    STAGE_BONUS,
    KitchenEnv,
    check_mujoco_version,
    scripted_action,
    shaped_distances,
    task_goal,
)


@pytest.fixture(scope="module")
def env():
    e = make_env("kitchen")
    yield e
    e.close()


def test_passes_gymnasium_check_env(env):
    check_env(env, skip_render_check=True)


def test_the_goal_and_the_spaces_are_the_references(env):
    assert env.action_space.n == 15 and env.max_episode_steps == 200
    assert env.observation_space["desired_goal"].shape == env.observation_space["achieved_goal"].shape == (GOAL_DIM,)
    goal = task_goal()
    np.testing.assert_allclose(goal[:6], [0.37, 1.45, -0.75, 1, 1, 1])  # slide, hinge, microwave; three flags
    np.testing.assert_allclose(goal[6:10], 0.0)  # the reference's goal leaves the quaternion at zero
    np.testing.assert_allclose(goal[10:], FINAL_KEY_POS["hinge_cabinet"], atol=1e-6)


def test_same_seed_same_trajectory():
    a, b = KitchenEnv(start_noise=0.02), KitchenEnv(start_noise=0.02)
    actions = np.random.default_rng(0).integers(0, a.action_space.n, size=40)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    for act in actions:
        oa = a.step(int(act))[0]
        ob = b.step(int(act))[0]
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
    other, _ = a.reset(seed=4)
    assert not np.array_equal(other["observation"], a.reset(seed=3)[0]["observation"])  # the seed matters
    fixed = KitchenEnv()  # the reference's fixed start by default
    np.testing.assert_array_equal(fixed.reset(seed=1)[0]["observation"], fixed.reset(seed=2)[0]["observation"])
    for e in (a, b, fixed):
        e.close()


def test_each_move_action_pushes_the_hand_its_way_along_its_axis(env):
    """From the start, any move also tips the hand forward (+y) a few centimetres: the weld holds the
    wrist's position, not its orientation, as in the reference. A pair of opposite moves still
    differs along its own axis, and for x and z mostly along it (from the start posture, -y, toward
    the robot, is weak: the hand's tipping forward takes most of it)."""
    def moved(action):
        obs, _ = env.reset(seed=0)
        start = obs["observation"][10:13].copy()
        for _ in range(3):
            obs = env.step(action)[0]
        return obs["observation"][10:13] - start

    for axis in range(3):
        difference = moved(2 * axis) - moved(2 * axis + 1)
        assert difference[axis] > 0.02, (axis, difference)
        if axis != 1:
            assert difference[axis] > 2 * np.abs(np.delete(difference, axis)).max(), (axis, difference)


def test_render_state_of_a_stored_state_equals_the_live_image(env):
    obs, _ = env.reset(seed=1)
    stored, live = [], []
    for t in range(30):
        obs = env.step(scripted_action(obs["observation"]))[0]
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


def test_the_distance_is_the_references_staged_one():
    goal = task_goal()
    hand = np.array([-0.4, 0.1, 2.0])
    point = np.zeros(GOAL_DIM)
    point[10:] = hand
    # nothing done: the slide cabinet's key position and joint error, plus two stages to go
    expected = np.linalg.norm(hand - KEY_POS["slide_cabinet"]) + 0.37 + 2 * STAGE_BONUS
    assert shaped_distances(point[None], goal)[0] == pytest.approx(expected)
    point[0] = 0.30  # slide done (within 0.1 of 0.37): the microwave is next
    expected = np.linalg.norm(hand - KEY_POS["microwave"]) + 0.75 + STAGE_BONUS
    assert shaped_distances(point[None], goal)[0] == pytest.approx(expected)
    point[[1, 2]] = [0.6, -0.5]  # all three done: the last task's distance, with no bonus
    expected = np.linalg.norm(hand - KEY_POS["hinge_cabinet"]) + abs(0.6 - 1.45)
    assert shaped_distances(point[None], goal)[0] == pytest.approx(expected)
    assert KitchenEnv.is_success(None, np.r_[point[:3], np.zeros(40)], goal)


def test_the_scripted_expert_solves_the_task(env):
    """The rules open the slide cabinet and then the microwave; the planner then pushes the hinge
    door open, and the task stays solved while the expert waits."""
    obs, info = env.reset(seed=0)
    assert info["distance"] > 2 * STAGE_BONUS
    done, solved_at = [], None
    for t in range(600):
        obs, _, _, _, info = env.step(env.expert_action(obs))
        done.append(info["tasks_done"])
        if info["is_success"]:
            solved_at = t + 1
            break
    assert solved_at is not None, f"not solved in 600 steps: joints {obs['observation'][:3]}"
    assert done.index(1) < done.index(2) < solved_at - 1  # the slide, the microwave, then the hinge
    for _ in range(20):
        obs, _, _, _, info = env.step(env.expert_action(obs))
    assert info["is_success"]


def test_the_rules_alone_open_the_slide_cabinet_and_the_microwave(env):
    """``scripted_action``, a function of the state only, does the first two tasks."""
    obs, info = env.reset(seed=0)
    done = []
    for _ in range(450):
        obs, _, _, _, info = env.step(scripted_action(obs["observation"]))
        done.append(info["tasks_done"])
    assert max(done) >= 2 and info["distance"] < STAGE_BONUS
