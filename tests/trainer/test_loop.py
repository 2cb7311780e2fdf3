import json

import numpy as np
import pytest
import torch

from tests.utils.factories import tiny_config
from trainer.loop import HuGE


def weights(run):
    return torch.cat([p.detach().flatten() for p in run.policy.net.parameters()]
                     + [p.detach().flatten() for p in run.goal_selector.net.parameters()])


def counting(env):
    """The env, its class swapped for a subclass that counts its env.step calls (in ``env.steps``)."""
    base = type(env)

    def step(self, action):
        self.steps += 1
        return base.step(self, action)

    env.__class__ = type(f"Counting{base.__name__}", (base,), {"step": step})
    env.steps = 0
    return env


def test_counts_every_env_step_trimmed_ones_too_and_writes_the_summary(tmp_path, monkeypatch):
    import trainer.loop

    made = []
    real_make_env = trainer.loop.make_env
    monkeypatch.setattr(trainer.loop, "make_env", lambda *a, **k: made.append(counting(real_make_env(*a, **k)))
                        or made[-1])
    # (sampled ways to the breadcrumb, which run into walls and get trimmed; greedy ones seldom do)
    run = HuGE(tiny_config(max_env_steps=500, return_greedy_prob=0.0), tmp_path)
    summary = run.train()
    lengths = run.buffer.lengths[: run.buffer.size]
    # every call to env.step counts: exploration's (stuck steps trimmed from the stored trajectories
    # included) in env_steps, evaluation's in eval_env_steps
    assert summary["env_steps"] + summary["eval_env_steps"] == made[0].steps
    assert summary["env_steps"] > int(lengths.sum())  # some episodes got stuck: their trimmed steps still count
    assert summary["env_steps"] >= 500
    assert summary["paper_env_steps"] == summary["episodes"] * run.horizon > summary["env_steps"]
    assert summary["stopped_by"] == "max_env_steps"
    saved = json.loads((tmp_path / "summary.json").read_text())
    for key in ("success_rate", "final_distance", "env_steps", "env_steps_to_success", "labels_used",
                "wall_seconds", "mode", "env", "seed", "last_evaluations", "after_first_pass", "paper_env_steps"):
        assert key in saved
    assert saved["labels_used"] > 0
    assert saved["config"] == json.loads(json.dumps(run.cfg.to_dict()))  # what --reuse checks a run against
    for name in ("metrics.csv", "curves.png", "heatmap.png", "checkpoint.pt"):
        assert (tmp_path / name).exists(), name
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert "eval/success_rate" in header and "time/env_steps" in header and "labels/used" in header


def test_resume_gives_the_same_result_as_an_uninterrupted_run(tmp_path):
    straight = HuGE(tiny_config(max_env_steps=1200), tmp_path / "straight")
    expected = straight.train()

    first = HuGE(tiny_config(max_env_steps=600), tmp_path / "resumed")
    first.train()
    resumed = HuGE(tiny_config(max_env_steps=1200), tmp_path / "resumed")
    resumed.load_checkpoint()
    got = resumed.train()

    for key in ("env_steps", "episodes", "labels_used", "success_rate", "final_distance"):
        assert got[key] == expected[key], key
    assert torch.equal(weights(straight), weights(resumed))
    np.testing.assert_array_equal(straight.buffer.states[: straight.buffer.size],
                                  resumed.buffer.states[: resumed.buffer.size])
    assert len(resumed.history) == len(straight.history)


@pytest.mark.parametrize("mode", ["oracle", "uniform", "gcsl"])
def test_baseline_modes_run_without_labels(tmp_path, mode):
    summary = HuGE(tiny_config(mode=mode, max_env_steps=300), tmp_path).train()
    assert summary["mode"] == mode and summary["labels_used"] == 0


def test_stop_on_success_needs_a_streak(tmp_path):
    run = HuGE(tiny_config(max_env_steps=100_000, stop_on_success=True, success_rate_target=0.0), tmp_path)
    run.env.success_threshold = 1e9  # every evaluation passes (rate and distance)
    summary = run.train()
    # target 0 passes every evaluation: stops after `success_patience` evaluations
    assert summary["episodes"] == run.cfg.eval_every * run.cfg.success_patience
    assert summary["env_steps_to_success"] is not None


def test_nav2d_trains_on_a_custom_map(tmp_path):
    from tests.utils.factories import TINY_MAP

    summary = HuGE(tiny_config(env="nav2d", layout=TINY_MAP, max_env_steps=300), tmp_path).train()
    assert summary["env"] == "nav2d" and summary["env_steps"] >= 300


