"""``huge bench robots``: HuGE with synthetic (oracle) labels on the robot tasks, beside the paper's table.

Each task's runs are kept under docs/benchmarks/runs/<task>/; the page's robot table is rebuilt from them.
With ``crowd`` (a condition of ``huge bench labels``: noise, mistakes, a crowd with adversarial or careless
annotators) and ``variant`` (with or without the reliability model, random or disagreement selection),
the same protocol under those labels (issue 21): kept under <task>-<crowd>-<variant>/, in the page's
``robots:crowd`` table beside the task's clean runs."""

from __future__ import annotations

import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np

from huge.bench.common import (
    keep_runs,
    machine_description,
    median,
    number,
    page_holding,
    picture,
    read_kept_runs,
    read_record,
    update_section,
)
from huge.bench.labels import CONDITIONS, VARIANTS, rankings, run_config, runs_on_its_own
from huge.bench.training import TrainingRun, acting_note, check_config, train_all
from trainer.config import TrainConfig
from trainer.metrics import read_metrics
from trainer.plots import plot_curves

# final distance to goal of HuGE in the paper (mean over 4 seeds) and its budget per task, in env
# steps as the reference counts them (max_path_length per episode: summary.json's paper_env_steps)
PAPER_HUGE = {"pusher": 0.11, "kitchen": 0.67, "block_stacking": 0.0, "bandu": 0.36}
PAPER_BUDGET = {"pusher": 1_000_000, "kitchen": 10_000_000, "block_stacking": 2_500_000, "bandu": 2_500_000}
TARGET = {"pusher": (0.11, 4), "kitchen": (0.67, 3), "block_stacking": (0.05, 4), "bandu": (0.36, 4)}
"""Issue 22: (the mean final distance over the seeds, at most; the fewest seeds that count)."""
PROTOCOL = 2
"""The robot table's protocol (BENCHMARKS.md): the paper's units, a fixed budget (the paper's, as
the reference counts steps, or the wall-clock cap, whichever ends first), no early stop, the final
distance as the mean over the last 5 evaluations. Kept runs of another protocol wait for a rerun."""


CROWD_SEEDS = 3
"""Issue 21: a crowd's cell on a robot task counts with this many seeds."""


def labels_of(crowd: str | None, variant: str | None) -> dict:
    """The TrainConfig fields of a crowd condition and variant (none: the headline's synthetic human)."""
    return run_config(crowd, variant) if crowd is not None and variant is not None else {}


def folder_name(env: str, crowd: str | None = None, variant: str | None = None) -> str:
    """Where a task's runs are kept: <task>/, or <task>-<crowd>-<variant>/ under a crowd's labels."""
    return env if crowd is None else f"{env}-{crowd}-{variant}"


class UnknownLabels(ValueError):
    """A crowd condition or variant that ``huge bench labels`` does not define, or a pair of them that
    would only repeat another cell."""


def default_variant(crowd: str) -> str:
    """The reliability model with random selection for a crowd of annotators; plain for one synthetic human."""
    return "model-random" if crowd not in CONDITIONS or runs_on_its_own(crowd, "model-random") else "plain-random"


def check_labels(crowd: str | None, variant: str | None) -> None:
    if crowd is None:
        if variant is not None:
            raise UnknownLabels(f"--variant {variant} needs --crowd: without it the runs are the robot table's "
                                "(one clean synthetic human, plain-random)")
        return
    if crowd not in CONDITIONS:
        raise UnknownLabels(f"unknown crowd condition {crowd!r}; expected one of: {', '.join(CONDITIONS)}")
    if variant not in VARIANTS:
        raise UnknownLabels(f"unknown variant {variant!r}; expected one of: {', '.join(VARIANTS)}")
    if not runs_on_its_own(crowd, variant):
        raise UnknownLabels(f"{crowd} is one synthetic human, so the reliability model has no annotators to tell "
                            f"apart and {variant} would repeat the plain variant's runs: use "
                            f"--variant {variant.replace('model-', 'plain-', 1)}")


