"""Where the episodes run: in the trainer's own env, or in ``RolloutWorker`` actors on Ray.

``LocalRollouts`` runs exploration and evaluation episodes one after another in the trainer's env
(the default, ``rollout_workers = 0``). ``RayRollouts`` runs them in ``rollout_workers`` Ray actors
of the class ``RolloutWorker`` (``ray::RolloutWorker`` in ``ps``), on this machine or across a
cluster, each with its own env, policy copy and explorer built from the run's config: a round of
exploration episodes runs side by side with the policy's current weights (put in the object store
once per round), and an evaluation's episodes are spread over the workers. Both give the trainer
the same interface; the HuGE loop asks for a round of ``size`` episodes and learns from them when
they are back.

A worker that dies (killed, out of memory, its node lost) is replaced by a new actor, which runs
the lost episode again from the same job (its reset seed and random stream), so the run's
trajectories, env steps and labels are what they would have been; one that cannot be brought back
ends the run with ``WorkerLost``.

Workers pay off where env steps are slow (the block tasks' picks and places; the earlier IK kitchen
ran 86 steps/s, 70% of an hour in rollouts and evaluation) with cores to spare; the policy and
goal-selector updates stay in the trainer process, and bound the speed-up (``huge bench rollouts``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from envs import make_env
from envs.base import HuGEEnvLike
from trainer.cluster import Cluster, ClusterError, connect, ray_module
from trainer.config import TrainConfig
from trainer.evaluate import (
    EvalEpisode,
    EvalResult,
    evaluate,
    evaluate_episode,
    reported_offset,
    summarize,
)
from trainer.explorer import Explorer
from trainer.policy import make_policy
from trainer.types import Trajectory


def build_explorer(env: HuGEEnvLike, cfg: TrainConfig) -> Explorer:
    return Explorer(env, explore_steps=cfg.explore_steps, sticky_prob=cfg.sticky_prob,
                    stuck_window=cfg.stuck_window, stuck_threshold=stuck_threshold(env, cfg),
                    reach_threshold=env.success_threshold, greedy_prob=cfg.return_greedy_prob)


def stuck_threshold(env: HuGEEnvLike, cfg: TrainConfig) -> float:
    return cfg.stuck_threshold if cfg.stuck_threshold is not None else env.stuck_threshold


def build_policy(env: HuGEEnvLike, cfg: TrainConfig, device: torch.device, *, average_decay: float | None = None):
    space = env.observation_space
    return make_policy(
        env.action_space, space["observation"].low, space["observation"].high,
        space["desired_goal"].low, space["desired_goal"].high, hidden=cfg.policy_hidden,
        fourier=cfg.policy_fourier, fourier_scale=cfg.policy_fourier_scale, lr=cfg.policy_lr,
        grad_clip=cfg.grad_clip, average_decay=cfg.policy_average if average_decay is None else average_decay,
        avoid_loops=cfg.greedy_avoids_loops, device=device)


@dataclass(frozen=True)
class Start:
    """An episode's start: the reset seed and the observation it gave in the trainer's env."""

    seed: int
    obs: dict


class LocalRollouts:
    """Episodes in the trainer's own env, one after another (one episode per round)."""

    size = 1

    def __init__(self, env: HuGEEnvLike, explorer: Explorer):
        self.env, self.explorer = env, explorer

    def explore(self, starts: list[Start], policy, breadcrumbs: list[np.ndarray], *, policy_budget: int,
                rng: np.random.Generator) -> list[Trajectory]:
        return [self.explorer.rollout(start.obs, policy, crumb, policy_budget=policy_budget, rng=rng)
                for start, crumb in zip(starts, breadcrumbs, strict=True)]

    def evaluate(self, policy, *, episodes: int, horizon: int, seed: int, reach_threshold: float) -> EvalResult:
        return evaluate(self.env, policy, episodes=episodes, horizon=horizon, seed=seed, reach_threshold=reach_threshold)

    def start(self) -> None:
        pass

    def stats(self) -> dict[str, Any]:
        return {"backend": "local", "workers": 0, "nodes": 1, "worker_restarts": 0}

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class ExploreJob:
    """One exploration episode: everything a worker needs to run it, and to run it again the same."""

    seed: int
    use_policy: bool
    breadcrumb: np.ndarray
    policy_budget: int
    rng_seed: int


