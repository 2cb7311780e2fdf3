"""A crowd channel that fails says so: each failed call is counted per kind in summary.json and
logged at warning level with its cause (repeats rate-limited), and a run that has had no label for
``label_silence_s`` while queries wait says so on its progress line."""

import io
import json
import logging
import re
import time

import pytest
from rich.console import Console

from contract.broker import InProcessBroker, RedisBroker
from contract.wire import Choice
from envs import make_env
from tests.trainer.test_crowd_feedback import answer, make_queries
from tests.utils.factories import tiny_config
from trainer.feedback import CrowdFeedback, make_crowd_feedback
from trainer.loop import HuGE, Progress

CLOSED_PORT = "127.0.0.1:1"  # nothing listens: every connection is refused at once


class FlakyBroker(InProcessBroker):
    """An in-process broker whose ``method`` raises for its first ``times`` calls."""

    def __init__(self, method: str, times: int):
        super().__init__()
        self.failures_left = times
        real = getattr(self, method)

        def flaky(*args, **kwargs):
            if self.failures_left > 0:
                self.failures_left -= 1
                raise ConnectionError(f"{method}: connection reset by peer")
            return real(*args, **kwargs)

        setattr(self, method, flaky)


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == "trainer.feedback"]


def test_a_broker_that_refuses_is_counted_as_publish_failures_and_logged_with_its_cause(caplog):
    crowd = CrowdFeedback(RedisBroker(f"redis://{CLOSED_PORT}/0"), make_env("four_rooms"), experiment="exp",
                          timeout_s=0.1, broker_name="the label broker at redis://127.0.0.1:1/0")
    with caplog.at_level(logging.WARNING, logger="trainer.feedback"):
        for _ in range(3):
            assert crowd.request(make_queries(2)) == []
    assert crowd.summary()["channel_failures"] == {"publish": 3, "read": 0, "ack": 0, "backfill": 0}
    (warning,) = warnings_of(caplog)  # three failures of one kind and cause within a minute: one line
    assert "publishing 2 queries to the label broker at redis://127.0.0.1:1/0 failed" in warning
    assert "ConnectionError" in warning and "127.0.0.1:1" in warning  # the cause, as redis-py gives it


def test_failed_reads_and_acks_are_counted_and_the_labels_still_arrive_once_the_broker_recovers(caplog):
    broker = FlakyBroker("read_labels", times=2)
    crowd = CrowdFeedback(broker, make_env("four_rooms"), experiment="exp", timeout_s=0.1)
    queries = make_queries(2)
    with caplog.at_level(logging.WARNING, logger="trainer.feedback"):
        assert crowd.request(queries) == []  # published, then the read fails
        for q in queries:
            answer(broker, "exp", q.query_id, Choice.LEFT)
        assert crowd.request([]) == []  # the second failed read
        labels = crowd.request([])
    assert sorted(label.query_id for label in labels) == sorted(q.query_id for q in queries)
    assert crowd.summary()["channel_failures"]["read"] == 2
    messages = warnings_of(caplog)
    assert any("reading labels from the label broker failed (ConnectionError: read_labels: connection reset by peer)"
               in m for m in messages), messages
    assert any("read works again after 2 failed calls" in m for m in messages), messages

    broker = FlakyBroker("ack_labels", times=1)
    crowd = CrowdFeedback(broker, make_env("four_rooms"), experiment="exp", timeout_s=0.1)
    (q,) = make_queries(1)
    crowd.request([q])
    answer(broker, "exp", q.query_id)
    assert len(crowd.request([])) == 1  # ingested; its acknowledgement failed
    assert crowd.summary()["channel_failures"]["ack"] == 1


def test_a_backfill_the_server_refuses_is_counted_and_named(caplog):
    cfg = tiny_config(feedback="crowd", experiment="exp", server_url=f"http://{CLOSED_PORT}", label_timeout_s=0.05)
    crowd = make_crowd_feedback(cfg, make_env("four_rooms"), broker=InProcessBroker(), server_token="t")
    with caplog.at_level(logging.WARNING, logger="trainer.feedback"):
        crowd.request(make_queries(1))
        crowd.request([])
    assert crowd.summary()["channel_failures"]["backfill"] == 2
    (warning,) = warnings_of(caplog)
    assert f"reading labels back from http://{CLOSED_PORT}" in warning and "ConnectError" in warning


