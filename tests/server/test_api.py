"""The HTTP contract of DESIGN.md section 6 against the real PostgreSQL and Redis."""

import asyncio
import datetime as dt
import time

import anyio
import httpx
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from contract.wire import Choice
from server.models import Annotator, Label, Query, utc
from server.outbox import Outbox
from server.security import ANNOTATOR_COOKIE
from tests.utils.api import BASE, service_context


def wait_for(probe, seconds: float = 5.0):
    """probe() once it is truthy (the server delivers labels in the background), or its last value."""
    deadline = time.time() + seconds
    while not (value := probe()) and time.time() < deadline:
        time.sleep(0.02)
    return value


def count_labels(service):
    with service.app.state.sessions() as session:
        return session.scalar(select(func.count()).select_from(Label))


def test_health_and_readiness(service):
    assert service.client.get("/healthz").json() == {"status": "ok"}
    ready = service.client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["sql"] and ready.json()["broker"]


def test_the_server_connects_at_startup_and_starts_without_redis(caplog):
    """Its PostgreSQL connections are open before the first request; with Redis down it still
    starts, logs why, and is not ready until Redis answers."""
    from fastapi.testclient import TestClient

    from server.app import create_app

    with service_context(lease_seconds=1.0, db_threads=3) as service:
        idle = service.app.state.server.dialect.direct._aio.idle
        assert len(idle) == 3 and all(connection.autocommit for connection in idle)
        no_redis = service.settings.model_copy(update={"redis_url": "redis://127.0.0.1:1/0"})
        with TestClient(create_app(no_redis), base_url=BASE) as client:
            assert client.get("/healthz").status_code == 200
            ready = client.get("/readyz")
            assert ready.status_code == 503 and ready.json() == {"status": "not ready", "sql": True, "broker": False}
    messages = [record.getMessage() for record in caplog.records]
    assert any("could not connect to Redis at startup" in m for m in messages)
    assert not any("could not connect to PostgreSQL" in m for m in messages)


def test_annotator_cookie_is_signed_httponly_samesite(service):
    response = service.client.post("/api/v1/annotators", json={"prolific_pid": "P1", "study_id": "S1"})
    assert response.status_code == 201
    cookie = response.headers["set-cookie"]
    assert ANNOTATOR_COOKIE in cookie and "HttpOnly" in cookie and "SameSite=lax" in cookie
    annotator_id = response.json()["annotator_id"]
    with service.app.state.sessions() as session:
        assert session.get(Annotator, annotator_id).prolific_pid == "P1"


def test_a_full_labelling_round_trip(service):
    (q,) = service.seed()
    annotator = service.new_annotator()
    got = annotator.get("/api/v1/experiments/exp-a/queries/next")
    assert got.status_code == 200
    body = got.json()
    assert body["query_id"] == q.query_id and body["progress"] == {"done": 0, "target": 30}
    for which in ("goal", "left", "right"):
        image = annotator.get(body[f"{which}_image_url"])
        assert image.status_code == 200 and image.headers["content-type"] == "image/png"
        assert image.content == f"\x89PNG-{which}".encode("latin-1")
    posted = annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "right", "response_ms": 1234})
    assert posted.status_code == 201
    label_id = posted.json()["label_id"]
    with service.app.state.sessions() as session:
        row = session.scalar(select(Label).where(Label.id == label_id))
        assert row.choice == "right" and row.response_ms == 1234
    # published after the 201 by the server's delivery thread, which then marks it (here: at once)
    events = wait_for(lambda: service.broker.read_labels("exp-a", "trainer"))
    assert [(e.label.label_id, e.label.choice) for e in events] == [(label_id, Choice.RIGHT)]
    with service.app.state.sessions() as session:
        service.app.state.server.outbox.flush_marks(session)
        assert session.scalar(select(Label.published_at).where(Label.id == label_id)) is not None
    assert annotator.get("/api/v1/experiments/exp-a/queries/next").status_code == 204
    assert service.broker.queue_depth("exp-a") == 0
    # answering twice is a conflict, and stores nothing
    again = annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"})
    assert again.status_code == 409 and count_labels(service) == 1


