"""A study as the open internet sees it: Chromium -> HTTPS -> Caddy (Debian's, a certificate made
at test time) -> `huge serve --workers 2` on PostgreSQL and Redis, configured as the README's
"Run a study" says (HUGE_PUBLIC_ORIGIN, HUGE_FORWARDED_ALLOW_IPS, HUGE_COOKIE_SECURE).

An annotator gives consent, fills in the demographics and answers three queries through the proxy;
the export, fetched over verified TLS, holds exactly those three labels. Screenshots are kept in
test-artifacts/browser/tls-*.png.
"""

from __future__ import annotations

import json
import os
import shutil
import ssl
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, text

from contract.broker import RedisBroker
from huge.bench.common import free_port, stop
from tests.browser.chromium import ARTIFACTS, VIEWPORTS, answer_demographics
from tests.utils.live_server import prepare_service
from tests.utils.services import REDIS_URL, delete_prefix, redis_or_fail
from trainer.queries import seed_queries

TOKEN = "tls-admin-token-0123456789abcdef"
EXPERIMENT = "tls-study"


def make_certificate(folder: Path) -> tuple[Path, Path]:
    """A self-signed certificate for localhost (the test's CA: httpx verifies against it)."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True, timeout=60)
    return cert, key


def start_caddy(folder: Path, *, https_port: int, upstream_port: int, cert: Path, key: Path) -> subprocess.Popen:
    """Caddy as a TLS reverse proxy on https://localhost:https_port, as deploy/Caddyfile has it but
    with the test's certificate and ports (and no admin endpoint or redirect listener to collide)."""
    config = folder / "Caddyfile"
    config.write_text(f"""{{
\tadmin off
\tauto_https disable_redirects
\thttp_port {free_port()}
\thttps_port {https_port}
}}
https://localhost:{https_port} {{
\ttls {cert} {key}
\treverse_proxy 127.0.0.1:{upstream_port}
}}
""")
    home = {"HOME": str(folder), "XDG_DATA_HOME": str(folder), "XDG_CONFIG_HOME": str(folder)}
    return subprocess.Popen(["caddy", "run", "--adapter", "caddyfile", "--config", str(config)],
                            env={"PATH": os.environ.get("PATH", "/usr/bin:/bin"), **home},
                            stdout=open(folder / "caddy.log", "w"), stderr=subprocess.STDOUT)  # noqa: SIM115


def wait_https(url: str, cert: Path, *, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            if httpx.get(url, verify=ssl.create_default_context(cafile=str(cert)), timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise AssertionError(f"{url} did not answer 200 within {seconds:.0f} s")
        time.sleep(0.3)


@pytest.mark.slow
def test_a_study_behind_a_tls_proxy_stores_exactly_what_the_annotator_answered(tmp_path, browser):
    if shutil.which("caddy") is None:
        pytest.fail("caddy is not installed; scripts/setup.sh installs Debian's caddy package")

    client = redis_or_fail()
    setup = prepare_service("tls", redis_url=REDIS_URL, admin_token=TOKEN)
    https_port = free_port()
    origin = f"https://localhost:{https_port}"
    env = {**setup.env, "HUGE_PUBLIC_ORIGIN": origin, "HUGE_FORWARDED_ALLOW_IPS": "127.0.0.1",
           "HUGE_COOKIE_SECURE": "true"}
    cert, key = make_certificate(tmp_path)
    server = subprocess.Popen([sys.executable, "-m", "huge.cli", "serve", "--port", str(setup.port), "--workers", "2"],
                              env=env, stdout=open(tmp_path / "server.log", "w"), stderr=subprocess.STDOUT)  # noqa: SIM115
    caddy = start_caddy(tmp_path, https_port=https_port, upstream_port=setup.port, cert=cert, key=key)
    try:
        wait_https(f"{origin}/readyz", cert)
        seed_queries(RedisBroker(REDIS_URL, prefix=setup.prefix), experiment=EXPERIMENT, env_name="four_rooms", count=3)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        context = browser.new_context(ignore_https_errors=True, viewport=VIEWPORTS["phone"], is_mobile=True)
        page = context.new_page()
        shot = lambda name: page.screenshot(path=str(ARTIFACTS / f"tls-{name}.png"), full_page=True)  # noqa: E731
        page.goto(f"{origin}/e/{EXPERIMENT}?PROLIFIC_PID=tls-participant-1")
        page.get_by_role("button", name="I agree, start").click()
        answer_demographics(page)
        shot("1-demographics")
        page.get_by_role("button", name="Continue").click()
        page.locator("#screen-label").wait_for(state="visible")
        page.wait_for_function("() => document.getElementById('img-right').complete "
                               "&& document.getElementById('img-right').naturalWidth > 0")
        shot("2-pair")
        for i, choice in enumerate(["left", "right", "unknown"]):
            page.locator("#app[data-state=ready]").wait_for()
            page.locator(f"button.answer.{choice}").click()
            page.wait_for_function(f"() => document.getElementById('progress').textContent.startsWith('{i + 1} /')")
        page.locator("#screen-wait").wait_for(state="visible")
        shot("3-waiting")
        cookies = {c["name"]: c for c in context.cookies()}
        context.close()
        assert cookies and all(c["secure"] and c["httpOnly"] for c in cookies.values()), cookies

        # the export and the demographics tables, over TLS verified against the test's certificate,
        # through the same proxy
        tls = ssl.create_default_context(cafile=str(cert))
        admin = {"Authorization": f"Bearer {TOKEN}"}
        response = httpx.get(f"{origin}/api/v1/admin/experiments/{EXPERIMENT}/labels.jsonl", verify=tls,
                             headers=admin, timeout=30)
        assert response.status_code == 200, response.text
        assert response.headers["strict-transport-security"].startswith("max-age=")
        rows = [json.loads(line) for line in response.text.splitlines()]
        assert sorted(r["choice"] for r in rows) == ["left", "right", "unknown"], rows
        assert len({r["annotator_id"] for r in rows}) == 1 and len({r["query_id"] for r in rows}) == 3
        tables = httpx.get(f"{origin}/api/v1/admin/demographics", verify=tls, headers=admin, timeout=30).json()
        assert tables["annotators"] == 1
        assert {name: [row["value"] for row in rows] for name, rows in tables["tables"].items()
                if name in ("country", "gender", "age_group")} == {
            "country": ["Spain"], "gender": ["Prefer not to say"], "age_group": ["25-34"]}
        engine = create_engine(setup.database_url)
        with engine.connect() as conn:  # the study's participant id arrived through the proxy too
            assert conn.execute(text("SELECT prolific_pid FROM annotators")).scalars().all() == ["tls-participant-1"]
        engine.dispose()
    finally:
        for process in (caddy, server):
            stop(process)
        delete_prefix(client, setup.prefix)
        setup.drop()
