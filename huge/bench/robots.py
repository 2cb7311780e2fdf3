"""``huge bench robots``: HuGE with synthetic (oracle) labels on the robot tasks, beside the paper's table.

Each task's runs are kept under docs/benchmarks/runs/<task>/; the page's robot table is rebuilt from them."""

from __future__ import annotations

import datetime as dt
import sys
from pathlib import Path

import numpy as np

from huge.bench.common import (
    keep_runs,
    machine_description,
    median,
    number,
    picture,
    read_kept_runs,
    read_record,
    update_section,
)
from huge.bench.training import TrainingRun, acting_note, check_config, train_all
from trainer.config import TrainConfig
from trainer.metrics import read_metrics
from trainer.plots import plot_curves

# final distance to goal of HuGE in the paper (mean over 4 seeds) and its budget per task, in env
# steps as the reference counts them (max_path_length per episode: summary.json's paper_env_steps)
PAPER_HUGE = {"pusher": 0.11, "kitchen": 0.67, "block_stacking": 0.0, "bandu": 0.36}
PAPER_BUDGET = {"pusher": 1_000_000, "kitchen": 10_000_000, "block_stacking": 2_500_000, "bandu": 2_500_000}
TARGET = {"pusher": (0.11, 4), "kitchen": (0.67, 3), "block_stacking": (0.05, 4), "bandu": (0.36, 4)}
"""Issue 22: (the mean final distance over the seeds, at most; the fewest seeds that count)."""
PROTOCOL = 2
"""The robot table's protocol (BENCHMARKS.md): the paper's units, a fixed budget (the paper's, as
the reference counts steps, or the wall-clock cap, whichever ends first), no early stop, the final
distance as the mean over the last 5 evaluations. Kept runs of another protocol wait for a rerun."""


def expected_config(env: str, seed: int, *, max_minutes: float, workers: int) -> TrainConfig:
    """The configuration ``huge train`` builds for one run of this bench's command."""
    return TrainConfig.for_env(env, mode="huge", feedback="oracle", seed=seed, max_env_steps=PAPER_BUDGET[env],
                               max_paper_env_steps=PAPER_BUDGET[env], max_minutes=max_minutes, stop_on_success=False,
                               rollout_workers=workers)


