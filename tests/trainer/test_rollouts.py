"""RolloutWorker actors on a real two-node Ray cluster: the same episodes as in the trainer's own
env, a killed worker replaced without changing what the run sees, and a whole run with them."""

import copy
import os
import signal
import sys

import numpy as np
import pytest
import torch

from envs import make_env
from tests.utils.factories import tiny_config
from trainer.cluster import ClusterError, connect, ray_module
from trainer.config import TrainConfig
from trainer.loop import HuGE
from trainer.rollouts import (
    LocalRollouts,
    RayRollouts,
    RolloutWorker,
    Start,
    WorkerError,
    WorkerLost,
    build_explorer,
    build_policy,
)


@pytest.fixture(scope="module")
def setup(ray_cluster):
    cfg = tiny_config(rollout_workers=2)
    env = make_env(cfg.env)
    torch.manual_seed(3)
    policy = build_policy(env, cfg, torch.device("cpu"))
    workers = RayRollouts(cfg, 2, address=ray_cluster)
    yield cfg, env, policy, workers
    workers.close()


def replay(env, cfg, policy, starts, crumbs, rng, budget=30):
    """The exploration episodes run here, from the same seeds and random streams."""
    explorer = build_explorer(env, cfg)
    out = []
    for start, crumb in zip(starts, crumbs, strict=True):
        obs, _ = env.reset(seed=start.seed)
        out.append(explorer.rollout(obs, policy, crumb, policy_budget=budget,
                                    rng=np.random.default_rng(int(rng.integers(2**63)))))
    return out


def assert_same(got, expected):
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.policy_steps == b.policy_steps


def test_worker_evaluation_equals_the_local_one_and_the_workers_spread_over_both_nodes(setup):
    cfg, env, policy, workers = setup
    local = LocalRollouts(env, build_explorer(env, cfg))
    args = dict(episodes=5, horizon=40, seed=1234, reach_threshold=env.success_threshold)
    here, there = local.evaluate(policy, **args), workers.evaluate(policy, **args)
    assert there.env_steps == here.env_steps
    np.testing.assert_array_equal(there.final_states, here.final_states)
    assert (there.success_rate, there.final_distance) == (here.success_rate, here.final_distance)
    stats = workers.stats()
    assert (stats["backend"], stats["workers"], stats["nodes"]) == ("ray", 2, 2)  # one CPU per node
    assert stats["per_round"]["evaluate"]["episodes"] == 5 and stats["per_round"]["evaluate"]["weights_bytes"] > 0


def test_worker_exploration_replays_exactly_in_the_trainer_env(setup):
    """Each worker episode uses its own stream drawn from the trainer's generator: replaying that
    stream locally from the same reset seed gives the same trajectory."""
    cfg, env, policy, workers = setup
    rng = np.random.default_rng(5)
    starts = [Start(s, env.reset(seed=s)[0]) for s in (11, 12, 13)]  # three episodes, two workers
    crumbs = [np.array([0.2 * i, 0.5], np.float32) for i in range(3)]
    expected = replay(env, cfg, policy, starts, crumbs, copy.deepcopy(rng))
    assert_same(workers.explore(starts, policy, crumbs, policy_budget=30, rng=rng), expected)


def test_a_killed_worker_is_replaced_and_its_episode_runs_again_the_same(setup):
    cfg, env, policy, workers = setup
    before = workers.stats()["worker_restarts"]
    pid = ray_module().get(workers._slots[0].actor.where.remote())["pid"]
    os.kill(pid, signal.SIGKILL)
    rng = np.random.default_rng(8)
    starts = [Start(s, env.reset(seed=s)[0]) for s in (21, 22)]
    crumbs = [np.array([0.7, 0.1 * i], np.float32) for i in range(2)]
    expected = replay(env, cfg, policy, starts, crumbs, copy.deepcopy(rng))
    assert_same(workers.explore(starts, policy, crumbs, policy_budget=30, rng=rng), expected)
    assert workers.stats()["worker_restarts"] == before + 1
    assert ray_module().get(workers._slots[0].actor.where.remote())["pid"] != pid


