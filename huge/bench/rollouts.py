"""``huge bench rollouts``: exploration and evaluation env steps/s in the trainer's process and with
RolloutWorker actors on Ray, on one env, with an untrained policy (no learning: the rollouts
alone); what a round costs beyond its episodes (the weights' put, shipping trajectories back,
waiting); the learner's update time per episode; and from those, a scaling model of a cluster.

The run is kept as JSON under docs/benchmarks/runs/rollouts/, and its section of the page is built
from that record alone (``rollout_section``)."""

from __future__ import annotations

import datetime as dt
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from envs import make_env
from huge.bench.common import machine_description, record_note, update_section
from trainer.config import TrainConfig
from trainer.loop import HuGE
from trainer.rollouts import LocalRollouts, RayRollouts, Start, build_explorer, build_policy

# the paper's Kitchen budget: "10M steps" counted as max_path_length per episode (the reference's
# huge/algo/huge.py), about 50,000 episodes
PAPER_KITCHEN_EPISODES = 50_000
MODEL_WORKERS = (8, 32, 128)


def measure(env_name: str, workers: int, *, episodes: int, repeats: int, ray_address: str | None = None) -> dict:
    torch.set_num_threads(1)
    cfg = TrainConfig.for_env(env_name, rollout_workers=workers)
    env = make_env(env_name)
    horizon = int(cfg.horizon or env.max_episode_steps)
    policy = build_policy(env, cfg, torch.device("cpu"))
    t0 = time.perf_counter()
    rollouts = (RayRollouts(cfg, workers, address=ray_address) if workers
                else LocalRollouts(env, build_explorer(env, cfg)))
    rng = np.random.default_rng(0)
    explore_rates, eval_rates, lengths = [], [], []
    try:
        rollouts.start()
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
                steps += sum(tr.steps_taken for tr in trajectories)
                lengths += [tr.length for tr in trajectories]
                done += n
            explore_rates.append(steps / (time.perf_counter() - t))
            t = time.perf_counter()
            result = rollouts.evaluate(policy, episodes=episodes, horizon=horizon, seed=50_000 + 1000 * r,
                                       reach_threshold=env.success_threshold)
            eval_rates.append(result.env_steps / (time.perf_counter() - t))
        per_round = rollouts.stats().get("per_round")
    finally:
        rollouts.close()
        env.close()
    return {"env": env_name, "workers": workers, "explore": statistics.median(explore_rates),
            "eval": statistics.median(eval_rates), "startup_s": startup, "mean_length": float(np.mean(lengths)),
            "per_round": per_round}


def measure_learner(env_name: str, *, updates: int = 200) -> dict:
    """The learner's work per exploration episode, in this process: policy_updates_per_episode GCSL
    updates, and a goal-selector update (with its batch of synthetic labels) every label_every
    episodes, on a buffer of random-action episodes."""
    torch.set_num_threads(1)
    cfg = TrainConfig.for_env(env_name, max_env_steps=10**9)
    with tempfile.TemporaryDirectory() as tmp:
        run = HuGE(cfg, Path(tmp))
        rng = np.random.default_rng(0)
        for seed in range(max(cfg.random_episodes, 10)):
            obs, _ = run.env.reset(seed=seed)
            run.buffer.add(run.explorer.rollout(obs, None, obs["desired_goal"], policy_budget=1, rng=rng))
        run.goal = obs["desired_goal"]
        t = time.perf_counter()
        for _ in range(updates):
            run.policy.update(run.buffer.sample(cfg.policy_batch, rng))
        update_s = (time.perf_counter() - t) / updates
        selector = []
        for _ in range(5):
            labels = run.feedback.request(run._make_queries())
            t = time.perf_counter()
            run._ingest(labels)
            selector.append(time.perf_counter() - t)
        run.metrics.close()
    return {"policy_update_s": update_s, "policy_updates_per_episode": cfg.policy_updates_per_episode,
            "selector_update_s": statistics.median(selector), "label_every": cfg.label_every,
            "eval_every": cfg.eval_every, "eval_episodes": cfg.eval_episodes,
            "per_episode_s": cfg.policy_updates_per_episode * update_s + statistics.median(selector) / cfg.label_every}


