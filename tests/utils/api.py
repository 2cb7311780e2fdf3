"""A real service for tests: PostgreSQL (fresh database, migrated) + Redis (fresh key prefix)."""

import uuid
from contextlib import contextmanager

from fastapi.testclient import TestClient

from contract.broker import RedisBroker
from contract.wire import Choice, QueryCreate
from server import db, services
from server.app import create_app
from server.settings import Settings
from tests.utils.services import (
    REDIS_URL,
    delete_prefix,
    fresh_postgres_database,
    fresh_prefix,
    redis_or_fail,
)

ADMIN_TOKEN = "admin-token-for-tests-0123456789"
BASE = "http://testserver"


@contextmanager
def service_context(*, lease_seconds: float, **settings_overrides):
    client_redis = redis_or_fail()
    url, drop = fresh_postgres_database()
    db.upgrade(url)
    prefix = fresh_prefix()
    settings = Settings(_env_file=None, env="test", database_url=url, redis_url=REDIS_URL, key_prefix=prefix,
                        admin_token=ADMIN_TOKEN, secret_key="secret-for-tests-0123456789abcdef", lease_seconds=lease_seconds,
                        rate_limit_per_ip=10_000, rate_limit_per_annotator=10_000, rate_limit_sessions_per_ip=10_000,
                        allowed_hosts=["testserver"],  # TestClient's host name
                        **settings_overrides)
    app = create_app(settings)
    try:
        with TestClient(app, base_url=BASE) as client:
            yield Service(app, client, settings)
    finally:
        delete_prefix(client_redis, prefix)
        drop()


class Service:
    def __init__(self, app, client, settings):
        self.app, self.client, self.settings = app, client, settings
        self.broker: RedisBroker = app.state.broker

    def seed(self, experiment="exp-a", n=1, oracle=Choice.LEFT) -> list[QueryCreate]:
        with self.app.state.sessions() as session:
            services.ensure_experiment(session, name=experiment, env="four_rooms")
        out = []
        for i in range(n):
            q = QueryCreate(query_id=str(uuid.uuid4()), experiment=experiment, left_state=[0.1 * i, 0.2],
                            right_state=[0.3, 0.4], goal=[0.8, 0.7], oracle_choice=oracle)
            self.broker.publish_query(q, {"goal": b"\x89PNG-goal", "left": b"\x89PNG-left", "right": b"\x89PNG-right"})
            out.append(q)
        return out

    def new_annotator(self) -> TestClient:
        client = TestClient(self.app, base_url=BASE)
        assert client.post("/api/v1/annotators").status_code == 201
        return client

    def admin_headers(self):
        return {"Authorization": f"Bearer {ADMIN_TOKEN}"}
