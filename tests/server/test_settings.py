import pytest

from server.settings import Settings


def test_default_secrets_are_refused_outside_development(monkeypatch):
    monkeypatch.delenv("HUGE_ENV", raising=False)
    with pytest.raises(ValueError, match="HUGE_SECRET_KEY is the default"):
        Settings(_env_file=None)
    assert Settings(_env_file=None, env="development").lease_seconds == 30.0


def test_settings_come_from_huge_environment_variables(monkeypatch):
    monkeypatch.setenv("HUGE_SECRET_KEY", "s" * 32)
    monkeypatch.setenv("HUGE_ADMIN_TOKEN", "t" * 32)
    monkeypatch.setenv("HUGE_LEASE_SECONDS", "12.5")
    monkeypatch.setenv("HUGE_RATE_LIMIT_PER_IP", "99")
    settings = Settings(_env_file=None)
    assert settings.lease_seconds == 12.5 and settings.rate_limit_per_ip == 99