def run_robot_bench(*, envs: list[str], seeds: list[int], max_minutes: float, jobs: int, out: Path, kept: Path,
                    benchmarks_file: Path, console, reuse: bool = False, workers: int = 0,
                    ray_address: str | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for env in envs:
        for seed in seeds:
            run_dir = out / f"{env}-s{seed}"
            cmd = [sys.executable, "-m", "huge.cli", "train", "--env", env, "--mode", "huge", "--feedback", "oracle",
                   "--seed", str(seed), "--max-env-steps", str(PAPER_BUDGET[env]), "--max-minutes", str(max_minutes),
                   "--set", f"max_paper_env_steps={PAPER_BUDGET[env]}", "--no-stop-on-success", "--out", str(run_dir),
                   "--quiet", *(["--workers", str(workers)] if workers else [])]
            runs.append(TrainingRun(f"{env} seed {seed}", run_dir, cmd,
                                    expected_config(env, seed, max_minutes=max_minutes, workers=workers)))
    console.print(f"bench robots: {len(runs)} runs ({', '.join(envs)} x seeds {seeds}), {jobs} at a time, "
                  f"{max_minutes:g} min each at most")
    summaries, elapsed = train_all(runs, jobs=jobs, reuse=reuse, console=console, ray_address=ray_address)
    for env in envs:
        done = {run.run_dir.name.removeprefix(f"{env}-"): run.run_dir for run, s in zip(runs, summaries, strict=True)
                if s and run.run_dir.name.startswith(f"{env}-s")}
        if not done:
            continue
        command = (f"huge bench robots --envs {env} --seeds {','.join(str(s) for s in seeds)} "
                   f"--max-minutes {max_minutes:g} --jobs {jobs}" + (f" --workers {workers}" if workers else ""))
        keep_runs(kept / env, done, {"bench": "robots", "command": command, "env": env, "seeds": seeds,
                                     "max_minutes": max_minutes, "workers": workers, "jobs": jobs,
                                     "protocol": PROTOCOL,
                                     "date": dt.date.today().isoformat(), "machine": machine_description(),
                                     "elapsed_s": round(elapsed)})
        draw(kept / env, kept.parent / f"{env}-curves.png")
    section = robots_table(kept, page=benchmarks_file)
    update_section(benchmarks_file, "robots", section)
    console.print(section)


def draw(folder: Path, png: Path) -> None:
    """The curves of every kept seed of one robot task, one colour per seed."""
    runs = read_kept_runs(folder)
    curves = {f"huge s{s['seed']}": read_metrics(folder / name / "metrics.csv") for name, s in runs.items()
              if (folder / name / "metrics.csv").exists()}
    if curves:
        plot_curves(curves, png, title=f"{folder.name} (HuGE, oracle labels)",
                    threshold=next(iter(runs.values()))["success_threshold"])


def _cell(values, fmt="{:,.0f}"):
    """Per-seed values joined by " / "; a seed without one (never successful) keeps its place as "-"."""
    if all(v is None for v in values):
        return "-"
    return " / ".join("-" if v is None else fmt.format(v) for v in values)


HEADER = ["| task | paper HuGE (budget, paper env steps) | ours: final distance, mean of the last 5 evaluations "
          "(per seed) | evaluations passing after the first pass (per seed) | env steps, real / paper, median "
          "| labels, median | wall-clock min, median | ended by | target |",
          "|---|---|---|---|---|---|---|---|---|"]


def robot_row(env: str, runs: list[dict]) -> str:
    """One task's row: the paper beside our seeds, each seed's figures under the protocol."""
    paper = f"{PAPER_HUGE[env]:g} ({PAPER_BUDGET[env]:,})"
    if not runs:
        return f"| {env} | {paper} | no runs under this protocol yet | - | - | - | - | - | waits for its runs |"
    dist = np.array([r["last_evaluations"]["final_distance"] for r in runs])
    steady = [r["after_first_pass"] for r in runs]
    limit, fewest = TARGET[env]
    verdict = (f"mean <= {limit:g} over >= {fewest} seeds: "
               + ("met" if dist.mean() <= limit and len(runs) >= fewest else
                  "missed" if dist.mean() > limit else f"too few seeds ({len(runs)})"))
    ended = sorted({r.get("stopped_by") or "-" for r in runs})
    return (f"| {env} | {paper} | {dist.mean():.3f} +- {dist.std():.3f} ({_cell(list(dist), '{:.3f}')}) "
            f"| {_cell([a['share'] for a in steady], '{:.0%}')} "
            f"| {number(median(r['env_steps'] for r in runs))} / {number(median(r['paper_env_steps'] for r in runs))} "
            f"| {number(median(r['labels_used'] for r in runs))} "
            f"| {number(median(r['wall_seconds'] / 60 for r in runs), 1)} | {', '.join(ended)} | {verdict} |")


def robots_table(kept: Path, *, page: Path) -> str:
    """The page's robot table, from the runs kept under ``kept/<task>/`` alone."""
    rows, notes, episodes = [], [], {}
    for env in PAPER_HUGE:
        folder = kept / env
        record = read_record(folder)
        runs = []
        if record is not None and record.get("protocol") != PROTOCOL:
            notes.append(f"- {env}: the kept runs (`{record['command']}`, {record['date']}) predate this protocol; "
                         "the row waits for a rerun")
            record = None
        if record is not None:
            unchecked = record.get("unchecked", {})  # run -> why it cannot be checked; the table says so
            for name, s in read_kept_runs(folder).items():
                if not (name in unchecked and s.get("config") is None):
                    check_config(folder / name, s.get("config"), expected_config(
                        env, s["seed"], max_minutes=record["max_minutes"], workers=record["workers"]))
                runs.append(s)
            notes.append(f"- {env}: `{record['command']}` ({record['date']}; {record['machine']}; "
                         f"{record['jobs']} runs side by side){'. ' + record['note'] if record.get('note') else ''}; "
                         f"[curves]({picture(page, kept, f'{env}-curves.png')})"
                         + ("." + note if (note := acting_note(runs)) else ""))
            if unchecked:
                notes.append(f"- {env}: configuration not checked for {', '.join(sorted(unchecked))} "
                             f"({'; '.join(sorted(set(unchecked.values())))})")
        rows.append(robot_row(env, runs))
        if runs:
            episodes[env] = runs[0]["last_evaluations"]["episodes_each"]
    protocol = ("Protocol: the paper's distance for each task; a fixed budget for every seed (the paper's, "
                "counted as the reference counts env steps, or the wall-clock cap, whichever ends first), no early "
                "stop; the final distance is the mean over the last 5 evaluations ("
                + (", ".join(f"{e} {n} episodes each" for e, n in episodes.items()) or "episodes per evaluation as "
                   "each task's defaults give") + "). An evaluation "
                "episode ends at the horizon or when the agent's stop rule fires (within the success threshold of "
                "the goal), and its distance is taken then. A seed without a passing evaluation shows \"-\" for "
                "the passing share.")
    return "\n".join(["### robots: HuGE with synthetic (oracle) labels, beside the paper", "", protocol, "",
                      *HEADER, *rows, "", *notes]) + "\n"
