"""Ray, for the trainer's rollout workers and the benches' seeds: joining a cluster or starting a
local one, and what it holds. Ray is an optional dependency (``pip install -e '.[distributed]'``);
nothing here imports it until it is used."""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
from dataclasses import dataclass
from typing import Any

INSTALL_HINT = "pip install -e '.[distributed]' (scripts/setup.sh installs it)"


class ClusterError(RuntimeError):
    """Ray is missing, the cluster cannot be reached, or it is too small for what was asked."""


def ray_module():
    """The ``ray`` package, or a ClusterError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ClusterError(f"rollout workers and --ray-address run on Ray, which this install lacks: "
                           f"{INSTALL_HINT}; or use --workers 0 (episodes in the trainer's process)") from None
    return ray


# This process's one Ray connection, kept from its first connect to its exit (Ray's own exit handler
# closes it): Ray cannot safely join again in the same process, since an object or actor handle
# left from the first connection, freed later, lands in the new one (seen as "Tried to decrease
# ref count for nonexistent object ID" in the test suite's Ray logs; the likely cause of a CI run
# whose pytest quit with exit code 1 and no report)
_joined: dict[str, Any] = {"address": None, "users": 0}


@dataclass
class Cluster:
    """A use of this process's Ray connection: ``started`` when this process started a local Ray.
    Closing it frees nothing of Ray's (the workers that used it stop their own actors); the
    connection stays for the next use, until the process exits or ``disconnect()``."""

    address: str | None
    started: bool
    closed: bool = False

    def cpus(self) -> float:
        return float(ray_module().cluster_resources().get("CPU", 0.0))

    def nodes(self) -> int:
        return sum(1 for node in ray_module().nodes() if node.get("Alive"))

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            _joined["users"] -= 1


def connect(address: str | None = None, *, local_cpus: int | None = None, wait_s: float | None = None) -> Cluster:
    """Join the Ray cluster at ``address`` (HOST:PORT, or ``auto``), else at ``RAY_ADDRESS``, else
    start a local Ray with ``local_cpus`` CPUs (default: the machine's cores). A cluster that is
    not up yet (a head still starting, as in compose) is waited for ``wait_s`` seconds (default
    ``HUGE_RAY_WAIT_S``, else 60). The connection is made once per process and kept; asking for
    another cluster while a Cluster of the first is open is a ClusterError. (Start a
    cluster's nodes with ``RAY_worker_niceness=0`` where other work shares them: Ray's default runs
    workers at nice 15.)"""
    ray = ray_module()
    address = address or os.environ.get("RAY_ADDRESS") or None
    wait_s = float(os.environ.get("HUGE_RAY_WAIT_S", 60)) if wait_s is None else wait_s
    if not (ray.is_initialized() and _joined["address"] == address):
        if ray.is_initialized() and _joined["users"] > 0:
            raise ClusterError(f"this process is already joined to the Ray cluster at "
                               f"{_joined['address'] or 'local'!s} and still uses it; it cannot also join "
                               f"{address or 'a local Ray'}: run the second job in its own process")
        if address is not None:
            _wait_for_head(address, wait_s)  # first: a head that is not there leaves the connection as it was
        disconnect()
        _init(ray, address, local_cpus)
        _joined["address"] = address
    _joined["users"] += 1
    return Cluster(address, started=address is None)


def disconnect() -> None:
    """Leave Ray now (a local Ray this process started stops with it): before the cluster this
    process joined is stopped under it, which would otherwise end the process (Ray's core worker
    quits when it loses its node)."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
    _joined.update(address=None, users=0)


def _init(ray, address: str | None, local_cpus: int | None) -> None:
    if address is None:
        # Ray runs its workers at nice 15 by default: beside any busy process (another run, a test)
        # they then get next to no CPU, and a worker took a minute to import torch
        ray.init(address="local", num_cpus=local_cpus or os.cpu_count() or 1, include_dashboard=False,
                 log_to_driver=False, logging_level=logging.WARNING, runtime_env=worker_runtime_env(),
                 _system_config={"worker_niceness": 0})
        return
    try:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING, runtime_env=worker_runtime_env())
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ClusterError(f"could not join the Ray cluster at {address!r}: {exc}") from None


def _wait_for_head(address: str, wait_s: float) -> None:
    """ray.init waits without end for a head that is not there, so first wait (at most wait_s) for
    its port to answer, as a compose trainer must while the ray-head container starts."""
    host, sep, port = address.rpartition(":")
    if address != "auto" and "://" not in address and (not sep or not port.isdigit()):
        raise ClusterError(f"--ray-address expects HOST:PORT (the head's 'ray start --head --port PORT'), "
                           f"got {address!r}")
    deadline = time.monotonic() + wait_s
    while (problem := _unreachable(address)) is not None:
        if time.monotonic() >= deadline:
            raise ClusterError(f"could not join the Ray cluster at {address!r} within {wait_s:.0f} s ({problem}); "
                               "start one with 'ray start --head --port PORT' and pass --ray-address HOST:PORT, "
                               "or leave --ray-address out for a local Ray")
        time.sleep(1.0)


def _unreachable(address: str) -> str | None:
    """Why the head at HOST:PORT cannot be reached, or None when its port answers (``auto`` and
    ``ray://`` addresses are left to Ray)."""
    if address == "auto" or "://" in address:
        return None
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=3):
            return None
    except OSError as exc:
        return exc.strerror or str(exc)


def worker_runtime_env() -> dict[str, Any]:
    """What Ray's worker processes get from the driver: its import path (a user's task module beside
    the working directory, as ``--env MODULE:ATTR`` finds it here), one thread per library and the
    offscreen GL backend. (On a cluster, every node needs the project installed and the task's
    module at the same path.)"""
    path = [os.getcwd(), *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]]
    env = {"PYTHONPATH": os.pathsep.join(dict.fromkeys(path)), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    if os.environ.get("MUJOCO_GL"):
        env["MUJOCO_GL"] = os.environ["MUJOCO_GL"]
    return {"env_vars": env}