def test_a_worker_that_keeps_dying_ends_the_round_with_a_clear_message(ray_cluster, setup):
    cfg, env, policy, shared = setup
    shared.close()  # its two actors hold the cluster's two CPUs (it starts again when next used)
    workers = RayRollouts(cfg, 1, address=ray_cluster, max_restarts=0)
    try:
        workers.evaluate(policy, episodes=1, horizon=5, seed=0, reach_threshold=0.1)  # started
        os.kill(ray_module().get(workers._slots[0].actor.where.remote())["pid"], signal.SIGKILL)
        with pytest.raises(WorkerLost, match="died 1 times in a row and was not brought back.*--resume"):
            workers.evaluate(policy, episodes=1, horizon=5, seed=0, reach_threshold=0.1)
    finally:
        workers.close()


def test_a_worker_that_cannot_build_its_env_says_why(ray_cluster, setup):
    policy, shared = setup[2], setup[3]
    shared.close()
    workers = RayRollouts(TrainConfig(env="nav2d"), 1, address=ray_cluster)  # nav2d needs a --layout map
    try:
        with pytest.raises(WorkerError, match="--layout"):
            workers.evaluate(policy, episodes=1, horizon=5, seed=0, reach_threshold=0.1)
    finally:
        workers.close()


def test_more_workers_than_the_cluster_has_cpus_is_refused_before_anything_runs(ray_cluster, setup):
    cfg, _, policy, _ = setup
    workers = RayRollouts(cfg, 3, address=ray_cluster)
    with pytest.raises(ClusterError, match="--workers 3 needs 3 CPUs .* has 2"):
        workers.evaluate(policy, episodes=1, horizon=5, seed=0, reach_threshold=0.1)


def test_the_process_joins_ray_once_and_keeps_the_connection(ray_cluster, setup):
    """Closing the workers leaves the connection for the next use: Ray cannot join twice in one
    process safely (a handle from the first connection freed later lands in the second)."""
    ray = ray_module()
    first = connect(ray_cluster)
    job = ray.get_runtime_context().get_job_id()
    first.close()
    second = connect(ray_cluster)
    try:
        assert ray.is_initialized() and ray.get_runtime_context().get_job_id() == job
        with pytest.raises(ClusterError, match="already joined to the Ray cluster at 127.0.0.1:.*its own process"):
            connect("127.0.0.1:1")
    finally:
        second.close()
    assert ray.is_initialized()


def test_without_ray_installed_the_message_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ClusterError, match=r"pip install -e '\.\[distributed\]'"):
        RayRollouts(tiny_config(), 2)


def test_a_rollout_worker_is_a_plain_object_too():
    cfg = tiny_config()
    worker = RolloutWorker(cfg)
    from trainer.rollouts import EvalJob
    episode, seconds = worker.run(EvalJob(seed=3, horizon=10, reach_threshold=0.1), 1, None)
    assert 1 <= episode.env_steps <= 10 and seconds >= 0
    worker.close()


def test_a_run_with_workers_trains_and_is_reproducible(tmp_path, ray_cluster):
    cfg = tiny_config(max_env_steps=600, rollout_workers=2, ray_address=ray_cluster)
    first = HuGE(cfg, tmp_path / "a").train()
    second = HuGE(cfg, tmp_path / "b").train()
    assert first["env_steps"] >= 600 and first["episodes"] % 2 == 0  # rounds of two episodes
    assert first["labels_used"] > 0
    for key in ("env_steps", "episodes", "final_distance", "labels_used"):
        assert first[key] == second[key], key
    assert first["rollouts"]["backend"] == "ray" and first["rollouts"]["nodes"] == 2
    # evaluations every eval_every episodes, as without workers
    rows = (tmp_path / "a" / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) == first["episodes"] // cfg.eval_every