def expected_config(env: str, seed: int, *, max_minutes: float, workers: int, labels: dict | None = None) -> TrainConfig:
    """The configuration ``huge train`` builds for one run of this bench's command (``labels``: a
    crowd's fields, ``labels_of``)."""
    return TrainConfig.for_env(env, mode="huge", feedback="oracle", seed=seed, max_env_steps=PAPER_BUDGET[env],
                               max_paper_env_steps=PAPER_BUDGET[env], max_minutes=max_minutes, stop_on_success=False,
                               rollout_workers=workers, **(labels or {}))


def run_robot_bench(*, envs: list[str], seeds: list[int], max_minutes: float, jobs: int, out: Path, kept: Path,
                    benchmarks_file: Path, console, reuse: bool = False, workers: int = 0,
                    ray_address: str | None = None, crowd: str | None = None, variant: str | None = None) -> None:
    check_labels(crowd, variant)
    labels = labels_of(crowd, variant)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for env in envs:
        for seed in seeds:
            run_dir = out / f"{folder_name(env, crowd, variant)}-s{seed}"
            cmd = [sys.executable, "-m", "huge.cli", "train", "--env", env, "--mode", "huge", "--feedback", "oracle",
                   "--seed", str(seed), "--max-env-steps", str(PAPER_BUDGET[env]), "--max-minutes", str(max_minutes),
                   "--set", f"max_paper_env_steps={PAPER_BUDGET[env]}", "--no-stop-on-success", "--out", str(run_dir),
                   "--quiet", *(["--workers", str(workers)] if workers else [])]
            for key, value in labels.items():
                cmd += ["--set", f"{key}={json.dumps(value)}"]
            runs.append(TrainingRun(f"{folder_name(env, crowd, variant)} seed {seed}", run_dir, cmd,
                                    expected_config(env, seed, max_minutes=max_minutes, workers=workers, labels=labels)))
    console.print(f"bench robots: {len(runs)} runs ({', '.join(envs)} x seeds {seeds}"
                  + (f", labels {crowd} {variant}" if crowd else "") + f"), {jobs} at a time, "
                  f"{max_minutes:g} min each at most")
    summaries, elapsed = train_all(runs, jobs=jobs, reuse=reuse, console=console, ray_address=ray_address)
    for env in envs:
        name = folder_name(env, crowd, variant)
        done = {run.run_dir.name.removeprefix(f"{name}-"): run.run_dir for run, s in zip(runs, summaries, strict=True)
                if s and run.run_dir.name.startswith(f"{name}-s")}
        if not done:
            continue
        command = (f"huge bench robots --envs {env} --seeds {','.join(str(s) for s in seeds)} "
                   f"--max-minutes {max_minutes:g} --jobs {jobs}" + (f" --workers {workers}" if workers else "")
                   + (f" --crowd {crowd} --variant {variant}" if crowd else ""))
        keep_runs(kept / name, done, {"bench": "robots", "command": command, "env": env, "seeds": seeds,
                                      "max_minutes": max_minutes, "workers": workers, "jobs": jobs,
                                      "protocol": PROTOCOL, **({"crowd": crowd, "variant": variant} if crowd else {}),
                                      "date": dt.date.today().isoformat(), "machine": machine_description(),
                                      "elapsed_s": round(elapsed)})
        draw(kept / name, kept.parent / f"{name}-curves.png")
    key = "robots:crowd" if crowd else "robots"
    page = page_holding(benchmarks_file, key)  # (the section's links are relative to its page)
    section = robots_crowd_table(kept, page=page) if crowd else robots_table(kept, page=page)
    update_section(page, key, section)
    console.print(section)


def draw(folder: Path, png: Path) -> None:
    """The curves of every kept seed of one robot task (under one kind of labels), one colour per seed."""
    runs = read_kept_runs(folder)
    curves = {f"huge s{s['seed']}": read_metrics(folder / name / "metrics.csv") for name, s in runs.items()
              if (folder / name / "metrics.csv").exists()}
    record = read_record(folder) or {}
    title = (f"{record['env']}: HuGE, {record['crowd']}, {record['variant']}" if record.get("crowd") else
             f"{folder.name} (HuGE, oracle labels)")
    if curves:
        plot_curves(curves, png, title=title,
                    threshold=next(iter(runs.values()))["success_threshold"])


