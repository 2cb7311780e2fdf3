"""A real uvicorn server in a background thread, for browser tests."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import uvicorn


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    def __init__(self, app):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.time() + 15
        while not self.server.started:
            if time.time() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


def server_env(*, database_url: str, redis_url: str, prefix: str, admin_token: str) -> dict[str, str]:
    """Environment for a `huge serve` process of a test: its own database and key prefix, no rate limits."""
    import os

    return {**os.environ, "HUGE_ENV": "test", "HUGE_DATABASE_URL": database_url, "HUGE_REDIS_URL": redis_url,
            "HUGE_KEY_PREFIX": prefix, "HUGE_RATE_LIMIT_PER_IP": "0", "HUGE_RATE_LIMIT_PER_ANNOTATOR": "0",
            "HUGE_RATE_LIMIT_SESSIONS_PER_IP": "0",
            "HUGE_SECRET_KEY": "test-secret-0123456789abcdefghij", "HUGE_ADMIN_TOKEN": admin_token,
            "OMP_NUM_THREADS": "1"}


@dataclass
class ServiceSetup:
    """What a test needs to run `huge serve` on its own database and key prefix."""

    database_url: str
    drop: Callable[[], None]
    prefix: str
    port: int
    base: str
    env: dict[str, str]


def prepare_service(tag: str, *, redis_url: str, admin_token: str) -> ServiceSetup:
    """A fresh, migrated PostgreSQL database, a fresh key prefix, a free port and the server's environment."""
    import uuid

    from server import db
    from tests.utils.services import fresh_postgres_database

    url, drop = fresh_postgres_database()
    db.upgrade(url)
    prefix = f"huge-{tag}-{uuid.uuid4().hex[:8]}"
    port = free_port()
    env = server_env(database_url=url, redis_url=redis_url, prefix=prefix, admin_token=admin_token)
    return ServiceSetup(url, drop, prefix, port, f"http://127.0.0.1:{port}", env)


def start_serve(env: dict[str, str], port: int):
    """`huge serve` as a separate process (it can be killed and restarted like a real server)."""
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "huge.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
