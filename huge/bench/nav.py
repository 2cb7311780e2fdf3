"""``huge bench nav``: modes x seeds side by side, a paper-style table in BENCHMARKS.md, a PNG."""

from __future__ import annotations

import datetime as dt
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from huge.bench.common import machine_description, median, number, run_one, update_section
from trainer.metrics import read_metrics
from trainer.plots import plot_curves


def run_nav_bench(*, env: str, modes: list[str], seeds: list[int], max_env_steps: int, noise: float, jobs: int,
                  stop_on_success: bool, out: Path, benchmarks_file: Path, overrides: dict, console,
                  reuse: bool = False) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tag = f"{env}-noise{noise:g}"
    runs = []
    for mode in modes:
        for seed in seeds:
            run_dir = out / tag / f"{mode}-s{seed}"
            cmd = [sys.executable, "-m", "huge.cli", "train", "--env", env, "--mode", mode, "--seed", str(seed),
                   "--max-env-steps", str(max_env_steps), "--noise", str(noise), "--out", str(run_dir), "--quiet",
                   "--stop-on-success" if stop_on_success else "--no-stop-on-success"]
            for key, value in overrides.items():
                cmd += ["--set", f"{key}={json.dumps(value)}"]
            runs.append((mode, seed, run_dir, cmd))
    console.print(f"bench nav: {len(runs)} runs ({', '.join(modes)} x seeds {seeds}), {jobs} at a time, "
                  f"budget {max_env_steps:,} env steps")
    started = time.perf_counter()

    def launch(item):
        mode, seed, run_dir, cmd = item
        run_dir.mkdir(parents=True, exist_ok=True)
        summary_path = run_dir / "summary.json"
        code = 0 if reuse and summary_path.exists() else run_one(cmd, run_dir / "train.log")
        if code != 0 or not summary_path.exists():
            console.print(f"[red]{mode} seed {seed} failed (exit {code}); see {run_dir / 'train.log'}[/]")
            return None
        s = json.loads(summary_path.read_text())
        console.print(f"  {mode:8s} seed {seed}: solved={s['solved']} steps_to_success={s['env_steps_to_success']} "
                      f"labels={s['labels_used']} wall={s['wall_seconds']}s final_dist={s['final_distance']:.3f}")
        return s

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        summaries = list(pool.map(launch, runs))
    elapsed = time.perf_counter() - started

    results: dict[str, list[dict]] = {m: [] for m in modes}
    curves: dict[str, list[dict]] = {}
    for (mode, seed, run_dir, _), s in zip(runs, summaries, strict=True):
        if s is None:
            continue
        results[mode].append(s)
        if (run_dir / "metrics.csv").exists():
            curves[f"{mode} s{seed}"] = read_metrics(run_dir / "metrics.csv")
    png = out / f"{tag}-curves.png"
    threshold = next((r["success_threshold"] for rs in results.values() for r in rs), None)
    plot_curves(curves, png, title=f"{env} (noise {noise:g})", threshold=threshold)

    command = ("huge bench nav " + f"--env {env} --modes {','.join(modes)} --seeds {','.join(map(str, seeds))} "
               f"--max-env-steps {max_env_steps} --noise {noise:g} --jobs {jobs}"
               + ("" if stop_on_success else " --no-stop-on-success")
               + "".join(f" --set {k}={json.dumps(v)}" for k, v in overrides.items()))
    if reuse:  # the table was rebuilt from earlier runs: their own wall-clock figures stand, not this one's
        elapsed = sum(r["wall_seconds"] for rs in results.values() for r in rs) / max(jobs, 1)
    section = format_section(env=env, noise=noise, results=results, command=command, png=png,
                             elapsed=elapsed, jobs=jobs, max_env_steps=max_env_steps)
    update_section(benchmarks_file, f"nav:{tag}:{','.join(modes)}", section)
    console.print(section)
    console.print(f"recorded in {benchmarks_file}; curves: {png}")


def format_section(*, env, noise, results, command, png, elapsed, jobs, max_env_steps) -> str:
    lines = [
        f"### nav: {env}, label noise sigma = {noise:g}",
        "",
        f"- command: `{command}`",
        f"- date: {dt.date.today().isoformat()}; machine: {machine_description()}; {jobs} runs side by side, "
        f"1 torch thread each; whole benchmark about {elapsed:.0f} s",
        f"- budget {max_env_steps:,} env steps per run; 'to success' = at the first evaluation with success rate "
        ">= 0.9 (medians over the seeds that got there); solved = the final 20-episode greedy evaluation has "
        f"success rate >= 0.9 and mean final distance <= the success threshold; curves: `{png}`",
        "",
        "| mode | reached eval success >= 0.9 | solved (final eval) | final distance (mean +- std) "
        "| env steps to success (median, max) | labels to success (median, max) "
        "| wall-clock to success s (median, max) | wall-clock per run s (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for mode, runs in results.items():
        if not runs:
            lines.append(f"| {mode} | 0/0 | 0/0 | - | - | - | - | - |")
            continue
        dist = np.array([r["final_distance"] for r in runs])
        reached = [r for r in runs if r["env_steps_to_success"] is not None]
        solved = [r for r in runs if r["solved"]]
        steps = [r["env_steps_to_success"] for r in reached]
        labels = [r["labels_to_success"] for r in reached]
        secs = [r["seconds_to_success"] for r in reached]
        walls = [r["wall_seconds"] for r in runs]
        labels_cell = "-" if mode != "huge" else f"{number(median(labels))}, {number(max(labels) if labels else None)}"
        lines.append(
            f"| {mode} | {len(reached)}/{len(runs)} | {len(solved)}/{len(runs)} | {dist.mean():.3f} +- {dist.std():.3f} "
            f"| {number(median(steps))}, {number(max(steps) if steps else None)} | {labels_cell} "
            f"| {number(median(secs), 1)}, {number(max(secs) if secs else None, 1)} | {number(median(walls), 1)} |"
        )
    lines += ["", "Per seed (final success rate / mean final distance / env steps to success / labels / wall s): "
              + "; ".join(f"{m} s{r['seed']}: {r['success_rate']:.2f} / {r['final_distance']:.3f} / "
                          f"{number(r['env_steps_to_success'])} / {r['labels_used']} / {r['wall_seconds']:.0f}"
                          for m, rs in results.items() for r in rs)]
    # where the time goes (huge mode, median seconds per part)
    huge_runs = results.get("huge") or next((r for r in results.values() if r), [])
    if huge_runs:
        parts = sorted({k for r in huge_runs for k in r["time_breakdown_seconds"]})
        med = {p: median([r["time_breakdown_seconds"].get(p, 0.0) for r in huge_runs]) for p in parts}
        total = sum(v for v in med.values() if v) or 1.0
        lines += ["", "Where the time goes (" + huge_runs[0]["mode"] + ", median seconds per run): "
                  + ", ".join(f"{p} {med[p]:.1f} ({100 * med[p] / total:.0f}%)" for p in parts)]
    return "\n".join(lines) + "\n"

