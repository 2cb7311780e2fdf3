"""``huge bench crowd``: the closed loop end to end, simulated annotators over HTTP, per seed.

``distributed``: ``huge serve`` + ``huge crowd`` + ``huge train --feedback crowd`` as separate
processes against PostgreSQL (a fresh database) and Redis (a fresh key prefix); every label goes
trainer -> Redis -> server -> annotator over HTTP -> SQL -> Redis -> trainer.
``embedded``: ``huge up --crowd N --exit-when-done`` (one process, SQLite, in-process broker).
Each run stops on success; its summary.json gives the figures, written to BENCHMARKS.md.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import redis

from huge.bench.common import (
    free_port,
    fresh_database,
    keep_runs,
    machine_description,
    median,
    read_kept_runs,
    read_record,
    stop,
    update_section,
    wait_ready,
)
from huge.bench.training import acting_note
from server import db

CLI = [sys.executable, "-m", "huge.cli"]
FIELDS = ("solved", "success_rate", "final_distance", "env_steps_to_success", "env_steps", "labels_used",
          "labels_received", "labels_skipped", "wall_seconds", "label_latency_ms_p50", "label_latency_ms_p99")


def run_distributed(*, seed: int, out: Path, annotators: int, noise: float, skip_prob: float, max_env_steps: int,
                    database_admin_url: str, redis_url: str, workers: int) -> dict:
    database_url, drop = fresh_database(database_admin_url)
    db.upgrade(database_url)
    prefix = f"huge-crowdbench-{uuid.uuid4().hex[:8]}"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    token = uuid.uuid4().hex * 2
    env = {**os.environ, "HUGE_ENV": "production", "HUGE_DATABASE_URL": database_url, "HUGE_REDIS_URL": redis_url,
           "HUGE_KEY_PREFIX": prefix, "HUGE_RATE_LIMIT_PER_IP": "0", "HUGE_RATE_LIMIT_SESSIONS_PER_IP": "0",
           "HUGE_SECRET_KEY": uuid.uuid4().hex * 2,
           "HUGE_ADMIN_TOKEN": token, "HUGE_TRAINER_TOKEN": uuid.uuid4().hex * 2, "OMP_NUM_THREADS": "1"}
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "processes.log"
    experiment = f"bench-s{seed}"
    with open(logs, "w") as log:
        server = subprocess.Popen(CLI + ["serve", "--port", str(port), "--workers", str(workers)], env=env,
                                  stdout=log, stderr=subprocess.STDOUT)
        crowd = None
        try:
            wait_ready(url)
            crowd = subprocess.Popen(CLI + ["crowd", "--url", url, "--experiment", experiment, "--annotators",
                                            str(annotators), "--noise", str(noise), "--skip-prob", str(skip_prob),
                                            "--think-s", "0.5", "--seconds", "3600"], env=env, stdout=log, stderr=subprocess.STDOUT)
            done = subprocess.run(CLI + ["train", "--env", "four_rooms", "--mode", "huge", "--feedback", "crowd",
                                         "--experiment", experiment, "--redis-url", redis_url, "--server-url", url,
                                         "--seed", str(seed), "--max-env-steps", str(max_env_steps),
                                         "--stop-on-success", "--out", str(out / "run"), "--quiet",
                                         "--set", f"key_prefix={prefix}"], env=env, stdout=log,
                                  stderr=subprocess.STDOUT, timeout=3600)
            if done.returncode != 0:
                raise RuntimeError(f"huge train failed (exit {done.returncode}); see {logs}")
        finally:
            if crowd is not None:
                stop(crowd)
            stop(server)
            client = redis.Redis.from_url(redis_url)
            for key in client.scan_iter(match=f"{prefix}:*", count=1000):
                client.delete(key)
            drop()
    return json.loads((out / "run" / "summary.json").read_text())


def run_embedded(*, seed: int, out: Path, annotators: int, noise: float, skip_prob: float,
                 max_env_steps: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "processes.log", "w") as log:
        done = subprocess.run(CLI + ["up", "--crowd", str(annotators), "--noise", str(noise), "--skip-prob",
                                     str(skip_prob), "--seed", str(seed), "--max-env-steps", str(max_env_steps),
                                     "--port", str(free_port()), "--out", str(out), "--exit-when-done"],
                              env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=log, stderr=subprocess.STDOUT,
                              timeout=3600)
    if done.returncode != 0:
        raise RuntimeError(f"huge up failed (exit {done.returncode}); see {out / 'processes.log'}")
    return json.loads((out / "run" / "summary.json").read_text())


def run_crowd_bench(*, modes: list[str], seeds: list[int], annotators: int, noise: float, skip_prob: float,
                    max_env_steps: int, database_admin_url: str, redis_url: str, workers: int, out: Path, kept: Path,
                    benchmarks_file: Path, console) -> dict[str, list[dict]]:
    results: dict[str, list[dict]] = {}
    done: dict[str, Path] = {}
    started = time.perf_counter()
    for mode in modes:
        for seed in seeds:
            console.print(f"  {mode}, seed {seed} ...")
            run_out = out / f"{mode}-s{seed}"
            if mode == "distributed":
                summary = run_distributed(seed=seed, out=run_out, annotators=annotators, noise=noise,
                                          skip_prob=skip_prob, max_env_steps=max_env_steps,
                                          database_admin_url=database_admin_url, redis_url=redis_url, workers=workers)
            else:
                summary = run_embedded(seed=seed, out=run_out, annotators=annotators, noise=noise,
                                       skip_prob=skip_prob, max_env_steps=max_env_steps)
            row = {k: summary.get(k) for k in FIELDS}
            results.setdefault(mode, []).append({"seed": seed, **row})
            done[f"{mode}-s{seed}"] = run_out / "run"
            console.print(f"    solved {row['solved']}, {row['env_steps']} env steps, {row['labels_used']} labels, "
                          f"{row['wall_seconds']} s, latency p50 {row['label_latency_ms_p50']} ms "
                          f"p99 {row['label_latency_ms_p99']} ms")
    command = (f"huge bench crowd --modes {','.join(modes)} --seeds {','.join(map(str, seeds))} "
               f"--annotators {annotators} --noise {noise} --skip-prob {skip_prob} --max-env-steps {max_env_steps}"
               + (f" --workers {workers}" if workers != 1 else ""))
    keep_runs(kept / "crowd", done, {"bench": "crowd", "command": command, "modes": modes, "seeds": seeds,
                                     "annotators": annotators, "noise": noise, "skip_prob": skip_prob,
                                     "workers": workers, "max_env_steps": max_env_steps,
                                     "date": dt.date.today().isoformat(), "machine": machine_description(),
                                     "elapsed_s": round(time.perf_counter() - started)})
    section = crowd_table(kept / "crowd")
    update_section(benchmarks_file, "crowd", section)
    console.print(section)
    return results


def crowd_table(folder: Path) -> str:
    """The page's crowd section, from the runs kept in ``folder`` alone."""
    record = read_record(folder)
    if record is None:
        return f"### crowd: FourRooms learned from simulated annotators over HTTP\n\nNo kept runs in `{folder}`.\n"
    results: dict[str, list[dict]] = {m: [] for m in record["modes"]}
    kept = read_kept_runs(folder)
    for name, summary in kept.items():
        mode = name.rsplit("-s", 1)[0]
        results[mode].append({"seed": summary["seed"], **{k: summary.get(k) for k in FIELDS}})
    lines = [
        "### crowd: FourRooms learned from simulated annotators over HTTP",
        "",
        f"`{record['command']}` ({record['date']}; {record['machine']}; {record['elapsed_s'] / 60:.0f} min for the "
        f"whole bench). {record['annotators']} simulated annotators answer through the public HTTP API from the "
        f"shaped distance with noise sigma {record['noise']} and {record['skip_prob']:.0%} \"I don't know\", taking "
        "0.25-0.75 s per answer; every run stops on success. distributed = `huge serve` "
        f"(--workers {record['workers']}) + `huge crowd` + `huge train --feedback crowd` as separate processes on "
        "PostgreSQL and Redis; embedded = `huge up --crowd N` (one process, SQLite, in-process broker). Label "
        "latency: label committed to SQL (the moment before the 201) -> ingested by the trainer."
        + acting_note(list(kept.values())),
        "",
        "| mode | seed | solved | final success | env steps to success | env steps | labels used (left/right, "
        "don't know) | wall-clock (s) | latency p50 (ms) | latency p99 (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, rows in results.items():
        for r in rows:
            lines.append(f"| {mode} | {r['seed']} | {'yes' if r['solved'] else 'no'} | {r['success_rate']:.2f} | "
                         f"{_n(r['env_steps_to_success'])} | {_n(r['env_steps'])} | {r['labels_used']} "
                         f"({r['labels_received']}, {r['labels_skipped']}) | {r['wall_seconds']:.0f} | "
                         f"{_ms(r['label_latency_ms_p50'])} | {_ms(r['label_latency_ms_p99'])} |")
        if len(rows) > 1:
            med = lambda k, rows=rows: median([r[k] for r in rows])  # noqa: E731
            lines.append(f"| **{mode} median** | | {sum(bool(r['solved']) for r in rows)}/{len(rows)} | | "
                         f"{_n(med('env_steps_to_success'))} | {_n(med('env_steps'))} | {_n(med('labels_used'))} | "
                         f"{_n(med('wall_seconds'))} | {_ms(med('label_latency_ms_p50'))} | "
                         f"{_ms(med('label_latency_ms_p99'))} |")
    return "\n".join(lines) + "\n"


def _n(value) -> str:
    return "never" if value is None else f"{value:,.0f}"


def _ms(value) -> str:
    return "-" if value is None else f"{value:.0f}"