def scaling_model(record: dict) -> dict:
    """Episodes per second and the paper's Kitchen budget's wall-clock for W workers, from the
    measured costs: a round of W episodes takes the slowest episode's time, plus the round's
    overhead (a + b W, fitted to the measured rounds), plus W episodes' learner work (serial, in
    the trainer); evaluation adds eval_episodes greedy episodes every eval_every episodes, spread
    over the workers."""
    rows = {r["workers"]: r for r in record["rows"]}
    learner = record["learner"]
    ray_rows = sorted(w for w in rows if w > 0)
    one = rows[ray_rows[0]]["per_round"]["explore"]
    episode_s = one["mean_episode_s"]  # one episode's own time on a worker
    slow = max((rows[w]["per_round"]["explore"]["slowest_episode_s"] / max(rows[w]["per_round"]["explore"]["mean_episode_s"], 1e-9)
                for w in ray_rows), default=1.0)  # the slowest of a round against the mean
    if len(ray_rows) >= 2:
        w1, w2 = ray_rows[0], ray_rows[-1]
        o1, o2 = rows[w1]["per_round"]["explore"]["overhead_s"], rows[w2]["per_round"]["explore"]["overhead_s"]
        b = max((o2 - o1) / (w2 - w1), 0.0)
        a = max(o1 - b * w1, 0.0)
    else:
        a, b = one["overhead_s"], 0.0
    eval_episode_s = rows[ray_rows[0]]["per_round"]["evaluate"]["mean_episode_s"]
    learn = learner["per_episode_s"]
    local_rate = rows[0]["explore"] / rows[0]["mean_length"] if 0 in rows else None  # episodes/s, no learning
    local_episode_s = 1.0 / local_rate if local_rate else episode_s
    evals_per_episode = learner["eval_episodes"] / learner["eval_every"]

    def seconds_per_episode(w: int) -> float:
        if w == 0:
            return local_episode_s + learn + evals_per_episode * local_episode_s
        round_s = (slow if w > 1 else 1.0) * episode_s + a + b * w + w * learn
        return round_s / w + evals_per_episode * eval_episode_s / min(w, learner["eval_episodes"])

    base = seconds_per_episode(0)
    predicted = [{"workers": w, "episodes_per_s": 1.0 / seconds_per_episode(w), "speedup": base / seconds_per_episode(w),
                  "paper_budget_h": PAPER_KITCHEN_EPISODES * seconds_per_episode(w) / 3600}
                 for w in sorted({0, *ray_rows, *MODEL_WORKERS})]
    # the learner's share of a round (W x learn) passes the rest (slowest episode + overhead) at
    bound = (slow * episode_s + a) / (learn - b) if learn > b else None
    return {"episode_s": episode_s, "slowest_factor": slow, "overhead_a_s": a, "overhead_b_s": b, "learn_s": learn,
            "eval_episode_s": eval_episode_s, "learner_bound_workers": bound,
            "max_episodes_per_s": 1.0 / (learn + b), "predicted": predicted}


def run_rollout_bench(*, env: str, workers: list[int], episodes: int, repeats: int, benchmarks_file: Path,
                      console, kept: Path | None = None, ray_address: str | None = None) -> dict:
    rows = []
    for w in workers:
        rows.append(measure(env, w, episodes=episodes, repeats=repeats, ray_address=ray_address))
        r = rows[-1]
        extra = ""
        if r["per_round"]:
            e = r["per_round"]["explore"]
            extra = (f"; per round: put {1e3 * e['put_s']:.2f} ms, overhead {1e3 * e['overhead_s']:.1f} ms, "
                     f"weights {e['weights_bytes'] / 1e3:.0f} kB, trajectories back {e['result_bytes'] / 1e3:.0f} kB")
        console.print(f"  {env}, {w} workers: exploration {r['explore']:,.0f} env steps/s, evaluation "
                      f"{r['eval']:,.0f} env steps/s (start-up {r['startup_s']:.1f} s){extra}")
    learner = measure_learner(env)
    console.print(f"  learner: {1e3 * learner['policy_update_s']:.1f} ms per policy update, "
                  f"{learner['per_episode_s']:.2f} s per episode")
    command = (f"huge bench rollouts --env {env} --workers {','.join(map(str, workers))} --episodes {episodes} "
               f"--repeats {repeats}" + (f" --ray-address {ray_address}" if ray_address else ""))
    record = {"bench": "rollouts", "command": command, "env": env, "date": dt.date.today().isoformat(),
              "machine": machine_description(), "episodes": episodes, "repeats": repeats, "rows": rows,
              "learner": learner}
    if kept is not None:
        kept.mkdir(parents=True, exist_ok=True)
        (kept / f"{env}.json").write_text(json.dumps(record, indent=2) + "\n")
    section = rollout_section(record)
    update_section(benchmarks_file, f"rollouts:{env}", section)
    console.print(section)
    return record