def test_identity_comes_from_the_cookie_only(service):
    service.seed()
    anonymous = service.client
    anonymous.cookies.clear()
    assert anonymous.get("/api/v1/experiments/exp-a/queries/next").status_code == 401
    anonymous.cookies.set(ANNOTATOR_COOKIE, "forged.cookie.value")
    assert anonymous.get("/api/v1/experiments/exp-a/queries/next").status_code == 401
    assert anonymous.put("/api/v1/annotators/me/demographics", json={"country": "X"}).status_code == 401


def test_demographics_validation(service):
    annotator = service.new_annotator()
    ok = annotator.put("/api/v1/annotators/me/demographics",
                       json={"country": "Spain", "gender": "prefer not to say", "age_group": "25-34"})
    assert ok.status_code == 200
    assert annotator.put("/api/v1/annotators/me/demographics", json={"shoe_size": "44"}).status_code == 422
    assert annotator.put("/api/v1/annotators/me/demographics", json={"country": "x" * 65}).status_code == 422


def test_bad_requests(service):
    (q,) = service.seed()
    annotator = service.new_annotator()
    assert annotator.get("/api/v1/experiments/nope/queries/next").status_code == 404
    annotator.get("/api/v1/experiments/exp-a/queries/next")
    assert annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "up"}).status_code == 422
    malformed = annotator.post(f"/api/v1/queries/{q.query_id}/label", content=b"{not json",
                               headers={"content-type": "application/json"})
    assert malformed.status_code == 422
    assert annotator.post("/api/v1/queries/00000000-0000-0000-0000-000000000000/label",
                          json={"choice": "left"}).status_code == 404
    big = annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left", "pad": "x" * 10_000})
    assert big.status_code == 413
    # the same without a Content-Length (chunked): to the hot path, and to a route that reads its body itself
    for path in (f"/api/v1/queries/{q.query_id}/label", "/admin/login"):
        chunked = annotator.post(path, content=iter([b'{"choice": "left", "pad": "', b"x" * 10_000, b'"}']),
                                 headers={"content-type": "application/json"})
        assert chunked.status_code == 413 and "request body over" in chunked.json()["detail"], path
    assert annotator.get(f"/api/v1/queries/{q.query_id}/images/middle.png").status_code == 422
    assert count_labels(service) == 0


def test_answering_after_the_lease_is_gone(service):
    (q,) = service.seed()
    slow = service.new_annotator()
    slow.get("/api/v1/experiments/exp-a/queries/next")
    time.sleep(service.settings.lease_seconds + 0.3)
    late = slow.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"})
    assert late.status_code == 410
    # the query went back to the pool: someone else gets it and can answer
    other = service.new_annotator()
    assert other.get("/api/v1/experiments/exp-a/queries/next").json()["query_id"] == q.query_id
    assert other.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 201


def test_asking_again_before_answering_gives_the_same_query_and_lease(service, monkeypatch):
    """One open lease per annotator: a second `next` before answering returns the same query with
    the same lease_expires_at (not now + the lease); after the answer the next query comes, even
    while the answer's completion is still on its way to the broker."""
    first_q, second_q, _ = service.seed(n=3)
    annotator = service.new_annotator()
    url = "/api/v1/experiments/exp-a/queries/next"
    first = annotator.get(url).json()
    time.sleep(0.3)
    again = annotator.get(url)
    assert again.status_code == 200 and again.json()["query_id"] == first["query_id"] == first_q.query_id
    assert again.json()["lease_expires_at"] == first["lease_expires_at"]
    held = []  # the outbox is slow: the answer's delivery (completing the query in the broker) waits
    monkeypatch.setattr(service.app.state.server.outbox.delivery, "put", lambda _seq, delivery: held.append(delivery))
    assert annotator.post(f"/api/v1/queries/{first_q.query_id}/label", json={"choice": "left"}).status_code == 201
    assert len(held) == 1
    after = annotator.get(url).json()
    assert after["query_id"] == second_q.query_id
    expires = dt.datetime.fromisoformat(after["lease_expires_at"])
    assert expires > dt.datetime.fromisoformat(first["lease_expires_at"])
    assert service.broker.queue_depth("exp-a") == 2, "that lease completed the answered query"


