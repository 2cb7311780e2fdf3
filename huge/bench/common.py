"""What every bench shares: the machine's description, one run as a subprocess, medians and
number cells, free ports, a server's readiness, a fresh PostgreSQL database, the page's marked
sections and the kept runs' folders. (The training benches' own helpers are in
``huge.bench.training``: this module imports nothing of the trainer, so the server bench loads
no torch.)"""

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
from pathlib import Path

import httpx
import psycopg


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


FURTHER_TABLES = Path("docs/benchmarks/tables.md")
"""The page of further tables, beside the main page (BENCHMARKS.md) that summarises them."""


def _marks(path: Path, key: str) -> bool:
    return path.exists() and f"<!-- bench:{key} -->" in path.read_text()


def page_holding(path: Path, key: str) -> Path:
    """The page a bench's section goes to: ``path``, unless ``path`` does not mark the section and the
    page of further tables beside it does (a rerun of a table that lives there lands there, not as
    a second copy at the end of the main page)."""
    further = path.parent / FURTHER_TABLES
    return further if not _marks(path, key) and _marks(further, key) else path


def update_section(path: Path, key: str, section: str) -> Path:
    """Replace the section marked ``key`` in the markdown file (or in the page of further tables
    beside it, where that one holds it: ``page_holding``), or append it; returns the page written."""
    path = page_holding(path, key)
    begin, end = f"<!-- bench:{key} -->", f"<!-- /bench:{key} -->"
    block = f"{begin}\n{section}{end}\n"
    text = path.read_text() if path.exists() else "# Benchmarks\n\n"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end) + r"\n?", re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + block
    path.write_text(text)
    return path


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


def record_note(record: dict) -> str:
    """The sentence a table adds for its record's ``note`` (how its runs were made), '' without one."""
    return f" {record['note']}." if record.get("note") else ""


def read_kept_runs(folder: Path) -> dict[str, dict]:
    """run name -> summary, for every run kept in ``folder``, in name order."""
    return {p.parent.name: json.loads(p.read_text()) for p in sorted(folder.glob("*/summary.json"))}


def picture(page: Path, kept: Path, name: str) -> str:
    """The markdown path, relative to the page, of a picture drawn next to the kept runs."""
    return os.path.relpath(kept.parent / name, page.parent)
