"""The robot benchmark's table (paper figures beside ours, targets judged per seed) and its curves' colours."""

import json
from io import StringIO

import pytest
from rich.console import Console

from huge.bench.common import KeptRunMismatch
from huge.bench.robots import PAPER_BUDGET, robot_row, run_robot_bench
from trainer.config import TrainConfig
from trainer.plots import line_groups


def summary(seed, distance, success, steps_to_success):
    return {"seed": seed, "final_distance": distance, "success_rate": success, "solved": success >= 0.9,
            "env_steps": 20_000,
            "env_steps_to_success": steps_to_success, "labels_used": 9000, "wall_seconds": 1500.0,
            "time_breakdown_seconds": {"policy_update": 700.0, "rollout": 50.0}}


def test_table_puts_the_paper_beside_each_seed_and_judges_the_targets():
    rows = {"block_stacking": robot_row("block_stacking", [summary(0, 0.0, 1.0, 14_000), summary(1, 0.2, 0.0, None)]),
            "kitchen": robot_row("kitchen", [summary(0, 4.5, 0.0, None)])}
    assert "0 (2,500,000)" in rows["block_stacking"] and "(0.000 / 0.200)" in rows["block_stacking"]
    assert "0.100 +- 0.100" in rows["block_stacking"] and "| 1/2 |" in rows["block_stacking"]
    assert "<= 0.05: missed" in rows["block_stacking"]  # one seed over the target is a miss
    assert "(14,000 / -)" in rows["block_stacking"]  # a seed never successful keeps its place
    assert "0.67 (10,000,000)" in rows["kitchen"] and "record how far 1 h gets" in rows["kitchen"]


def test_the_seeds_of_one_mode_get_a_colour_each_and_modes_share_one_when_compared():
    seeds = line_groups(["huge s0", "huge s1", "huge s2"])
    assert len({colour for _, colour in seeds.values()}) == 3
    modes = line_groups(["huge s0", "huge s1", "gcsl s0", "gcsl s1"])
    assert modes["huge s0"] == modes["huge s1"] == ("huge", "C0")
    assert modes["gcsl s0"] == modes["gcsl s1"] == ("gcsl", "C1")


def bench_config(**changes):
    cfg = TrainConfig.for_env("pusher", mode="huge", feedback="oracle", seed=0, max_env_steps=PAPER_BUDGET["pusher"],
                              max_minutes=60, stop_on_success=True, **changes)
    return json.loads(json.dumps(cfg.to_dict()))


def test_reuse_refuses_a_run_trained_under_another_configuration(tmp_path):
    benchmarks = tmp_path / "BENCHMARKS.md"
    benchmarks.write_text("# Benchmarks\n")
    run_dir = tmp_path / "pusher-s0"
    run_dir.mkdir()
    record = {**summary(0, 0.02, 1.0, 15_000), "success_threshold": 0.03}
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
    assert "| pusher | 0.11 (1,000,000) | 0.020 +- 0.000 (0.020) |" in benchmarks.read_text()
    assert (tmp_path / "kept" / "pusher" / "s0" / "summary.json").exists()  # the table's run is kept
    assert (tmp_path / "kept" / "pusher" / "s0" / "metrics.csv").exists()