def bound_text(model: dict) -> str:
    w = model["learner_bound_workers"]
    if w is None:
        return "**The learner never bounds it** (the overhead per worker outgrows it)"
    if w < 1:
        return (f"**The learner bounds it from the first worker** (its share of a round passes the episodes' and "
                f"the overhead's at W = {w:.1f})")
    return f"**The learner bounds it from about W = {w:.0f}** (its share of a round passes the episodes' and the overhead's)"


def rollout_table(folder: Path, env: str) -> str:
    """The page's section for one env's rollout bench, from its kept record alone."""
    path = folder / f"{env}.json"
    if not path.exists():
        return f"### rollouts: {env}\n\nNo kept run in `{path}`.\n"
    return rollout_section(json.loads(path.read_text()))


def rollout_section(record: dict) -> str:
    """One table: the measured rows (0 workers = the trainer's own env), then the model's rows for
    larger clusters, with the costs the model is built from in the text under it."""
    rows, env = record["rows"], record["env"]
    base = rows[0]
    model = scaling_model(record) if any(r["workers"] > 0 for r in rows) and rows[0]["workers"] == 0 else None
    predicted = {p["workers"]: p for p in model["predicted"]} if model else {}
    lines = [
        f"### rollouts: {env}, episodes in the trainer's process and in RolloutWorker actors on Ray",
        "",
        f"`{record['command']}` ({record['date']}, {record['machine']}; medians over {record['repeats']} repeats of "
        f"{record['episodes']} exploration and {record['episodes']} greedy evaluation episodes, untrained policy, no "
        "learning; ratios against 0 workers; a round's overhead is its time less its slowest episode: the weights' "
        "put, shipping, waiting). The last column is the model's (below), learning included."
        + record_note(record),
        "",
        "| workers | exploration env steps/s (ratio) | evaluation env steps/s (ratio) | start-up s "
        "| overhead per round ms (weights put) | weights / trajectories per round kB | learning run: episodes/s "
        f"(speed-up), hours per {PAPER_KITCHEN_EPISODES:,} episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = (r.get("per_round") or {}).get("explore")
        cost = (f"{1e3 * e['overhead_s']:.1f} ({1e3 * e['put_s']:.2f}) | {e['weights_bytes'] / 1e3:.0f} / "
                f"{e['result_bytes'] / 1e3:.0f}") if e else "- | -"
        p = predicted.get(r["workers"])
        run = f"{p['episodes_per_s']:.3f} ({p['speedup']:.1f}x), {p['paper_budget_h']:,.0f}" if p else "-"
        lines.append(f"| {r['workers']} | {r['explore']:,.1f} ({r['explore'] / base['explore']:.2f}) | {r['eval']:,.1f} "
                     f"({r['eval'] / base['eval']:.2f}) | {r['startup_s']:.1f} | {cost} | {run} |")
    if model:
        for w in MODEL_WORKERS:
            p = predicted[w]
            lines.append(f"| {w} (model) | - | - | - | - | - | {p['episodes_per_s']:.3f} ({p['speedup']:.1f}x), "
                         f"{p['paper_budget_h']:,.0f} |")
        ln = record["learner"]
        lines += [
            "",
            f"The model: a round of W episodes takes its slowest episode ({model['episode_s']:.2f} s on a worker, x "
            f"{model['slowest_factor']:.2f} for the slowest of a round), the overhead ({1e3 * model['overhead_a_s']:.0f} ms "
            f"+ {1e3 * model['overhead_b_s']:.1f} ms per worker, fitted to the measured rounds) and W episodes of "
            f"learning in the trainer, one after another: {1e3 * ln['policy_update_s']:.1f} ms per policy update x "
            f"{ln['policy_updates_per_episode']}, plus a {ln['selector_update_s']:.2f} s goal-selector update every "
            f"{ln['label_every']} episodes, **{model['learn_s']:.2f} s per episode**; evaluation adds "
            f"{ln['eval_episodes']} episodes every {ln['eval_every']}, spread over the workers. "
            f"{PAPER_KITCHEN_EPISODES:,} episodes is the paper's Kitchen budget (10M steps as it counts them). "
            f"{bound_text(model)}: beyond, episodes/s "
            f"approach {model['max_episodes_per_s']:.2f} whatever the cluster's size. A faster learner moves the bound: its updates on a GPU (`--set device=cuda`; "
            "not measured, this machine has none), or fewer updates of larger batches (untried). On a cluster: README, "
            f"\"On a Ray cluster\" (`huge train --env {env} --workers 32 --ray-address HEAD:6380 --set device=cuda`).",
        ]
    return "\n".join(lines) + "\n"
