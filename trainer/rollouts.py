"""Where the episodes run: in the trainer's own env, or in rollout worker processes.

``LocalRollouts`` runs exploration and evaluation episodes one after another in the trainer's env
(the default, ``rollout_workers = 0``). ``WorkerRollouts`` runs them in ``rollout_workers``
processes, each with its own env, policy copy and explorer built from the same config: a round of
exploration episodes runs side by side with the policy's current weights, and an evaluation's
episodes are spread over the workers. Both give the trainer the same interface; the HuGE loop
asks for a round of ``size`` episodes and learns from them when they are back.

Workers pay off where env steps are slow (the kitchen: 86 steps/s, 70% of an hour in rollouts and
evaluation) on a machine with cores to spare; the policy and goal-selector updates stay in the
trainer process.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection
import signal
import traceback
from dataclasses import dataclass

import numpy as np
import torch

from envs import make_env
from envs.base import HuGEEnvLike
from trainer.config import TrainConfig
from trainer.evaluate import EvalEpisode, EvalResult, evaluate, evaluate_episode, summarize
from trainer.explorer import Explorer
from trainer.policy import make_policy
from trainer.types import Trajectory


def build_explorer(env: HuGEEnvLike, cfg: TrainConfig) -> Explorer:
    return Explorer(env, explore_steps=cfg.explore_steps, sticky_prob=cfg.sticky_prob,
                    stuck_window=cfg.stuck_window, stuck_threshold=stuck_threshold(env, cfg),
                    reach_threshold=env.success_threshold)


def stuck_threshold(env: HuGEEnvLike, cfg: TrainConfig) -> float:
    return cfg.stuck_threshold if cfg.stuck_threshold is not None else env.stuck_threshold


def build_policy(env: HuGEEnvLike, cfg: TrainConfig, device: torch.device, *, average_decay: float | None = None):
    space = env.observation_space
    return make_policy(
        env.action_space, space["observation"].low, space["observation"].high,
        space["desired_goal"].low, space["desired_goal"].high, hidden=cfg.policy_hidden,
        fourier=cfg.policy_fourier, fourier_scale=cfg.policy_fourier_scale, lr=cfg.policy_lr,
        grad_clip=cfg.grad_clip, average_decay=cfg.policy_average if average_decay is None else average_decay,
        device=device)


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

    def close(self) -> None:
        pass


class WorkerError(RuntimeError):
    """A rollout worker failed; the message carries its traceback."""


class WorkerRollouts:
    """``count`` worker processes (spawned, one torch thread each); a round is one episode per worker.

    Each exploration episode gets its own random stream, drawn from the trainer's generator, so a
    run is reproducible for a given seed and worker count (not across worker counts)."""

    def __init__(self, cfg: TrainConfig, count: int):
        if count < 1:
            raise ValueError(f"rollout_workers must be >= 1 for worker processes, got {count}")
        self.cfg, self.size = cfg, count
        self._conns: list = []
        self._procs: list = []

    def _start(self) -> None:
        """Started on first use (and again after close): building HuGE for a look at a checkpoint
        starts no processes."""
        ctx = mp.get_context("spawn")  # no fork after torch / MuJoCo / PyBullet are initialised
        cfg, count = self.cfg, self.size
        for i in range(count):
            ours, theirs = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(theirs, cfg), name=f"huge-rollout-{i}", daemon=True)
            proc.start()
            theirs.close()
            self._conns.append(ours)
            self._procs.append(proc)
        for conn in self._conns:
            self._receive(conn)  # "ready": the env and the policy copy are built

    def explore(self, starts: list[Start], policy, breadcrumbs: list[np.ndarray], *, policy_budget: int,
                rng: np.random.Generator) -> list[Trajectory]:
        jobs = [("explore", start.seed, policy is not None, np.asarray(crumb), policy_budget,
                 int(rng.integers(2**63))) for start, crumb in zip(starts, breadcrumbs, strict=True)]
        return self._run(jobs, None if policy is None else policy.acting_weights(greedy=False))

    def evaluate(self, policy, *, episodes: int, horizon: int, seed: int, reach_threshold: float) -> EvalResult:
        jobs = [("evaluate", seed + i, horizon, reach_threshold) for i in range(episodes)]
        results: list[EvalEpisode] = self._run(jobs, policy.acting_weights(greedy=True))
        return summarize(results)

    def _run(self, jobs: list[tuple], weights: dict | None) -> list:
        """Jobs in order over the workers, at most one in flight per worker; results in job order.
        Each worker that gets a job first gets the policy's weights (once per call). On any failure
        the workers are closed (a later call starts fresh ones, with no stale replies in the pipes)."""
        try:
            if not self._conns:
                self._start()
            return self._dispatch(jobs, weights)
        except BaseException:
            self.close()
            raise

    def _dispatch(self, jobs: list[tuple], weights: dict | None) -> list:
        results: list = [None] * len(jobs)
        busy: dict[int, int] = {}  # worker -> job index
        pending = iter(range(len(jobs)))
        for w in range(min(self.size, len(jobs))):
            busy[w] = next(pending)
            if weights is not None:
                self._conns[w].send(("weights", weights))
            self._conns[w].send(jobs[busy[w]])
        while busy:
            for conn in mp.connection.wait([self._conns[w] for w in busy]):
                w = self._conns.index(conn)
                results[busy.pop(w)] = self._receive(conn)
                nxt = next(pending, None)
                if nxt is not None:
                    busy[w] = nxt
                    conn.send(jobs[nxt])
        return results

    def _receive(self, conn):
        try:
            status, payload = conn.recv()
        except EOFError:
            raise WorkerError("a rollout worker exited unexpectedly (out of memory, or killed?)") from None
        if status == "error":
            raise WorkerError(f"a rollout worker failed:\n{payload}")
        return payload

    def close(self) -> None:
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):
                conn.send(("close",))
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
        self._conns, self._procs = [], []


def make_rollouts(cfg: TrainConfig, env: HuGEEnvLike, explorer: Explorer) -> LocalRollouts | WorkerRollouts:
    if cfg.rollout_workers < 0:
        raise ValueError(f"rollout_workers must be 0 (episodes in this process) or a number of worker "
                         f"processes, got {cfg.rollout_workers}")
    return WorkerRollouts(cfg, cfg.rollout_workers) if cfg.rollout_workers > 0 else LocalRollouts(env, explorer)


def _worker_main(conn, cfg: TrainConfig) -> None:
    """A worker's life: build the env, explorer and an acting policy copy, then serve jobs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the trainer's to handle; it closes us
    try:
        torch.set_num_threads(1)
        env = make_env(cfg.env, layout=cfg.layout, **cfg.env_kwargs)
        explorer = build_explorer(env, cfg)
        policy = build_policy(env, cfg, torch.device("cpu"), average_decay=0.0)
        conn.send(("ok", "ready"))
    except Exception:  # noqa: BLE001 - reported to the trainer, which raises it
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            job = conn.recv()
        except EOFError:  # the trainer is gone
            return
        if job[0] == "close":
            env.close()
            return
        if job[0] == "weights":  # no reply: the job that follows uses them
            policy.load_acting_weights(job[1])
            continue
        try:
            conn.send(("ok", _serve(job, env, explorer, policy)))
        except Exception:  # noqa: BLE001
            conn.send(("error", traceback.format_exc()))


def _serve(job: tuple, env: HuGEEnvLike, explorer: Explorer, policy):
    if job[0] == "explore":
        _, seed, use_policy, breadcrumb, policy_budget, rng_seed = job
        obs, _ = env.reset(seed=seed)
        return explorer.rollout(obs, policy if use_policy else None, breadcrumb,
                                policy_budget=policy_budget, rng=np.random.default_rng(rng_seed))
    if job[0] == "evaluate":
        _, seed, horizon, reach_threshold = job
        return evaluate_episode(env, policy, seed=seed, horizon=horizon, reach_threshold=reach_threshold)
    raise ValueError(f"unknown rollout job {job[0]!r}")
