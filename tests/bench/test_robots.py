"""The robot benchmark's table (paper figures beside ours, targets judged per seed) and its curves' colours."""

import json
from io import StringIO

import pytest
from rich.console import Console

from huge.bench.common import KeptRunMismatch
from huge.bench.robots import PAPER_BUDGET, robot_row, run_robot_bench
from trainer.config import TrainConfig
from trainer.plots import line_groups


def summary(seed, distance, success, steps_to_success, share=None):
    return {"seed": seed, "final_distance": distance, "success_rate": success, "solved": success >= 0.9,
            "env_steps": 20_000, "paper_env_steps": 30_000, "stopped_by": "max_paper_env_steps",
            "last_evaluations": {"evaluations": 5, "episodes_each": 10, "final_distance": distance,
                                 "success_rate": success},
            "after_first_pass": {"first_pass_env_steps": steps_to_success, "later_evaluations": 4 if share else 0,
                                 "passed": 0, "share": share},
            "env_steps_to_success": steps_to_success, "labels_used": 9000, "wall_seconds": 1500.0,
            "time_breakdown_seconds": {"policy_update": 700.0, "rollout": 50.0}}


def test_table_puts_the_paper_beside_each_seed_and_judges_the_targets_on_the_mean():
    rows = {"block_stacking": robot_row("block_stacking", [summary(0, 0.0, 1.0, 14_000, 0.75),
                                                           summary(1, 0.2, 0.0, None)]),
            "kitchen": robot_row("kitchen", [summary(0, 0.5, 0.0, None)])}
    assert "0 (2,500,000)" in rows["block_stacking"] and "(0.000 / 0.200)" in rows["block_stacking"]
    assert "0.100 +- 0.100" in rows["block_stacking"] and "| 75% / - |" in rows["block_stacking"]
    assert "| 20,000 / 30,000 |" in rows["block_stacking"]  # real env steps beside the reference's count
    assert "mean <= 0.05 over >= 4 seeds: too few seeds (2)" in rows["block_stacking"]  # two more could tip it
    four = robot_row("block_stacking", [summary(s, 0.1, 0.0, None) for s in range(4)])
    assert "mean <= 0.05 over >= 4 seeds: missed" in four
    assert "0.67 (10,000,000)" in rows["kitchen"] and "too few seeds (1)" in rows["kitchen"]
    assert "max_paper_env_steps" in rows["kitchen"]


def test_the_seeds_of_one_mode_get_a_colour_each_and_modes_share_one_when_compared():
    seeds = line_groups(["huge s0", "huge s1", "huge s2"])
    assert len({colour for _, colour in seeds.values()}) == 3
    modes = line_groups(["huge s0", "huge s1", "gcsl s0", "gcsl s1"])
    assert modes["huge s0"] == modes["huge s1"] == ("huge", "C0")
    assert modes["gcsl s0"] == modes["gcsl s1"] == ("gcsl", "C1")


def bench_config(**changes):
    cfg = TrainConfig.for_env("pusher", mode="huge", feedback="oracle", seed=0, max_env_steps=PAPER_BUDGET["pusher"],
                              max_paper_env_steps=PAPER_BUDGET["pusher"], max_minutes=60, stop_on_success=False,
                              **changes)
    return json.loads(json.dumps(cfg.to_dict()))


def test_reuse_refuses_a_run_trained_under_another_configuration(tmp_path):
    benchmarks = tmp_path / "BENCHMARKS.md"
    benchmarks.write_text("# Benchmarks\n")
    run_dir = tmp_path / "pusher-s0"
    run_dir.mkdir()
    record = {**summary(0, 0.07, 1.0, 15_000), "success_threshold": 0.03}
    saved = bench_config(policy_batch=77)
    del saved["policy_average"]  # a field the run predates counts as its default
    (run_dir / "summary.json").write_text(json.dumps({**record, "config": saved}))
    console = Console(file=StringIO())
    with pytest.raises(KeptRunMismatch) as caught:
        run_robot_bench(envs=["pusher"], seeds=[0], max_minutes=60, jobs=1, out=tmp_path, kept=tmp_path / "kept",
                        benchmarks_file=benchmarks, console=console, reuse=True)
    assert f"policy_batch: 77 (bench: {bench_config()['policy_batch']})" in str(caught.value)
    assert "policy_average" not in str(caught.value)
    assert benchmarks.read_text() == "# Benchmarks\n"  # nothing written from a mixed table
    (run_dir / "summary.json").write_text(json.dumps({**record, "config": bench_config()}))
    (run_dir / "metrics.csv").write_text("time/env_steps,time/wall_seconds,eval/success_rate,eval/final_distance,"
                                         "explore/breadcrumb_distance\n7000,700,0.0,0.5,0.3\n15000,1500,1.0,0.02,0.01\n")
    run_robot_bench(envs=["pusher"], seeds=[0], max_minutes=60, jobs=1, out=tmp_path, kept=tmp_path / "kept",
                    benchmarks_file=benchmarks, console=console, reuse=True)
    assert "| pusher | 0.11 (1,000,000) | 0.070 +- 0.000 (0.070) |" in benchmarks.read_text()
    assert "Protocol: the paper's distance for each task" in benchmarks.read_text()
    assert (tmp_path / "kept" / "pusher" / "s0" / "summary.json").exists()  # the table's run is kept
    assert (tmp_path / "kept" / "pusher" / "s0" / "metrics.csv").exists()


