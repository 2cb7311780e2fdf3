import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from huge.bench.report import rebuild
from huge.cli import app

ROOT = Path(__file__).resolve().parents[2]

runner = CliRunner()
TINY = ["--set", "policy_hidden=[32,32]", "--set", "selector_hidden=[16,16]", "--set", "policy_updates_per_episode=5",
        "--set", "selector_steps=5", "--set", "eval_episodes=2", "--set", "final_eval_episodes=2"]


def run(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output, result.output
    return result


def test_help_lists_every_command():
    result = run("--help")
    assert result.exit_code == 0
    for command in ("train", "bench", "envs", "db"):
        assert command in result.output
    assert "nav" in run("bench", "--help").output


def test_train_contract_flags_write_the_summary(tmp_path):
    out = tmp_path / "run"
    result = run("train", "--env", "four_rooms", "--mode", "huge", "--feedback", "oracle", "--seed", "0",
                 "--max-env-steps", "400", "--out", out, "--quiet", *TINY)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env"] == "four_rooms" and summary["mode"] == "huge" and summary["seed"] == 0
    assert summary["env_steps"] >= 400
    assert "HuGE run" in result.output  # the results table
    assert (out / "curves.png").exists() and (out / "heatmap.png").exists()


def test_resume_continues_a_run(tmp_path):
    out = tmp_path / "run"
    assert run("train", "--max-env-steps", "300", "--out", out, "-q", *TINY).exit_code == 0
    result = run("train", "--max-env-steps", "700", "--out", out, "-q", "--resume")
    assert result.exit_code == 0, result.output
    assert json.loads((out / "summary.json").read_text())["env_steps"] >= 700
    again = run("train", "--out", out, "-q", "--resume")  # no budget given: the saved one (700), not the default
    assert again.exit_code == 0, again.output
    assert json.loads((out / "summary.json").read_text())["config"]["max_env_steps"] == 700


def test_the_run_folder_is_named_by_the_seed_and_mode_the_run_has(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = run("train", "--max-env-steps", "200", "-q", "--set", "seed=3", "--set", "mode=gcsl", *TINY)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "runs" / "four_rooms-gcsl-s3" / "summary.json").exists()


def test_custom_layout_file(tmp_path):
    layout = tmp_path / "map.txt"
    layout.write_text("#########\n#S......#\n#.#####.#\n#......G#\n#########\n")
    result = run("train", "--env", "nav2d", "--layout", layout, "--max-env-steps", "300", "--out", tmp_path / "r",
                 "-q", *TINY)
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["env"] == "nav2d"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "moon"], "--env 'moon' is not a shipped name"),
        (["--mode", "random"], "'random' is not one of"),
        (["--env", "nav2d"], "needs a map: pass --layout FILE"),
        (["--env", "nav2d", "--layout", "/nonexistent/map.txt"], "layout file /nonexistent/map.txt does not exist"),
        (["--feedback", "telepathy"], "unknown feedback 'telepathy'"),
        (["--set", "no_such_field=1"], "unknown config field(s): no_such_field"),
        (["--resume", "--out", "/nonexistent/run"], "no checkpoint in /nonexistent/run"),
    ],
)
def test_user_errors_are_clear_and_fail(tmp_path, args, message):
    result = run("train", "--max-env-steps", "10", *(["--out", str(tmp_path / "r")] if "--out" not in args else []),
                 *args)
    assert result.exit_code != 0
    assert message in " ".join(result.output.split()), result.output


def test_malformed_layout_names_the_problem(tmp_path):
    layout = tmp_path / "bad.txt"
    layout.write_text("#####\n#S..#\n#..G##\n#####\n")
    result = run("train", "--env", "nav2d", "--layout", layout, "--out", tmp_path / "r")
    assert result.exit_code == 2
    assert "map row 3 has 6 characters but row 1 has 5" in result.output