@dataclass(frozen=True)
class EvalJob:
    """One greedy evaluation episode toward the task's goal."""

    seed: int
    horizon: int
    reach_threshold: float


class RolloutWorker:
    """One rollout worker: its own env, explorer and acting copy of the policy, built from the run's
    config. ``RayRollouts`` runs it as a Ray actor; it is a plain object, so it also runs here."""

    def __init__(self, cfg: TrainConfig):
        torch.set_num_threads(1)
        self.env = make_env(cfg.env, layout=cfg.layout, **cfg.env_kwargs)
        self.explorer = build_explorer(self.env, cfg)
        self.policy = build_policy(self.env, cfg, torch.device("cpu"), average_decay=0.0)
        self.version: int | None = None  # which round's weights the policy copy holds

    def where(self) -> dict[str, Any]:
        """The node this worker runs on and its process id."""
        return {"node": ray_module().get_runtime_context().get_node_id(), "pid": os.getpid()}

    def run(self, job: ExploreJob | EvalJob, version: int, weights: dict | None) -> tuple[Any, float]:
        """Run one episode with round ``version``'s weights (loaded once per round); returns the
        trajectory or the evaluation episode and the seconds it took here."""
        started = time.perf_counter()
        if weights is not None and version != self.version:
            self.policy.load_acting_weights({k: torch.tensor(v) for k, v in weights.items()})
            self.version = version
        if isinstance(job, ExploreJob):
            obs, _ = self.env.reset(seed=job.seed)
            result = self.explorer.rollout(obs, self.policy if job.use_policy else None, job.breadcrumb,
                                           policy_budget=job.policy_budget, rng=np.random.default_rng(job.rng_seed))
        else:
            result = evaluate_episode(self.env, self.policy, seed=job.seed, horizon=job.horizon,
                                      reach_threshold=job.reach_threshold)
        return result, time.perf_counter() - started

    def close(self) -> None:
        self.env.close()


class WorkerError(RuntimeError):
    """A rollout worker raised an error (its env or its episode failed); the message carries its traceback."""


class WorkerLost(RuntimeError):
    """A rollout worker died and could not be brought back."""


@dataclass
class _Slot:
    """One of the ``size`` worker places: its actor, and how often in a row its actor died."""

    actor: Any
    node: str
    deaths: int = 0


