"""What every bench shares: the machine's description, one run as a subprocess, medians and
number cells, free ports, a server's readiness, a fresh PostgreSQL database, and the page's
marked sections."""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import socket
import statistics
import subprocess
import time
import uuid
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import psycopg

from trainer.config import TrainConfig
from trainer.loop import checkpoint_config


def machine_description() -> str:
    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores ({cpu}), {platform.system()} {platform.release()}, Python {platform.python_version()}"


def run_one(cmd: list[str], log_path: Path) -> int:
    """Run one training command with one thread per library (runs go side by side), output to a log."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with log_path.open("w") as log:
        return subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


def median(values: Iterable[float | None]) -> float | None:
    """The median of the values that are not None (None when there are none)."""
    present = [v for v in values if v is not None]
    return float(statistics.median(present)) if present else None


def number(value: float | None, digits: int = 0, *, missing: str = "-") -> str:
    """A table cell: thousands separated, ``missing`` for None."""
    return missing if value is None else f"{value:,.{digits}f}"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_ready(url: str, timeout: float = 60.0) -> None:
    """Wait until the server at ``url`` answers ``/readyz`` with 200."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise RuntimeError(f"the server at {url} did not become ready")


def stop(process: subprocess.Popen) -> None:
    """Terminate a child process, killing it if it has not gone within 20 s."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def fresh_database(admin_url: str) -> tuple[str, Callable[[], None]]:
    """A new, empty PostgreSQL database for one benchmark run: (SQLAlchemy URL, drop callback)."""
    name = f"huge_bench_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(admin_url, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')

    def drop() -> None:
        with psycopg.connect(admin_url, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    return admin_url.rsplit("/", 1)[0].replace("postgresql://", "postgresql+psycopg://", 1) + "/" + name, drop


def update_section(path: Path, key: str, section: str) -> None:
    """Replace the section marked ``key`` in the markdown file, or append it."""
    begin, end = f"<!-- bench:{key} -->", f"<!-- /bench:{key} -->"
    block = f"{begin}\n{section}{end}\n"
    text = path.read_text() if path.exists() else "# Benchmarks\n\n"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end) + r"\n?", re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + block
    path.write_text(text)


# --- the kept runs: docs/benchmarks/runs/<table>/ holds bench.json (the command, date, machine and the
# bench's arguments) and one folder per run with its summary.json and metrics.csv, nothing larger.

KEPT = Path("docs/benchmarks/runs")
KEPT_FILES = ("summary.json", "metrics.csv")
RECORD = "bench.json"


class KeptRunMismatch(ValueError):
    """A run was trained under another configuration than the bench's command gives."""


def keep_runs(folder: Path, runs: dict[str, Path], record: dict) -> None:
    """Replace ``folder`` with the bench's record and a copy of each run's summary and metrics."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for name, run_dir in runs.items():
        (folder / name).mkdir()
        for file in KEPT_FILES:
            if (run_dir / file).exists():
                shutil.copyfile(run_dir / file, folder / name / file)
    write_record(folder, record)


def write_record(folder: Path, record: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / RECORD).write_text(json.dumps(record, indent=2) + "\n")


def read_record(folder: Path) -> dict | None:
    """The bench's record in a kept folder, or None when nothing is kept there."""
    path = folder / RECORD
    return json.loads(path.read_text()) if path.exists() else None


def read_kept_runs(folder: Path) -> dict[str, dict]:
    """run name -> summary, for every run kept in ``folder``, in name order."""
    return {p.parent.name: json.loads(p.read_text()) for p in sorted(folder.glob("*/summary.json"))}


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


def picture(page: Path, kept: Path, name: str) -> str:
    """The markdown path, relative to the page, of a picture drawn next to the kept runs."""
    return os.path.relpath(kept.parent / name, page.parent)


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
