"""Admin sessions that can be ended (issue 23): logout revokes the session on the server, a new
HUGE_ADMIN_TOKEN ends the sessions made under the old one, wrong tokens are throttled per address,
and the settings refuse one value for two secrets."""

import pytest
from fastapi.testclient import TestClient

from server import db
from server.app import create_app
from server.settings import Settings
from tests.utils.api import BASE, service_context

ADMIN_COOKIE = "huge_admin"
WRONG = "not-the-admin-token-0123456789"


@pytest.fixture
def service():
    with service_context(lease_seconds=30.0, db_threads=2) as service:
        yield service


def log_in(client: TestClient, token: str) -> str:
    answer = client.post("/admin/login", data={"token": token}, follow_redirects=False)
    assert answer.status_code == 303, answer.text
    return answer.cookies[ADMIN_COOKIE]


def refused(app, cookie: str) -> bool:
    """True when the dashboard and the admin API both refuse ``cookie`` as they refuse no cookie."""
    kept = TestClient(app, base_url=BASE, cookies={ADMIN_COOKIE: cookie})
    page = kept.get("/admin", follow_redirects=False)
    api = kept.get("/api/v1/admin/stats")
    if page.status_code == 200 and api.status_code == 200:
        return False
    assert page.status_code == 303 and page.headers["location"] == "/admin/login", page.status_code
    assert api.status_code == 401, api.status_code
    return True


def test_a_cookie_kept_from_before_logout_is_refused_by_every_server_process(service):
    other_process = create_app(service.settings, broker=service.broker)  # a second worker on the same Redis
    with TestClient(other_process, base_url=BASE):
        cookie = log_in(service.client, service.settings.admin_token)
        assert not refused(service.app, cookie) and not refused(other_process, cookie)
        service.client.post("/admin/logout", follow_redirects=False)
        assert refused(service.app, cookie)
        assert refused(other_process, cookie)
        assert not refused(service.app, log_in(service.client, service.settings.admin_token))  # a new login works


def test_a_cookie_from_before_the_admin_token_changed_is_refused(service):
    cookie = log_in(service.client, service.settings.admin_token)  # not logged out: the session is live
    new_token = "the-rotated-admin-token-0123456789"
    restarted = create_app(service.settings.model_copy(update={"admin_token": new_token}), broker=service.broker)
    with TestClient(restarted, base_url=BASE) as client:
        assert refused(restarted, cookie)
        assert client.get("/api/v1/admin/stats", headers=service.admin_headers()).status_code == 403
        assert not refused(restarted, log_in(client, new_token))


def test_the_eleventh_wrong_login_in_the_window_gets_429(service):
    client = service.client
    wrong = [client.post("/admin/login", data={"token": WRONG}) for _ in range(11)]
    assert [answer.status_code for answer in wrong] == [401] * 10 + [429]
    assert 0 < int(wrong[-1].headers["retry-after"]) <= 15 * 60
    # the right token too, so guessing on gains nothing; another address is not throttled, and
    # bearer tokens (a trainer on the same machine) have a count of their own
    assert client.post("/admin/login", data={"token": service.settings.admin_token}).status_code == 429
    other = TestClient(service.app, base_url=BASE, client=("203.0.113.5", 4000))
    assert other.post("/admin/login", data={"token": service.settings.admin_token},
                      follow_redirects=False).status_code == 303
    assert client.get("/api/v1/admin/stats", headers=service.admin_headers()).status_code == 200


def test_wrong_bearer_tokens_are_throttled_too(service):
    client = service.client
    wrong = {"Authorization": f"Bearer {WRONG}"}
    codes = [client.get("/api/v1/admin/stats", headers=wrong).status_code for _ in range(10)]
    assert codes == [403] * 10
    throttled = client.get("/api/v1/admin/stats", headers=service.admin_headers())
    assert throttled.status_code == 429 and 0 < int(throttled.headers["retry-after"]) <= 15 * 60
    backfill = client.get("/api/v1/experiments/exp-a/labels", headers=service.admin_headers())
    assert backfill.status_code == 429  # the trainer's route counts the same
    assert client.post("/admin/login", data={"token": service.settings.admin_token},
                       follow_redirects=False).status_code == 303  # the login form's own count


def test_without_redis_logout_revokes_the_session_in_memory(tmp_path):
    url = f"sqlite:///{tmp_path / 'embedded.db'}"
    db.upgrade(url)
    app = create_app(Settings(_env_file=None, env="development", database_url=url, allowed_hosts=["testserver"],
                              admin_token="embedded-admin-token-0123456789"))
    with TestClient(app, base_url=BASE) as client:
        cookie = log_in(client, "embedded-admin-token-0123456789")
        assert not refused(app, cookie)
        client.post("/admin/logout", follow_redirects=False)
        assert refused(app, cookie)


@pytest.mark.parametrize("same", [("HUGE_SECRET_KEY", "HUGE_ADMIN_TOKEN"), ("HUGE_ADMIN_TOKEN", "HUGE_TRAINER_TOKEN"),
                                  ("HUGE_SECRET_KEY", "HUGE_TRAINER_TOKEN")])
def test_settings_refuse_one_value_for_two_secrets(monkeypatch, same):
    for name, value in (("HUGE_SECRET_KEY", "s" * 32), ("HUGE_ADMIN_TOKEN", "a" * 32), ("HUGE_TRAINER_TOKEN", "t" * 32)):
        monkeypatch.setenv(name, value)
    monkeypatch.setenv(same[1], "the-same-value-for-both-0123456789")
    monkeypatch.setenv(same[0], "the-same-value-for-both-0123456789")
    with pytest.raises(ValueError, match=f"{same[0]} and {same[1]} are the same value; give each its own random value"):
        Settings(_env_file=None)
