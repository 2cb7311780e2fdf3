"""What the training benches (nav, robots) share: their runs as subprocesses, ``jobs`` at a time
(here, or with ``--ray-address`` as Ray tasks of one CPU each anywhere on a cluster), and the check
that a kept or reused run was trained under the configuration the bench's command gives."""

from __future__ import annotations

import datetime as dt
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from huge.bench.common import KeptRunMismatch, keep_runs, machine_description, number, run_one
from trainer.config import TrainConfig
from trainer.loop import CHECKPOINT, checkpoint_config

WHERE_NOT_WHAT = ("ray_address",)  # fields that say where a run went, not what it learned
ACTING_ONLY = {"greedy_avoids_loops": False}
"""Fields that change only how a run's evaluations act, not what it trains on, each with the value
a run that predates the field acted with. A kept run that differs from its bench's command only
there is not refused; its table says how its evaluations acted (``acting_note``)."""
PREDATES = {"return_greedy_prob": 0.0, **ACTING_ONLY}
"""Fields whose default changed after kept runs were made without them, each with the value such a
run trained or acted with (not today's default): a kept run that does not record
``return_greedy_prob`` went to its breadcrumbs with sampled actions."""


def acting_note(runs: list[dict], whose: str = "its") -> str:
    """The sentence a table adds when some of ``whose`` runs' evaluations acted plainly greedy (they
    predate ``greedy_avoids_loops`` or turned it off); '' when none did."""
    plain = [r for r in runs if not (r.get("config") or {}).get("greedy_avoids_loops", ACTING_ONLY["greedy_avoids_loops"])]
    if not plain:
        return ""
    share = f"{whose.capitalize()} runs" if len(plain) == len(runs) else f"{len(plain)} of {whose} {len(runs)} runs"
    return (f" {share} predate `greedy_avoids_loops` (docs/architecture.md): a discrete policy's evaluations "
            "there acted plainly greedy, so a rerun may pass earlier and more steadily.")


def config_differences(saved: dict, expected: TrainConfig, *, acting: bool = False) -> list[str]:
    """Fields where a run's saved configuration differs from ``expected``, as "name: saved (bench: expected)".
    A field the run does not record (it predates the field) counts as its default, except that a
    ``PREDATES`` field counts as the value such a run trained or acted with. Those fields are compared only
    with ``acting`` (a run to reuse must act as the bench's command would; a kept run for a table
    need not, since its table says how it acted)."""
    want = {k: v for k, v in json.loads(json.dumps(expected.to_dict())).items()
            if k not in WHERE_NOT_WHAT and (acting or k not in ACTING_ONLY)}
    defaults = {**json.loads(json.dumps(TrainConfig(env=expected.env).to_dict())), **PREDATES}
    have = json.loads(json.dumps(saved, default=str))
    return [f"{name}: {have.get(name, defaults[name])!r} (bench: {value!r})" for name, value in want.items()
            if have.get(name, defaults[name]) != value]


def check_config(where: Path, saved: dict | None, expected: TrainConfig, *, acting: bool = False) -> None:
    """Refuse a run for a table when it was not trained with the configuration the table's command
    gives (with ``acting``: nor evaluated as it would be, ``config_differences``)."""
    if saved is None:
        raise KeptRunMismatch(f"{where} records no configuration (neither in summary.json nor in a checkpoint), so "
                              "no table can say which command made it; rerun it")
    differences = config_differences(saved, expected, acting=acting)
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


def train_remotely(cmd: list[str]) -> dict:
    """One training command on whichever Ray node runs this task: in a folder of its own there, with
    that node's Python; the run's files (all but the checkpoint) and its log come back as bytes,
    since the nodes need not share a disk."""
    import ray

    with tempfile.TemporaryDirectory(prefix="huge-bench-") as tmp:
        run_dir = Path(tmp) / "run"
        cmd = [sys.executable, *cmd[1:]]
        cmd[cmd.index("--out") + 1] = str(run_dir)
        if "--workers" in cmd and "--ray-address" not in cmd:  # its rollout workers join this cluster too
            cmd += ["--ray-address", ray.get_runtime_context().gcs_address]
        run_dir.mkdir()
        code = run_one(cmd, Path(tmp) / "train.log")
        files = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != CHECKPOINT}
        files["train.log"] = (Path(tmp) / "train.log").read_bytes()
        return {"code": code, "files": files}