def test_bad_labels_file_names_the_line(tmp_path):
    labels = tmp_path / "labels.jsonl"
    labels.write_text('{"left_state": [0.1, 0.2], "right_state": [0.3, 0.4], "goal": [0.8, 0.7], "choice": "left"}\n'
                      '{"left_state": [0.1, 0.2], "right_state": [0.3, 0.4], "goal": [0.8, 0.7], "choice": "maybe"}\n')
    result = run("train", "--feedback", f"replay:{labels}", "--out", tmp_path / "r")
    assert result.exit_code == 2
    flat = " ".join(result.output.split())
    assert "line 2" in flat and "choice" in flat


def test_replay_feedback_trains(tmp_path):
    labels = tmp_path / "labels.jsonl"
    row = '{"left_state": [0.8, 0.3], "right_state": [0.3, 0.3], "goal": [0.8, 0.7], "choice": "right"}\n'
    labels.write_text(row * 50)
    result = run("train", "--feedback", f"replay:{labels}", "--max-env-steps", "400", "--out", tmp_path / "r", "-q",
                 *TINY)
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["labels_used"] > 0


def test_bench_nav_writes_a_table(tmp_path):
    bench_file = tmp_path / "BENCH.md"
    result = run("bench", "nav", "--modes", "gcsl,huge", "--seeds", "0", "--max-env-steps", "200", "--jobs", "2",
                 "--out", tmp_path / "bench", "--benchmarks-file", bench_file, "--keep", tmp_path / "kept", *TINY)
    assert result.exit_code == 0, result.output
    text = bench_file.read_text()
    assert "| gcsl | " in text and "| huge | " in text and "final distance (mean +- std)" in text
    assert "huge bench nav --env four_rooms" in text
    assert (tmp_path / "four_rooms-noise0-curves.png").exists()  # drawn beside the kept runs
    kept = tmp_path / "kept" / "four_rooms-noise0"
    assert sorted(p.name for p in kept.iterdir()) == ["bench.json", "gcsl-s0", "huge-s0"]
    assert sorted(p.name for p in (kept / "huge-s0").iterdir()) == ["metrics.csv", "summary.json"]
    # a second run replaces its section instead of appending a copy
    run("bench", "nav", "--modes", "gcsl,huge", "--seeds", "0", "--max-env-steps", "200", "--jobs", "2",
        "--out", tmp_path / "bench", "--benchmarks-file", bench_file, "--keep", tmp_path / "kept", *TINY)
    assert bench_file.read_text().count("### nav: four_rooms") == 1


def test_train_with_rollout_workers_and_the_rollout_bench(tmp_path, ray_cluster):
    out = tmp_path / "run"
    result = run("train", "--env", "four_rooms", "--max-env-steps", "300", "--workers", "2", "--out", out, "--quiet",
                 "--ray-address", ray_cluster, *TINY)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] >= 300 and summary["episodes"] % 2 == 0
    assert run("train", "--workers", "-1", "--out", tmp_path / "bad").exit_code != 0

    bench_file = tmp_path / "BENCH.md"
    result = run("bench", "rollouts", "--env", "four_rooms", "--workers", "0,1", "--episodes", "2", "--repeats", "1",
                 "--benchmarks-file", bench_file, "--keep", tmp_path / "kept", "--ray-address", ray_cluster)
    assert result.exit_code == 0, result.output
    text = bench_file.read_text()
    assert "huge bench rollouts --env four_rooms --workers 0,1" in text and "| 1 | " in text
    assert "The model:" in text and "| 128 (model) | " in text  # the model's rows, from the measured costs
    record = json.loads((tmp_path / "kept" / "four_rooms.json").read_text())
    assert record["rows"][1]["per_round"]["explore"]["rounds"] == 2 and record["learner"]["policy_update_s"] > 0


def test_envs_lists_the_registered_envs():
    result = run("envs")
    assert result.exit_code == 0 and "huge/FourRooms-v0" in result.output and "huge/Maze-v0" in result.output


def test_db_upgrade_on_postgres_and_a_clear_error_when_unreachable():
    from tests.utils.services import fresh_postgres_database

    url, drop = fresh_postgres_database()
    try:
        result = run("db", "upgrade", "--database-url", url)
        assert result.exit_code == 0, result.output
        assert "revision 0002" in result.output
        assert "0002" in run("db", "current", "--database-url", url).output
    finally:
        drop()
    bad = run("db", "upgrade", "--database-url", "postgresql+psycopg://nobody@127.0.0.1:1/x")
    assert bad.exit_code == 2 and "cannot migrate" in bad.output