def test_an_answered_query_whose_lease_lapses_before_its_completion_is_not_leased_again(service, monkeypatch):
    """Under load the outbox may complete an answered query in the broker after its lease there has
    lapsed; the next annotator then gets another query, and the answered one keeps its one label
    (`huge bench crowd-abuse` at 1,000 annotators found 24 queries with two labels)."""
    first_q, second_q = service.seed(n=2)
    a, b = service.new_annotator(), service.new_annotator()
    url = "/api/v1/experiments/exp-a/queries/next"
    assert a.get(url).json()["query_id"] == first_q.query_id
    held = []  # the outbox is slow: the answer's completion in the broker waits
    monkeypatch.setattr(service.app.state.server.outbox.delivery, "put", lambda _seq, delivery: held.append(delivery))
    assert a.post(f"/api/v1/queries/{first_q.query_id}/label", json={"choice": "left"}).status_code == 201
    time.sleep(1.2)  # past the lease (1 s): in the broker the answered query is free again
    assert b.get(url).json()["query_id"] == second_q.query_id
    assert b.post(f"/api/v1/queries/{first_q.query_id}/label", json={"choice": "right"}).status_code == 410
    with service.app.state.sessions() as session:
        assert session.scalar(select(func.count()).select_from(Label).where(Label.query_id == first_q.query_id)) == 1


def test_a_lapsed_lease_whose_statement_commits_late_does_not_take_the_query_from_its_next_holder(service, monkeypatch):
    """A asks again just before its lease lapses; its lease statement is slow, and commits after B's,
    who got the query once A's lease lapsed. The row must keep B's lease: B's answer is taken, and
    A gets nothing (`huge bench crowd-abuse` at 1,000 annotators: hoarders' statements overwrote
    honest annotators' leases, whose answers were then refused, and the bench saw double leases)."""
    from server import services

    (q,) = service.seed()
    server = service.app.state.server
    a_id, b_id = (service.client.post("/api/v1/annotators").json()["annotator_id"] for _ in range(2))
    written = server.dialect.lease_query

    async def a_commits_late(row, **kwargs):
        if row["leased_to"] == a_id and kwargs["again"]:
            await asyncio.sleep(0.6)
        return await written(row, **kwargs)

    monkeypatch.setattr(server.dialect, "lease_query", a_commits_late)

    async def race():
        def lease(annotator_id):
            return services.lease_query(server.db, server.dialect, server.broker, experiment="exp-a",
                                        annotator_id=annotator_id)

        first, _ = await lease(a_id)
        assert first.id == q.query_id
        await asyncio.sleep(0.85)  # A's lease (1 s) has 0.15 s left when A asks again
        again = asyncio.create_task(lease(a_id))
        await asyncio.sleep(0.35)  # past A's lease: the broker gives the query to B
        (taken, _) = await lease(b_id)
        assert taken.id == q.query_id
        return await again, taken

    late, taken = asyncio.run(race())
    assert late is None, "A's lapsed lease is not written over B's, and nothing else waits"
    with service.app.state.sessions() as session:
        row = session.get(Query, q.query_id)
        assert row.leased_to == b_id and utc(row.lease_expires_at) == taken.lease_expires_at
    b = TestClient(service.app, base_url=BASE, cookies={ANNOTATOR_COOKIE: service.app.state.signer.annotator_cookie(b_id)})
    assert b.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 201


