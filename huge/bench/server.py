"""``huge bench server``: simulated annotators over HTTP (asyncio) against uvicorn + PostgreSQL + Redis.

Bounded in count and time, loopback only. Each simulated annotator starts a session, then loops:
lease the next query, fetch its three images, answer. At the end every 201 is checked against SQL
(exactly one row) and the label stream (exactly one event).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import gc
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.parse
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import create_engine, text

from contract.broker import RedisBroker
from contract.keys import label_stream
from contract.wire import Choice, QueryCreate
from envs import make_env
from huge.bench.common import (
    free_port,
    fresh_database,
    machine_description,
    update_section,
    wait_ready,
)
from server import db
from trainer.queries import png as encode_png


@dataclass
class LevelResult:
    concurrency: int
    seconds: float
    labels: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    latency_ms: dict[str, list[float]] = field(default_factory=lambda: {"next": [], "image": [], "label": []})
    label_ids: list[str] = field(default_factory=list)
    cpu_seconds: dict[str, float] = field(default_factory=dict)  # per component, over the level
    leased: list[str] = field(default_factory=list)  # query ids in the order they were handed out
    no_query: int = 0  # 204s: the seeded pool ran dry (the level then measures the seeding, not the server)

    def error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1


def _process_table() -> dict[int, tuple[int, str, float]]:
    """pid -> (parent pid, command name, CPU seconds used so far), from /proc (Linux)."""
    ticks = os.sysconf("SC_CLK_TCK")
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                raw = f.read()
        except OSError:  # the process ended
            continue
        name = raw[raw.index("(") + 1:raw.rindex(")")]
        fields = raw[raw.rindex(")") + 2:].split()
        table[int(entry)] = (int(fields[1]), name, (int(fields[11]) + int(fields[12])) / ticks)
    return table


def cpu_used(before: dict[int, tuple[int, str, float]], after: dict[int, tuple[int, str, float]],
             server_pid: int) -> dict[str, float]:
    """CPU seconds between two ``_process_table`` snapshots used by the server (uvicorn and its
    workers), PostgreSQL, Redis and this process (the load generator). A process that ended in
    between is not counted (PostgreSQL backends of closed connections)."""
    children: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in after.items():
        children.setdefault(ppid, []).append(pid)
    server_pids, todo = set(), [server_pid]
    while todo:
        pid = todo.pop()
        server_pids.add(pid)
        todo += children.get(pid, [])
    used = {"server": 0.0, "postgres": 0.0, "redis": 0.0, "load generator": 0.0}
    for pid, (_, name, cpu) in after.items():
        delta = max(0.0, cpu - before.get(pid, (0, "", 0.0))[2])  # max: a pid reused in between
        if pid in server_pids:
            used["server"] += delta
        elif pid == os.getpid():
            used["load generator"] += delta
        elif name.startswith("postgres"):
            used["postgres"] += delta
        elif name.startswith("redis-server"):
            used["redis"] += delta
    return used


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))]


class HttpError(OSError):
    """The connection failed or the server sent something that is not an HTTP/1.1 response."""


class _Client:
    """One simulated annotator's browser: a keep-alive HTTP/1.1 connection of its own and its
    cookie, sent by hand. A minimal client on purpose: the generator shares the machine with the
    server it measures, and this costs about a fifth of what aiohttp did per request. It speaks
    only what the server sends (Content-Length bodies, or none for 204)."""

    IDLE_SECONDS = 4.0  # reconnect rather than reuse a connection uvicorn may be closing (after 5 s)

    def __init__(self, url: str, *, timeout: float = 30.0):
        parsed = urllib.parse.urlsplit(url)
        self.host, self.port, self.timeout = parsed.hostname, parsed.port or 80, timeout
        self.fixed = f"Host: {parsed.netloc}\r\nOrigin: {url}\r\n"
        self.cookie = ""
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._last_used = 0.0

    async def request(self, method: str, path: str, *, payload: object = None) -> tuple[int, bytes]:
        """(status, body) of one request; ``payload`` goes as a JSON body."""
        body = b"" if payload is None else json.dumps(payload).encode()
        head = f"{method} {path} HTTP/1.1\r\n{self.fixed}{self.cookie}"
        if payload is not None:
            head += "Content-Type: application/json\r\n"
        if method != "GET":
            head += f"Content-Length: {len(body)}\r\n"
        return await self.round_trip((head + "\r\n").encode() + body)

    async def round_trip(self, request: bytes) -> tuple[int, bytes]:
        """(status, body) for a request's bytes, within the timeout; a broken connection is closed
        and raised as HttpError (a timeout as TimeoutError)."""
        try:
            async with asyncio.timeout(self.timeout):
                return await self._exchange(request)
        except (OSError, asyncio.IncompleteReadError, ValueError, TimeoutError) as exc:
            self.close()
            if isinstance(exc, TimeoutError):
                raise
            raise HttpError(f"{type(exc).__name__}: {exc}") from None

    async def _exchange(self, request: bytes) -> tuple[int, bytes]:
        if self._writer is None or time.monotonic() - self._last_used > self.IDLE_SECONDS:
            self.close()
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        self._writer.write(request)
        reader = self._reader
        status = int((await reader.readuntil(b"\r\n")).split(b" ", 2)[1])
        length, close = 0, False
        for line in (await reader.readuntil(b"\r\n\r\n")).split(b"\r\n"):
            name, _, value = line.partition(b":")
            name = name.lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"set-cookie" and value.strip().startswith(b"huge_annotator="):
                self.cookie = f"Cookie: {value.strip().split(b';', 1)[0].decode()}\r\n"
            elif name == b"connection" and b"close" in value.lower():
                close = True
            elif name == b"transfer-encoding":
                raise ValueError("a chunked response: this client reads Content-Length bodies only")
        body = await reader.readexactly(length) if length else b""
        self._last_used = time.monotonic()
        if close:
            self.close()
        return status, body

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None


async def _annotator(client: _Client, experiment: str, stop_at: float, result: LevelResult, rng_seed: int,
                     think_seconds: float = 0.0) -> None:
    rng = random.Random(rng_seed)
    if think_seconds:  # people arrive spread out, not all in the same millisecond
        await asyncio.sleep(rng.uniform(0, think_seconds))
    try:
        status, _ = await client.request("POST", "/api/v1/annotators")
        if status != 201:
            result.error(f"session {status}")
            return
    except (HttpError, TimeoutError) as exc:
        result.error(f"session {type(exc).__name__}")
        client.close()
        return
    while time.perf_counter() < stop_at:
        try:
            t0 = time.perf_counter()
            status, body = await client.request("GET", f"/api/v1/experiments/{experiment}/queries/next")
            result.latency_ms["next"].append(1000 * (time.perf_counter() - t0))
            if status == 204:
                result.no_query += 1
                await asyncio.sleep(0.2)
                continue
            if status != 200:
                result.error(f"next {status}")
                await asyncio.sleep(0.1)
                continue
            query = json.loads(body)
            result.leased.append(query["query_id"])
            for key in ("goal_image_url", "left_image_url", "right_image_url"):
                t0 = time.perf_counter()
                status, _ = await client.request("GET", query[key])
                result.latency_ms["image"].append(1000 * (time.perf_counter() - t0))
                if status != 200:
                    result.error(f"image {status}")
            if think_seconds:  # a person looks at the pair (0.5x to 1.5x the mean) ...
                pause = rng.uniform(0.5, 1.5) * think_seconds
                if time.perf_counter() + pause >= stop_at:
                    # ... and leaves if the level ends first (answering then, all at once, made a
                    # burst of one answer per annotator in the level's last millisecond)
                    break
                await asyncio.sleep(pause)
            choice = rng.choice(["left", "right", "left", "right", "unknown"])
            t0 = time.perf_counter()
            status, body = await client.request("POST", f"/api/v1/queries/{query['query_id']}/label",
                                                payload={"choice": choice, "response_ms": rng.randint(300, 3000)})
            result.latency_ms["label"].append(1000 * (time.perf_counter() - t0))
            if status == 201:
                result.labels += 1
                result.label_ids.append(json.loads(body)["label_id"])
            else:
                result.error(f"label {status}")
        except (HttpError, TimeoutError) as exc:
            result.error(type(exc).__name__)
            await asyncio.sleep(0.1)
    client.close()


async def run_level(url: str, experiment: str, concurrency: int, seconds: float,
                    think_seconds: float = 0.0) -> LevelResult:
    result = LevelResult(concurrency=concurrency, seconds=seconds)
    stop_at = time.perf_counter() + seconds
    started = time.perf_counter()
    await asyncio.gather(*(_annotator(_Client(url), experiment, stop_at, result, i, think_seconds)
                           for i in range(concurrency)))
    result.seconds = time.perf_counter() - started
    return result


QUERIES_PER_SECOND = 800  # seeded per second of a level, well above what one machine answers


def _seed(broker: RedisBroker, experiment: str, count: int, png: bytes) -> None:
    pipe_batch = 500
    for start in range(0, count, pipe_batch):
        for i in range(start, min(count, start + pipe_batch)):
            q = QueryCreate(query_id=str(uuid.uuid4()), experiment=experiment, left_state=[0.1, 0.2 + i * 1e-6],
                            right_state=[0.3, 0.4], goal=[0.8, 0.7], oracle_choice=Choice.LEFT)
            broker.publish_query(q, {"goal": png, "left": png, "right": png})


def _example_png() -> bytes:
    env = make_env("four_rooms")
    obs, _ = env.reset(seed=0)
    return encode_png(env.render_state(obs["observation"], obs["desired_goal"]))


def run_server_bench(*, levels: list[int], seconds: float, workers: int, port: int, database_admin_url: str,
                     think_seconds: float = 0.0,
                     redis_url: str, kept: Path, benchmarks_file: Path, console) -> list[LevelResult]:
    if port == 0:
        port = free_port()
    database_url, drop_database = fresh_database(database_admin_url)
    db.upgrade(database_url)
    prefix = f"huge-bench-{uuid.uuid4().hex[:8]}"
    experiment = "loadtest"
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "HUGE_ENV": "development", "HUGE_DATABASE_URL": database_url, "HUGE_REDIS_URL": redis_url,
           "HUGE_KEY_PREFIX": prefix, "HUGE_RATE_LIMIT_PER_IP": "0", "HUGE_RATE_LIMIT_PER_ANNOTATOR": "0",
           "HUGE_RATE_LIMIT_SESSIONS_PER_IP": "0",
           "HUGE_SECRET_KEY": uuid.uuid4().hex * 2, "HUGE_ADMIN_TOKEN": uuid.uuid4().hex * 2}
    server_log = Path(tempfile.gettempdir()) / f"{prefix}-server.log"
    console.print(f"  server log: {server_log}")
    log_file = server_log.open("w")
    server = subprocess.Popen([sys.executable, "-m", "huge.cli", "serve", "--port", str(port), "--workers",
                               str(workers)], env=env, stdout=log_file, stderr=subprocess.STDOUT)
    broker = RedisBroker(redis_url, prefix=prefix)
    results = []
    try:
        wait_ready(url)
        broker.announce_experiment(experiment, "four_rooms")
        png = _example_png()
        gc.freeze()  # the generator's own full collections would stall its clock (imports, envs: all permanent)
        for level in levels:
            # more queries than the level can answer: a pool that runs dry caps labels/s at its size
            _seed(broker, experiment, QUERIES_PER_SECOND * int(seconds) + 2 * level, png)
            console.print(f"  {level} concurrent annotators for {seconds:.0f} s ...")
            before = _process_table()
            result = asyncio.run(run_level(url, experiment, level, seconds, think_seconds))
            result.cpu_seconds = cpu_used(before, _process_table(), server.pid)
            results.append(result)
            lat = {k: _pct(v, .99) or 0.0 for k, v in result.latency_ms.items()}
            console.print(f"    {result.labels / result.seconds:.0f} labels/s, p99 next {lat['next']:.0f} ms, "
                          f"image {lat['image']:.0f} ms, label {lat['label']:.0f} ms, errors {result.errors or 0}")
            console.print("    CPU ms per label: " + _cpu_per_label(result))
            if result.no_query:
                console.print(f"    [red]the seeded queries ran out ({result.no_query} answers 204): labels/s is "
                              "capped by the seeding, raise QUERIES_PER_SECOND[/red]")
        time.sleep(3)  # let the outbox flush anything a failed publish left behind
        counts = _count_check(database_url, broker, prefix, experiment, results)
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:  # connections of the last level still draining
            server.kill()
            server.wait()
        log_file.close()
        for key in broker.redis.scan_iter(match=f"{prefix}:*", count=1000):
            broker.redis.delete(key)
        drop_database()
    key = "server" if not think_seconds else f"server-think{think_seconds:g}"
    record = bench_record(results, counts, workers=workers, seconds=seconds, levels=levels, think=think_seconds)
    keep_repeat(kept / key, record)
    section = server_table(kept / key)
    update_section(benchmarks_file, key, section)
    console.print(section)
    return results


def _count_check(database_url: str, broker: RedisBroker, prefix: str, experiment: str,
                 results: list[LevelResult]) -> dict:
    created = [i for r in results for i in r.label_ids]
    engine = create_engine(database_url)
    with engine.connect() as conn:
        rows = [r[0] for r in conn.execute(text("SELECT id FROM labels"))]
    engine.dispose()
    stream = broker.redis.xrange(label_stream(prefix, experiment))
    events = [json.loads(fields[b"label"])["label_id"] for _, fields in stream]
    created_set = set(created)
    return {
        "responses_201": len(created), "unique_201": len(created_set),
        "sql_rows": len(rows), "sql_rows_matching": len(created_set & set(rows)),
        "sql_duplicates": len(rows) - len(set(rows)),
        "stream_events": len(events), "stream_matching": len(created_set & set(events)),
        "stream_duplicates": len(events) - len(set(events)),
    }


def _cpu_per_label(result: LevelResult) -> str:
    if not result.labels:
        return "-"
    return ", ".join(f"{k} {1000 * v / result.labels:.1f}" for k, v in result.cpu_seconds.items())


def bench_record(results: list[LevelResult], counts: dict, *, workers: int, seconds: float, levels: list[int],
                 think: float) -> dict:
    """What one run of the bench measured, as plain data: the page's table is built from these."""
    cmd = f"huge bench server --levels {','.join(map(str, levels))} --seconds {seconds:g} --workers {workers}"
    if think:
        cmd += f" --think {think:g}"
    rows = []
    for r in results:
        rows.append({
            "concurrency": r.concurrency, "seconds": r.seconds, "labels": r.labels,
            "requests": sum(len(v) for v in r.latency_ms.values()),
            "latency_ms": {k: [_pct(v, .5), _pct(v, .99)] for k, v in r.latency_ms.items()},
            "errors": dict(sorted(r.errors.items())), "no_query": r.no_query,
            "cpu_ms_per_label": {k: 1000 * v / r.labels for k, v in r.cpu_seconds.items()} if r.labels else {},
        })
    return {"bench": "server", "command": cmd, "workers": workers, "think": think,
            "date": dt.date.today().isoformat(), "machine": machine_description(), "levels": rows, "counts": counts}


