"""``huge bench stability``: once the greedy policy first passes an evaluation, does it stay solved?
(issue 21). Each task runs a fixed budget with no early stop, and the table gives, per seed, the
share of the evaluations after the first passing one that pass too. The 2-D tasks run here and are
kept under docs/benchmarks/runs/stability/; the Pusher's row reads the robot table's kept runs,
which are no-stop runs of a fixed budget already."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from huge.bench.common import (
    median,
    number,
    read_kept_runs,
    read_record,
    record_note,
    update_section,
)
from huge.bench.robots import PROTOCOL
from huge.bench.training import TrainingRun, acting_note, check_config, train_and_keep
from trainer.config import TrainConfig
from trainer.metrics import read_metrics

TASKS: dict[str, dict] = {
    "four_rooms": {"env": "four_rooms", "max_env_steps": 100_000},
    "maze": {"env": "maze", "max_env_steps": 600_000},
    "corridor": {"env": "nav2d", "layout": "examples/maps/corridor.txt", "max_env_steps": 300_000},
    "spiral": {"env": "nav2d", "layout": "examples/maps/spiral.txt", "max_env_steps": 600_000},
    "rooms_grid": {"env": "nav2d", "layout": "examples/maps/rooms_grid.txt", "max_env_steps": 300_000},
}
"""The 2-D tasks of the check and each one's budget in env steps (several times what a run to
success takes: the maze about 290-440k, FourRooms about 11k; the spiral first passed at about 200k
and held from about 400k on). The maps in examples/maps/ are ones no default was tuned on."""
ROBOT_ROWS = ("pusher",)
"""Rows read from the robot table's kept runs (docs/benchmarks/runs/<task>/)."""
TARGET_SHARE = 0.9
"""Issue 21: at least this share of the evaluations after the first pass pass too, on every seed."""
FOLDER = "stability"


def expected_config(record: dict, task: str, seed: int) -> TrainConfig:
    """The configuration ``huge train`` builds for one run (a map is read again from its file)."""
    spec = TASKS[task]
    layout = Path(spec["layout"]).read_text() if spec.get("layout") else None
    return TrainConfig.for_env(spec["env"], mode="huge", feedback="oracle", seed=seed,
                               max_env_steps=record["budgets"][task], stop_on_success=False, layout=layout,
                               **record["overrides"])


def run_stability_bench(*, tasks: list[str], seeds: list[int], jobs: int, out: Path, kept: Path,
                        benchmarks_file: Path, overrides: dict, console, reuse: bool = False,
                        budget_scale: float = 1.0, ray_address: str | None = None) -> None:
    budgets = {task: max(1, int(TASKS[task]["max_env_steps"] * budget_scale)) for task in tasks}
    command = (f"huge bench stability --tasks {','.join(tasks)} --seeds {','.join(map(str, seeds))} --jobs {jobs}"
               + (f" --budget-scale {budget_scale:g}" if budget_scale != 1.0 else "")
               + "".join(f" --set {k}={json.dumps(v)}" for k, v in overrides.items()))
    record = {"bench": "stability", "command": command, "tasks": tasks, "seeds": seeds, "budgets": budgets,
              "overrides": overrides, "jobs": jobs}
    runs = []
    for task in tasks:
        spec = TASKS[task]
        for seed in seeds:
            run_dir = out / FOLDER / f"{task}-s{seed}"
            cmd = [sys.executable, "-m", "huge.cli", "train", "--env", spec["env"], "--mode", "huge", "--seed", str(seed),
                   "--max-env-steps", str(budgets[task]), "--no-stop-on-success", "--out", str(run_dir), "--quiet"]
            if spec.get("layout"):
                cmd += ["--layout", spec["layout"]]
            for key, value in overrides.items():
                cmd += ["--set", f"{key}={json.dumps(value)}"]
            runs.append(TrainingRun(f"{task} seed {seed}", run_dir, cmd, expected_config(record, task, seed)))
    console.print(f"bench stability: {len(runs)} runs ({', '.join(tasks)} x seeds {seeds}), {jobs} at a time, "
                  "no early stop")
    train_and_keep(runs, kept / FOLDER, record, jobs=jobs, reuse=reuse, console=console, ray_address=ray_address)
    section = stability_table(kept)
    update_section(benchmarks_file, FOLDER, section)
    console.print(section)


