"""`huge train --workers N --ray-address` on a real two-node Ray cluster on this machine
(tests/utils/ray_cluster.py): FourRooms solves with two RolloutWorker actors, one on each node; a
worker killed mid-run is replaced and the run still solves with exact env-step accounting; the
benches run their seeds as Ray tasks; without Ray the command says what to install."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import torch

from tests.cli.test_cli import TINY, run
from tests.utils.ray_cluster import rollout_worker_pids


def train(out, address, *extra) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "huge.cli", "train", "--env", "four_rooms", "--workers", "2", "--ray-address", address,
           "--max-env-steps", "60000", "--stop-on-success", "--out", str(out), "--quiet", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})


def finish(proc: subprocess.Popen, out) -> dict:
    output, _ = proc.communicate(timeout=900)
    assert proc.returncode == 0, output
    return json.loads((out / "summary.json").read_text())


def test_four_rooms_with_two_workers_on_two_nodes_solves_though_a_worker_is_killed_mid_run(tmp_path, ray_cluster):
    """One run shows both: two workers, one per node, solve FourRooms, and a worker SIGKILLed after
    the second evaluation is replaced without the run losing or doubling an episode. (One run, not
    two: each takes minutes of the suite's 2 cores.)"""
    out = tmp_path / "run"
    before = set(rollout_worker_pids())
    proc = train(out, ray_cluster)
    killed: list[int] = []

    def kill_one_after_the_first_evaluations() -> None:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            rows = (out / "metrics.csv").read_text().splitlines()[1:] if (out / "metrics.csv").exists() else []
            ours = sorted(set(rollout_worker_pids()) - before)
            if len(rows) >= 2 and ours:
                os.kill(ours[0], signal.SIGKILL)
                killed.append(ours[0])
                return
            time.sleep(0.2)

    watcher = threading.Thread(target=kill_one_after_the_first_evaluations)
    watcher.start()
    summary = finish(proc, out)
    watcher.join()
    assert killed, "the run ended before a worker could be killed"
    assert summary["solved"], summary
    rollouts = summary["rollouts"]
    assert (rollouts["backend"], rollouts["workers"], rollouts["nodes"]) == ("ray", 2, 2)
    assert rollouts["worker_restarts"] >= 1
    assert summary["episodes"] % 2 == 0
    explore = rollouts["per_round"]["explore"]
    assert explore["rounds"] == summary["episodes"] // 2 and explore["weights_bytes"] > 0
    # every env step counted is a step of a stored trajectory: the lost episode was run again, once
    buffer = torch.load(out / "checkpoint.pt", weights_only=False)["buffer"]
    assert buffer["added"] == buffer["size"] == summary["episodes"]
    assert buffer["steps_taken"] == summary["env_steps"] >= int(buffer["lengths"].sum())


def test_the_nav_bench_runs_its_seeds_as_ray_tasks(tmp_path, ray_cluster):
    bench_file = tmp_path / "BENCH.md"
    result = run("bench", "nav", "--modes", "gcsl", "--seeds", "0,1", "--max-env-steps", "200", "--jobs", "2",
                 "--ray-address", ray_cluster, "--out", tmp_path / "bench", "--benchmarks-file", bench_file,
                 "--keep", tmp_path / "kept", *TINY)
    assert result.exit_code == 0, result.output
    assert "2 nodes, 2 CPUs" in result.output
    for seed in (0, 1):
        run_dir = tmp_path / "bench" / "four_rooms-noise0" / f"gcsl-s{seed}"
        assert {"summary.json", "metrics.csv", "train.log"} <= {p.name for p in run_dir.iterdir()}
        assert not (run_dir / "checkpoint.pt").exists()  # what comes back from a node is the run's record
    assert "| gcsl | " in bench_file.read_text()


def test_workers_without_ray_say_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the [distributed] extra were not installed
    result = run("train", "--env", "four_rooms", "--workers", "2", "--max-env-steps", "100", "--out", tmp_path / "r",
                 "--quiet", *TINY)
    said = " ".join(result.output.split())
    assert result.exit_code == 2
    assert "pip install -e '.[distributed]'" in said and "--workers 0" in said
    assert not (tmp_path / "r" / "summary.json").exists()


def test_a_trainer_without_the_clusters_token_is_told_where_to_get_it(tmp_path, ray_cluster):
    env = {k: v for k, v in os.environ.items() if k != "RAY_AUTH_TOKEN_PATH"}
    env.update(HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1")  # no ~/.ray/auth_token either
    done = subprocess.run([sys.executable, "-m", "huge.cli", "train", "--env", "four_rooms", "--workers", "1",
                           "--ray-address", ray_cluster, "--max-env-steps", "100", "--out", str(tmp_path / "r"),
                           "--quiet"], capture_output=True, text=True, env=env, timeout=300)
    said = " ".join((done.stdout + done.stderr).split())
    assert done.returncode == 2, said
    assert "could not join the Ray cluster" in said and "ray get-auth-token" in said
    assert not (tmp_path / "r" / "summary.json").exists()


def test_a_cluster_that_cannot_be_reached_is_one_clear_line(tmp_path, monkeypatch):
    monkeypatch.setenv("HUGE_RAY_WAIT_S", "2")
    result = run("train", "--env", "four_rooms", "--workers", "1", "--ray-address", "127.0.0.1:9", "--max-env-steps",
                 "100", "--out", tmp_path / "r", "--quiet", *TINY)
    assert result.exit_code == 2
    assert "could not join the Ray cluster at '127.0.0.1:9' within 2 s" in " ".join(result.output.split())
    result = run("train", "--workers", "1", "--ray-address", "head-without-port", "--out", tmp_path / "r", *TINY)
    assert result.exit_code == 2 and "--ray-address expects HOST:PORT" in " ".join(result.output.split())