def test_repeated_failures_are_logged_once_a_minute_with_their_count(caplog):
    from trainer.feedback import ChannelFailures

    now = [0.0]
    failures = ChannelFailures(every_s=60.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="trainer.feedback"):
        for second in range(0, 150):  # one failed read a second for two and a half minutes
            now[0] = float(second)
            failures.failed("read", "reading labels", ConnectionError("refused"), "retrying")
        failures.failed("read", "reading labels", TimeoutError("timed out"), "retrying")  # a new cause: at once
        failures.succeeded("read")
    messages = warnings_of(caplog)
    assert failures.counts["read"] == 151
    assert len(messages) == 5, messages
    assert messages[0] == "crowd channel: reading labels failed (ConnectionError: refused); retrying"
    assert messages[1].startswith("crowd channel: reading labels failed again, 60 times in the last 60 s")
    assert messages[2].startswith("crowd channel: reading labels failed again, 60 times in the last 60 s")
    assert "TimeoutError: timed out" in messages[3]
    assert messages[4] == "crowd channel: read works again after 151 failed calls (the last: TimeoutError: timed out)"


def test_a_silent_crowd_is_named_once_the_silence_is_longer_than_label_silence_s(caplog):
    broker = InProcessBroker()
    crowd = CrowdFeedback(broker, make_env("four_rooms"), experiment="exp", timeout_s=0.05, silence_s=1.0,
                          crowd_url="http://crowd.example/e/exp")
    queries = make_queries(3)
    with caplog.at_level(logging.WARNING, logger="trainer.feedback"):
        crowd.request(queries)
        assert crowd.problem() is None  # queries wait, but not for long yet
        time.sleep(1.1)
        crowd.request([])
        crowd.request([])
    problem = crowd.problem()
    # 1 s, or more on a loaded machine (each request waits its timeout too)
    assert problem is not None and re.match(r"no label for \d+ s while 3 queries wait", problem), problem
    assert "is the crowd server reachable? (crowd: http://crowd.example/e/exp)" in problem
    assert sum("no label for" in m for m in warnings_of(caplog)) == 1, "logged once per silence"
    answer(broker, "exp", queries[0].query_id)
    assert len(crowd.request([])) == 1
    assert crowd.problem() is None


@pytest.mark.parametrize("failing", [None, "publish_query"])
def test_a_crowd_run_reports_failures_in_its_summary_and_silence_on_its_progress_line(tmp_path, failing):
    broker = InProcessBroker() if failing is None else FlakyBroker(failing, times=10**6)
    cfg = tiny_config(feedback="crowd", experiment="exp", label_timeout_s=0.05, label_silence_s=1.0,
                      max_env_steps=1000)
    run = HuGE(cfg, tmp_path, broker=broker)
    seen: list[Progress] = []

    slept: list[bool] = []

    def on_progress(p: Progress) -> None:
        seen.append(p)
        # nobody answers: once the first request is out, outlast the silence (however fast the
        # machine steps the env)
        if run.feedback._heard_at is not None and not slept:
            slept.append(True)
            time.sleep(1.1)

    summary = run.train(on_progress=on_progress)
    problems = [p.feedback_problem for p in seen if p.feedback_problem]
    assert problems, "the progress line never said the crowd was silent"
    assert problems[-1].startswith("no label for") and "is the crowd server reachable?" in problems[-1]
    saved = json.loads((tmp_path / "summary.json").read_text())["channel_failures"]
    assert saved == summary["channel_failures"]
    if failing is None:
        assert " queries wait" in problems[-1]
        assert saved == {"publish": 0, "read": 0, "ack": 0, "backfill": 0}
    else:
        assert "publish failed" in problems[-1] and "connection reset by peer" in problems[-1]
        assert saved["publish"] > 0 and saved["read"] == 0  # a failed publish ends the exchange

    # and the CLI prints it on the progress line
    from huge import cli

    class Run:
        cfg = run.cfg

        @staticmethod
        def train(on_progress):
            on_progress(seen[-1])
            return {}

    out = io.StringIO()
    cli.console, saved_console = Console(file=out, width=400, force_terminal=False), cli.console
    try:
        cli._train_with_progress(Run, quiet=False)
    finally:
        cli.console = saved_console
    assert "no label for" in out.getvalue() and "is the crowd server reachable?" in out.getvalue()
