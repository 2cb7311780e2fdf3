"""Deployment behind a TLS reverse proxy and on a laptop, through real `huge serve` processes: the
public origin, the hosts the server answers to, whose X-Forwarded-For the rate limit believes, and
the security headers on every response."""

import uuid

import httpx
import pytest

from contract.broker import RedisBroker
from contract.wire import Choice, QueryCreate
from huge.bench.common import stop, wait_ready
from server.security import ANNOTATOR_COOKIE
from server.settings import Settings
from tests.utils.live_server import free_port, prepare_service, start_serve
from tests.utils.services import REDIS_URL, delete_prefix, redis_or_fail

PUBLIC = "https://crowd.example.org"
ADMIN_TOKEN = "guard-admin-token-0123456789abcdef"
EXPERIMENT = "guarded"
LIMIT = 3  # requests a minute from one address on the rate-limited servers
POLICY = ("default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; form-action 'self'; "
          "base-uri 'none'")


@pytest.fixture(scope="module")
def servers():
    """Three `huge serve` processes on one database: `proxied` (HUGE_PUBLIC_ORIGIN, Secure cookies,
    no rate limit), and `direct` and `trusting` (LIMIT requests a minute per address; X-Forwarded-For
    believed from no one by default, from loopback when HUGE_FORWARDED_ALLOW_IPS=127.0.0.1)."""
    client = redis_or_fail()
    setup = prepare_service("guard", redis_url=REDIS_URL, admin_token=ADMIN_TOKEN)
    variants = {"proxied": {"HUGE_PUBLIC_ORIGIN": PUBLIC, "HUGE_COOKIE_SECURE": "true"},
                "direct": {"HUGE_RATE_LIMIT_PER_IP": str(LIMIT)},
                "trusting": {"HUGE_RATE_LIMIT_PER_IP": str(LIMIT), "HUGE_FORWARDED_ALLOW_IPS": "127.0.0.1"}}
    ports = {name: setup.port if name == "proxied" else free_port() for name in variants}
    processes = [start_serve({**setup.env, **extra}, ports[name]) for name, extra in variants.items()]
    try:
        bases = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
        for base in bases.values():
            wait_ready(base)
        broker = RedisBroker(REDIS_URL, prefix=setup.prefix)
        broker.announce_experiment(EXPERIMENT, "four_rooms")
        yield bases, broker
    finally:
        for process in processes:
            stop(process)
        delete_prefix(client, setup.prefix)
        setup.drop()


def publish_query(broker: RedisBroker) -> str:
    query = QueryCreate(query_id=str(uuid.uuid4()), experiment=EXPERIMENT, left_state=[0.1, 0.2],
                        right_state=[0.3, 0.4], goal=[0.8, 0.7], oracle_choice=Choice.LEFT)
    broker.publish_query(query, {"goal": b"\x89PNG-goal", "left": b"\x89PNG-left", "right": b"\x89PNG-right"})
    return query.query_id


def test_a_post_through_the_proxy_with_the_public_origin_is_accepted(servers):
    bases, _ = servers
    base = bases["proxied"]
    # the proxy keeps the Host, or sends its own upstream address: the public origin passes either way
    for host in ("crowd.example.org", base.removeprefix("http://")):
        started = httpx.post(f"{base}/api/v1/annotators", headers={"Host": host, "Origin": PUBLIC})
        assert started.status_code == 201, (host, started.text)
    # the server's own loopback origin still works for local tools; a foreign origin does not
    own = httpx.post(f"{base}/api/v1/annotators", headers={"Origin": base})
    assert own.status_code == 201
    evil = httpx.post(f"{base}/api/v1/annotators", headers={"Host": "crowd.example.org",
                                                             "Origin": "https://evil.example"})
    assert evil.status_code == 403 and "evil.example" in evil.json()["detail"]


