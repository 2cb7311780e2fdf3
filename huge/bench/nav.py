"""``huge bench nav``: modes x seeds side by side on a 2-D map; the runs are kept under
docs/benchmarks/runs/<env>-noise<sigma>/ and its table on the page is rebuilt from them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from envs.task import is_outside, signature
from huge.bench.common import (
    median,
    number,
    page_holding,
    picture,
    read_kept_runs,
    read_record,
    record_note,
    update_section,
)
from huge.bench.training import TrainingRun, acting_note, check_config, train_and_keep
from trainer.config import TrainConfig
from trainer.metrics import read_metrics
from trainer.plots import plot_curves


def table_name(env: str, noise: float, layout: Path | None = None) -> str:
    name = signature(env) if is_outside(env) else env
    return f"{name}{'-' + layout.stem if layout is not None else ''}-noise{noise:g}"


def expected_config(record: dict, mode: str, seed: int) -> TrainConfig:
    """The configuration ``huge train`` builds for one run of this bench's command (a map given with
    --layout is read again from its file: a changed map no longer matches its kept runs)."""
    layout = Path(record["layout"]).read_text() if record.get("layout") else None
    return TrainConfig.for_env(record["env"], env_kwargs=record.get("env_kwargs", {}), mode=mode, feedback="oracle", seed=seed,
                               max_env_steps=record["max_env_steps"], noise_std=record["noise"],
                               stop_on_success=record["stop_on_success"], layout=layout, **record["overrides"])


def run_nav_bench(*, env: str, modes: list[str], seeds: list[int], max_env_steps: int, noise: float, jobs: int,
                  stop_on_success: bool, out: Path, kept: Path, benchmarks_file: Path, overrides: dict, console,
                  reuse: bool = False, env_kwargs: dict | None = None, ray_address: str | None = None,
                  layout: Path | None = None) -> None:
    table = table_name(env, noise, layout)
    env_kwargs = dict(env_kwargs or {})
    given = (f" --env-kwargs '{json.dumps(env_kwargs)}'" if env_kwargs else "") + (f" --layout {layout}" if layout else "")
    command = ("huge bench nav " + f"--env {env}{given} --modes {','.join(modes)} --seeds {','.join(map(str, seeds))} "
               f"--max-env-steps {max_env_steps} --noise {noise:g} --jobs {jobs}"
               + ("" if stop_on_success else " --no-stop-on-success")
               + "".join(f" --set {k}={json.dumps(v)}" for k, v in overrides.items()))
    record = {"bench": "nav", "command": command, "env": env, "env_kwargs": env_kwargs, "modes": modes, "seeds": seeds,
              "max_env_steps": max_env_steps, "noise": noise, "stop_on_success": stop_on_success,
              "overrides": overrides, "jobs": jobs, **({"layout": str(layout)} if layout else {})}
    runs = []
    for mode in modes:
        for seed in seeds:
            run_dir = out / table / f"{mode}-s{seed}"
            cmd = [sys.executable, "-m", "huge.cli", "train", "--env", env, "--mode", mode, "--seed", str(seed),
                   "--max-env-steps", str(max_env_steps), "--noise", str(noise), "--out", str(run_dir), "--quiet",
                   "--stop-on-success" if stop_on_success else "--no-stop-on-success"]
            for key, value in overrides.items():
                cmd += ["--set", f"{key}={json.dumps(value)}"]
            if env_kwargs:
                cmd += ["--env-kwargs", json.dumps(env_kwargs)]
            if layout is not None:
                cmd += ["--layout", str(layout)]
            runs.append(TrainingRun(f"{mode} seed {seed}", run_dir, cmd, expected_config(record, mode, seed)))
    console.print(f"bench nav: {len(runs)} runs ({', '.join(modes)} x seeds {seeds}), {jobs} at a time, "
                  f"budget {max_env_steps:,} env steps")
    train_and_keep(runs, kept / table, record, jobs=jobs, reuse=reuse, console=console, ray_address=ray_address)
    draw(kept / table, kept.parent / f"{table}-curves.png")
    page = page_holding(benchmarks_file, f"nav:{table}")  # (the section's links are relative to its page)
    section = nav_table(kept / table, page=page)
    update_section(page, f"nav:{table}", section)
    console.print(section)
    console.print(f"kept in {kept / table}; table in {page}; curves: {kept.parent / f'{table}-curves.png'}")


def draw(folder: Path, png: Path) -> None:
    """The success curves of every kept run of one nav table, one colour per seed."""
    record = read_record(folder)
    runs = read_kept_runs(folder)
    curves = {name.replace("-s", " s"): read_metrics(folder / name / "metrics.csv") for name in runs
              if (folder / name / "metrics.csv").exists()}
    threshold = next((s["success_threshold"] for s in runs.values()), None)
    plot_curves(curves, png, title=f"{record['env']} (noise {record['noise']:g})", threshold=threshold)


def nav_table(folder: Path, *, page: Path) -> str:
    """The page's section for one nav table, from its kept runs alone."""
    record = read_record(folder)
    if record is None:
        return f"### nav: {folder.name}\n\nNo kept runs in `{folder}`.\n"
    summaries = read_kept_runs(folder)
    results: dict[str, list[dict]] = {m: [] for m in record["modes"]}
    for name, s in summaries.items():
        check_config(folder / name, s.get("config"), expected_config(record, s["mode"], s["seed"]))
        results[s["mode"]].append(s)
    png = picture(page, folder.parent, f"{folder.name}-curves.png")
    where = f" ({record['layout']})" if record.get("layout") else ""
    lines = [
        f"### nav: {record['env']}{where}, label noise sigma = {record['noise']:g}",
        "",
        f"`{record['command']}` ({record['date']}; {record['machine']}; {record['jobs']} runs side by side, "
        f"1 torch thread each; about {record['elapsed_s']} s in all). Budget {record['max_env_steps']:,} env steps "
        "per run; 'to success' is at the first evaluation with success rate >= 0.9 (medians over the seeds "
        "that got there)." + record_note(record)
        + acting_note(list(summaries.values())),
        "",
        "| mode | reached success >= 0.9 | solved (final eval) | final distance (mean +- std) "
        "| env steps to success (median, max) | labels to success (median, max) "
        "| wall-clock to success s (median, max) | wall-clock per run s (median) "
        "| evaluations passing after the first pass (min over seeds) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, runs in results.items():
        if not runs:
            lines.append(f"| {mode} | 0/0 | 0/0 | - | - | - | - | - | - |")
            continue
        dist = np.array([r["final_distance"] for r in runs])
        reached = [r for r in runs if r["env_steps_to_success"] is not None]
        solved = [r for r in runs if r["solved"]]
        steps = [r["env_steps_to_success"] for r in reached]
        labels = [r["labels_to_success"] for r in reached]
        secs = [r["seconds_to_success"] for r in reached]
        walls = [r["wall_seconds"] for r in runs]
        labels_cell = "-" if mode != "huge" else f"{number(median(labels))}, {number(max(labels) if labels else None)}"
        shares = [r["after_first_pass"]["share"] for r in runs
                  if r.get("after_first_pass") and r["after_first_pass"]["share"] is not None]
        steady = f"{min(shares):.0%} ({len(shares)} seeds)" if shares else "-"
        lines.append(
            f"| {mode} | {len(reached)}/{len(runs)} | {len(solved)}/{len(runs)} | {dist.mean():.3f} +- {dist.std():.3f} "
            f"| {number(median(steps))}, {number(max(steps) if steps else None)} | {labels_cell} "
            f"| {number(median(secs), 1)}, {number(max(secs) if secs else None, 1)} | {number(median(walls), 1)} "
            f"| {steady} |"
        )
    lines += ["", "Per seed (final success rate / final distance / env steps to success / labels): "
              + "; ".join(f"{m} s{r['seed']}: {r['success_rate']:.2f} / {r['final_distance']:.3f} / "
                          f"{number(r['env_steps_to_success'])} / {r['labels_used']}"
                          for m, rs in results.items() for r in rs),
              "", f"![{folder.name} curves]({png})"]
    return "\n".join(lines) + "\n"