def test_kept_runs_of_an_older_protocol_leave_the_row_waiting(tmp_path):
    from huge.bench.common import write_record
    from huge.bench.robots import robots_table

    folder = tmp_path / "kept" / "pusher"
    (folder / "s0").mkdir(parents=True)
    (folder / "s0" / "summary.json").write_text(json.dumps(summary(0, 0.02, 1.0, 15_000)))
    write_record(folder, {"command": "huge bench robots --envs pusher --seeds 0", "date": "2026-12-16",
                          "max_minutes": 60, "workers": 0, "jobs": 2, "machine": "m"})  # no protocol: stop on success
    table = robots_table(tmp_path / "kept", page=tmp_path / "BENCHMARKS.md")
    assert "| pusher | 0.11 (1,000,000) | no runs under this protocol yet |" in table
    assert "predate this protocol; the row waits for a rerun" in table


def test_a_crowds_runs_are_checked_against_its_labels_and_shown_beside_the_clean_ones(tmp_path):
    from huge.bench.labels import run_config
    from huge.bench.report import build_section

    benchmarks = tmp_path / "BENCHMARKS.md"
    benchmarks.write_text("# Benchmarks\n")
    crowd = run_config("adversarial30", "model-random")
    console = Console(file=StringIO())
    metrics = ("time/env_steps,time/wall_seconds,eval/success_rate,eval/final_distance,explore/breadcrumb_distance\n"
               "7000,700,0.0,0.5,0.3\n15000,1500,1.0,0.02,0.01\n")
    ranking = {"spearman": 0.8, "careless_at_bottom": 1.0}
    for name, config in [("pusher-s0", bench_config()), ("pusher-adversarial30-model-random-s0", bench_config(**crowd))]:
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(
            {**summary(0, 0.09, 1.0, 15_000, 0.9), "success_threshold": 0.03, "reliability_ranking": ranking,
             "config": config}))
        (tmp_path / name / "metrics.csv").write_text(metrics)
    run_robot_bench(envs=["pusher"], seeds=[0], max_minutes=60, jobs=1, out=tmp_path, kept=tmp_path / "kept",
                    benchmarks_file=benchmarks, console=console, reuse=True)
    run_robot_bench(envs=["pusher"], seeds=[0], max_minutes=60, jobs=1, out=tmp_path, kept=tmp_path / "kept",
                    benchmarks_file=benchmarks, console=console, reuse=True, crowd="adversarial30",
                    variant="model-random")
    page = benchmarks.read_text()
    assert "<!-- bench:robots:crowd -->" in page and "<!-- bench:robots -->" in page
    assert "| pusher | clean, plain-random (the robot table's runs) | 0.090 +- 0.000 (0.090) | 90% |" in page
    assert ("| pusher | adversarial30, model-random | 0.090 +- 0.000 (0.090) | 90% | 0.80 (0.80), 1.00 |"
            in page)
    assert "mean <= 0.11 over >= 3 seeds: too few seeds (1)" in page
    assert "--crowd adversarial30 --variant model-random" in page
    kept = tmp_path / "kept" / "pusher-adversarial30-model-random"
    assert (kept / "s0" / "summary.json").exists()
    assert build_section("robots:crowd", tmp_path / "kept", benchmarks) in page  # the report rebuilds it as it is

    # a run made with the clean synthetic human is not the crowd's, and the bench says so
    (tmp_path / "pusher-adversarial30-model-random-s0" / "summary.json").write_text(json.dumps(
        {**summary(0, 0.09, 1.0, 15_000), "success_threshold": 0.03, "config": bench_config()}))
    with pytest.raises(KeptRunMismatch) as caught:
        run_robot_bench(envs=["pusher"], seeds=[0], max_minutes=60, jobs=1, out=tmp_path, kept=tmp_path / "kept",
                        benchmarks_file=benchmarks, console=console, reuse=True, crowd="adversarial30",
                        variant="model-random")
    assert "annotators: 0 (bench: 20)" in str(caught.value)


@pytest.mark.parametrize(("crowd", "variant", "message"), [
    ("nope", "model-random", "unknown crowd condition 'nope'"),
    ("adversarial30", "x", "unknown variant 'x'"),
    ("sigma1", "model-random", "use --variant plain-random"),
    ("mistake0.2", "model-floor-random", "use --variant plain-floor-random"),
    (None, "plain-random", "--variant plain-random needs --crowd"),
])
def test_labels_the_bench_cannot_run_are_refused_with_what_to_do(crowd, variant, message):
    from huge.bench.robots import UnknownLabels, check_labels, default_variant

    with pytest.raises(UnknownLabels, match=message):
        check_labels(crowd, variant)
    assert default_variant("sigma1") == "plain-random" and default_variant("careless40") == "model-random"


def test_the_floor_variants_train_with_the_slip_floor_and_the_others_without():
    from huge.bench.labels import SLIP_FLOOR, VARIANTS, run_config
    from trainer.config import TrainConfig

    assert run_config("mistake0.2", "plain-floor-random") == {
        "mistake_prob": 0.2, "reliability_model": False, "query_selection": "random", "selector_flip_floor": SLIP_FLOOR}
    assert run_config("adversarial30", "model-floor-random")["selector_flip_floor"] == SLIP_FLOOR
    default = TrainConfig.for_env("pusher").selector_flip_floor
    assert default == 0.0  # the kept runs of every other variant were made without it
    assert all(TrainConfig.for_env("pusher", **config).selector_flip_floor == default
               for name, config in VARIANTS.items() if "floor" not in name)