def held_from(run_dir: Path, target: float) -> int | None:
    """The env steps of the evaluation from which every later one of the run passed too (read from
    its metrics.csv); None when its last evaluation failed or nothing was kept. It tells a policy that
    was still learning after a lucky first pass from one that flips once solved."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        return None
    since = None
    for row in read_metrics(path):
        if "eval/success_rate" in row:  # (an evaluation's row)
            passed = row["eval/success_rate"] >= target
            since = None if not passed else (since if since is not None else int(row["time/env_steps"]))
    return since


def _with_held_from(run_dir: Path, summary: dict) -> dict:
    """A kept run's summary with ``held_from`` beside it, at the run's own pass mark."""
    target = (summary.get("config") or {}).get("success_rate_target", 0.9)
    return {**summary, "held_from": held_from(run_dir, target)}


def _seed_cell(run: dict) -> str:
    steady, held = run["after_first_pass"], run["held_from"]
    if steady["share"] is None:
        return f"s{run['seed']}: never passed"
    tail = f"all from {held / 1000:.0f}k" if held is not None else "the last failed"
    return f"s{run['seed']}: {steady['passed']}/{steady['later_evaluations']} ({tail})"


def _row(task: str, runs: list[dict], budget: str) -> str:
    shares = [r["after_first_pass"]["share"] for r in runs if r.get("after_first_pass")]
    firsts = [r["after_first_pass"]["first_pass_env_steps"] for r in runs if r.get("after_first_pass")]
    per_seed = ", ".join(
        _seed_cell(r) for r in sorted(runs, key=lambda r: r["seed"]))
    known = [s for s in shares if s is not None]
    met = bool(runs) and len(known) == len(runs) and min(known) >= TARGET_SHARE
    # (rounded down, to a tenth of a percent: 78 of 87 is 89.6%, which "90%" would hide)
    low = f"{math.floor(min(known) * 1000 + 1e-9) / 10:g}%" if known else "-"
    episodes = sorted({r["last_evaluations"]["episodes_each"] for r in runs if r.get("last_evaluations")})
    return (f"| {task} | {len(runs)} | {budget} | {', '.join(map(str, episodes)) or '-'} "
            f"| {number(median(f for f in firsts if f is not None))} | {per_seed or '-'} "
            f"| {low} | {'**met**' if met else 'not met'} |")


def stability_table(kept: Path) -> str:
    """The page's section, from the kept runs alone."""
    folder = kept / FOLDER
    record = read_record(folder)
    lines = ["### stability: does the greedy policy stay solved after it first passes?", ""]
    rows, notes = [], []
    if record is not None:
        by_task: dict[str, list[dict]] = {}
        for name, s in read_kept_runs(folder).items():
            task = name.rsplit("-s", 1)[0]
            check_config(folder / name, s.get("config"), expected_config(record, task, s["seed"]))
            by_task.setdefault(task, []).append(_with_held_from(folder / name, s))
        lines.append(f"`{record['command']}` ({record['date']}; {record['machine']}; {record['jobs']} runs side by "
                     f"side; about {record['elapsed_s']} s in all)."
                     + record_note(record) + acting_note([s for runs in by_task.values() for s in runs]))
        rows += [_row(task, by_task.get(task, []), f"{record['budgets'][task]:,} env steps") for task in record["tasks"]]
    for env in ROBOT_ROWS:
        robot = read_record(kept / env)
        if robot is not None and robot.get("protocol") == PROTOCOL:
            robot_runs = [_with_held_from(kept / env / name, s) for name, s in read_kept_runs(kept / env).items()]
            rows.append(_row(env, robot_runs, "the robot table's"))
            notes.append(acting_note(robot_runs, whose=f"the {env}'s"))
    if not rows:
        return lines[0] + f"\n\nNo kept runs in `{folder}`.\n"
    lines += ["", "A pass: an evaluation's success rate >= 0.9 (greedy, fresh episodes). No early stop. Target: on "
              f"every seed, >= {TARGET_SHARE:.0%} of the evaluations after the first pass pass too. \"All from 215k\": "
              "every evaluation from 215k env steps to the end passed." + "".join(notes), "",
              "| task | seeds | budget | episodes per evaluation | first pass, env steps (median) "
              "| later evaluations passing, per seed (and from where every one passed) | lowest share | target |", "|---|---|---|---|---|---|---|---|", *rows]
    return "\n".join(lines) + "\n"
