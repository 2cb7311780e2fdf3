"""The loop closed for real: trainer -> Redis -> server -> simulated annotators over HTTP -> SQL ->
Redis -> trainer, against the real PostgreSQL and Redis; FourRooms must be solved.

The figures it measures are written to test-artifacts/crowd_e2e.json.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from huge.bench.common import wait_ready
from tests.utils.live_server import prepare_service, start_serve
from tests.utils.services import REDIS_URL, delete_prefix, redis_or_fail
from trainer.config import TrainConfig
from trainer.loop import HuGE

TOKEN = "e2e-admin-token-0123456789abcdef"
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"


@pytest.mark.slow
def test_four_rooms_is_solved_by_a_simulated_crowd_through_the_server(tmp_path):
    client = redis_or_fail()
    setup = prepare_service("e2e", redis_url=REDIS_URL, admin_token=TOKEN)
    prefix, port, base, env, drop = setup.prefix, setup.port, setup.base, setup.env, setup.drop
    server = start_serve(env, port)
    crowd = None
    try:
        wait_ready(base)
        crowd = subprocess.Popen([sys.executable, "-m", "huge.cli", "crowd", "--url", base, "--experiment", "e2e",
                                  "--annotators", "20", "--noise", "0.3", "--skip-prob", "0.1", "--seconds", "3600",
                                  "--admin-token", TOKEN], env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.STDOUT)
        # the crowd's labels arrive asynchronously, so no two runs are alike; a run usually stops
        # solved near 20k env steps, but the greedy policy can lose success after first reaching
        # it (a clean-clone CI run: success at 26,790, lost again by 40k): room to get it back.
        # The stop asks for all of 100 fresh episodes and the verdict is taken on 50 more. A looser
        # stop passes by luck: with 98 of 100 a policy at about 96% success (a few goals it loops on)
        # stopped at 11,547 env steps and then scored 46/50 with a mean final distance of 0.066, over
        # the 0.05 bar (CI, 2026-12-17); with 38 of 40, then 20, one scored 16/20 (CI, 2026-12-15).
        # At 96% success 100 of 100 passes 1.7% of the time, at 99% 37%, so the run trains on
        # until the policy no longer loops on any goal
        cfg = TrainConfig.for_env("four_rooms", feedback="crowd", experiment="e2e", redis_url=REDIS_URL,
                                  key_prefix=prefix, server_url=base, seed=0, max_env_steps=80_000,
                                  stop_on_success=True, confirm_success_rate=1.0, final_eval_episodes=50,
                                  label_timeout_s=30.0)
        run = HuGE(cfg, tmp_path, server_token=TOKEN)
        summary = run.train()
        latencies = np.array(run.feedback.latencies_s) * 1000
        result = {k: summary[k] for k in ("solved", "success_rate", "final_distance", "env_steps",
                                           "env_steps_to_success", "labels_used", "labels_received",
                                           "labels_skipped", "wall_seconds")}
        result.update(label_latency_ms_p50=float(np.percentile(latencies, 50)),
                      label_latency_ms_p99=float(np.percentile(latencies, 99)), latencies=len(latencies))
        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / "crowd_e2e.json").write_text(json.dumps(result, indent=2))
        assert summary["solved"], result
        assert summary["labels_received"] > 0 and summary["labels_skipped"] > 0
    finally:
        if crowd is not None:
            crowd.kill()
        server.kill()
        server.wait()
        delete_prefix(client, prefix)
        drop()