@pytest.mark.parametrize("server", ["proxied", "direct"])
def test_a_host_the_server_does_not_answer_to_is_refused(servers, server):
    """DNS rebinding: a page on evil.example resolved to this machine sends its own Host and a matching
    Origin; only the Host tells it apart (the refusal comes before the rate limit, so it counts nothing)."""
    bases, _ = servers
    base = bases[server]
    for method in ("POST", "GET"):
        refused = httpx.request(method, f"{base}/api/v1/annotators",
                                headers={"Host": "evil.example", "Origin": "http://evil.example"})
        assert refused.status_code == 400, (method, refused.text)
        detail = refused.json()["detail"]
        assert "evil.example" in detail and "HUGE_PUBLIC_ORIGIN" in detail
    if server == "proxied":  # loopback names and IP addresses are answered (`huge up --host 0.0.0.0` on a phone)
        port = base.rsplit(":", 1)[1]
        for host in (f"localhost:{port}", f"[::1]:{port}", f"10.1.2.3:{port}"):
            answered = httpx.post(f"{base}/api/v1/annotators", headers={"Host": host, "Origin": f"http://{host}"})
            assert answered.status_code == 201, (host, answered.text)


def until_refused(base: str, headers: dict[str, str]) -> list[int]:
    """GET /healthz until the per-IP limit answers 429 (the readiness checks may have used some of it)."""
    codes = []
    while 429 not in codes and len(codes) <= LIMIT + 1:
        codes.append(httpx.get(f"{base}/healthz", headers=headers).status_code)
    return codes


def test_x_forwarded_for_from_a_loopback_client_is_not_believed_by_default(servers):
    bases, _ = servers

    def check():
        codes = until_refused(bases["direct"], {})
        spoofed = [httpx.get(f"{bases['direct']}/healthz", headers={"X-Forwarded-For": address}).status_code
                   for address in ("203.0.113.7", "203.0.113.8")]
        return codes, spoofed

    codes, spoofed = check()  # the limit is a moving window: no minute boundary to straddle
    assert codes[-1] == 429, codes
    assert spoofed == [429, 429]


def test_x_forwarded_for_from_a_trusted_proxy_is_the_address_counted(servers):
    bases, _ = servers

    def check():
        first = until_refused(bases["trusting"], {"X-Forwarded-For": "203.0.113.7"})
        other = httpx.get(f"{bases['trusting']}/healthz", headers={"X-Forwarded-For": "203.0.113.8"})
        return first, other.status_code

    first, other = check()
    assert first == [200] * LIMIT + [429]  # this address's own budget, not the readiness checks'
    assert other == 200


def assert_secured(response: httpx.Response, *, hsts: bool, docs: bool = False) -> None:
    where = f"{response.request.method} {response.request.url.path} -> {response.status_code}"
    policy = response.headers.get("content-security-policy", "")
    if docs:  # FastAPI's /docs and /redoc load their scripts from a CDN and start them inline
        assert policy.startswith("default-src 'self'; ") and "https://cdn.jsdelivr.net" in policy, where
        assert "frame-ancestors 'none'" in policy and "form-action 'self'" in policy, where
    else:
        assert policy == POLICY, where
    assert response.headers.get("x-content-type-options") == "nosniff", where
    assert response.headers.get("referrer-policy") == "same-origin", where
    assert ("strict-transport-security" in response.headers) is hsts, where
    if hsts:
        assert response.headers["strict-transport-security"].startswith("max-age="), where