class RayRollouts:
    """``count`` RolloutWorker actors on Ray (one CPU each); a round is one episode per worker.

    Each exploration episode gets its own random stream, drawn from the trainer's generator, so a
    run is reproducible for a given seed and worker count (not across worker counts), whichever
    actor runs which episode and however often one is replaced."""

    def __init__(self, cfg: TrainConfig, count: int, *, address: str | None = None, reported_offset: float = 0.0,
                 max_restarts: int = 3,
                 start_timeout_s: float = 300.0):
        if count < 1:
            raise ValueError(f"rollout_workers must be >= 1 for rollout worker actors, got {count}")
        ray_module()  # fail now, not at the first round, when Ray is missing
        self.cfg, self.size, self.address = cfg, count, address
        self.reported_offset = reported_offset
        self.max_restarts, self.start_timeout_s = max_restarts, start_timeout_s
        self.cluster: Cluster | None = None
        self._slots: list[_Slot] = []
        self._actor_class: Any = None
        self._nodes: set[str] = set()
        self._restarts = 0
        self._version = 0
        # per kind of call (explore, evaluate): what a round costs, for the scaling model (BENCHMARKS.md)
        self.timings = {kind: {"rounds": 0, "episodes": 0, "put_s": 0.0, "round_s": 0.0, "episode_s": 0.0,
                               "slowest_episode_s": 0.0, "weights_bytes": 0, "result_bytes": 0}
                        for kind in ("explore", "evaluate")}

    # ---- start-up --------------------------------------------------------------------------------
    def start(self) -> None:
        """Join (or start) Ray and start the workers. Done on first use (and again after close), so
        building HuGE for a look at a checkpoint starts no Ray."""
        self.cluster = connect(self.address, local_cpus=max(os.cpu_count() or 1, self.size))
        cpus = self.cluster.cpus()
        if cpus < self.size:
            raise ClusterError(f"--workers {self.size} needs {self.size} CPUs (one per RolloutWorker), but the Ray "
                               f"cluster{'' if self.cluster.started else ' at ' + str(self.cluster.address)} has "
                               f"{cpus:g}: add nodes ('ray start --address HEAD:PORT') or ask for fewer workers")
        self._actor_class = ray_module().remote(num_cpus=1, max_restarts=0)(RolloutWorker)  # exported once
        actors = [self._new_actor() for _ in range(self.size)]
        places = self._wait_ready(actors)
        self._slots = [_Slot(actor, place["node"]) for actor, place in zip(actors, places, strict=True)]
        self._nodes.update(slot.node for slot in self._slots)

    def _new_actor(self):
        return self._actor_class.remote(self.cfg)

    def _wait_ready(self, actors: list) -> list[dict]:
        ray = ray_module()
        refs = [actor.where.remote() for actor in actors]
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=self.start_timeout_s)
        if len(ready) < len(refs):
            raise WorkerLost(f"only {len(ready)} of {len(refs)} rollout workers started within "
                             f"{self.start_timeout_s:.0f} s: the cluster has no free CPU for them")
        try:
            return ray.get(refs)
        except ray.exceptions.RayActorError as exc:
            raise WorkerError(f"a rollout worker could not start:\n{exc}") from None

    # ---- rounds ----------------------------------------------------------------------------------
    def explore(self, starts: list[Start], policy, breadcrumbs: list[np.ndarray], *, policy_budget: int,
                rng: np.random.Generator) -> list[Trajectory]:
        jobs = [ExploreJob(start.seed, policy is not None, np.asarray(crumb), policy_budget, int(rng.integers(2**63)))
                for start, crumb in zip(starts, breadcrumbs, strict=True)]
        return self._run("explore", jobs, None if policy is None else policy.acting_weights(greedy=False))

    def evaluate(self, policy, *, episodes: int, horizon: int, seed: int, reach_threshold: float) -> EvalResult:
        jobs = [EvalJob(seed + i, horizon, reach_threshold) for i in range(episodes)]
        results: list[EvalEpisode] = self._run("evaluate", jobs, policy.acting_weights(greedy=True))
        return summarize(results, reported_offset=self.reported_offset)

    def _run(self, kind: str, jobs: list, weights: dict | None) -> list:
        """Jobs in order over the workers, at most one in flight per worker; results in job order.
        The weights go into the object store once per call; a worker loads them with its first job.
        On an error the workers are closed (a later call starts fresh ones)."""
        try:
            if not self._slots:
                self.start()
            return self._dispatch(kind, jobs, weights)
        except BaseException:
            self.close()
            raise

    def _dispatch(self, kind: str, jobs: list, weights: dict | None) -> list:
        ray = ray_module()
        started = time.perf_counter()
        self._version += 1
        arrays = None if weights is None else {k: v.numpy() for k, v in weights.items()}
        ref = None if arrays is None else ray.put(arrays)
        put_s = time.perf_counter() - started
        results: list = [None] * len(jobs)
        in_flight: dict[Any, tuple[int, int]] = {}  # result ref -> (slot, job index)
        pending = iter(range(len(jobs)))

        def submit(slot: int, index: int) -> None:
            call = self._slots[slot].actor.run.remote(jobs[index], self._version, ref)
            in_flight[call] = (slot, index)

        for slot in range(min(self.size, len(jobs))):
            submit(slot, next(pending))
        slowest = 0.0
        while in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=1)
            slot, index = in_flight.pop(done[0])
            try:
                results[index], seconds = ray.get(done[0])
            except ray.exceptions.RayActorError as exc:  # the worker died: a new one runs the same job
                self._replace(slot, exc)
                submit(slot, index)
                continue
            except ray.exceptions.RayTaskError as exc:  # the episode raised: it would again
                raise WorkerError(f"a rollout worker failed:\n{exc}") from None
            self._slots[slot].deaths = 0  # an episode came back: the place works again
            self.timings[kind]["episode_s"] += seconds
            slowest = max(slowest, seconds)
            nxt = next(pending, None)
            if nxt is not None:
                submit(slot, nxt)
        t = self.timings[kind]
        t["rounds"] += 1
        t["episodes"] += len(jobs)
        t["put_s"] += put_s
        t["round_s"] += time.perf_counter() - started
        t["slowest_episode_s"] += slowest
        t["weights_bytes"] += 0 if arrays is None else sum(v.nbytes for v in arrays.values())
        t["result_bytes"] += sum(_nbytes(r) for r in results)
        return results

    def _replace(self, slot: int, exc: Exception) -> None:
        """A new actor in place of a dead one, anywhere on the cluster; WorkerLost when one place's
        actors died more than max_restarts times in a row (without an episode back in between)."""
        place = self._slots[slot]  # (an actor whose __init__ fails is caught by _wait_ready)
        if place.deaths >= self.max_restarts:
            raise WorkerLost(f"rollout worker {slot} died {place.deaths + 1} times in a row and was not brought back "
                             f"(the last time: {str(exc).splitlines()[0]}); the run's last checkpoint stands: "
                             "continue it with --resume once the cluster is healthy")
        with contextlib.suppress(Exception):
            ray_module().kill(place.actor, no_restart=True)
        actor = self._new_actor()
        node = self._wait_ready([actor])[0]["node"]
        self._slots[slot] = _Slot(actor, node, place.deaths + 1)
        self._nodes.add(node)
        self._restarts += 1

    # ---- the run's record ------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """summary.json's ``rollouts``: where the episodes ran, and what a round cost per kind of call
        (means per round: the weights' put, the whole round, its slowest episode, the rest as
        overhead, i.e. shipping and waiting, and the bytes each way)."""
        def per_round(t: dict) -> dict:
            n = max(t["rounds"], 1)
            return {"rounds": t["rounds"], "episodes": t["episodes"], "put_s": round(t["put_s"] / n, 6),
                    "round_s": round(t["round_s"] / n, 6), "slowest_episode_s": round(t["slowest_episode_s"] / n, 6),
                    "mean_episode_s": round(t["episode_s"] / max(t["episodes"], 1), 6),
                    "overhead_s": round((t["round_s"] - t["slowest_episode_s"]) / n, 6),
                    "weights_bytes": round(t["weights_bytes"] / n), "result_bytes": round(t["result_bytes"] / n)}

        return {"backend": "ray", "workers": self.size, "nodes": len(self._nodes), "worker_restarts": self._restarts,
                "address": self.address or os.environ.get("RAY_ADDRESS") or "local",
                "per_round": {kind: per_round(t) for kind, t in self.timings.items()}}

    def close(self) -> None:
        ray = ray_module()
        for place in self._slots:
            with contextlib.suppress(Exception):
                ray.kill(place.actor, no_restart=True)
        self._slots = []
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None


def _nbytes(result) -> int:
    """The arrays' bytes in a trajectory or an evaluation episode (what a worker sends back)."""
    values = [getattr(result, f.name) for f in dataclasses.fields(result)]
    return sum(v.nbytes for v in values if isinstance(v, np.ndarray))


def make_rollouts(cfg: TrainConfig, env: HuGEEnvLike, explorer: Explorer) -> LocalRollouts | RayRollouts:
    if cfg.rollout_workers < 0:
        raise ValueError(f"rollout_workers must be 0 (episodes in this process) or a number of rollout "
                         f"worker actors, got {cfg.rollout_workers}")
    if cfg.rollout_workers == 0:
        return LocalRollouts(env, explorer)
    return RayRollouts(cfg, cfg.rollout_workers, address=cfg.ray_address, reported_offset=reported_offset(env))