def test_asking_again_does_not_extend_the_lease(service):
    (q,) = service.seed()
    annotator = service.new_annotator()
    url = "/api/v1/experiments/exp-a/queries/next"
    assert annotator.get(url).json()["query_id"] == q.query_id
    time.sleep(0.6)
    assert annotator.get(url).json()["query_id"] == q.query_id
    time.sleep(0.6)  # past the first call's lease (1 s), not past one the second call would have given
    assert annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 410


def test_unsafe_requests_from_another_origin_are_refused(service):
    (q,) = service.seed()
    annotator = service.new_annotator()
    annotator.get("/api/v1/experiments/exp-a/queries/next")
    evil = annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"},
                          headers={"Origin": "https://evil.example"})
    assert evil.status_code == 403
    same = annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"},
                          headers={"Origin": "http://testserver"})
    assert same.status_code == 201


def test_admin_endpoints_need_the_token(service):
    (q,) = service.seed(oracle=Choice.RIGHT)
    annotator = service.new_annotator()
    annotator.get("/api/v1/experiments/exp-a/queries/next")
    path = f"/api/v1/admin/queries/{q.query_id}"
    assert service.client.get(path).status_code == 401
    assert service.client.get(path, headers={"Authorization": "Bearer wrong"}).status_code == 403
    got = service.client.get(path, headers=service.admin_headers())
    assert got.status_code == 200
    assert got.json() == {"query_id": q.query_id, "experiment": "exp-a", "left_state": [0.0, 0.2],
                          "right_state": [0.3, 0.4], "goal": [0.8, 0.7], "oracle_choice": "right"}
    assert service.client.get("/api/v1/admin/queries/unknown", headers=service.admin_headers()).status_code == 404


def test_label_backfill_pages_through_the_labels(service):
    qs = service.seed(n=3)
    annotator = service.new_annotator()
    for _ in qs:
        body = annotator.get("/api/v1/experiments/exp-a/queries/next").json()
        assert annotator.post(f"/api/v1/queries/{body['query_id']}/label", json={"choice": "left"}).status_code == 201
    path = "/api/v1/experiments/exp-a/labels"
    assert service.client.get(path).status_code == 401
    first = service.client.get(path, params={"limit": 2}, headers=service.admin_headers()).json()
    assert first["count"] == 2
    rest = service.client.get(path, params={"after": first["next_after"]}, headers=service.admin_headers()).json()
    assert rest["count"] == 1
    ids = [r["query_id"] for r in first["data"] + rest["data"]]
    assert sorted(ids) == sorted(q.query_id for q in qs)


def test_rate_limits_give_429(service):
    from fastapi.testclient import TestClient

    from server.app import create_app

    settings = service.settings.model_copy(update={"rate_limit_per_annotator": 3})
    with TestClient(create_app(settings, broker=service.broker), base_url=BASE) as annotator:
        assert annotator.post("/api/v1/annotators").status_code == 201
        service.seed()
        answers = [annotator.get("/api/v1/experiments/exp-a/queries/next") for _ in range(5)]
    assert answers[-1].status_code == 429 and answers[-1].headers["retry-after"] == "60"


def test_a_label_survives_a_broker_failure_and_is_published_later(service, monkeypatch):
    (q,) = service.seed()
    annotator = service.new_annotator()
    annotator.get("/api/v1/experiments/exp-a/queries/next")

    def down(*args, **kwargs):
        raise ConnectionError("redis down")

    monkeypatch.setattr(service.broker, "deliver", down)
    monkeypatch.setattr(service.broker, "publish_label", down)
    assert annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 201
    delivery = service.app.state.server.outbox.delivery
    assert wait_for(lambda: delivery.pending() == 0)  # the delivery thread tried, and failed
    time.sleep(0.1)
    with service.app.state.sessions() as session:
        assert session.scalar(select(Label)).published_at is None
    monkeypatch.undo()
    deadline = time.time() + 25
    while time.time() < deadline and not service.broker.read_labels("exp-a", "trainer"):
        time.sleep(0.3)
    events = service.broker.read_labels("exp-a", "trainer")
    assert len(events) == 1 and events[0].label.query_id == q.query_id
    assert service.broker.queue_depth("exp-a") == 0  # the outbox completed the answered query too


