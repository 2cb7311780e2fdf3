"""A short `huge bench crowd-abuse` run: real uvicorn + PostgreSQL + Redis, bounded and on loopback."""

import json

import pytest
from rich.console import Console

from huge.bench.abuse import KEY, LeaseRecord, Limits, lapses, max_in_window, run_abuse_bench
from tests.utils.live_server import free_port
from tests.utils.services import PG_ADMIN_DSN, REDIS_URL, redis_or_fail


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_crowd_with_bad_actors_loses_and_doubles_nothing(tmp_path):
    redis_or_fail()
    page, kept = tmp_path / "BENCH.md", tmp_path / "kept"
    # limits low enough that the short run's hostile clients pass them, if spoofing let them
    limits = Limits(per_ip=30, per_annotator=240, sessions_per_ip=3)
    record = run_abuse_bench(annotators=40, seconds=20, workers=2, lease_seconds=3, think=(0.5, 2.0), limits=limits,
                             port=free_port(), database_admin_url=PG_ADMIN_DSN, redis_url=REDIS_URL, kept=kept,
                             benchmarks_file=page, console=Console(quiet=True))
    assert record["failures"] == [], record["failures"]
    c = record["counts"]
    assert c["responses_201"] > 0
    assert c["responses_201"] == c["sql_rows"] == c["stream_events"] == c["stream_matching"]
    assert record["server_error_count"] == 0, record["server_errors"]
    assert record["doubled_replays"] == 0 and sum(record["replays"].values()) > 0
    hostile = record["hostile"]
    # from the exempt address, a spoofed X-Forwarded-For is not counted as another address ...
    assert hostile["spoofed_exempt_address_429"] == 0
    # ... and from a counted one, new spoofed addresses do not buy new sessions or requests
    assert hostile["outside_limited"] > 0
    assert hostile["outside_sessions"] <= limits.sessions_per_ip
    assert hostile["outside_counted_max"] <= limits.per_ip
    assert hostile["refusable_accepted_count"] == 0
    assert record["leases"]["overlapping"] == 0 and record["repeat_violation_count"] == 0
    assert json.loads((kept / KEY / "run-01.json").read_text())["command"] == record["command"]
    text = page.read_text()
    assert f"<!-- bench:{KEY} -->" in text and "| 5xx responses, every profile | 0 | 0 | passed |" in text


def test_a_lapsed_lease_counts_until_its_query_is_leased_again():
    leases = [LeaseRecord("a", 1, 0.0, 10.0), LeaseRecord("a", 2, 10.4, 20.4, answered=True),
              LeaseRecord("b", 3, 1.0, 11.0), LeaseRecord("b", 3, 11.1, 21.1, answered=True),
              LeaseRecord("c", 4, 2.0, 12.0), LeaseRecord("c", 5, 4.0, 14.0, answered=True),
              LeaseRecord("d", 6, 28.0, 38.0),  # lapses after the run's end: not counted
              # 8 asked for its open lease just before it lapsed, and the answer came after 7 had got
              # the query: not a double lease, and the query was offered again
              LeaseRecord("e", 7, 5.0, 15.0, answered=True), LeaseRecord("e", 8, 5.05, 4.9)]
    found = lapses(leases, end=30.0)
    assert found["lapsed_counted"] == 4 and found["not_reoffered"] == 1  # c: leased again early, not after
    assert found["reoffer_max_s"] == pytest.approx(0.4) and found["retaken_by_same"] == 1
    assert found["overlapping"] == 1 and found["leased_after_answer"] == 0


def test_the_most_requests_in_any_window():
    sent = [0.0, 1.0, 2.0, 50.0, 59.0, 61.0, 62.0]
    assert max_in_window([(t, t + 0.1) for t in sent], 58.0) == 4
    # a request answered late may have arrived after the window: not counted in it
    assert max_in_window([(0.0, 0.1), (1.0, 1.1), (50.0, 59.0)], 58.0) == 2
    assert max_in_window([], 58.0) == 0
