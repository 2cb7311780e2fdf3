"""The env contract (envs/base.py): every project env implements it, and its defaults."""

import gymnasium as gym
import numpy as np
import pytest

from envs import ENVS, make_env
from envs.base import CONTRACT, HuGEEnv, unwrap_huge_env
from tests.utils.factories import TINY_MAP


@pytest.mark.parametrize("name", sorted(ENVS))
def test_every_env_derives_from_the_base_class_and_has_every_member(name):
    env = make_env(name, **({"layout": TINY_MAP} if name == "nav2d" else {}))
    try:
        assert isinstance(env, HuGEEnv)
        assert all(hasattr(env, member) for member in CONTRACT)
    finally:
        env.close()


def test_an_env_without_the_contract_is_refused_with_what_it_lacks():
    with pytest.raises(TypeError, match="lacks .*render_state.*derive the env from HuGEEnv"):
        unwrap_huge_env(gym.make("CartPole-v1"))


def test_a_wrapped_env_is_unwrapped():
    wrapped = gym.make("huge/FourRooms-v0")
    assert wrapped is not wrapped.unwrapped and unwrap_huge_env(wrapped) is wrapped.unwrapped


class Minimal(HuGEEnv):
    """Only the required members: the defaults of the others are under test."""

    max_episode_steps, success_threshold, stuck_threshold = 10, 0.1, 0.01

    def __init__(self):
        box = gym.spaces.Box(-5.0, 5.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Discrete(2)

    def render_state(self, state, goal=None):
        return np.zeros((4, 4, 3), np.uint8)

    def achieved_goal(self, states):
        return states

    def goal_distance(self, state, goal):
        return float(np.abs(np.asarray(state) - goal).sum())

    def achieved_distance(self, achieved, goal):
        return self.goal_distance(achieved, goal)

    def is_success(self, state, goal):
        return self.goal_distance(state, goal) < self.success_threshold


def test_the_defaults_of_the_optional_members():
    env = Minimal()
    goal = np.array([1.0, 2.0])
    states = np.array([[0.0, 0.0], [1.0, 1.5], [3.0, 2.0]])
    np.testing.assert_array_equal(env.goal_distances(states, goal), [3.0, 0.5, 2.0])
    assert env.goal_state(goal).dtype == np.float32 and np.array_equal(env.goal_state(goal), goal)
    assert env.reached(np.array([1.0, 2.05]), goal, 0.1) and not env.reached(np.array([1.0, 2.2]), goal, 0.1)
    assert env.expert_action({"observation": states[0]}) is None
    assert env.inert_state_dims == ()
    assert unwrap_huge_env(env) is env


def test_the_required_members_are_abstract():
    with pytest.raises(TypeError, match="abstract"):
        HuGEEnv()
