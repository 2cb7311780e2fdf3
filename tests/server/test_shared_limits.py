"""Rate limits shared by every server process (issue 23): counted in Redis, so two `huge serve`
workers give one budget, not one each; new sessions are limited per address, so they cannot reset
the per-annotator limit without end; exempt addresses and limits of 0 cost nothing."""

import asyncio
import subprocess
import sys
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from huge.bench.common import stop
from server.app import create_app
from server.security import ANNOTATOR_COOKIE
from tests.utils.api import BASE, service_context
from tests.utils.live_server import free_port, prepare_service
from tests.utils.services import REDIS_URL, delete_prefix, redis_or_fail

ADMIN_TOKEN = "limits-admin-token-0123456789abcdef"
PER_IP = 30
PER_ANNOTATOR = 5
SESSIONS = 2


def serve_two_workers(env: dict[str, str], port: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "huge.cli", "serve", "--port", str(port), "--workers", "2"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)


def responses_until_ready(base: str, timeout: float = 60.0) -> int:
    """Wait until the server answers /healthz; return how many HTTP answers it gave meanwhile (each
    one counted against this address's per-IP limit). Both workers start together; a second's wait
    lets the later one listen too."""
    answered, deadline = 0, time.time() + timeout
    while time.time() < deadline:
        try:
            answered += 1
            if httpx.get(f"{base}/healthz", timeout=2).status_code == 200:
                time.sleep(1.0)
                return answered
        except httpx.TransportError:
            answered -= 1
        time.sleep(0.2)
    raise RuntimeError(f"the server at {base} did not start")


@pytest.fixture(scope="module")
def servers():
    """Two `huge serve --workers 2` on one database and key prefix: `ip` (HUGE_RATE_LIMIT_PER_IP=30)
    and `sessions` (no per-IP limit; 5 requests a minute per annotator, 2 sessions an hour per
    address). Each has its own budget on 127.0.0.1: the rules' keys name their amounts."""
    client = redis_or_fail()
    setup = prepare_service("limits", redis_url=REDIS_URL, admin_token=ADMIN_TOKEN)
    variants = {"ip": {"HUGE_RATE_LIMIT_PER_IP": str(PER_IP)},
                "sessions": {"HUGE_RATE_LIMIT_PER_ANNOTATOR": str(PER_ANNOTATOR),
                             "HUGE_RATE_LIMIT_SESSIONS_PER_IP": str(SESSIONS)}}
    ports = {name: free_port() for name in variants}
    few = {"HUGE_DB_THREADS": "2"}  # PostgreSQL's connections are shared with the rest of the suite
    processes = [serve_two_workers({**setup.env, **few, **extra}, ports[name]) for name, extra in variants.items()]
    try:
        bases = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
        used = {name: responses_until_ready(base) for name, base in bases.items()}
        yield bases, used
    finally:
        for process in processes:
            stop(process)
        delete_prefix(client, setup.prefix)
        setup.drop()


def test_the_per_ip_limit_is_one_budget_across_two_server_processes(servers):
    bases, used = servers
    # a new connection per request, so the two workers share the requests between them
    answers = [httpx.get(f"{bases['ip']}/api/v1/experiments") for _ in range(60)]
    codes = [answer.status_code for answer in answers]
    # a moving window: exactly the limit passes in any 60 s, readiness checks included; no slack
    assert codes.count(200) == PER_IP - used["ip"], codes
    assert set(codes) == {200, 429} and codes == sorted(codes), codes  # once full, it stays full
    assert all(answer.headers["retry-after"] == "60" for answer in answers if answer.status_code == 429)


