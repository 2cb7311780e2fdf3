"""A trainer learning from a simulated crowd through the real server, PostgreSQL and Redis while
something breaks, one fault per test: the server is killed and restarted, Redis is flushed, or
the trainer is killed and resumed from its checkpoint. Afterwards the labels the trainer has used
are exactly the labels in SQL for its experiment (none lost, none counted twice), and training
went on after the fault.
"""

import json
import signal
import subprocess
import sys
import time

import pytest
import torch
from sqlalchemy import create_engine, text

from contract.broker import RedisBroker
from huge.bench.common import wait_ready
from tests.utils.live_server import prepare_service, start_serve
from tests.utils.services import redis_or_fail

FAULT_REDIS = "redis://127.0.0.1:6379/12"  # a database of its own: this test flushes it
ADMIN_TOKEN = "trainer-fault-admin-token-0123456789"
TRAINER_TOKEN = "trainer-fault-trainer-token-0123456789"
EXPERIMENT = "trainer-faults"


def sql_labels(url: str) -> tuple[int, int]:
    """(labels, of which "I don't know") in SQL for the experiment."""
    engine = create_engine(url)
    with engine.connect() as conn:
        total, unknown = conn.execute(text(
            "SELECT count(*), count(*) FILTER (WHERE l.choice = 'unknown') FROM labels l "
            "JOIN queries q ON q.id = l.query_id JOIN experiments e ON e.id = q.experiment_id "
            "WHERE e.name = :name"), {"name": EXPERIMENT}).one()
    engine.dispose()
    return int(total), int(unknown)


def wait_until(predicate, *, seconds: float, what: str) -> None:
    """Polls until ``predicate()``; ``seconds`` only guards against a hang, so the limits in this file
    are several times what a run takes (the same machine can be 3-4x slower on a busy day)."""
    deadline = time.monotonic() + seconds
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {seconds:.0f} s waiting for {what}")
        time.sleep(0.5)


def checkpoint_steps(out) -> int:
    return torch.load(out / "checkpoint.pt", weights_only=False)["counters"]["env_steps"]


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["server_restart", "redis_flush", "trainer_kill"])
def test_trainer_uses_every_sql_label_exactly_once_after_a_fault(tmp_path, fault):
    redis_or_fail()
    setup = prepare_service("tfault", redis_url=FAULT_REDIS, admin_token=ADMIN_TOKEN)
    url, prefix, port, base, drop = setup.database_url, setup.prefix, setup.port, setup.base, setup.drop
    env = {**setup.env, "HUGE_TRAINER_TOKEN": TRAINER_TOKEN}
    broker = RedisBroker(FAULT_REDIS, prefix=prefix)
    broker.redis.flushdb()
    out = tmp_path / "run"
    cli = [sys.executable, "-m", "huge.cli"]
    budget = 100_000 if fault == "trainer_kill" else 5_000
    train = cli + ["train", "--env", "four_rooms", "--feedback", "crowd", "--experiment", EXPERIMENT,
                   "--redis-url", FAULT_REDIS, "--server-url", base, "--seed", "0", "--max-env-steps", str(budget),
                   "--label-timeout", "0.5", "--out", str(out), "--quiet",
                   "--set", f"key_prefix={prefix}", "--set", "checkpoint_every=7",
                   # what is checked is the labels' accounting, not learning: fewer policy updates
                   "--set", "policy_updates_per_episode=10"]
    log = open(tmp_path / "trainer.log", "w")  # noqa: SIM115 - closed in finally
    server = start_serve(env, port)
    crowd = trainer = None
    try:
        wait_ready(base)
        crowd = subprocess.Popen(cli + ["crowd", "--url", base, "--experiment", EXPERIMENT, "--annotators", "10",
                                        "--noise", "0.3", "--skip-prob", "0.1", "--seconds", "3600",
                                        "--think-s", "0.75",  # slower than the trainer waits: labels queue up
                                        "--admin-token", ADMIN_TOKEN], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        trainer = subprocess.Popen(train, env=env, stdout=log, stderr=subprocess.STDOUT)
        count = lambda: sql_labels(url)[0]  # noqa: E731
        wait_until(lambda: count() >= 20, seconds=900, what="the first 20 labels")

        if fault == "server_restart":  # the server dies mid-run and comes back
            server.kill()
            server.wait()
            time.sleep(3)
            server = start_serve(env, port)
            wait_ready(base)
        elif fault == "redis_flush":  # Redis loses queries, images, label events and consumer groups
            broker.redis.flushdb()
        else:  # the trainer is killed (no clean shutdown) after a checkpoint, with labels acked since
            stamp = (out / "checkpoint.pt").stat().st_mtime
            wait_until(lambda: (out / "checkpoint.pt").stat().st_mtime > stamp, seconds=600, what="a checkpoint")
            time.sleep(3)
            trainer.send_signal(signal.SIGKILL)
            trainer.wait()
            budget = checkpoint_steps(out) + 2000
            trainer = subprocess.Popen(cli + ["train", "--resume", "--out", str(out), "--max-env-steps", str(budget),
                                              "--quiet"], env=env, stdout=log, stderr=subprocess.STDOUT)
        before = count()
        wait_until(lambda: count() >= before + 20, seconds=600, what=f"labels after the {fault}")
        assert trainer.wait(timeout=1800) == 0, (tmp_path / "trainer.log").read_text()[-3000:]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["env_steps"] >= budget  # training went on to the end of its budget
        assert summary["labels_used"] >= before  # and used labels given after the fault

        # the crowd stops; one more resume catches up on the labels answered after the trainer ended
        crowd.send_signal(signal.SIGKILL)
        crowd.wait()
        time.sleep(2)  # requests in flight when the crowd died finish on the server
        final = subprocess.run(cli + ["train", "--resume", "--out", str(out), "--max-env-steps", str(budget),
                                      "--quiet"], env=env, stdout=log, stderr=subprocess.STDOUT, timeout=900)
        assert final.returncode == 0
        summary = json.loads((out / "summary.json").read_text())
        total, unknown = sql_labels(url)
        assert total >= 40
        assert summary["labels_used"] == total, (summary, total)
        assert summary["labels_received"] == total - unknown
        assert summary["labels_skipped"] == unknown
        assert summary["labels_backfilled"] > 0  # events the stream never delivered came from SQL
    finally:
        for process in (trainer, crowd, server):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait()
        log.close()
        broker.redis.flushdb()
        drop()