def _cell(values, fmt="{:,.0f}"):
    """Per-seed values joined by " / "; a seed without one (never successful) keeps its place as "-"."""
    if all(v is None for v in values):
        return "-"
    return " / ".join("-" if v is None else fmt.format(v) for v in values)


HEADER = ["| task | paper HuGE (budget, paper env steps) | ours: final distance, mean of the last 5 evaluations "
          "(per seed) | evaluations passing after the first pass (per seed) | env steps, real / paper, median "
          "| labels, median | wall-clock min, median | ended by | target |",
          "|---|---|---|---|---|---|---|---|---|"]


def _figures(env: str, runs: list[dict], fewest: int) -> list[str]:
    """A row's cells after its names: each seed's figures under the protocol, and the verdict."""
    dist = np.array([r["last_evaluations"]["final_distance"] for r in runs])
    steady = [r["after_first_pass"] for r in runs]
    limit = TARGET[env][0]
    # (with fewer seeds than the target counts, the seeds still to come could tip the mean either way)
    verdict = (f"mean <= {limit:g} over >= {fewest} seeds: "
               + (f"too few seeds ({len(runs)})" if len(runs) < fewest else "met" if dist.mean() <= limit else "missed"))
    ended = sorted({r.get("stopped_by") or "-" for r in runs})
    return [f"{dist.mean():.3f} +- {dist.std():.3f} ({_cell(list(dist), '{:.3f}')})",
            _cell([a["share"] for a in steady], "{:.0%}"),
            f"{number(median(r['env_steps'] for r in runs))} / {number(median(r['paper_env_steps'] for r in runs))}",
            number(median(r["labels_used"] for r in runs)),
            number(median(r["wall_seconds"] / 60 for r in runs), 1), ", ".join(ended), verdict]


def robot_row(env: str, runs: list[dict]) -> str:
    """One task's row: the paper beside our seeds, each seed's figures under the protocol."""
    paper = f"{PAPER_HUGE[env]:g} ({PAPER_BUDGET[env]:,})"
    if not runs:
        return f"| {env} | {paper} | no runs under this protocol yet | - | - | - | - | - | waits for its runs |"
    return "| " + " | ".join([env, paper, *_figures(env, runs, TARGET[env][1])]) + " |"


def _ranking(runs: list[dict]) -> str:
    """The reliability estimates against the true profiles: the median over seeds of the Spearman
    correlation and of the share of careless annotators among as many lowest estimates."""
    spearman, bottom = rankings(runs)
    if not bottom:
        return "-"
    return f"{number(median(spearman), 2)} ({_cell(spearman, '{:.2f}')}), {number(median(bottom), 2)}"


def crowd_row(env: str, labels: str, runs: list[dict]) -> str:
    """One task's row under one kind of labels."""
    cells = _figures(env, runs, CROWD_SEEDS)
    return "| " + " | ".join([env, labels, *cells[:2], _ranking(runs), *cells[2:]]) + " |"


def _protocol_runs(kept: Path, name: str, notes: list[str], page: Path) -> list[dict]:
    """The runs kept under ``kept/name`` (each checked against the bench's command) and the table's
    note on them; none when the folder holds no runs or runs of an older protocol (a note says so)."""
    folder = kept / name
    record = read_record(folder)
    if record is None:
        return []
    if record.get("protocol") != PROTOCOL:
        notes.append(f"- {name}: the kept runs (`{record['command']}`, {record['date']}) predate this protocol; "
                     "the row waits for a rerun")
        return []
    labels = labels_of(record.get("crowd"), record.get("variant"))
    unchecked = record.get("unchecked", {})  # run -> why it cannot be checked; the table says so
    runs = []
    for run, s in read_kept_runs(folder).items():
        if not (run in unchecked and s.get("config") is None):
            check_config(folder / run, s.get("config"), expected_config(
                record["env"], s["seed"], max_minutes=record["max_minutes"], workers=record["workers"], labels=labels))
        runs.append(s)
    notes.append(f"- {name}: `{record['command']}` ({record['date']}; {record['machine']}; "
                 f"{record['jobs']} runs side by side){'. ' + record['note'] if record.get('note') else ''}; "
                 f"[curves]({picture(page, kept, f'{name}-curves.png')})"
                 + ("." + note if (note := acting_note(runs)) else ""))
    if unchecked:
        notes.append(f"- {name}: configuration not checked for {', '.join(sorted(unchecked))} "
                     f"({'; '.join(sorted(set(unchecked.values())))})")
    return runs


