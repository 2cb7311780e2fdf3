"""The benchmark page is rebuilt from its kept runs alone, byte for byte, and refuses a run that its
table's command would not have trained."""

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from huge.bench.common import KeptRunMismatch, write_record
from huge.bench.nav import expected_config
from huge.bench.report import UnknownSection, rebuild
from huge.cli import app

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "BENCHMARKS.md"
MORE = ROOT / "docs" / "benchmarks" / "tables.md"  # the page of further tables, rebuilt with it
KEPT = ROOT / "docs" / "benchmarks" / "runs"


def test_the_page_is_what_its_kept_runs_give_byte_for_byte():
    for page in (PAGE, MORE):
        assert rebuild(page, KEPT) == page.read_text(), f"run `huge bench report` and commit {page.name}"


def test_the_page_is_short_and_every_table_it_shows_has_kept_runs():
    text = PAGE.read_text()
    assert len(text.splitlines()) <= 250
    assert "No kept runs in" not in text and "No kept record in" not in text
    assert "No kept runs in" not in MORE.read_text() and "(docs/benchmarks/tables.md)" in text


def test_report_check_exits_nonzero_when_a_table_differs(tmp_path):
    # a copy of the page and its kept runs, in the same places relative to each other
    page, kept = tmp_path / "BENCHMARKS.md", tmp_path / "docs" / "benchmarks" / "runs"
    shutil.copyfile(PAGE, page)
    shutil.copytree(KEPT, kept)
    runner = CliRunner()
    ok = runner.invoke(app, ["bench", "report", "--check", "--benchmarks-file", str(page), "--keep", str(kept)])
    assert ok.exit_code == 0, ok.output
    page.write_text(page.read_text().replace("| huge |", "| huge (edited) |", 1))
    changed = runner.invoke(app, ["bench", "report", "--check", "--benchmarks-file", str(page), "--keep", str(kept)])
    assert changed.exit_code == 1
    rebuilt = runner.invoke(app, ["bench", "report", "--benchmarks-file", str(page), "--keep", str(kept)])
    assert rebuilt.exit_code == 0 and page.read_text() == PAGE.read_text()


def nav_record(**changes):
    return {"bench": "nav", "command": "huge bench nav --env four_rooms --modes huge --seeds 0", "env": "four_rooms",
            "modes": ["huge"], "seeds": [0], "max_env_steps": 40_000, "noise": 0.0, "stop_on_success": True,
            "overrides": {}, "jobs": 1, "date": "2026-12-17", "machine": "test", "elapsed_s": 60, **changes}


def nav_summary(config):
    return {"mode": "huge", "seed": 0, "final_distance": 0.03, "success_rate": 1.0, "solved": True,
            "env_steps_to_success": 12_000, "labels_to_success": 250, "seconds_to_success": 50.0,
            "wall_seconds": 60.0, "labels_used": 260, "success_threshold": 0.05,
            "config": json.loads(json.dumps(config.to_dict()))}


def test_a_kept_run_under_another_configuration_is_refused(tmp_path):
    kept = tmp_path / "runs"
    page = tmp_path / "BENCHMARKS.md"
    page.write_text("# Benchmarks\n\n<!-- bench:nav:four_rooms-noise0 -->\n<!-- /bench:nav:four_rooms-noise0 -->\n")
    record = nav_record()
    write_record(kept / "four_rooms-noise0", record)
    (kept / "four_rooms-noise0" / "huge-s0").mkdir()
    summary = kept / "four_rooms-noise0" / "huge-s0" / "summary.json"
    summary.write_text(json.dumps(nav_summary(expected_config(record, "huge", 0))))
    text = rebuild(page, kept)
    assert "| huge | 1/1 | 1/1 | 0.030 +- 0.000 | 12,000, 12,000 | 250, 250 |" in text
    assert "huge bench nav --env four_rooms --modes huge --seeds 0" in text
    summary.write_text(json.dumps(nav_summary(expected_config(nav_record(noise=0.5), "huge", 0))))
    with pytest.raises(KeptRunMismatch) as caught:
        rebuild(page, kept)
    assert "noise_std: 0.5 (bench: 0.0)" in str(caught.value)


