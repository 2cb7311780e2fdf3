"""Rollout worker processes: the same episodes as in the trainer's own env, and a whole run with them."""

import copy

import numpy as np
import pytest
import torch

from envs import make_env
from tests.utils.factories import tiny_config
from trainer.config import TrainConfig
from trainer.loop import HuGE
from trainer.rollouts import (
    LocalRollouts,
    Start,
    WorkerError,
    WorkerRollouts,
    build_explorer,
    build_policy,
)


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config(rollout_workers=2)
    env = make_env(cfg.env)
    torch.manual_seed(3)
    policy = build_policy(env, cfg, torch.device("cpu"))
    workers = WorkerRollouts(cfg, 2)
    yield cfg, env, policy, workers
    workers.close()


def test_worker_evaluation_equals_the_local_one(setup):
    cfg, env, policy, workers = setup
    local = LocalRollouts(env, build_explorer(env, cfg))
    args = dict(episodes=5, horizon=40, seed=1234, reach_threshold=env.success_threshold)
    here, there = local.evaluate(policy, **args), workers.evaluate(policy, **args)
    assert there.env_steps == here.env_steps
    np.testing.assert_array_equal(there.final_states, here.final_states)
    assert (there.success_rate, there.final_distance) == (here.success_rate, here.final_distance)


def test_worker_exploration_replays_exactly_in_the_trainer_env(setup):
    """Each worker episode uses its own stream drawn from the trainer's generator: replaying that
    stream locally from the same reset seed gives the same trajectory."""
    cfg, env, policy, workers = setup
    rng = np.random.default_rng(5)
    seeds = [11, 12, 13]  # three episodes over two workers: one waits for a free worker
    starts = [Start(s, env.reset(seed=s)[0]) for s in seeds]
    crumbs = [np.array([0.2 * i, 0.5], np.float32) for i in range(3)]
    replay = copy.deepcopy(rng)
    got = workers.explore(starts, policy, crumbs, policy_budget=30, rng=rng)
    explorer = build_explorer(env, cfg)
    for start, crumb, trajectory in zip(starts, crumbs, got, strict=True):
        obs, _ = env.reset(seed=start.seed)
        expected = explorer.rollout(obs, policy, crumb, policy_budget=30,
                                    rng=np.random.default_rng(int(replay.integers(2**63))))
        np.testing.assert_array_equal(trajectory.states, expected.states)
        np.testing.assert_array_equal(trajectory.actions, expected.actions)
        assert trajectory.policy_steps == expected.policy_steps


def test_a_run_with_workers_trains_and_is_reproducible(tmp_path):
    cfg = tiny_config(max_env_steps=600, rollout_workers=2)
    first = HuGE(cfg, tmp_path / "a").train()
    second = HuGE(cfg, tmp_path / "b").train()
    assert first["env_steps"] >= 600 and first["episodes"] % 2 == 0  # rounds of two episodes
    assert first["labels_used"] > 0
    for key in ("env_steps", "episodes", "final_distance", "labels_used"):
        assert first[key] == second[key], key
    # evaluations every eval_every episodes, as without workers
    rows = (tmp_path / "a" / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) == first["episodes"] // cfg.eval_every


def test_a_worker_that_cannot_build_its_env_says_why(setup):
    policy = setup[2]
    workers = WorkerRollouts(TrainConfig(env="nav2d"), 1)  # nav2d needs a --layout map
    try:
        with pytest.raises(WorkerError, match="--layout"):
            workers.evaluate(policy, episodes=1, horizon=5, seed=0, reach_threshold=0.1)
    finally:
        workers.close()
