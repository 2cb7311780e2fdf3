"""`huge up --crowd N --crowd-mix ...`: simulated annotators with profiles answer over HTTP, the
trainer sees only their server-side ids, its summary ranks its reliability estimates against the
profiles the crowd drew, and the estimates reach the server (its dashboard and export)."""

import io

from rich.console import Console

from huge.bench.common import free_port
from huge.embedded import start_embedded


def test_an_embedded_crowd_with_adversaries_is_ranked_by_the_trainer(tmp_path):
    run = start_embedded(port=free_port(), host="127.0.0.1", out=tmp_path, crowd=6, noise=0.0, skip_prob=0.0,
                         max_env_steps=1200, seed=0, label_timeout_s=3.0, console=Console(file=io.StringIO()),
                         crowd_mix={"oracle": 0.5, "adversarial": 0.5})
    run.cfg.stop_on_success = False
    summary = run.train()
    rows = summary["annotators"]
    assert rows and all(len(r["id"]) > 8 and not r["id"].startswith("synthetic") for r in rows)  # the server's ids
    assert {r["profile"] for r in rows} <= {"oracle", "adversarial"} and all("profile" in r for r in rows)
    assert sum(r["labels"] for r in rows) == summary["labels_used"] > 0
    assert summary["reliability_ranking"]["annotators"] == sum(r["estimated_reliability"] is not None for r in rows)
    # the trainer published its estimates for the server's dashboard and export
    published = run.feedback.broker.reliability(run.cfg.experiment)
    assert published.keys() == {r["id"] for r in rows if r["estimated_reliability"] is not None}
