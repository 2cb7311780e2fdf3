"""``huge bench robots``: HuGE with synthetic (oracle) labels on the robot tasks, beside the paper's table."""

from __future__ import annotations

import datetime as dt
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from huge.bench.common import machine_description, run_one, update_section
from trainer.config import TrainConfig
from trainer.metrics import read_metrics
from trainer.plots import plot_curves

# final distance to goal of HuGE in the paper (mean over 4 seeds) and its env-step budget per task
PAPER_HUGE = {"pusher": 0.11, "kitchen": 0.67, "block_stacking": 0.0, "bandu": 0.36}
PAPER_BUDGET = {"pusher": 1_000_000, "kitchen": 10_000_000, "block_stacking": 2_500_000, "bandu": 2_500_000}
TARGET = {"pusher": 0.11, "block_stacking": 0.05}  # issue 5: within the wall-clock budget, per seed


class ReusedRunMismatch(ValueError):
    """--reuse found a finished run trained under another configuration than the bench's command gives."""


def config_differences(saved: dict, expected: TrainConfig) -> list[str]:
    """Fields where a run's saved configuration differs from ``expected``, as "name: saved (bench: expected)".
    A field the run does not record (it predates the field) counts as its default."""
    want = json.loads(json.dumps(expected.to_dict()))
    defaults = json.loads(json.dumps(TrainConfig(env=expected.env).to_dict()))
    have = json.loads(json.dumps(saved, default=str))
    return [f"{name}: {have.get(name, defaults[name])!r} (bench: {value!r})" for name, value in want.items()
            if have.get(name, defaults[name]) != value]


def check_reused_run(env: str, seed: int, run_dir: Path, summary: dict, *, max_minutes: float, workers: int) -> None:
    """Refuse to put a run in the table that the bench's own command would not have trained."""
    from trainer.loop import checkpoint_config

    saved = summary.get("config") or checkpoint_config(run_dir)
    if saved is None:
        raise ReusedRunMismatch(f"--reuse: {run_dir} has a summary but neither its configuration nor a checkpoint; "
                                "rerun it without --reuse")
    expected = TrainConfig.for_env(env, mode="huge", feedback="oracle", seed=seed, max_env_steps=PAPER_BUDGET[env],
                                   max_minutes=max_minutes, stop_on_success=True, rollout_workers=workers)
    differences = config_differences(saved, expected)
    if differences:
        raise ReusedRunMismatch(
            f"--reuse: {run_dir} was trained under another configuration than this bench's command gives: "
            f"{'; '.join(differences)}. Rerun it without --reuse, or change the env's defaults (envs/registry.py) "
            "if that configuration is the one to report")