def test_openapi_documents_the_errors(service):
    spec = service.client.get("/openapi.json").json()
    label = spec["paths"]["/api/v1/queries/{query_id}/label"]["post"]["responses"]
    assert {"201", "401", "404", "409", "410", "422"} <= set(label)


def test_seeded_queries_from_a_real_env_reach_annotators(service):
    from trainer.queries import seed_queries

    assert seed_queries(service.broker, experiment="seeded", env_name="four_rooms", count=3) == 3
    listed = service.client.get("/api/v1/experiments").json()
    assert {"name": "seeded", "env": "four_rooms", "queue_depth": 3} in listed["data"]
    annotator = service.new_annotator()
    body = annotator.get("/api/v1/experiments/seeded/queries/next").json()
    image = annotator.get(body["left_image_url"])
    assert image.status_code == 200 and image.content.startswith(b"\x89PNG")
    import io

    from PIL import Image

    assert Image.open(io.BytesIO(image.content)).size == (192, 192)
    query = service.client.get(f"/api/v1/admin/queries/{body['query_id']}", headers=service.admin_headers()).json()
    assert len(query["left_state"]) == 2 and query["oracle_choice"] in ("left", "right")


def answer_all(service, annotator, choices, experiment="exp-a"):
    for choice in choices:
        body = annotator.get(f"/api/v1/experiments/{experiment}/queries/next").json()
        assert annotator.post(f"/api/v1/queries/{body['query_id']}/label",
                              json={"choice": choice, "response_ms": 1500}).status_code == 201


def test_admin_stats_demographics_and_exports(service):
    service.seed(n=4, oracle=Choice.LEFT)
    annotator = service.new_annotator()
    annotator.put("/api/v1/annotators/me/demographics", json={"country": "Kenya", "gender": "Prefer not to say"})
    answer_all(service, annotator, ["left", "left", "right", "unknown"])
    assert service.client.get("/api/v1/admin/stats").status_code == 401
    stats = service.client.get("/api/v1/admin/stats", headers=service.admin_headers()).json()
    assert stats["labels"]["total"] == 4
    assert stats["labels"]["by_choice"] == {"left": 2, "right": 1, "unknown": 1}
    assert sum(h["count"] for h in stats["labels"]["per_hour"]) == 4 and len(stats["labels"]["per_hour"]) == 24
    assert stats["annotators"] == {"total": 1, "active_now": 1, "active_window_minutes": 5}
    (row,) = stats["per_annotator"]
    assert row["labels"] == 4 and row["skip_rate"] == 0.25 and row["median_response_ms"] == 1500
    assert abs(row["oracle_agreement"] - 2 / 3) < 1e-9
    assert stats["experiments"] == [{"name": "exp-a", "env": "four_rooms", "queue_depth": 0, "labels": 4}]
    demo = service.client.get("/api/v1/admin/demographics", headers=service.admin_headers()).json()
    assert {"value": "Kenya", "count": 1, "percent": 100.0} in demo["tables"]["country"]
    csv_text = service.client.get("/api/v1/admin/experiments/exp-a/labels.csv", headers=service.admin_headers()).text
    header = csv_text.splitlines()[0].split(",")
    assert header[:6] == ["label_id", "query_id", "annotator_id", "choice", "response_ms", "created_at"]
    assert len(csv_text.strip().splitlines()) == 5
    jsonl = service.client.get("/api/v1/admin/experiments/exp-a/labels.jsonl", headers=service.admin_headers())
    assert [__import__("json").loads(line)["choice"] for line in jsonl.text.splitlines()] == [
        "left", "left", "right", "unknown"]
    assert all(__import__("json").loads(line)["estimated_reliability"] is None for line in jsonl.text.splitlines())


