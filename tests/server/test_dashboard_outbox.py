"""The dashboard counts the labels the outbox has not published to the broker after a minute: the
server-side sign that labels are not reaching the trainer."""

import datetime as dt

from sqlalchemy import select, update

from server.models import Label, now
from server.stats import UNDELIVERED_AFTER_S, undelivered


def answer(service, choices):
    annotator = service.new_annotator()
    for choice in choices:
        body = annotator.get("/api/v1/experiments/exp-a/queries/next").json()
        assert annotator.post(f"/api/v1/queries/{body['query_id']}/label",
                              json={"choice": choice, "response_ms": 900}).status_code == 201


def test_labels_left_unpublished_for_over_a_minute_are_counted(service):
    service.seed(n=3)
    answer(service, ["left", "right", "unknown"])
    stats = service.client.get("/api/v1/admin/stats", headers=service.admin_headers()).json()
    assert stats["outbox"]["undelivered"] == 0 and stats["outbox"]["undelivered_after_s"] == UNDELIVERED_AFTER_S

    with service.app.state.sessions() as session:  # two labels the broker never got, one of them old enough
        stamp = now()
        seqs = sorted(session.scalars(select(Label.seq)))
        session.execute(update(Label).where(Label.seq == seqs[0])
                        .values(published_at=None, created_at=stamp - dt.timedelta(minutes=5)))
        session.execute(update(Label).where(Label.seq == seqs[1]).values(published_at=None))
        # not committed: the server's outbox thread cannot publish them before they are counted
        found = undelivered(session, before=stamp - dt.timedelta(seconds=UNDELIVERED_AFTER_S))
        session.rollback()
    assert found["undelivered"] == 1
    assert dt.datetime.fromisoformat(found["oldest_undelivered_at"]) < stamp - dt.timedelta(minutes=4)
