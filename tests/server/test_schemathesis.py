"""Schemathesis against a live `huge serve --workers 2` on PostgreSQL and Redis: every operation of
the OpenAPI document, with a real annotator session and the admin and trainer tokens, checked for
no server error, documented status codes and responses that match their schemas.

The run fails on any failure, and also when an operation only ever answered 401/403 (it was never
reached with valid credentials) or only 404 (it never found its data): the experiment, the export
format and the run picture those operations name are given in the config below.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from contract.broker import RedisBroker
from huge.bench.common import stop, wait_ready
from tests.utils.live_server import prepare_service
from tests.utils.services import REDIS_URL, delete_prefix, redis_or_fail
from trainer.queries import png, seed_queries

ROOT = Path(__file__).resolve().parents[2]
ADMIN_TOKEN = "schemathesis-admin-token-0123456789"
TRAINER_TOKEN = "schemathesis-trainer-token-0123456789"
EXPERIMENT = "demo"
CHECKS = ["not_a_server_error", "status_code_conformance", "response_schema_conformance"]

CONFIG = """\
hooks = "tests.server.schemathesis_hooks"
seed = 20261217
max-failures = 20

[warnings]
fail-on = ["missing_auth", "missing_test_data"]

[checks]
enabled = false
{checks}

[generation]
max-examples = {examples}

[headers]
Cookie = "huge_annotator={cookie}"
Authorization = "Bearer {admin}"

[[operations]]
include-name = "GET /api/v1/admin/experiments/{{experiment}}/labels.{{fmt}}"
parameters = {{ experiment = "{experiment}", fmt = "jsonl" }}

[[operations]]
include-name = "GET /api/v1/admin/run/{{name}}.png"
parameters = {{ name = "curves" }}

[[operations]]
include-name = "GET /e/{{experiment}}"
parameters = {{ experiment = "{experiment}" }}

[[operations]]
include-name = "GET /api/v1/admin/queries/{{query_id}}"
parameters = {{ query_id = "{answered}" }}

[[operations]]
include-name = "GET /api/v1/queries/{{query_id}}/images/{{which}}.png"
parameters = {{ query_id = "{leased}" }}

[[operations]]
include-name = "POST /api/v1/queries/{{query_id}}/label"
parameters = {{ query_id = "{leased}" }}

[[operations]]
include-name = "GET /api/v1/experiments/{{experiment}}/labels"
headers = {{ Authorization = "Bearer {trainer}" }}
parameters = {{ experiment = "{experiment}" }}
"""


@pytest.mark.slow
def test_every_operation_conforms_to_the_openapi_document(tmp_path):
    client = redis_or_fail()
    setup = prepare_service("schemathesis", redis_url=REDIS_URL, admin_token=ADMIN_TOKEN)
    run_dir = tmp_path / "trainer"
    (run_dir / "run").mkdir(parents=True)  # where an embedded trainer writes its plots
    (run_dir / "run" / "curves.png").write_bytes(png(__import__("numpy").zeros((8, 8, 3), "uint8")))
    # (no throttle on wrong admin tokens: half the generated logins are wrong, and the right ones must get in)
    env = {**setup.env, "HUGE_TRAINER_TOKEN": TRAINER_TOKEN, "HUGE_RUN_DIR": str(run_dir),
           "HUGE_RATE_LIMIT_ADMIN_FAILURES": "0"}
    server = subprocess.Popen([sys.executable, "-m", "huge.cli", "serve", "--port", str(setup.port), "--workers", "2"],
                              env=env, stdout=open(tmp_path / "server.log", "w"), stderr=subprocess.STDOUT)  # noqa: SIM115
    try:
        wait_ready(setup.base)
        seed_queries(RedisBroker(REDIS_URL, prefix=setup.prefix), experiment=EXPERIMENT, env_name="four_rooms",
                     count=200)
        session = httpx.post(f"{setup.base}/api/v1/annotators", timeout=10)
        assert session.status_code == 201, session.text
        answered = []
        for _ in range(3):  # a few labels, so that the exports and the backfill have rows to show
            query = httpx.get(f"{setup.base}/api/v1/experiments/{EXPERIMENT}/queries/next", cookies=session.cookies)
            answered.append(query.json()["query_id"])
            httpx.post(f"{setup.base}/api/v1/queries/{answered[-1]}/label", cookies=session.cookies,
                       json={"choice": "left", "response_ms": 700})
        # and one leased, not answered: its images and its label are what the query operations find
        leased = httpx.get(f"{setup.base}/api/v1/experiments/{EXPERIMENT}/queries/next", cookies=session.cookies)
        config = tmp_path / "schemathesis.toml"
        config.write_text(CONFIG.format(checks="\n".join(f"{name}.enabled = true" for name in CHECKS), examples=25,
                                        cookie=session.cookies["huge_annotator"], admin=ADMIN_TOKEN,
                                        trainer=TRAINER_TOKEN, experiment=EXPERIMENT, answered=answered[0],
                                        leased=leased.json()["query_id"]))
        done = subprocess.run([str(Path(sys.executable).with_name("schemathesis")), "--config-file", str(config),
                               "--no-color", "run", f"{setup.base}/openapi.json"],
                              cwd=ROOT, env={**os.environ, "SCHEMATHESIS_ADMIN_TOKEN": ADMIN_TOKEN},
                              capture_output=True, text=True, timeout=900)
        (tmp_path / "schemathesis.txt").write_text(done.stdout + done.stderr)
        assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
        assert "Selected: " in done.stdout and "Authentication failed" not in done.stdout, done.stdout[-3000:]
    finally:
        stop(server)  # a terminate, so that uvicorn ends its worker processes too (a kill orphans them)
        delete_prefix(client, setup.prefix)
        setup.drop()