def _launch_remotely(run: TrainingRun, remote) -> int:
    """Run one bench run as a Ray task and write what it made into its folder here."""
    import ray

    result = ray.get(remote.remote(run.cmd))
    for name, data in result["files"].items():
        (run.run_dir / name).write_bytes(data)
    return result["code"]


def train_and_keep(runs: list[TrainingRun], folder: Path, record: dict, *, jobs: int, reuse: bool, console,
                   ray_address: str | None = None) -> None:
    """``train_all``, then keep the finished runs in ``folder`` with the bench's record (its
    command and settings, plus the date, the machine and the seconds it took)."""
    summaries, elapsed = train_all(runs, jobs=jobs, reuse=reuse, console=console, ray_address=ray_address)
    done = {run.run_dir.name: run.run_dir for run, s in zip(runs, summaries, strict=True) if s}
    keep_runs(folder, done, {**record, "date": dt.date.today().isoformat(), "machine": machine_description(),
                             "elapsed_s": round(elapsed)})


def train_all(runs: list[TrainingRun], *, jobs: int, reuse: bool, console,
              ray_address: str | None = None) -> tuple[list[dict | None], float]:
    """Run the commands ``jobs`` at a time, or with ``reuse`` take each finished run's summary
    (after checking every one's configuration, before anything runs). With ``ray_address`` each
    run is a Ray task of one CPU on that cluster (``jobs`` still caps how many are out at once).
    Returns the summaries in order (None for a failed run) and the bench's seconds (with
    ``reuse``: the runs' own, per job)."""
    if reuse:  # a table is built from one configuration or not at all
        for run in runs:
            path = run.run_dir / "summary.json"
            if path.exists():
                saved = json.loads(path.read_text()).get("config") or checkpoint_config(run.run_dir)
                check_config(run.run_dir, saved, run.expected, acting=True)
    cluster, remote = None, None
    if ray_address is not None and not reuse:
        from trainer.cluster import connect, ray_module

        cluster = connect(ray_address)
        remote = ray_module().remote(num_cpus=1, max_retries=0)(train_remotely)
        console.print(f"  on the Ray cluster at {ray_address}: {cluster.nodes()} nodes, {cluster.cpus():g} CPUs")
    started = time.perf_counter()

    def launch(run: TrainingRun) -> dict | None:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        path = run.run_dir / "summary.json"
        if reuse and path.exists():
            code = 0
        elif remote is not None:
            code = _launch_remotely(run, remote)
        else:
            code = run_one(run.cmd, run.run_dir / "train.log")
        if code != 0 or not path.exists():
            console.print(f"[red]{run.label} failed (exit {code}); see {run.run_dir / 'train.log'}[/]")
            return None
        s = json.loads(path.read_text())
        console.print(f"  {run.label}: solved {s['solved']}, final distance {s['final_distance']:.3f}, success "
                      f"{s['success_rate']:.2f}, {s['env_steps']:,} env steps (to success: "
                      f"{number(s['env_steps_to_success'])}), {s['labels_used']} labels, {s['wall_seconds']:.0f} s")
        return s

    try:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            summaries = list(pool.map(launch, runs))
    finally:
        if cluster is not None:
            cluster.close()
    elapsed = time.perf_counter() - started
    if reuse:  # the table was rebuilt from earlier runs: their own wall-clock figures stand, not this one's
        elapsed = sum(s["wall_seconds"] for s in summaries if s) / max(jobs, 1)
    return summaries, elapsed