def test_the_trainers_reliability_estimates_show_beside_the_oracle_agreement_and_in_the_export(service):
    service.seed(n=3, oracle=Choice.LEFT)
    annotator = service.new_annotator()
    answer_all(service, annotator, ["right", "right", "left"])
    (row,) = service.client.get("/api/v1/admin/stats", headers=service.admin_headers()).json()["per_annotator"]
    assert row["estimated_reliability"] is None  # no trainer has estimated it yet
    service.broker.publish_reliability("exp-a", {row["annotator_id"]: 0.25, "someone-else": 0.9})
    (row,) = service.client.get("/api/v1/admin/stats", headers=service.admin_headers()).json()["per_annotator"]
    assert row["estimated_reliability"] == 0.25 and abs(row["oracle_agreement"] - 1 / 3) < 1e-9
    jsonl = service.client.get("/api/v1/admin/experiments/exp-a/labels.jsonl", headers=service.admin_headers())
    assert {__import__("json").loads(line)["estimated_reliability"] for line in jsonl.text.splitlines()} == {0.25}
    csv_text = service.client.get("/api/v1/admin/experiments/exp-a/labels.csv", headers=service.admin_headers()).text
    assert "estimated_reliability" in csv_text.splitlines()[0] and ",0.25," in csv_text


def test_dashboard_login_with_the_token(service):
    client = service.client
    assert client.get("/admin", follow_redirects=False).status_code == 303
    wrong = client.post("/admin/login", data={"token": "nope"}, follow_redirects=False)
    assert wrong.status_code == 401
    ok = client.post("/admin/login", data={"token": service.settings.admin_token}, follow_redirects=False)
    assert ok.status_code == 303 and "HttpOnly" in ok.headers["set-cookie"]
    assert client.get("/admin").status_code == 200
    assert client.get("/api/v1/admin/stats").status_code == 200  # the session cookie works for the API too


def test_rate_limit_per_ip(service):
    from server.app import create_app

    settings = service.settings.model_copy(update={"rate_limit_per_ip": 5})
    from fastapi.testclient import TestClient

    with TestClient(create_app(settings, broker=service.broker), base_url="http://testserver") as client:
        codes = [client.get("/api/v1/experiments").status_code for _ in range(7)]
    assert codes[:5] == [200] * 5 and codes[-1] == 429


def test_completion_code_after_the_target(service):
    service.settings.labels_target = 2
    service.seed(n=2)
    annotator = service.new_annotator()
    assert annotator.get("/api/v1/annotators/me").json()["completion_code"] is None
    answer_all(service, annotator, ["left", "right"])
    me = annotator.get("/api/v1/annotators/me").json()
    assert me["done"] == 2 and me["target"] == 2 and len(me["completion_code"]) == 10


def test_pages_render(service):
    service.seed(experiment="only-one")
    landing = service.client.get("/", follow_redirects=False)
    assert landing.status_code == 303 and landing.headers["location"] == "/e/only-one"
    page = service.client.get("/e/only-one")
    assert page.status_code == 200 and "Which picture is" in page.text and "Prefer not to say" in page.text
    missing = service.client.get("/e/unknown-experiment")  # a person's link before the trainer has started
    assert missing.status_code == 404 and "text/html" in missing.headers["content-type"]
    assert "is not open (yet)" in missing.text and 'href="/e/only-one"' in missing.text
    assert service.client.get("/static/label.js").status_code == 200


