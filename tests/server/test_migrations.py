"""Alembic owns the schema: upgrade and downgrade on the real PostgreSQL (and SQLite, embedded)."""

import pytest
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from server import db
from tests.utils.services import fresh_postgres_database

TABLES = {"experiments", "queries", "annotators", "labels"}


@pytest.fixture(params=["postgresql", "sqlite"])
def database_url(request, tmp_path):
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'huge.db'}"
        return
    url, drop = fresh_postgres_database()
    yield url
    drop()


def test_upgrade_creates_the_schema_and_downgrade_removes_it(database_url):
    db.upgrade(database_url)
    assert db.current_revision(database_url) == "0002"
    engine = db.make_engine(database_url)
    assert set(inspect(engine).get_table_names()) >= TABLES
    engine.dispose()
    db.downgrade(database_url, "base")
    engine = db.make_engine(database_url)
    assert not TABLES & set(inspect(engine).get_table_names())
    engine.dispose()
    db.upgrade(database_url)  # and back up again
    assert db.current_revision(database_url) == "0002"


def test_labels_are_unique_per_query_and_annotator(database_url):
    db.upgrade(database_url)
    engine = db.make_engine(database_url)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO experiments (name, active) VALUES ('exp', true)"))
        exp_id = conn.execute(text("SELECT id FROM experiments WHERE name = 'exp'")).scalar_one()
        conn.execute(text("INSERT INTO queries (id, experiment_id, left_state, right_state, goal) "
                          "VALUES ('q1', :e, '[0.1, 0.2]', '[0.3, 0.4]', '[0.8, 0.7]')"), {"e": exp_id})
        conn.execute(text("INSERT INTO annotators (id) VALUES ('a1')"))
        conn.execute(text("INSERT INTO labels (id, query_id, annotator_id, choice) VALUES ('l1', 'q1', 'a1', 'left')"))
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(text("INSERT INTO labels (id, query_id, annotator_id, choice) VALUES ('l2', 'q1', 'a1', 'right')"))
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(text("INSERT INTO annotators (id) VALUES ('a2')"))
        conn.execute(text("INSERT INTO labels (id, query_id, annotator_id, choice) VALUES ('l3', 'q1', 'a2', 'maybe')"))
    with engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM labels")).scalar_one() == 1
        assert conn.execute(text("SELECT created_at FROM labels")).scalar_one() is not None
    engine.dispose()


def test_an_experiment_keeps_a_long_task_name(database_url):
    """A user's task by import path (issue 19) is longer than the shipped envs' names."""
    db.upgrade(database_url)
    engine = db.make_engine(database_url)
    name = "labs.robots.tabletop.tasks:" + "PickTheRedBlockAndPlaceItOnTheShelf" * 4
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO experiments (name, env, active) VALUES ('long', :env, :active)"),
                     {"env": name[:255], "active": True})
        assert conn.execute(text("SELECT env FROM experiments WHERE name = 'long'")).scalar() == name[:255]
    engine.dispose()