def test_serve_refuses_default_secrets(monkeypatch):
    from server.settings import get_settings

    for name in ("HUGE_ENV", "HUGE_SECRET_KEY", "HUGE_ADMIN_TOKEN"):
        monkeypatch.delenv(name, raising=False)
    get_settings.cache_clear()
    result = run("serve", "--port", "8799")
    get_settings.cache_clear()
    assert result.exit_code == 2
    assert "HUGE_SECRET_KEY is the default" in " ".join(result.output.split())


def test_set_and_the_config_are_not_undone_by_flags_left_at_their_defaults(tmp_path):
    """`--set max_minutes=...` (as `huge bench nav --set` passes it) used to be replaced by the
    --max-minutes flag's None, and `--set noise_std=...` by --noise's 0.0: the run then ignored its
    budget."""
    out = tmp_path / "run"
    result = run("train", "--env", "examples.reacher:ReacherEnv", "--max-env-steps", "1000000", "--out", out,
                 "--quiet", "--set", "max_minutes=0.005", "--set", "noise_std=0.25", *TINY)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["max_minutes"] == 0.005 and summary["config"]["noise_std"] == 0.25
    assert summary["env_steps"] < 1_000_000
    run("train", "--env", "examples.reacher:ReacherEnv", "--max-env-steps", "300", "--out", tmp_path / "b",
        "--quiet", "--set", "noise_std=0.25", "--noise", "0.5", *TINY)
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["config"]["noise_std"] == 0.5, "a flag given wins"


def test_bench_labels_writes_a_table_of_conditions_and_variants(tmp_path):
    bench_file = tmp_path / "BENCH.md"
    result = run("bench", "labels", "--conditions", "clean,adversarial30", "--variants", "plain-random,model-random",
                 "--seeds", "0", "--max-env-steps", "300", "--jobs", "2", "--out", tmp_path / "bench",
                 "--benchmarks-file", bench_file, "--keep", tmp_path / "kept", *TINY)
    assert result.exit_code == 0, result.output
    text = bench_file.read_text()
    assert "### labels: four_rooms, HuGE under uneven labels" in text
    for cell in ("| clean | plain-random |", "| adversarial30 | plain-random |", "| adversarial30 | model-random |",
                 "| clean | model-random | = plain-random (one annotator: the model is plain Bradley-Terry) |"):
        assert cell in text
    kept = tmp_path / "kept" / "labels-four_rooms"
    # one synthetic human's model runs would be the plain ones again: not run
    assert sorted(p.name for p in kept.iterdir()) == ["adversarial30-model-random-s0", "adversarial30-plain-random-s0",
                                                      "bench.json", "clean-plain-random-s0"]
    crowd = json.loads((kept / "adversarial30-model-random-s0" / "summary.json").read_text())
    assert crowd["config"]["annotators"] == 20 and crowd["config"]["reliability_model"] is True
    bad = run("bench", "labels", "--conditions", "clean,noisy", "--out", tmp_path / "x")
    assert bad.exit_code == 2 and "unknown conditions noisy" in " ".join(bad.output.split())


def test_bench_labels_keeps_a_second_table_of_the_same_env_under_its_own_name(tmp_path):
    from huge.bench.report import rebuild

    bench_file = tmp_path / "BENCH.md"
    result = run("bench", "labels", "--table", "four_rooms-selection", "--conditions", "clean",
                 "--variants", "plain-disagreement", "--seeds", "0", "--max-env-steps", "300", "--jobs", "1",
                 "--out", tmp_path / "bench", "--benchmarks-file", bench_file, "--keep", tmp_path / "kept", *TINY)
    assert result.exit_code == 0, result.output
    kept = tmp_path / "kept" / "labels-four_rooms-selection"
    assert (kept / "clean-plain-disagreement-s0" / "summary.json").exists()
    assert "--table four_rooms-selection" in json.loads((kept / "bench.json").read_text())["command"]
    text = bench_file.read_text()
    assert "<!-- bench:labels:four_rooms-selection -->" in text and "| clean | plain-disagreement |" in text
    assert rebuild(bench_file, tmp_path / "kept") == text, "the report rebuilds the section from the kept runs"
    record = json.loads((kept / "bench.json").read_text())
    (kept / "bench.json").write_text(json.dumps({**record, "note": "Seed 0 was reused from another table"}))
    assert "Seed 0 was reused from another table." in rebuild(bench_file, tmp_path / "kept"), "a kept note is shown"
    bad = run("bench", "labels", "--table", "../up", "--out", tmp_path / "x")
    assert bad.exit_code == 2 and "--table must be a name" in " ".join(bad.output.split())


