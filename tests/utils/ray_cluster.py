"""A real two-node Ray cluster on this machine for the tests: a head and a second node, each a
`ray start --block` process with one CPU (so two rollout workers land one on each node), stopped by
terminating the two processes (never `ray stop`, which would stop every Ray on the machine).

Ray's token authentication is on, as on a user's cluster: the cluster's token is a file of its own
(``RAY_AUTH_TOKEN_PATH``), which the nodes, this process and every trainer it starts read; a
machine's ``~/.ray/auth_token`` is never needed nor touched."""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from huge.bench.common import free_port
from trainer.cluster import disconnect

RAY = str(Path(sys.executable).with_name("ray"))


def _start(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "RAY_worker_niceness": "0", "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    with log.open("w") as out:
        return subprocess.Popen([RAY, "start", "--block", "--disable-usage-stats", *args], stdout=out,
                                stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _alive_nodes(address: str) -> int:
    code = (f"import ray, logging; ray.init(address={address!r}, log_to_driver=False, logging_level=logging.ERROR); "
            "print(sum(1 for n in ray.nodes() if n['Alive']))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    return int(done.stdout.strip().splitlines()[-1]) if done.returncode == 0 and done.stdout.strip() else 0


@contextlib.contextmanager
def two_node_cluster(logs: Path, cpus_per_node: int = 1) -> Iterator[str]:
    """Yields the head's address (127.0.0.1:PORT) once both nodes are up; meanwhile this process's
    RAY_AUTH_TOKEN_PATH names the cluster's token."""
    logs.mkdir(parents=True, exist_ok=True)
    token = logs / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    saved = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    port = free_port()
    address = f"127.0.0.1:{port}"
    procs = [_start(["--head", f"--port={port}", "--node-ip-address=127.0.0.1", f"--num-cpus={cpus_per_node}",
                     "--include-dashboard=false"], logs / "head.log")]
    try:
        deadline = time.monotonic() + 180
        while _alive_nodes(address) < 1:
            if time.monotonic() > deadline or procs[0].poll() is not None:
                raise RuntimeError(f"the Ray head did not start: {(logs / 'head.log').read_text()[-2000:]}")
            time.sleep(1)
        procs.append(_start([f"--address={address}", "--node-ip-address=127.0.0.1", f"--num-cpus={cpus_per_node}"],
                            logs / "node.log"))
        while _alive_nodes(address) < 2:
            if time.monotonic() > deadline or procs[1].poll() is not None:
                raise RuntimeError(f"the second Ray node did not join: {(logs / 'node.log').read_text()[-2000:]}")
            time.sleep(1)
        yield address
    finally:
        disconnect()  # this process first: Ray's core worker ends its process when its node goes
        for proc in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
        if saved is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = saved


def rollout_worker_pids() -> list[int]:
    """The processes named ray::RolloutWorker on this machine (an actor's title, idle or running)."""
    out = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
    return [int(line.split(None, 1)[0]) for line in out.splitlines()
            if len(line.split(None, 1)) == 2 and line.split(None, 1)[1].startswith("ray::RolloutWorker")]
