"""``huge bench labels``: HuGE under uneven labels (issue 21). Conditions (a clean synthetic human,
noise, mistakes, crowds with adversarial or careless annotators) x variants (with and without the
reliability model, random or disagreement query selection) x seeds, each run until success; the
runs are kept under docs/benchmarks/runs/labels-<env>/ and the page's table is rebuilt from them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from huge.bench.common import (
    median,
    number,
    read_kept_runs,
    read_record,
    record_note,
    update_section,
)
from huge.bench.training import TrainingRun, acting_note, check_config, train_and_keep
from trainer.config import TrainConfig

CONDITIONS: dict[str, dict] = {
    "clean": {},
    "sigma0.5": {"noise_std": 0.5},
    "sigma1": {"noise_std": 1.0},
    "mistake0.2": {"mistake_prob": 0.2},
    "adversarial30": {"annotators": 20, "crowd_mix": "oracle:0.7,adversarial:0.3"},
    "careless40": {"annotators": 20, "crowd_mix": "oracle:0.6,lazy:0.2,random:0.2"},
}
"""What the labels are like. A condition without a crowd is one synthetic human."""
SLIP_FLOOR = 0.1
"""The floor variants' selector_flip_floor (trainer/goal_selector.py)."""
VARIANTS: dict[str, dict] = {
    "plain-random": {"reliability_model": False, "query_selection": "random"},
    "model-random": {"reliability_model": True, "query_selection": "random"},
    "plain-disagreement": {"reliability_model": False, "query_selection": "disagreement"},
    "model-disagreement": {"reliability_model": True, "query_selection": "disagreement"},
    "plain-floor-random": {"reliability_model": False, "query_selection": "random", "selector_flip_floor": SLIP_FLOOR},
    "model-floor-random": {"reliability_model": True, "query_selection": "random", "selector_flip_floor": SLIP_FLOOR},
    "bound-random": {"reliability_model": True, "reliability_given": True, "query_selection": "random"},
}
"""How the trainer takes them: with the reliability model or not (plain: Bradley-Terry alone), random
or disagreement query selection, and with the floor variants a goal selector that takes a tenth of
all answers for slips. The bound is the reliability model given the crowd's true profiles instead
of fitting them (``reliability_given``): what a model that knew who is who would save."""


def runs_on_its_own(condition: str, variant: str) -> bool:
    """False for the model's variants of a condition without a crowd: one annotator is the crowd's
    typical annotator, its flip relative to itself is 0, and the model is plain Bradley-Terry, so
    those runs would be the plain variant's again (the table says so instead)."""
    return not (VARIANTS[variant]["reliability_model"] and not CONDITIONS[condition].get("annotators"))


def plain_twin(variant: str) -> str:
    """The variant with the same query selection and no reliability model."""
    return variant.replace("model-", "plain-", 1).replace("bound-", "plain-", 1)


def baseline_variant(variant: str) -> str:
    """The clean condition's cell that a variant's "x clean" is against."""
    return variant if runs_on_its_own("clean", variant) else plain_twin(variant)


def run_config(condition: str, variant: str) -> dict:
    """The TrainConfig fields of one cell of the table."""
    return {**CONDITIONS[condition], **VARIANTS[variant]}


def expected_config(record: dict, condition: str, variant: str, seed: int) -> TrainConfig:
    return TrainConfig.for_env(record["env"], mode="huge", feedback="oracle", seed=seed,
                               max_env_steps=record["max_env_steps"], stop_on_success=True,
                               **run_config(condition, variant), **record["overrides"])


