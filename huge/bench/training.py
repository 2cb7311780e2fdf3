"""What the training benches (nav, robots) share: their runs as subprocesses, ``jobs`` at a time,
and the check that a kept or reused run was trained under the configuration the bench's command
gives."""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from huge.bench.common import KeptRunMismatch, number, run_one
from trainer.config import TrainConfig
from trainer.loop import checkpoint_config


def config_differences(saved: dict, expected: TrainConfig) -> list[str]:
    """Fields where a run's saved configuration differs from ``expected``, as "name: saved (bench: expected)".
    A field the run does not record (it predates the field) counts as its default."""
    want = json.loads(json.dumps(expected.to_dict()))
    defaults = json.loads(json.dumps(TrainConfig(env=expected.env).to_dict()))
    have = json.loads(json.dumps(saved, default=str))
    return [f"{name}: {have.get(name, defaults[name])!r} (bench: {value!r})" for name, value in want.items()
            if have.get(name, defaults[name]) != value]


def check_config(where: Path, saved: dict | None, expected: TrainConfig) -> None:
    """Refuse a run for a table when it was not trained with the configuration the table's command gives."""
    if saved is None:
        raise KeptRunMismatch(f"{where} records no configuration (neither in summary.json nor in a checkpoint), so "
                              "no table can say which command made it; rerun it")
    differences = config_differences(saved, expected)
    if differences:
        raise KeptRunMismatch(
            f"{where} was trained under another configuration than its bench's command gives: "
            f"{'; '.join(differences)}. Rerun it, or change the env's defaults (envs/registry.py) "
            "if that configuration is the one to report")


@dataclass(frozen=True)
class TrainingRun:
    """One ``huge train`` of a bench: its name in the console, its folder, its command, and the
    configuration that command gives (what ``--reuse`` checks a finished run against)."""

    label: str
    run_dir: Path
    cmd: list[str]
    expected: TrainConfig


def train_all(runs: list[TrainingRun], *, jobs: int, reuse: bool, console) -> tuple[list[dict | None], float]:
    """Run the commands ``jobs`` at a time, or with ``reuse`` take each finished run's summary
    (after checking every one's configuration, before anything runs). Returns the summaries in
    order (None for a failed run) and the bench's seconds (with ``reuse``: the runs' own, per job)."""
    if reuse:  # a table is built from one configuration or not at all
        for run in runs:
            path = run.run_dir / "summary.json"
            if path.exists():
                saved = json.loads(path.read_text()).get("config") or checkpoint_config(run.run_dir)
                check_config(run.run_dir, saved, run.expected)
    started = time.perf_counter()

    def launch(run: TrainingRun) -> dict | None:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        path = run.run_dir / "summary.json"
        code = 0 if reuse and path.exists() else run_one(run.cmd, run.run_dir / "train.log")
        if code != 0 or not path.exists():
            console.print(f"[red]{run.label} failed (exit {code}); see {run.run_dir / 'train.log'}[/]")
            return None
        s = json.loads(path.read_text())
        console.print(f"  {run.label}: solved {s['solved']}, final distance {s['final_distance']:.3f}, success "
                      f"{s['success_rate']:.2f}, {s['env_steps']:,} env steps (to success: "
                      f"{number(s['env_steps_to_success'])}), {s['labels_used']} labels, {s['wall_seconds']:.0f} s")
        return s

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        summaries = list(pool.map(launch, runs))
    elapsed = time.perf_counter() - started
    if reuse:  # the table was rebuilt from earlier runs: their own wall-clock figures stand, not this one's
        elapsed = sum(s["wall_seconds"] for s in summaries if s) / max(jobs, 1)
    return summaries, elapsed