def test_more_concurrent_requests_than_sql_threads_are_all_answered():
    """A request never holds a pooled connection while it waits for a thread, so a burst far
    larger than the SQL threads (and their connections) is served, not deadlocked until the pool
    times out (what 500 simulated annotators once hit)."""
    burst = 120
    with service_context(lease_seconds=30, db_threads=2) as service:
        service.seed(n=burst)

        async def run() -> list[int]:
            transport = httpx.ASGITransport(app=service.app)
            clients = [httpx.AsyncClient(transport=transport, base_url=BASE, headers={"Origin": BASE})
                       for _ in range(burst)]
            started = await asyncio.gather(*(c.post("/api/v1/annotators") for c in clients))
            assert [r.status_code for r in started] == [201] * burst
            with anyio.fail_after(60):
                got = await asyncio.gather(*(c.get("/api/v1/experiments/exp-a/queries/next") for c in clients))
                answered = await asyncio.gather(*(
                    c.post(f"/api/v1/queries/{r.json()['query_id']}/label", json={"choice": "left"})
                    for c, r in zip(clients, got, strict=True)))
            await asyncio.gather(*(c.aclose() for c in clients))
            return [r.status_code for r in got] + [r.status_code for r in answered]

        codes = asyncio.run(run())
        assert codes == [200] * burst + [201] * burst
        assert count_labels(service) == burst


def test_published_marks_flush_in_chunks_under_the_parameter_limit(service):
    """A long backlog of marks (the outbox thread stalled) still flushes: PostgreSQL takes at most
    65,535 bound parameters per statement."""
    (q,) = service.seed()
    annotator = service.new_annotator()
    annotator.get("/api/v1/experiments/exp-a/queries/next")
    assert annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 201
    server = service.app.state.server  # not the app's outbox: its thread flushes its own marks meanwhile
    backlog = Outbox(service.app.state.sessions, server.broker, server.dialect)
    with service.app.state.sessions() as session:
        label = session.scalar(select(Label))
        label.published_at = None
        session.commit()
        for seq in [*range(10_000, 80_000), label.seq]:  # rows that mostly do not exist: matched by none
            backlog.marks.add(seq)
        assert backlog.flush_marks(session) == 70_001
        session.refresh(label)
        assert label.published_at is not None
    assert backlog.marks.take() == []


def test_leasing_and_answering_are_one_self_committing_statement_each(service, monkeypatch):
    """On PostgreSQL the hot paths cost one round trip each (no BEGIN / COMMIT around them), on
    an autocommit asyncio psycopg connection of ``DirectStatements`` (no worker thread), and none
    through the session."""
    from sqlalchemy import event

    service.seed(n=0)
    annotator = service.new_annotator()
    # the first looks up the experiment (then cached); nothing to lease yet (asked again before
    # answering, a lease would only come back)
    assert annotator.get("/api/v1/experiments/exp-a/queries/next").status_code == 204
    service.seed()
    engine = service.app.state.sessions.kw["bind"]
    direct = service.app.state.server.dialect.direct
    through_session, direct_calls = [], []

    def record(conn, _cursor, statement, *_):
        through_session.append(statement.split()[0])

    async def spy(sql, params, one=direct.one):
        direct_calls.append(sql.split()[0])
        return await one(sql, params)

    monkeypatch.setattr(direct, "one", spy)
    event.listen(engine, "before_cursor_execute", record)
    try:
        body = annotator.get("/api/v1/experiments/exp-a/queries/next").json()
        leased = list(direct_calls)
        direct_calls.clear()
        assert annotator.post(f"/api/v1/queries/{body['query_id']}/label", json={"choice": "left"}).status_code == 201
        answered = list(direct_calls)
    finally:
        event.remove(engine, "before_cursor_execute", record)
    assert body["progress"]["done"] == 0
    assert leased == ["WITH"] and answered == ["WITH"] and through_session == []
    assert direct._aio.idle and all(connection.autocommit for connection in direct._aio.idle)
    with service.app.state.sessions() as session:
        annotator_row = session.scalars(select(Annotator)).one()
        assert annotator_row.last_seen_at is not None  # refreshed by the lease
        assert session.scalar(select(Label.choice)) == "left"
    assert annotator.get("/api/v1/experiments/exp-a/queries/next").status_code == 204
    # progress counts this annotator's labels
    service.seed()
    assert annotator.get("/api/v1/experiments/exp-a/queries/next").json()["progress"]["done"] == 1