def run_labels_bench(*, env: str, conditions: list[str], variants: list[str], seeds: list[int], max_env_steps: int,
                     jobs: int, out: Path, kept: Path, benchmarks_file: Path, overrides: dict, console,
                     reuse: bool = False, ray_address: str | None = None, table: str | None = None) -> None:
    """``table`` names the kept folder (labels-NAME) and the page's section (labels:NAME): a second
    table of the same env (default: the env's name)."""
    name = table or env
    folder = f"labels-{name}"
    command = (f"huge bench labels --env {env} --conditions {','.join(conditions)} --variants {','.join(variants)} "
               f"--seeds {','.join(map(str, seeds))} --max-env-steps {max_env_steps} --jobs {jobs}"
               + (f" --table {name}" if name != env else "")
               + "".join(f" --set {k}={json.dumps(v)}" for k, v in overrides.items()))
    record = {"bench": "labels", "command": command, "env": env, "conditions": conditions, "variants": variants,
              "seeds": seeds, "max_env_steps": max_env_steps, "overrides": overrides, "jobs": jobs}
    runs = []
    for condition in conditions:
        for variant in (v for v in variants if runs_on_its_own(condition, v)):
            for seed in seeds:
                run_dir = out / folder / f"{condition}-{variant}-s{seed}"
                cmd = [sys.executable, "-m", "huge.cli", "train", "--env", env, "--mode", "huge", "--seed", str(seed),
                       "--max-env-steps", str(max_env_steps), "--stop-on-success", "--out", str(run_dir), "--quiet"]
                for key, value in {**run_config(condition, variant), **overrides}.items():
                    cmd += ["--set", f"{key}={json.dumps(value)}"]
                runs.append(TrainingRun(f"{condition} {variant} seed {seed}", run_dir, cmd,
                                        expected_config(record, condition, variant, seed)))
    console.print(f"bench labels: {len(runs)} runs ({len(conditions)} conditions x {len(variants)} variants x "
                  f"seeds {seeds}, less the model's variants of one synthetic human, which are the plain ones), "
                  f"{jobs} at a time, budget {max_env_steps:,} env steps")
    train_and_keep(runs, kept / folder, record, jobs=jobs, reuse=reuse, console=console, ray_address=ray_address)
    section = labels_table(kept / folder)
    update_section(benchmarks_file, f"labels:{name}", section)
    console.print(section)


def rankings(runs: list[dict]) -> tuple[list[float], list[float]]:
    """The runs' reliability rankings against the true profiles: each run's Spearman correlation and
    share of careless annotators among as many lowest estimates (runs without a ranking left out)."""
    ranks = [r["reliability_ranking"] for r in runs if r.get("reliability_ranking")]
    return ([k["spearman"] for k in ranks if k.get("spearman") is not None],
            [k["careless_at_bottom"] for k in ranks if k.get("careless_at_bottom") is not None])


def labels_table(folder: Path) -> str:
    """The page's section, from the kept runs alone: per condition and variant, how many seeds got
    to success and what it took, beside the clean condition's figure of the same variant."""
    record = read_record(folder)
    if record is None:
        return f"### labels: {folder.name}\n\nNo kept runs in `{folder}`.\n"
    cells: dict[tuple[str, str], list[dict]] = {}
    for name, s in read_kept_runs(folder).items():
        condition, variant = name.rsplit("-s", 1)[0].split("-", 1)
        check_config(folder / name, s.get("config"), expected_config(record, condition, variant, s["seed"]))
        cells.setdefault((condition, variant), []).append(s)

    def to_success(runs: list[dict], key: str) -> float | None:
        return median(r[key] for r in runs if r["env_steps_to_success"] is not None)

    lines = [f"### labels: {record['env']}, HuGE under uneven labels", "",
             f"`{record['command']}` ({record['date']}; {record['machine']}; {record['jobs']} runs side by side; about "
             f"{record['elapsed_s']} s in all). Each run stops on success (budget {record['max_env_steps']:,} env "
             "steps); medians over the seeds that got there; x clean: against the clean condition's median in the "
             "same variant (the plain one's where the model's clean cell is plain's); ranking: the Spearman "
             "correlation of the reliability estimates with the true profiles (median over seeds) and the share of non-oracle annotators among as many lowest estimates."
             + record_note(record) + acting_note([r for runs in cells.values() for r in runs]), "",
             "| condition | variant | reached success >= 0.9 | labels to success (x clean) "
             "| env steps to success (x clean) | ranking: Spearman, careless at bottom |",
             "|---|---|---|---|---|---|"]
    for condition in record["conditions"]:
        for variant in record["variants"]:
            if not runs_on_its_own(condition, variant):
                same = plain_twin(variant)
                lines.append(f"| {condition} | {variant} | = {same} (one annotator: the model is plain Bradley-Terry) "
                             f"| = {same} | = {same} | - |")
                continue
            runs = cells.get((condition, variant), [])
            clean = cells.get(("clean", baseline_variant(variant)), [])
            reached = sum(r["env_steps_to_success"] is not None for r in runs)
            labels, steps = to_success(runs, "labels_to_success"), to_success(runs, "env_steps_to_success")
            base_labels, base_steps = to_success(clean, "labels_to_success"), to_success(clean, "env_steps_to_success")
            ratio = lambda a, b: f" ({a / b:.2f}x)" if a is not None and b else ""  # noqa: E731
            spearman, bottom = rankings(runs)
            ranking = f"{number(median(spearman), 2)}, {number(median(bottom), 2)}" if bottom else "-"
            lines.append(f"| {condition} | {variant} | {reached}/{len(runs)} | {number(labels)}{ratio(labels, base_labels)} "
                         f"| {number(steps)}{ratio(steps, base_steps)} | {ranking} |")
    return "\n".join(lines) + "\n"
