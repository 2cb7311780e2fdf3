"""``huge bench rollouts``: exploration and evaluation env steps/s in the trainer's process and with
rollout worker processes, on one env, with an untrained policy (no learning: the rollouts alone)."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch

from envs import make_env
from huge.bench.common import machine_description, update_section
from trainer.config import TrainConfig
from trainer.rollouts import LocalRollouts, RayRollouts, Start, build_explorer, build_policy


def measure(env_name: str, workers: int, *, episodes: int, repeats: int) -> dict:
    torch.set_num_threads(1)
    cfg = TrainConfig.for_env(env_name, rollout_workers=workers)
    env = make_env(env_name)
    horizon = int(cfg.horizon or env.max_episode_steps)
    policy = build_policy(env, cfg, torch.device("cpu"))
    t0 = time.perf_counter()
    rollouts = RayRollouts(cfg, workers) if workers else LocalRollouts(env, build_explorer(env, cfg))
    rng = np.random.default_rng(0)
    explore_rates, eval_rates = [], []
    try:
        rollouts.evaluate(policy, episodes=rollouts.size, horizon=2, seed=0, reach_threshold=0.0)  # start-up
        startup = time.perf_counter() - t0
        for r in range(repeats):
            steps, done, t = 0, 0, time.perf_counter()
            while done < episodes:
                n = min(rollouts.size, episodes - done)
                seeds = [1000 * r + done + i for i in range(n)]
                starts = [Start(s, env.reset(seed=s)[0]) for s in seeds]
                crumbs = [start.obs["desired_goal"] for start in starts]
                trajectories = rollouts.explore(starts, policy, crumbs, policy_budget=max(horizon - cfg.explore_steps, 1),
                                                rng=rng)
                steps += sum(tr.length for tr in trajectories)
                done += n
            explore_rates.append(steps / (time.perf_counter() - t))
            t = time.perf_counter()
            result = rollouts.evaluate(policy, episodes=episodes, horizon=horizon, seed=50_000 + 1000 * r,
                                       reach_threshold=env.success_threshold)
            eval_rates.append(result.env_steps / (time.perf_counter() - t))
    finally:
        rollouts.close()
        env.close()
    return {"env": env_name, "workers": workers, "explore": statistics.median(explore_rates),
            "eval": statistics.median(eval_rates), "startup_s": startup}


def run_rollout_bench(*, env: str, workers: list[int], episodes: int, repeats: int, benchmarks_file: Path,
                      console) -> list[dict]:

    rows = []
    for w in workers:
        rows.append(measure(env, w, episodes=episodes, repeats=repeats))
        r = rows[-1]
        console.print(f"  {env}, {w} workers: exploration {r['explore']:,.0f} env steps/s, evaluation "
                      f"{r['eval']:,.0f} env steps/s (start-up {r['startup_s']:.1f} s)")
    base = rows[0]
    lines = [
        f"### rollouts: {env}, episodes in the trainer's process and in rollout workers",
        "",
        f"`huge bench rollouts --env {env} --workers {','.join(map(str, workers))} --episodes {episodes} "
        f"--repeats {repeats}` ({time.strftime('%Y-%m-%d')}, {machine_description()}; medians over {repeats} "
        f"repeats of {episodes} exploration episodes and {episodes} greedy evaluation episodes with an untrained "
        "policy; 0 workers = the trainer's own env; ratios against the first row)",
        "",
        "| workers | exploration env steps/s | ratio | evaluation env steps/s | ratio | worker start-up s |",
        "|---|---|---|---|---|---|",
        *[f"| {r['workers']} | {r['explore']:,.1f} | {r['explore'] / base['explore']:.2f} | {r['eval']:,.1f} | "
          f"{r['eval'] / base['eval']:.2f} | {r['startup_s']:.1f} |" for r in rows],
    ]
    section = "\n".join(lines) + "\n"
    update_section(benchmarks_file, f"rollouts:{env}", section)
    console.print(section)
    return rows