@pytest.mark.parametrize("env", ["block_stacking", "pusher"])
def test_robot_envs_train_and_resume(tmp_path, env):
    """The loop runs on a continuous-action env (the block tasks) and a MuJoCo one, with labels,
    and a resumed run ends where an uninterrupted one does."""
    cfg = dict(env=env, max_env_steps=240 if env == "block_stacking" else 400, eval_every=10, checkpoint_every=10)
    straight = HuGE(tiny_config(**cfg), tmp_path / "straight")
    expected = straight.train()
    assert expected["labels_used"] > 0 and expected["env_steps"] >= cfg["max_env_steps"]
    if env == "block_stacking":
        assert straight.buffer.actions.dtype == np.float32 and straight.buffer.actions.shape[2:] == (2,)
    first = HuGE(tiny_config(**{**cfg, "max_env_steps": cfg["max_env_steps"] // 2}), tmp_path / "resumed")
    first.train()
    resumed = HuGE(tiny_config(**cfg), tmp_path / "resumed")
    resumed.load_checkpoint()
    got = resumed.train()
    for key in ("env_steps", "episodes", "labels_used", "final_distance"):
        assert got[key] == expected[key], key
    assert torch.equal(weights(straight), weights(resumed))


def test_a_wall_clock_budget_stops_the_run(tmp_path):
    summary = HuGE(tiny_config(max_env_steps=10_000_000, max_minutes=0.02), tmp_path).train()
    assert 0 < summary["env_steps"] < 10_000_000
    assert summary["max_minutes"] == 0.02 and (tmp_path / "summary.json").exists()


def test_a_budget_in_the_references_steps_ends_the_run_after_as_many_episodes(tmp_path):
    run = HuGE(tiny_config(max_env_steps=10_000_000, max_paper_env_steps=1_000), tmp_path)
    summary = run.train()
    assert summary["stopped_by"] == "max_paper_env_steps"
    assert summary["episodes"] == -(-1_000 // run.horizon)  # rounds are single episodes here
    assert summary["paper_env_steps"] == summary["episodes"] * run.horizon


def test_the_protocol_figures_are_the_last_five_evaluations_and_the_passes_after_the_first():
    from trainer.evaluate import protocol_figures

    rates = [0.0, 0.5, 1.0, 0.0, 1.0, 1.0, 0.8, 1.0]
    history = [{"time/env_steps": 100 * i, "eval/success_rate": r, "eval/reported_distance": 1.0 - r}
               for i, r in enumerate(rates)]
    got = protocol_figures(history, episodes_each=10, target=0.9)
    assert got["last_evaluations"] == {"evaluations": 5, "episodes_each": 10,
                                       "final_distance": pytest.approx(np.mean([1.0, 0.0, 0.0, 0.2, 0.0])),
                                       "success_rate": pytest.approx(np.mean([0.0, 1.0, 1.0, 0.8, 1.0]))}
    assert got["after_first_pass"] == {"first_pass_env_steps": 200, "later_evaluations": 5, "passed": 3,
                                       "share": pytest.approx(0.6)}
    never = protocol_figures(history[:2], episodes_each=10, target=0.9)["after_first_pass"]
    assert never["first_pass_env_steps"] is None and never["share"] is None


def test_the_pusher_reports_the_papers_distance_with_its_reach_floor(tmp_path):
    summary = HuGE(tiny_config(env="pusher", max_env_steps=200, eval_every=1), tmp_path).train()
    assert summary["reported_distance_offset"] == 0.05
    assert summary["final_distance"] == pytest.approx(summary["shaped_final_distance"] + 0.05)
    assert summary["last_evaluations"]["final_distance"] >= 0.05  # the paper's distance is never below its floor


def test_policy_rate_decays_linearly_over_the_budget(tmp_path):
    run = HuGE(tiny_config(max_env_steps=1000, policy_lr=4e-4, policy_lr_final=1e-4), tmp_path / "decay")
    rates = []
    for steps in (0, 500, 1000, 2000):
        run.counters.env_steps = steps
        rates.append(run._policy_lr())
    assert rates == pytest.approx([4e-4, 2.5e-4, 1e-4, 1e-4])
    run.counters.env_steps = 0
    summary = run.train()
    # the last round of updates ran just before the budget was spent: close to the final rate
    assert run.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4, abs=3e-5)
    assert summary["env_steps"] >= 1000
    fixed = HuGE(tiny_config(max_env_steps=1000, policy_lr=4e-4, policy_lr_final=1e-4, policy_lr_decay_steps=4000),
                 tmp_path / "fixed")
    fixed.counters.env_steps = 1000
    assert fixed._policy_lr() == pytest.approx(3.25e-4)
    late = HuGE(tiny_config(max_env_steps=1000, policy_lr=4e-4, policy_lr_final=1e-4, policy_lr_decay_start=600),
                tmp_path / "late")
    late_rates = []
    for steps in (0, 600, 800, 1000, 1500):
        late.counters.env_steps = steps
        late_rates.append(late._policy_lr())
    assert late_rates == pytest.approx([4e-4, 4e-4, 2.5e-4, 1e-4, 1e-4])
    constant = HuGE(tiny_config(max_env_steps=300, policy_lr=4e-4), tmp_path / "constant")
    constant.train()
    assert constant.policy.optimizer.param_groups[0]["lr"] == pytest.approx(4e-4)