def test_every_page_and_response_carries_the_security_headers(servers):
    bases, broker = servers
    base = bases["proxied"]
    origin = {"Origin": base}
    with httpx.Client(base_url=base, headers=origin) as client:
        for path in ("/", f"/e/{EXPERIMENT}?PROLIFIC_PID=P1", "/admin/login", "/admin", "/static/label.js",
                     "/static/style.css", "/api/v1/experiments", "/openapi.json", "/healthz", "/no-such-page"):
            assert_secured(client.get(path, follow_redirects=False), hsts=True)
        for path in ("/docs", "/redoc"):
            assert_secured(client.get(path), hsts=True, docs=True)
        started = client.post("/api/v1/annotators")
        assert_secured(started, hsts=True)
        # the label cycle's hot paths (the cookie is Secure: httpx keeps it off plain http, so send it)
        cookie = {"Cookie": f"{ANNOTATOR_COOKIE}={started.cookies[ANNOTATOR_COOKIE]}"}
        query_id = publish_query(broker)
        leased = client.get(f"/api/v1/experiments/{EXPERIMENT}/queries/next", headers=cookie)
        assert leased.status_code == 200 and leased.json()["query_id"] == query_id
        image = client.get(f"/api/v1/queries/{query_id}/images/goal.png", headers=cookie)
        assert image.status_code == 200 and image.content == b"\x89PNG-goal"
        answered = client.post(f"/api/v1/queries/{query_id}/label", json={"choice": "left"}, headers=cookie)
        assert answered.status_code == 201
        nothing = client.get(f"/api/v1/experiments/{EXPERIMENT}/queries/next", headers=cookie)
        assert nothing.status_code == 204
        for response in (leased, image, answered, nothing):
            assert_secured(response, hsts=True)
        # refusals too: a foreign origin, a body over the limit, an unknown host
        assert_secured(client.post("/api/v1/annotators", headers={"Origin": "https://evil.example"}), hsts=True)
        assert_secured(client.post(f"/api/v1/queries/{query_id}/label", content=b"x" * 10_000,
                                   headers={**cookie, "Content-Type": "application/json"}), hsts=True)
        assert_secured(client.get("/", headers={"Host": "evil.example"}), hsts=True)
    # no HSTS while cookies are not Secure (plain http), a 429 included
    for response in (httpx.get(f"{bases['direct']}/api/v1/experiments"), httpx.get(f"{bases['direct']}/")):
        assert_secured(response, hsts=False)


def test_the_deployment_settings_read_from_the_environment(monkeypatch):
    monkeypatch.setenv("HUGE_PUBLIC_ORIGIN", "HTTPS://Crowd.Example.org:443/")
    monkeypatch.setenv("HUGE_FORWARDED_ALLOW_IPS", "10.0.0.5, 172.16.0.0/12")
    monkeypatch.setenv("HUGE_ALLOWED_HOSTS", "server")
    monkeypatch.setenv("HUGE_ALLOWED_ORIGINS", '["https://other.example.org"]')  # a JSON list still reads
    settings = Settings(_env_file=None, env="development")
    assert settings.public_origin == PUBLIC
    assert settings.forwarded_allow_ips == ["10.0.0.5", "172.16.0.0/12"]
    assert settings.allowed_hosts == ["server"] and settings.allowed_origins == ["https://other.example.org"]
    monkeypatch.setenv("HUGE_FORWARDED_ALLOW_IPS", "")
    assert Settings(_env_file=None, env="development").forwarded_allow_ips == []
    for name, value, message in (("HUGE_PUBLIC_ORIGIN", "crowd.example.org", "scheme://host"),
                                 ("HUGE_PUBLIC_ORIGIN", "https://crowd.example.org/label", "scheme://host"),
                                 ("HUGE_FORWARDED_ALLOW_IPS", "proxy", "IP addresses or networks")):
        monkeypatch.setenv(name, value)
        with pytest.raises(ValueError, match=message):
            Settings(_env_file=None, env="development")
        monkeypatch.delenv(name)


def test_hosts_are_loopback_addresses_and_the_names_given():
    from server.security import Hosts

    hosts = Hosts(["crowd.example.org", "server"])
    for host in (b"localhost:8000", b"127.0.0.1", b"[::1]:8000", b"10.0.0.5:8000", b"crowd.example.org",
                 b"Crowd.Example.org:443", b"server:8000", b"localhost."):
        assert hosts.allows(host), host
    for host in (b"evil.example", b"evil.example:8000", b"127.0.0.1.nip.io", b"localhost:x", b"", b"[::1"):
        assert not hosts.allows(host), host
