"""The embedded mode's server: SQLite and the in-process broker, the same contract as PostgreSQL + Redis."""

import time
import uuid

from fastapi.testclient import TestClient

from contract.wire import Choice, QueryCreate
from server import db, services
from server.app import create_app
from server.settings import Settings

BASE = "http://testserver"


def test_a_labelling_round_trip_on_sqlite(tmp_path):
    url = f"sqlite:///{tmp_path / 'embedded.db'}"
    db.upgrade(url)
    app = create_app(Settings(_env_file=None, env="development", database_url=url, lease_seconds=1.0,
                              allowed_hosts=["testserver"]))
    broker = app.state.broker
    with TestClient(app, base_url=BASE) as client:
        with app.state.sessions() as session:
            services.ensure_experiment(session, name="exp-e", env="four_rooms")
        queries = [QueryCreate(query_id=str(uuid.uuid4()), experiment="exp-e", left_state=[0.1, 0.2],
                               right_state=[0.3, 0.4], goal=[0.8, 0.7], oracle_choice=Choice.LEFT) for _ in range(2)]
        for q in queries:
            broker.publish_query(q, {"goal": b"\x89PNG-g", "left": b"\x89PNG-l", "right": b"\x89PNG-r"})
        assert client.post("/api/v1/annotators").status_code == 201
        first = client.get("/api/v1/experiments/exp-e/queries/next").json()
        assert first["progress"] == {"done": 0, "target": 30}
        assert client.get(first["left_image_url"]).content == b"\x89PNG-l"
        url_first = f"/api/v1/queries/{first['query_id']}/label"
        assert client.post(url_first, json={"choice": "right"}).status_code == 201
        assert client.post(url_first, json={"choice": "right"}).status_code == 409
        assert client.post(f"/api/v1/queries/{uuid.uuid4()}/label", json={"choice": "left"}).status_code == 404
        second = client.get("/api/v1/experiments/exp-e/queries/next").json()
        assert second["progress"]["done"] == 1
        time.sleep(1.3)  # the lease runs out
        late = client.post(f"/api/v1/queries/{second['query_id']}/label", json={"choice": "left"})
        assert late.status_code == 410
        deadline = time.time() + 5
        while not (events := broker.read_labels("exp-e", "trainer")) and time.time() < deadline:
            time.sleep(0.05)
        assert [e.label.query_id for e in events] == [first["query_id"]]
        assert broker.queue_depth("exp-e") == 1  # the answered query left the pool; the other is back in it


def test_asking_again_before_answering_gives_the_same_query_and_lease_on_sqlite(tmp_path):
    url = f"sqlite:///{tmp_path / 'embedded.db'}"
    db.upgrade(url)
    app = create_app(Settings(_env_file=None, env="development", database_url=url, lease_seconds=1.0,
                              allowed_hosts=["testserver"]))
    with TestClient(app, base_url=BASE) as client:
        with app.state.sessions() as session:
            services.ensure_experiment(session, name="exp-e", env="four_rooms")
        q = QueryCreate(query_id=str(uuid.uuid4()), experiment="exp-e", left_state=[0.1, 0.2],
                        right_state=[0.3, 0.4], goal=[0.8, 0.7], oracle_choice=Choice.LEFT)
        app.state.broker.publish_query(q, {"goal": b"\x89PNG-g", "left": b"\x89PNG-l", "right": b"\x89PNG-r"})
        assert client.post("/api/v1/annotators").status_code == 201
        first = client.get("/api/v1/experiments/exp-e/queries/next").json()
        time.sleep(0.3)
        again = client.get("/api/v1/experiments/exp-e/queries/next").json()
        assert again["query_id"] == first["query_id"] == q.query_id
        assert again["lease_expires_at"] == first["lease_expires_at"]
        time.sleep(0.8)  # past the first call's lease, not past one the second call would have given
        assert client.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 410


def test_once_one_query_is_answered_others_are_still_leased_again_on_sqlite(tmp_path):
    """The SQLite upsert's "answered?" test looked at every query, not the one leased: once any
    query had a label, no lease could be renewed or taken again (an annotator asking again got
    nothing, and a lapsed query was never leased again)."""
    url = f"sqlite:///{tmp_path / 'embedded.db'}"
    db.upgrade(url)
    app = create_app(Settings(_env_file=None, env="development", database_url=url, lease_seconds=1.0,
                              allowed_hosts=["testserver"]))
    broker = app.state.broker
    with TestClient(app, base_url=BASE) as a, TestClient(app, base_url=BASE) as b:
        with app.state.sessions() as session:
            services.ensure_experiment(session, name="exp-e", env="four_rooms")
        for _ in range(2):
            q = QueryCreate(query_id=str(uuid.uuid4()), experiment="exp-e", left_state=[0.1, 0.2],
                            right_state=[0.3, 0.4], goal=[0.8, 0.7], oracle_choice=Choice.LEFT)
            broker.publish_query(q, {"goal": b"\x89PNG-g", "left": b"\x89PNG-l", "right": b"\x89PNG-r"})
        assert a.post("/api/v1/annotators").status_code == 201 and b.post("/api/v1/annotators").status_code == 201
        first = a.get("/api/v1/experiments/exp-e/queries/next").json()
        assert a.post(f"/api/v1/queries/{first['query_id']}/label", json={"choice": "left"}).status_code == 201
        second = b.get("/api/v1/experiments/exp-e/queries/next")
        assert second.status_code == 200
        again = b.get("/api/v1/experiments/exp-e/queries/next")  # asked again: the same lease
        assert again.status_code == 200 and again.json()["query_id"] == second.json()["query_id"]
        time.sleep(1.2)  # b's lease lapses; a takes the query
        taken = a.get("/api/v1/experiments/exp-e/queries/next")
        assert taken.status_code == 200 and taken.json()["query_id"] == second.json()["query_id"]
        assert a.post(f"/api/v1/queries/{taken.json()['query_id']}/label", json={"choice": "right"}).status_code == 201