def test_new_sessions_do_not_reset_the_per_annotator_limit_without_end(servers):
    bases, _ = servers
    base = bases["sessions"]
    started, passed = [], 0
    for _ in range(4):
        session = httpx.post(f"{base}/api/v1/annotators", headers={"Origin": base})
        started.append(session.status_code)
        if session.status_code != 201:
            assert session.status_code == 429 and 3500 < int(session.headers["retry-after"]) <= 3600
            continue
        cookie = {"Cookie": f"{ANNOTATOR_COOKIE}={session.cookies[ANNOTATOR_COOKIE]}"}
        codes = [httpx.get(f"{base}/api/v1/annotators/me", headers=cookie).status_code for _ in range(8)]
        assert codes == [200] * PER_ANNOTATOR + [429] * (8 - PER_ANNOTATOR), codes  # both workers, one budget
        passed += codes.count(200)
    assert started == [201] * SESSIONS + [429] * (4 - SESSIONS)
    assert passed == SESSIONS * PER_ANNOTATOR  # what fresh sessions can buy from one address in an hour


@pytest.fixture
def service():
    with service_context(lease_seconds=30.0, db_threads=2) as service:
        yield service


def app_with(service, **limits):
    return create_app(service.settings.model_copy(update=limits), broker=service.broker)


def test_sessions_per_ip_are_limited_and_say_when_to_retry(service):
    with TestClient(app_with(service, rate_limit_sessions_per_ip=3), base_url=BASE) as client:
        answers = [client.post("/api/v1/annotators") for _ in range(5)]
        other = TestClient(client.app, base_url=BASE, client=("203.0.113.9", 5000)).post("/api/v1/annotators")
    assert [answer.status_code for answer in answers] == [201, 201, 201, 429, 429]
    assert 3500 < int(answers[-1].headers["retry-after"]) <= 3600
    assert answers[-1].json()["detail"].startswith("too many new sessions from this address")
    assert other.status_code == 201  # another address has its own budget


def test_exempt_addresses_are_not_counted_per_ip(service):
    app = app_with(service, rate_limit_per_ip=2, rate_limit_sessions_per_ip=1,
                   rate_limit_exempt_ips=["127.0.0.1", "10.0.0.0/8"])
    with TestClient(app, base_url=BASE) as client:
        for address in ("127.0.0.1", "10.1.2.3"):
            crowd = TestClient(app, base_url=BASE, client=(address, 5000))
            assert [crowd.post("/api/v1/annotators").status_code for _ in range(3)] == [201] * 3
            assert [crowd.get("/api/v1/experiments").status_code for _ in range(4)] == [200] * 4
        stranger = TestClient(app, base_url=BASE, client=("192.0.2.1", 5000))
        assert [stranger.get("/api/v1/experiments").status_code for _ in range(3)] == [200, 200, 429]
        assert client.get("/api/v1/experiments").status_code == 200  # TestClient's own "testclient"


def test_limits_of_zero_cost_nothing(service):
    app = app_with(service, rate_limit_per_ip=0, rate_limit_per_annotator=0, rate_limit_sessions_per_ip=0)
    limits = app.state.server.limits
    assert (limits.per_ip, limits.per_annotator, limits.sessions_per_ip) == (None, None, None)
    with TestClient(app, base_url=BASE) as client:
        assert client.post("/api/v1/annotators").status_code == 201
        service.seed()
        for _ in range(3):
            assert client.get("/api/v1/experiments/exp-a/queries/next").status_code in (200, 204)
            assert client.get("/api/v1/experiments").status_code == 200
    # no rate-limit key was written, and no Redis client was made for the limits
    assert list(redis_or_fail().scan_iter(match=f"{service.settings.key_prefix}:limits*")) == []
    assert limits._redis._loops == {}


def test_without_redis_the_limits_are_moving_windows_in_memory():
    from server.security import RateLimits

    limits = RateLimits(redis=None, per_ip=3, sessions_per_ip=1)

    async def hits():
        passed = [await limits.hit(limits.per_ip, "192.0.2.1") for _ in range(5)]
        return passed, await limits.retry_after(limits.per_ip, "192.0.2.1"), \
            await limits.hit(limits.per_ip, "192.0.2.2"), await limits.retry_after(limits.sessions_per_ip, "192.0.2.1")

    passed, wait, other, sessions_wait = asyncio.run(hits())
    assert passed == [True, True, True, False, False] and 0 < wait <= 60
    assert other is True and sessions_wait is None