def keep_repeat(folder: Path, record: dict) -> None:
    """Add one run to the kept repeats of its command; a run of another command starts the folder afresh."""
    kept = [json.loads(p.read_text()) for p in sorted(folder.glob("run-*.json"))]
    if kept and kept[-1]["command"] != record["command"]:
        for path in folder.glob("run-*.json"):
            path.unlink()
        kept = []
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"run-{len(kept) + 1:02d}.json").write_text(json.dumps(record, indent=2) + "\n")


def _count_ok(c: dict) -> bool:
    return (c["sql_rows_matching"] == c["unique_201"] == c["responses_201"] == c["stream_matching"]
            and c["sql_duplicates"] == 0 and c["stream_duplicates"] == 0 and c["sql_rows"] == c["responses_201"])


def _median_of(levels: list[dict], get) -> float | None:
    values = [v for v in (get(level) for level in levels) if v is not None]
    return statistics.median(values) if values else None


def _percentiles(levels: list[dict], key: str) -> str:
    p50 = _median_of(levels, lambda level: level["latency_ms"][key][0])
    p99 = _median_of(levels, lambda level: level["latency_ms"][key][1])
    return "-" if p50 is None or p99 is None else f"{p50:.0f} / {p99:.0f}"


def server_table(folder: Path) -> str:
    """The page's server section: per level, the median over the kept repeats of one command."""
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob("run-*.json"))]
    if not runs:
        return f"### server load\n\nNo kept runs in `{folder}`.\n"
    last = runs[-1]
    think = last["think"]
    dates = sorted({r["date"] for r in runs})
    lines = [
        "### server load: simulated annotators over HTTP" + (f", {think:g} s to answer" if think else ""),
        "",
        f"`{last['command']}`, {len(runs)} run(s) in one sitting ({', '.join(dates)}; {last['machine']}): uvicorn "
        f"with {last['workers']} worker process(es) + PostgreSQL + Redis + the load generator (one asyncio "
        "process), all on this machine. One label = lease next query + 3 image GETs + the label POST "
        "(5 requests); " + (f"each annotator looks at a pair for {think:g} s on average (0.5x-1.5x) before answering"
                            if think else "annotators answer at once (a closed loop: latency = annotators / "
                            "throughput)") + ". Each cell is the median over the runs; labels/s per run in brackets.",
        "",
        "| concurrent annotators | labels/s | requests/s | next p50 / p99 ms | image p50 / p99 ms | label p50 / p99 ms "
        "| errors | CPU ms per label |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, level in enumerate(last["levels"]):
        same = [r["levels"][i] for r in runs]
        errors = sum(sum(x["errors"].values()) for x in same)
        no_query = sum(x["no_query"] for x in same)
        cpu = ", ".join(f"{k} {_median_of(same, lambda x, k=k: x['cpu_ms_per_label'].get(k)):.1f}"
                        for k in level["cpu_ms_per_label"]) or "-"
        per_run = ", ".join(f"{x['labels'] / x['seconds']:.0f}" for x in same)
        lines.append(f"| {level['concurrency']} | {_median_of(same, lambda x: x['labels'] / x['seconds']):.0f} "
                     f"({per_run}) | {_median_of(same, lambda x: x['requests'] / x['seconds']):.0f} "
                     f"| {_percentiles(same, 'next')} | {_percentiles(same, 'image')} | {_percentiles(same, 'label')} "
                     f"| {errors}{f' (and {no_query} x 204: the seeded queries ran out)' if no_query else ''} "
                     f"| {cpu} |")
    c = {k: sum(r["counts"][k] for r in runs) for k in last["counts"]}
    ok = all(_count_ok(r["counts"]) for r in runs)
    lines += ["", f"Count check ({'passed' if ok else 'FAILED'}): {c['responses_201']} responses 201, "
              f"{c['sql_rows']} rows in SQL ({c['sql_rows_matching']} matching, {c['sql_duplicates']} duplicated), "
              f"{c['stream_events']} events on the label stream ({c['stream_matching']} matching, "
              f"{c['stream_duplicates']} duplicated), summed over the runs"
              + ("; each run passed on its own." if ok else ".")]
    return "\n".join(lines) + "\n"
