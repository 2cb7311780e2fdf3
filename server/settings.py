"""The service's one settings object (pydantic-settings, ``HUGE_`` prefix), cached per process."""

from __future__ import annotations

import hmac
import ipaddress
import json
from functools import lru_cache
from typing import Annotated
from urllib.parse import urlsplit

from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

DEFAULT_SECRET = "change-me"  # noqa: S105 - the placeholder the server refuses outside development
DEFAULT_ADMIN_TOKEN = "change-me-admin"  # noqa: S105

Names = Annotated[list[str], NoDecode]
"""A list setting written ``a,b`` (or as a JSON list) in the environment."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HUGE_", env_file=".env", extra="ignore")

    env: str = "production"
    """'development' allows the default secrets; anything else refuses them."""
    database_url: str = "sqlite:///huge.db"
    """SQLAlchemy URL: postgresql+psycopg://... in production, SQLite for the embedded mode."""
    redis_url: str | None = None
    """redis://host:port/db; None uses the in-process broker (embedded mode)."""
    key_prefix: str = "huge"
    admin_token: str = DEFAULT_ADMIN_TOKEN
    secret_key: str = DEFAULT_SECRET
    trainer_token: str | None = None
    """A second bearer token that may read the label backfill only (give it to trainers); unset =
    the trainer uses the admin token."""
    lease_seconds: float = 30.0
    image_ttl_seconds: float = 24 * 3600
    rate_limit_per_ip: int = 600
    """Requests per minute from one IP address (in any 60 s; 0 = no limit). The rate limits are
    counted in Redis, so they hold across every server process; without Redis, per process."""
    rate_limit_per_annotator: int = 240
    """Requests per minute from one annotator session (0 = no limit)."""
    rate_limit_sessions_per_ip: int = 30
    """Annotator sessions started per hour from one IP address (0 = no limit). 30 lets a lab or
    a classroom behind one address start together, and a person who clears their cookies start
    again, while one address can make at most 30 fresh annotators an hour, each under the
    per-annotator limit (so a new session does not buy a fresh limit without end)."""
    rate_limit_admin_failures: int = 10
    """Wrong admin tokens from one IP address in 15 minutes, counted apart for the login form and
    for bearer tokens; past it, every login (or bearer token) from that address gets 429 with
    Retry-After, the right one too, until the window has room (0 = no limit)."""
    rate_limit_exempt_ips: Names = []
    """Peers (IP addresses or networks, ``*`` for all) that the per-IP limits (requests, sessions)
    do not count: docker compose sets its loopback, from where its simulated crowd (sharing the
    server's network namespace) comes, and nobody else can."""
    max_body_bytes: int = 4096
    outbox_interval_seconds: float = 2.0
    """How often each server process publishes labels whose first publish failed."""
    cookie_secure: bool = False
    """Mark cookies Secure (set when served over HTTPS)."""
    public_origin: str | None = None
    """The origin people reach the server at, e.g. https://crowd.example.org behind a TLS reverse
    proxy: the CSRF check accepts it, and the server answers to its host name."""
    allowed_origins: Names = []
    """Extra origins allowed on unsafe methods besides the server's own and the public one (CSRF check)."""
    allowed_hosts: Names = []
    """Extra host names the server answers to besides loopback, IP addresses and the public
    origin's (e.g. ``server``, the name the trainer uses inside docker compose); any other Host is
    refused, so a DNS-rebinding page cannot reach a server on this machine or network."""
    forwarded_allow_ips: Names = []
    """Peers (IP addresses or networks; ``*`` for all) whose X-Forwarded-For and X-Forwarded-Proto
    are believed: the reverse proxy's address. None by default, so a client cannot choose the
    address its rate limit counts."""
    run_dir: str | None = None
    """A trainer's run folder (embedded mode): the dashboard shows its curves.png and heatmap.png."""
    labels_target: int = 30
    """Answers per annotator before the thank-you page (they may go on)."""
    image_cache_mb: float = Field(default=64, ge=0)
    """Memory per server process for the PNGs of recently leased queries (fetched with the lease,
    served without a Redis read); 0 turns the cache off."""
    db_threads: int = Field(default=16, ge=1, le=64)
    """Threads per server process for SQL work, and as many pooled connections (no request waits
    for one); on PostgreSQL also the number of asyncio connections for the lease and answer
    calls (opened at startup). SQL round trips on one machine are short, so a few threads keep
    the CPU busy; many more only fight over the GIL. Mind PostgreSQL's max_connections (100 by
    default): a server process may hold up to 2 x this + 1."""

    @field_validator("allowed_origins", "allowed_hosts", "forwarded_allow_ips", "rate_limit_exempt_ips", mode="before")
    @classmethod
    def _split_names(cls, value: object) -> object:
        if isinstance(value, str):
            value = json.loads(value) if value.lstrip().startswith("[") else value.split(",")
        return [name.strip() for name in value if name.strip()] if isinstance(value, list) else value

    @field_validator("public_origin")
    @classmethod
    def _check_public_origin(cls, value: str | None) -> str | None:
        if not value:
            return None
        parts = urlsplit(value.strip().lower())
        try:
            port = parts.port
        except ValueError:
            port = -1
        if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") \
                or parts.query or parts.fragment or parts.username or port == -1:
            raise ValueError(f"HUGE_PUBLIC_ORIGIN must be scheme://host[:port] (e.g. https://crowd.example.org), "
                             f"got {value!r}")
        host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
        default_port = {"http": 80, "https": 443}[parts.scheme]
        return f"{parts.scheme}://{host}" if port in (None, default_port) else f"{parts.scheme}://{host}:{port}"

    @field_validator("forwarded_allow_ips", "rate_limit_exempt_ips")
    @classmethod
    def _check_peers(cls, value: list[str], info: ValidationInfo) -> list[str]:
        for peer in value:
            try:
                if peer != "*":
                    ipaddress.ip_network(peer, strict=False)
            except ValueError:
                example = "the reverse proxy's address" if info.field_name == "forwarded_allow_ips" else "addresses"
                raise ValueError(f"HUGE_{str(info.field_name).upper()} takes IP addresses or networks (or *), "
                                 f"got {peer!r}; give {example}, e.g. 10.0.0.5 or 172.16.0.0/12") from None
        return value

    @model_validator(mode="after")
    def _refuse_shared_secrets(self) -> Settings:
        given = [("HUGE_SECRET_KEY", self.secret_key), ("HUGE_ADMIN_TOKEN", self.admin_token)]
        if self.trainer_token is not None:
            given.append(("HUGE_TRAINER_TOKEN", self.trainer_token))
        for i, (name, value) in enumerate(given):
            for other, other_value in given[i + 1:]:
                if hmac.compare_digest(value.encode(), other_value.encode()):
                    raise ValueError(
                        f"{name} and {other} are the same value; give each its own random value "
                        "(python -c 'import secrets; print(secrets.token_urlsafe(32))'): the admin token is "
                        "typed into the login form and given to trainers or a crowd, the secret key signs "
                        "every cookie, and the trainer token may only read labels, so one must not give away another"
                    )
        return self

    @model_validator(mode="after")
    def _refuse_default_secrets(self) -> Settings:
        if self.env != "development":
            for name, value, default in (("HUGE_SECRET_KEY", self.secret_key, DEFAULT_SECRET),
                                         ("HUGE_ADMIN_TOKEN", self.admin_token, DEFAULT_ADMIN_TOKEN)):
                if value == default or len(value) < 16:
                    raise ValueError(
                        f"{name} is the default or shorter than 16 characters; set a random value "
                        f"(python -c 'import secrets; print(secrets.token_urlsafe(32))'), "
                        "or set HUGE_ENV=development for local experiments"
                    )
            if self.trainer_token is not None and len(self.trainer_token) < 16:
                raise ValueError("HUGE_TRAINER_TOKEN is shorter than 16 characters; set a random value or unset it")
        return self


@lru_cache
def get_settings() -> Settings:
    return Settings()