def test_a_section_no_bench_builds_is_named(tmp_path):
    page = tmp_path / "BENCHMARKS.md"
    page.write_text("<!-- bench:nonsense -->\n<!-- /bench:nonsense -->\n")
    with pytest.raises(UnknownSection, match="bench:nonsense"):
        rebuild(page, tmp_path)


def test_a_run_that_predates_the_loop_free_actor_is_kept_and_its_table_says_how_it_acted():
    """greedy_avoids_loops changes how evaluations act, not what a run trains on: a kept run
    without it is not refused, and its table says its evaluations acted plainly greedy; --reuse
    does not take it as a run of the current command."""
    from huge.bench.training import acting_note, config_differences
    from trainer.config import TrainConfig

    expected = TrainConfig.for_env("four_rooms", seed=0)
    old = {k: v for k, v in json.loads(json.dumps(expected.to_dict())).items() if k != "greedy_avoids_loops"}
    assert config_differences(old, expected) == []
    assert config_differences({**old, "policy_lr": 1.0}, expected) == ["policy_lr: 1.0 (bench: 0.00025)"]
    # but --reuse, which would report the run as the command's, refuses it
    assert config_differences(old, expected, acting=True) == ["greedy_avoids_loops: False (bench: True)"]
    new = {**old, "greedy_avoids_loops": True}
    assert acting_note([{"config": new}]) == ""
    assert "Its runs predate `greedy_avoids_loops`" in acting_note([{"config": old}, {"config": old}])
    assert acting_note([{"config": old}, {"config": new}]).startswith(" 1 of its 2 runs predate")


def test_a_run_that_predates_the_greedy_way_to_the_breadcrumb_reads_as_sampled():
    """The 2-D maps' return_greedy_prob became 1 after runs were kept without the field: such a run
    went to its breadcrumbs with sampled actions, so it is refused where a table's command now
    gives the greedy way, and taken where the command sets 0 or the task samples by default (the
    robots, a user's task)."""
    from huge.bench.training import config_differences
    from trainer.config import TrainConfig

    expected = TrainConfig.for_env("four_rooms", seed=0)
    assert expected.return_greedy_prob == 1.0
    old = {k: v for k, v in json.loads(json.dumps(expected.to_dict())).items() if k != "return_greedy_prob"}
    assert config_differences(old, expected) == ["return_greedy_prob: 0.0 (bench: 1.0)"]
    assert config_differences(old, TrainConfig.for_env("four_rooms", seed=0, return_greedy_prob=0.0)) == []
    pusher = TrainConfig.for_env("pusher", seed=0)
    assert pusher.return_greedy_prob == 0.0
    assert config_differences({k: v for k, v in json.loads(json.dumps(pusher.to_dict())).items()
                               if k != "return_greedy_prob"}, pusher) == []


def test_a_bench_rerun_updates_its_table_where_the_page_of_further_tables_holds_it(tmp_path):
    """A table that lives on docs/benchmarks/tables.md is replaced there when its bench writes to the
    main page (the default --benchmarks-file), not appended to the main page a second time; one that
    neither page marks is appended to the main page."""
    from huge.bench.common import update_section

    main, further = tmp_path / "BENCHMARKS.md", tmp_path / "docs" / "benchmarks" / "tables.md"
    further.parent.mkdir(parents=True)
    main.write_text("# Benchmarks\n\n<!-- bench:envs -->\nold envs\n<!-- /bench:envs -->\n")
    further.write_text("# More\n\n<!-- bench:labels:x -->\nold x\n<!-- /bench:labels:x -->\n\nprose\n")
    assert update_section(main, "labels:x", "new x\n") == further
    assert further.read_text() == "# More\n\n<!-- bench:labels:x -->\nnew x\n<!-- /bench:labels:x -->\n\nprose\n"
    assert update_section(main, "envs", "new envs\n") == main
    assert update_section(main, "labels:y", "y\n") == main
    assert main.read_text() == ("# Benchmarks\n\n<!-- bench:envs -->\nnew envs\n<!-- /bench:envs -->\n\n"
                                "<!-- bench:labels:y -->\ny\n<!-- /bench:labels:y -->\n")