def run_robot_bench(*, envs: list[str], seeds: list[int], max_minutes: float, jobs: int, out: Path,
                    benchmarks_file: Path, console, reuse: bool = False, workers: int = 0) -> None:
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for env in envs:
        for seed in seeds:
            run_dir = out / f"{env}-s{seed}"
            cmd = [sys.executable, "-m", "huge.cli", "train", "--env", env, "--mode", "huge", "--feedback", "oracle",
                   "--seed", str(seed), "--max-env-steps", str(PAPER_BUDGET[env]), "--max-minutes", str(max_minutes),
                   "--stop-on-success", "--out", str(run_dir), "--quiet", *(["--workers", str(workers)] if workers else [])]
            runs.append((env, seed, run_dir, cmd))
    console.print(f"bench robots: {len(runs)} runs ({', '.join(envs)} x seeds {seeds}), {jobs} at a time, "
                  f"{max_minutes:g} min each at most")
    if reuse:  # before anything runs: a table is built from one configuration or not at all
        for env, seed, run_dir, _cmd in runs:
            summary_path = run_dir / "summary.json"
            if summary_path.exists():
                check_reused_run(env, seed, run_dir, json.loads(summary_path.read_text()), max_minutes=max_minutes,
                                 workers=workers)
    started = time.perf_counter()

    def launch(item):
        env, seed, run_dir, cmd = item
        run_dir.mkdir(parents=True, exist_ok=True)
        summary_path = run_dir / "summary.json"
        code = 0 if reuse and summary_path.exists() else run_one(cmd, run_dir / "train.log")
        if code != 0 or not summary_path.exists():
            console.print(f"[red]{env} seed {seed} failed (exit {code}); see {run_dir / 'train.log'}[/]")
            return None
        s = json.loads(summary_path.read_text())
        console.print(f"  {env} seed {seed}: final distance {s['final_distance']:.3f}, success {s['success_rate']:.2f}, "
                      f"{s['env_steps']:,} env steps, {s['labels_used']} labels, {s['wall_seconds']:.0f} s")
        return s

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        summaries = list(pool.map(launch, runs))
    elapsed = time.perf_counter() - started

    results: dict[str, list[dict]] = {e: [] for e in envs}
    for (env, _seed, _dir, _cmd), s in zip(runs, summaries, strict=True):
        if s is not None:
            results[env].append(s)
    pngs = []
    for env in envs:
        curves = {f"huge s{r['seed']}": read_metrics(out / f"{env}-s{r['seed']}" / "metrics.csv") for r in results[env]}
        if curves:
            png = out / f"{env}-curves.png"
            plot_curves(curves, png, title=f"{env} (HuGE, oracle labels)", threshold=results[env][0]["success_threshold"])
            pngs.append(str(png))
    command = (f"huge bench robots --envs {','.join(envs)} --seeds {','.join(map(str, seeds))} "
               f"--max-minutes {max_minutes:g} --jobs {jobs}" + (f" --workers {workers}" if workers else ""))
    if reuse:
        elapsed = sum(r["wall_seconds"] for rs in results.values() for r in rs) / max(jobs, 1)
    section = format_section(results, command=command, elapsed=elapsed, jobs=jobs, max_minutes=max_minutes, pngs=pngs,
                             workers=workers)
    update_section(benchmarks_file, f"robots:{','.join(envs)}", section)
    console.print(section)


def _cell(values, fmt="{:,.0f}"):
    """Per-seed values joined by " / "; a seed without one (never successful) keeps its place as "-"."""
    if all(v is None for v in values):
        return "-"
    return " / ".join("-" if v is None else fmt.format(v) for v in values)


def format_section(results: dict[str, list[dict]], *, command: str, elapsed: float, jobs: int, max_minutes: float,
                   pngs: list[str], workers: int = 0) -> str:
    lines = [
        "### robots: HuGE with synthetic (oracle) labels, beside the paper",
        "",
        f"- command: `{command}`",
        f"- date: {dt.date.today().isoformat()}; machine: {machine_description()}; {jobs} runs side by side, "
        f"1 torch thread each; about {elapsed / 60:.0f} min in all",
        f"- each run: `huge train --env ENV --mode huge --feedback oracle --seed S --max-env-steps <paper budget> "
        f"--max-minutes {max_minutes:g} --stop-on-success{f' --workers {workers}' if workers else ''}`; final distance = mean shaped distance of a final "
        "20-episode greedy evaluation (the paper's measure; lower is better); per seed values separated by /",
        "",
        "| task | paper HuGE final distance (1 budget, 4 seeds) | ours: final distance | final success "
        "| env steps (budget) | env steps to success | labels | wall-clock min | target |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for env, runs in results.items():
        if not runs:
            continue
        dist = [r["final_distance"] for r in runs]
        target = TARGET.get(env)
        verdict = "record how far 1 h gets" if target is None else (
            f"<= {target:g}: " + ("met" if all(d <= target for d in dist) else "missed"))
        lines.append(
            f"| {env} | {PAPER_HUGE[env]:g} ({PAPER_BUDGET[env]:,}) | {_cell(dist, '{:.3f}')} "
            f"(mean {np.mean(dist):.3f}) | {_cell([r['success_rate'] for r in runs], '{:.2f}')} "
            f"| {_cell([r['env_steps'] for r in runs])} | {_cell([r['env_steps_to_success'] for r in runs])} "
            f"| {_cell([r['labels_used'] for r in runs])} | {_cell([r['wall_seconds'] / 60 for r in runs], '{:.1f}')} "
            f"| {verdict} |")
    lines += ["", "Where the time goes (seconds, per seed): " + "; ".join(
        f"{env} s{r['seed']}: " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["time_breakdown_seconds"].items()))
        for env, runs in results.items() for r in runs)]
    if pngs:
        lines += ["", "Curves: " + ", ".join(f"`{p}`" for p in pngs)]
    return "\n".join(lines) + "\n"