def test_bench_nav_runs_a_map_of_ones_own_and_reports_how_steady_the_policy_stayed(tmp_path):
    bench_file = tmp_path / "BENCH.md"
    layout = tmp_path / "tiny.txt"
    layout.write_text("#######\n#S...G#\n#######\n")
    result = run("bench", "nav", "--env", "nav2d", "--layout", layout, "--modes", "gcsl", "--seeds", "0",
                 "--max-env-steps", "400", "--no-stop-on-success", "--jobs", "1", "--out", tmp_path / "bench",
                 "--benchmarks-file", bench_file, "--keep", tmp_path / "kept", *TINY)
    assert result.exit_code == 0, result.output
    text = bench_file.read_text()
    assert f"### nav: nav2d ({layout}), label noise sigma = 0" in text
    assert "evaluations passing after the first pass" in text
    assert (tmp_path / "kept" / "nav2d-tiny-noise0" / "gcsl-s0" / "summary.json").exists()
    assert run("bench", "nav", "--env", "nav2d", "--out", tmp_path / "x").exit_code == 2


def test_bench_stability_runs_without_a_stop_and_reads_the_pushers_row_from_the_robot_table(tmp_path):
    bench_file, kept = tmp_path / "BENCH.md", tmp_path / "kept"
    shutil.copytree(ROOT / "docs" / "benchmarks" / "runs" / "pusher", kept / "pusher")  # the robot table's runs
    result = run("bench", "stability", "--tasks", "four_rooms,corridor", "--seeds", "0", "--budget-scale", "0.005",
                 "--jobs", "2", "--out", tmp_path / "bench", "--benchmarks-file", bench_file, "--keep", kept, *TINY)
    assert result.exit_code == 0, result.output
    text = bench_file.read_text()
    assert "--budget-scale 0.005" in text and "| four_rooms | 1 | 500 env steps | 2 |" in text
    assert "| corridor | 1 | 1,500 env steps |" in text
    pusher = next(line for line in text.splitlines() if line.startswith("| pusher |"))
    assert "| 4 | the robot table's | 5 |" in pusher and "not met" in pusher  # 65-85% after the first pass
    assert "| 64.5% | not met |" in pusher  # 80 of 124 (64.52%): the lowest share, rounded down
    # and from where every evaluation passed, read from the kept metrics: a policy still learning
    # after a lucky first pass, not one that flips once solved
    assert "s3: 80/124 (all from 848k)" in pusher
    for name in ("four_rooms-s0", "corridor-s0"):
        summary = json.loads((kept / "stability" / name / "summary.json").read_text())
        assert summary["config"]["stop_on_success"] is False
    assert rebuild(bench_file, kept) == text  # huge bench report gives the same table
    bad = run("bench", "stability", "--tasks", "four_rooms,moon", "--out", tmp_path / "x")
    assert bad.exit_code == 2 and "unknown tasks moon" in " ".join(bad.output.split())


def test_a_crowd_mix_that_does_not_add_up_is_one_clear_line(tmp_path):
    for args in (["crowd", "--url", "http://127.0.0.1:9", "--experiment", "x", "--admin-token", "t"],
                 ["train", "--annotators", "4", "--out", tmp_path / "r"]):
        result = run(*args, "--crowd-mix", "oracle:0.5,random:0.2")
        assert result.exit_code == 2, result.output
        assert "fractions must sum to 1" in " ".join(result.output.split())