def _protocol_text(episodes: dict[str, int]) -> str:
    return ("Protocol: the paper's distance for each task; a fixed budget for every seed (the paper's, "
            "counted as the reference counts env steps, or the wall-clock cap, whichever ends first), no early "
            "stop; the final distance is the mean over the last 5 evaluations ("
            + (", ".join(f"{e} {n} episodes each" for e, n in episodes.items()) or "episodes per evaluation as "
               "each task's defaults give") + "). An evaluation "
            "episode ends at the horizon or when the agent's stop rule fires (within the success threshold of "
            "the goal), and its distance is taken then. A seed without a passing evaluation shows \"-\" for "
            "the passing share.")


def robots_table(kept: Path, *, page: Path) -> str:
    """The page's robot table, from the runs kept under ``kept/<task>/`` alone."""
    rows, notes, episodes = [], [], {}
    for env in PAPER_HUGE:
        runs = _protocol_runs(kept, env, notes, page)
        rows.append(robot_row(env, runs))
        if runs:
            episodes[env] = runs[0]["last_evaluations"]["episodes_each"]
    return "\n".join(["### robots: HuGE with synthetic (oracle) labels, beside the paper", "", _protocol_text(episodes), "",
                      *HEADER, *rows, "", *notes]) + "\n"


CROWD_HEADER = ["| task | labels: condition, variant | final distance, mean of the last 5 evaluations (per seed) "
                "| evaluations passing after the first pass (per seed) | ranking: Spearman (per seed), careless at "
                "bottom (medians) | env steps, real / paper, median | labels, median | wall-clock min, median "
                "| ended by | target |",
                "|---|---|---|---|---|---|---|---|---|---|"]


def crowd_cells(kept: Path, env: str) -> list[tuple[str, str]]:
    """The (crowd, variant) pairs with runs kept for ``env`` under ``kept``, in the labels bench's order."""
    return [(crowd, variant) for crowd in CONDITIONS for variant in VARIANTS
            if (kept / folder_name(env, crowd, variant) / "bench.json").exists()]


def robots_crowd_table(kept: Path, *, page: Path) -> str:
    """The robot tasks under uneven labels (issue 21), each beside its clean runs (the robot table's),
    from the runs kept under ``kept/<task>-<crowd>-<variant>/`` alone."""
    rows, notes, episodes = [], [], {}
    for env in PAPER_HUGE:
        cells = crowd_cells(kept, env)
        if not cells:
            continue
        clean = _protocol_runs(kept, env, notes, page)
        if clean:
            rows.append(crowd_row(env, "clean, plain-random (the robot table's runs)", clean))
        for crowd, variant in cells:
            runs = _protocol_runs(kept, folder_name(env, crowd, variant), notes, page)
            if runs:
                rows.append(crowd_row(env, f"{crowd}, {variant}", runs))
                episodes[env] = runs[0]["last_evaluations"]["episodes_each"]
    if not rows:
        return "### robots under uneven labels\n\nNo kept runs.\n"
    crowds = ", ".join(f"{name}: {', '.join(f'{k}={v}' for k, v in fields.items())}"
                       for name, fields in CONDITIONS.items() if fields)
    return "\n".join(["### robots under uneven labels: HuGE with synthetic crowds, beside the clean runs", "",
                      _protocol_text(episodes) + f" The conditions are those of `huge bench labels` ({crowds}); "
                      f"a cell counts with {CROWD_SEEDS} seeds. Ranking: the Spearman correlation of the "
                      "reliability estimates with the true profiles, and the share of non-oracle annotators among "
                      "as many lowest estimates.", "",
                      *CROWD_HEADER, *rows, "", *notes]) + "\n"
