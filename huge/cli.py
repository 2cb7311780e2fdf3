"""The ``huge`` command line: train, benchmark and inspect HuGE runs."""

from __future__ import annotations

import json
import os
import re
import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated, NoReturn
from urllib.parse import urlparse

import typer
import yaml
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from envs import ENVS, LayoutError
from envs.task import FORMS, TaskError, is_outside, parse_env_kwargs, signature
from trainer.breadcrumbs import Mode
from trainer.config import TrainConfig

# Commands import the rest of the project inside their bodies: trainer.loop needs torch, which the
# server's Docker image does not have, and the trainer's feedback and queries, the broker, the
# server, the simulated crowd (httpx) and the benches are slow to load for the commands that do not
# use them. (What the options need at import, envs and trainer.config, needs no torch.)

app = typer.Typer(help="HuGE Crowd: teach robots from crowdsourced human comparisons.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
bench_app = typer.Typer(help="Benchmarks that record their figures in BENCHMARKS.md.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
db_app = typer.Typer(help="The SQL schema (Alembic migrations).", no_args_is_help=True)
app.add_typer(db_app, name="db")
console = Console()
err_console = Console(stderr=True)


# The choices of --mode, from their one source; each member is named by its value
# (ModeName.huge == "huge").
def _env_name(value: str | None) -> str | None:
    """--env: a shipped env's name, MODULE:ATTR or gym:ID (constructed, and checked, when used)."""
    if value is not None and value not in ENVS and not is_outside(value):
        fail(f"--env {value!r} is not {FORMS}: one of {', '.join(ENVS)}")
    return value


ENV_HELP = "Environment: a shipped one (huge envs), MODULE:ATTR (your env class or factory) or gym:ID."
ENV_KWARGS_HELP = "Your task's constructor arguments, a JSON object (with MODULE:ATTR or gym:ID)."
EnvKwargs = Annotated[str | None, typer.Option("--env-kwargs", help=ENV_KWARGS_HELP, show_default=False)]
# options the benches share
BenchRayAddress = Annotated[str | None, typer.Option("--ray-address", show_default=False,
                                                     help="Run each seed as a Ray task (one CPU) on the cluster at "
                                                          "HOST:PORT; --jobs caps how many run at once.")]
BenchOverrides = Annotated[list[str] | None, typer.Option("--set", help="TrainConfig override KEY=VALUE for every run.")]
BenchmarksFile = Annotated[Path, typer.Option(help="Markdown file to record the table in.")]
BenchKept = Annotated[Path, typer.Option("--keep", help="Where the table's runs are kept (summary.json, metrics.csv).")]
BenchJobs = Annotated[int, typer.Option(min=1, help="Runs side by side (one torch thread each).")]
BenchReuse = Annotated[bool, typer.Option(help="Take the runs already finished in --out (their configuration "
                                               "checked); train the rest.")]


def _env_kwargs(text: str | None) -> dict:
    try:
        return parse_env_kwargs(text)
    except TaskError as exc:
        fail(str(exc))
ModeName = StrEnum("ModeName", [(mode.value, mode.value) for mode in Mode])  # type: ignore[misc]


def fail(message: str, code: int = 2) -> NoReturn:
    """A user error: one clear line on stderr, a non-zero exit, no traceback."""
    # as text, not markup: a message quoting "pip install -e '.[distributed]'" keeps its brackets
    err_console.print(Text.assemble(("error:", "bold red"), " ", message))
    raise typer.Exit(code)


def _parse_overrides(pairs: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for pair in pairs:
        if "=" not in pair:
            fail(f"--set expects KEY=VALUE (a TrainConfig field), got {pair!r}")
        key, raw = pair.split("=", 1)
        try:
            out[key.strip().replace("-", "_")] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip().replace("-", "_")] = raw
    return out


@app.command()
def train(
    ctx: typer.Context,
    env: Annotated[str | None, typer.Option("--env", "-e", help=ENV_HELP + f" [default: {TrainConfig.env}]",
                                            callback=_env_name, show_default=False)] = None,
    env_kwargs: EnvKwargs = None,
    mode: Annotated[ModeName, typer.Option("--mode", "-m", help="Breadcrumb selection.")] = ModeName(TrainConfig.mode),
    feedback: Annotated[str, typer.Option(help="oracle, replay:FILE (labels JSONL) or crowd.")] = TrainConfig.feedback,
    seed: Annotated[int, typer.Option("--seed", "-s")] = TrainConfig.seed,
    max_env_steps: Annotated[int, typer.Option("--max-env-steps", "--steps", "-n", min=1,
                                               help="Budget of real env steps.")] = TrainConfig.max_env_steps,
    max_minutes: Annotated[float | None, typer.Option("--max-minutes", min=0.0,
                                                      help="Wall-clock budget (minutes of training).")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (default runs/ENV-MODE-sSEED).")] = None,
    stop_on_success: Annotated[bool, typer.Option(
        "--stop-on-success/--no-stop-on-success",
        help=f"Stop once eval success stays >= {TrainConfig.success_rate_target}.")] = TrainConfig.stop_on_success,
    layout: Annotated[Path | None, typer.Option(help="ASCII map file for --env nav2d.")] = None,
    noise: Annotated[float, typer.Option("--noise", "--noise-std", min=0.0,
                                         help="Oracle label noise sigma (world units).")] = TrainConfig.noise_std,
    mistake_prob: Annotated[float, typer.Option(min=0.0, max=1.0)] = TrainConfig.mistake_prob,
    skip_prob: Annotated[float, typer.Option(min=0.0, max=1.0, help="'I don't know' rate.")] = TrainConfig.skip_prob,
    annotators: Annotated[int, typer.Option(min=0, help="Oracle feedback from N synthetic annotators, each with a "
                                                        "profile of --crowd-mix (0: one synthetic human).")] =
        TrainConfig.annotators,
    crowd_mix: Annotated[str, typer.Option(help="The annotators' profiles: PROFILE:FRACTION,... of oracle, "
                                                "adversarial, lazy, random.")] = TrainConfig.crowd_mix,
    config: Annotated[Path | None, typer.Option(help="YAML file of TrainConfig fields.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Override a TrainConfig field: KEY=VALUE.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its checkpoint.")] = False,
    experiment: Annotated[str | None, typer.Option(help="crowd: experiment name (URL-safe slug).")] = None,
    redis_url: Annotated[str, typer.Option(envvar="HUGE_REDIS_URL", help="crowd: the broker.")] =
        TrainConfig.redis_url,
    server_url: Annotated[str | None, typer.Option(help="crowd: the server, for the label backfill.")] = None,
    server_token: Annotated[str | None, typer.Option(envvar="HUGE_TRAINER_TOKEN", show_default=False,
                                                     help="crowd: the server's trainer (or admin) token.")] = None,
    label_timeout: Annotated[float, typer.Option(min=0.0, help="crowd: max wait per label batch (s).")] =
        TrainConfig.label_timeout_s,
    workers: Annotated[int | None, typer.Option("--workers", min=0, show_default=False,
                                                help="RolloutWorker actors on Ray, each with its own env "
                                                     "(default 0: episodes run in this process, no Ray).")] = None,
    ray_address: Annotated[str | None, typer.Option("--ray-address", show_default=False,
                                                    help="With --workers: the Ray cluster to join, HOST:PORT "
                                                         "(default: RAY_ADDRESS, else a local Ray).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Train a goal-conditioned policy with HuGE (or a baseline mode) and write DIR/summary.json."""
    try:
        import torch  # noqa: F401
    except ImportError:
        fail("huge train needs the trainer's packages (torch, matplotlib, tensorboard), which this install "
             "lacks: pip install 'torch==2.13.0' and then pip install -e '.[trainer]' (see the README)")
    from trainer.cluster import ClusterError
    from trainer.feedback import LabelFileError
    from trainer.loop import ConfigError, HuGE, checkpoint_config
    from trainer.rollouts import WorkerError, WorkerLost

    overrides: dict[str, object] = {}
    if config is not None:
        if not config.exists():
            fail(f"config file {config} does not exist")
        loaded = yaml.safe_load(config.read_text()) or {}
        if not isinstance(loaded, dict):
            fail(f"config file {config} must hold a mapping of TrainConfig fields, found {type(loaded).__name__}")
        overrides.update(loaded)
    overrides.update(_parse_overrides(set_ or []))
    env = _env_name(env or str(overrides.pop("env", None) or TrainConfig.env))  # --env, else the config's
    if env_kwargs is not None:
        overrides["env_kwargs"] = _env_kwargs(env_kwargs)
    elif not isinstance(overrides.get("env_kwargs", {}), dict):
        fail(f"env_kwargs in the config must be a mapping of keyword arguments, found {overrides['env_kwargs']!r}")
    layout_text = None
    if layout is not None:
        if not layout.exists():
            fail(f"layout file {layout} does not exist")
        layout_text = layout.read_text()
    # TrainConfig field <- (the flag's parameter, its value); a flag left at its default leaves
    # what --set or the config gave (and, with --resume, what the run was saved with)
    flags = {"mode": ("mode", str(mode)), "feedback": ("feedback", feedback), "seed": ("seed", seed),
             "max_env_steps": ("max_env_steps", max_env_steps), "max_minutes": ("max_minutes", max_minutes),
             "stop_on_success": ("stop_on_success", stop_on_success), "layout": ("layout", layout_text),
             "noise_std": ("noise", noise), "mistake_prob": ("mistake_prob", mistake_prob),
             "skip_prob": ("skip_prob", skip_prob), "experiment": ("experiment", experiment),
             "annotators": ("annotators", annotators), "crowd_mix": ("crowd_mix", crowd_mix),
             "redis_url": ("redis_url", redis_url), "server_url": ("server_url", server_url),
             "label_timeout_s": ("label_timeout", label_timeout), "rollout_workers": ("workers", workers),
             "ray_address": ("ray_address", ray_address)}

    def given(param: str) -> bool:  # (by name: typer may bring its own copy of click's enum)
        return getattr(ctx.get_parameter_source(param), "name", "DEFAULT") not in ("DEFAULT", "DEFAULT_MAP")

    for key, (param, value) in flags.items():
        if value is None or (key in overrides and not given(param)):
            continue
        overrides[key] = value
    run_name = f"{signature(env) if is_outside(env) else env}-{overrides.get('mode', mode)}-s{overrides.get('seed', seed)}"
    out_dir = out or Path("runs") / run_name
    try:
        if resume:
            saved = checkpoint_config(out_dir)
            if saved is None:
                fail(f"--resume: no checkpoint in {out_dir}; run without --resume first")
            # the budget flags change a resumed run when given (a larger --max-env-steps goes on)
            extended = {key: value for key, (param, value) in flags.items()
                        if key in ("max_env_steps", "max_minutes", "stop_on_success", "rollout_workers", "ray_address")
                        and given(param)}
            cfg = TrainConfig.from_dict({**saved, **extended})
        else:
            cfg = TrainConfig.for_env(str(env), **overrides)
        run = HuGE(cfg, out_dir, server_token=server_token)
        if resume:
            run.load_checkpoint()
    except (LayoutError, LabelFileError, ConfigError, ClusterError, KeyError, TypeError, ValueError) as exc:  # TaskError too
        fail(str(exc.args[0]) if exc.args else str(exc))

    console.print(f"[bold]HuGE[/] {cfg.env} / mode [cyan]{cfg.mode}[/] / feedback {cfg.feedback if cfg.mode == 'huge' else '-'}"
                  f" / seed {cfg.seed} -> {out_dir}")
    try:
        summary = _train_with_progress(run, quiet)
    except ClusterError as exc:  # Ray missing, the cluster unreachable or too small: nothing ran
        fail(str(exc))
    except (WorkerLost, WorkerError) as exc:
        fail(f"{exc} (run folder: {out_dir})", code=1)
    _print_summary(summary, out_dir)


class _TrainProgress(Progress):
    """The progress bar, with what the feedback source says is wrong (a silent crowd) on a line of
    its own under it, full width, so the crowd's address is not cut off."""

    problem: str | None = None

    def get_renderables(self):
        yield self.make_tasks_table(self.tasks)
        if self.problem:
            yield Text(self.problem, style="yellow")


def _train_with_progress(run, quiet: bool) -> dict:
    if quiet:
        return run.train()
    columns = [TextColumn("env steps"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.fields[status]}")]
    with _TrainProgress(*columns, console=console, transient=False) as progress:
        task = progress.add_task("train", total=run.cfg.max_env_steps, status="")

        def update(p) -> None:
            success = "-" if p.success_rate is None else f"{p.success_rate:.2f}"
            dist = "-" if p.final_distance is None else f"{p.final_distance:.3f}"
            progress.problem = p.feedback_problem
            progress.update(task, completed=min(p.env_steps, p.max_env_steps),
                            status=f"ep {p.episode}  success {success}  dist {dist}  labels {p.labels}")

        return run.train(on_progress=update)


def _least_reliable(annotators: list[dict], shown: int = 3) -> str:
    rated = sorted((a for a in annotators if a["estimated_reliability"] is not None),
                   key=lambda a: a["estimated_reliability"])
    short = lambda a: a if len(a) <= 13 else a[:8]  # noqa: E731 - a server's UUID: its first 8 characters
    cells = [f"{short(a['id'])} {a['estimated_reliability']:.2f}" + (f" ({a['profile']})" if "profile" in a else "")
             for a in rated[:shown]]
    return f"{len(annotators)}: " + ", ".join(cells) + (", ..." if len(rated) > shown else "")


def _print_summary(s: dict, out_dir: Path) -> None:
    table = Table(title="HuGE run", show_header=False)
    rows = [
        ("env / mode / seed", f"{s['env']} / {s['mode']} / {s['seed']}"),
        ("solved (final eval: success >= 0.9, mean distance <= threshold)", "yes" if s["solved"] else "no"),
        ("final success rate", f"{s['success_rate']:.2f}"),
        ("final distance (mean)", f"{s['final_distance']:.3f}  (threshold {s['success_threshold']})"),
        ("env steps", f"{s['env_steps']:,}"),
        ("env steps to success", "never" if s["env_steps_to_success"] is None else f"{s['env_steps_to_success']:,}"),
        ("labels used", f"{s['labels_used']:,}  (skipped {s['labels_skipped']})"),
        *([("annotators (estimated reliability, lowest first)", _least_reliable(s["annotators"]))]
          if s.get("annotators") else []),
        ("wall-clock", f"{s['wall_seconds']:.1f} s"),
        ("time spent", ", ".join(f"{k} {v:.1f}s" for k, v in s["time_breakdown_seconds"].items())),
    ]
    for key, value in rows:
        table.add_row(key, value)
    console.print(table)
    plots = [p for p in ("curves.png", "heatmap.png") if (out_dir / p).exists()]
    console.print(f"summary: {out_dir / 'summary.json'}   plots: {', '.join(str(out_dir / p) for p in plots)}")


@app.command("envs")
def list_envs() -> None:
    """List the environments, their Gymnasium ids and horizons."""
    table = Table("name", "gymnasium id", "task")
    for spec in ENVS.values():
        table.add_row(spec.name, spec.gym_id, spec.description)
    console.print(table)
    console.print("Your own task: --env MODULE:ATTR (an env class or factory, with --env-kwargs JSON) or "
                  "--env gym:ID (any Gymnasium id, Gymnasium-Robotics' included); see docs/own-task.md")


@bench_app.command("nav")
def bench_nav(
    env: Annotated[str, typer.Option("--env", "-e", help=ENV_HELP, callback=_env_name)] = "four_rooms",
    env_kwargs: EnvKwargs = None,
    layout: Annotated[Path | None, typer.Option(help="ASCII map file for --env nav2d.")] = None,
    modes: Annotated[str, typer.Option(help="Comma-separated modes.")] = "huge,oracle,uniform,gcsl",
    seeds: Annotated[str, typer.Option(help="Seeds: '0-4' or '0,1,2'.")] = "0-4",
    max_env_steps: Annotated[int, typer.Option("--max-env-steps", "--steps", "-n", min=1)] = 40_000,
    noise: Annotated[float, typer.Option("--noise", "--noise-std", min=0.0)] = 0.0,
    jobs: BenchJobs = 2,
    stop_on_success: Annotated[bool, typer.Option("--stop-on-success/--no-stop-on-success")] = True,
    out: Annotated[Path, typer.Option("--out", "-o")] = Path("runs/bench"),
    benchmarks_file: BenchmarksFile = Path("BENCHMARKS.md"),
    kept: BenchKept = Path("docs/benchmarks/runs"),
    set_: BenchOverrides = None,
    reuse: BenchReuse = False,
    ray_address: BenchRayAddress = None,
) -> None:
    """Run modes x seeds side by side; write the paper-style table to BENCHMARKS.md and a PNG of the curves."""
    from huge.bench.nav import run_nav_bench

    if (layout is None) != (env != "nav2d"):
        fail("--layout FILE goes with --env nav2d, and --env nav2d needs one")
    if layout is not None and not layout.exists():
        fail(f"layout file {layout} does not exist")
    try:
        seed_list = _parse_seeds(seeds)
        mode_list = [ModeName(m.strip()).value for m in modes.split(",") if m.strip()]
    except ValueError as exc:
        fail(f"{exc}; modes are {', '.join(m.value for m in ModeName)}, seeds like '0-4' or '0,2'")
    from trainer.cluster import ClusterError

    try:
        run_nav_bench(env=env, env_kwargs=_env_kwargs(env_kwargs), modes=mode_list, seeds=seed_list,
                      max_env_steps=max_env_steps, noise=noise, jobs=jobs, stop_on_success=stop_on_success, out=out,
                      kept=kept, benchmarks_file=benchmarks_file, overrides=_parse_overrides(set_ or []),
                      console=console, reuse=reuse, ray_address=ray_address, layout=layout)
    except ClusterError as exc:
        fail(str(exc))


@bench_app.command("labels")
def bench_labels(
    env: Annotated[str, typer.Option("--env", "-e", help=ENV_HELP, callback=_env_name)] = "four_rooms",
    conditions: Annotated[str, typer.Option(help="Comma-separated: clean, sigma0.5, sigma1, mistake0.2, "
                                                 "adversarial30, careless40.")] =
        "clean,sigma0.5,sigma1,mistake0.2,adversarial30,careless40",
    variants: Annotated[str, typer.Option(help="Comma-separated: plain-random, model-random, plain-disagreement, "
                                               "model-disagreement, plain-floor-random, model-floor-random, "
                                               "bound-random (the model given the crowd's true profiles: a bound).")] =
        "plain-random,model-random,plain-disagreement,model-disagreement",
    seeds: Annotated[str, typer.Option(help="Seeds: '0-4' or '0,1,2'.")] = "0-4",
    max_env_steps: Annotated[int, typer.Option("--max-env-steps", "--steps", "-n", min=1)] = 100_000,
    jobs: BenchJobs = 2,
    out: Annotated[Path, typer.Option("--out", "-o")] = Path("runs/bench-labels"),
    benchmarks_file: BenchmarksFile = Path("BENCHMARKS.md"),
    kept: BenchKept = Path("docs/benchmarks/runs"),
    set_: BenchOverrides = None,
    reuse: BenchReuse = False,
    ray_address: BenchRayAddress = None,
    table: Annotated[str | None, typer.Option(help="The table's name: its runs are kept in labels-NAME/ and its "
                                                   "page section is labels:NAME (default: the env's name).")] = None,
) -> None:
    """HuGE under uneven labels: conditions x variants x seeds, each run to success; a table in BENCHMARKS.md."""
    from huge.bench.labels import CONDITIONS, VARIANTS, run_labels_bench
    from trainer.cluster import ClusterError

    chosen = {"conditions": [c.strip() for c in conditions.split(",") if c.strip()],
              "variants": [v.strip() for v in variants.split(",") if v.strip()]}
    for kind, known in (("conditions", CONDITIONS), ("variants", VARIANTS)):
        unknown = [name for name in chosen[kind] if name not in known]
        if unknown or not chosen[kind]:
            fail(f"unknown {kind} {', '.join(unknown) or '(none given)'}; expected some of: {', '.join(known)}")
    if table is not None and not re.fullmatch(r"[a-z0-9][a-z0-9_.-]*", table):
        fail(f"--table must be a name of lower-case letters, digits, '.', '_' or '-' (it names a folder); got {table!r}")
    try:
        seed_list = _parse_seeds(seeds)
    except ValueError as exc:
        fail(str(exc))
    try:
        run_labels_bench(env=env, table=table, conditions=chosen["conditions"], variants=chosen["variants"], seeds=seed_list,
                         max_env_steps=max_env_steps, jobs=jobs, out=out, kept=kept, benchmarks_file=benchmarks_file,
                         overrides=_parse_overrides(set_ or []), console=console, reuse=reuse, ray_address=ray_address)
    except ClusterError as exc:
        fail(str(exc))


@bench_app.command("stability")
def bench_stability(
    tasks: Annotated[str, typer.Option(help="Comma-separated: four_rooms, maze, corridor, spiral, rooms_grid.")] =
        "four_rooms,maze,corridor,spiral,rooms_grid",
    seeds: Annotated[str, typer.Option(help="Seeds: '0-2' or '0,1,2'.")] = "0-2",
    jobs: BenchJobs = 2,
    budget_scale: Annotated[float, typer.Option(min=0.0, help="Each task's budget times this (a quick look).")] = 1.0,
    out: Annotated[Path, typer.Option("--out", "-o")] = Path("runs/bench-stability"),
    benchmarks_file: BenchmarksFile = Path("BENCHMARKS.md"),
    kept: BenchKept = Path("docs/benchmarks/runs"),
    set_: BenchOverrides = None,
    reuse: BenchReuse = False,
    ray_address: BenchRayAddress = None,
) -> None:
    """Does the greedy policy stay solved once it first passes? Fixed budgets, no early stop; a table in BENCHMARKS.md
    (the Pusher's row from the robot table's kept runs)."""
    from huge.bench.stability import TASKS, run_stability_bench
    from trainer.cluster import ClusterError

    chosen = [t.strip() for t in tasks.split(",") if t.strip()]
    unknown = [t for t in chosen if t not in TASKS]
    if unknown or not chosen:
        fail(f"unknown tasks {', '.join(unknown) or '(none given)'}; expected some of: {', '.join(TASKS)}")
    if budget_scale <= 0:
        fail(f"--budget-scale must be above 0, got {budget_scale:g}")
    try:
        seed_list = _parse_seeds(seeds)
    except ValueError as exc:
        fail(str(exc))
    try:
        run_stability_bench(tasks=chosen, seeds=seed_list, jobs=jobs, out=out, kept=kept, benchmarks_file=benchmarks_file,
                            overrides=_parse_overrides(set_ or []), console=console, reuse=reuse,
                            budget_scale=budget_scale, ray_address=ray_address)
    except ClusterError as exc:
        fail(str(exc))


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535)] = 8000,
    workers: Annotated[int, typer.Option(min=1, help="Server processes.")] = 1,
) -> None:
    """Start the crowdsourcing server (settings from HUGE_* environment variables or .env)."""
    import uvicorn

    from server.settings import get_settings

    try:
        settings = get_settings()
    except ValueError as exc:
        fail(str(exc).splitlines()[-1] if "HUGE_" not in str(exc) else _settings_message(exc))
    # X-Forwarded-For/-Proto only from HUGE_FORWARDED_ALLOW_IPS (uvicorn's own default believes any
    # loopback peer, so a client there could pick the address its rate limit counts)
    trusted = settings.forwarded_allow_ips
    uvicorn.run("server.main:app_factory", factory=True, host=host, port=port, workers=workers,
                log_level="info", access_log=False, proxy_headers=bool(trusted), forwarded_allow_ips=trusted)


def _settings_message(exc: Exception) -> str:
    for line in str(exc).splitlines():
        if "HUGE_" in line:
            return line.strip().removeprefix("Value error, ")
    return str(exc)


queries_app = typer.Typer(help="Comparison queries without a trainer (demos, load tests).", no_args_is_help=True)
app.add_typer(queries_app, name="queries")


@queries_app.command("seed")
def queries_seed(
    experiment: Annotated[str, typer.Option(help="Experiment name (a URL-safe slug).")],
    env: Annotated[str, typer.Option("--env", "-e", help=ENV_HELP, callback=_env_name)] = "four_rooms",
    env_kwargs: EnvKwargs = None,
    count: Annotated[int, typer.Option(min=1, max=100_000)] = 20,
    redis_url: Annotated[str, typer.Option(envvar="HUGE_REDIS_URL")] = "redis://127.0.0.1:6379/0",
    key_prefix: Annotated[str, typer.Option(envvar="HUGE_KEY_PREFIX")] = "huge",
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Render COUNT pairs of real env states and push them through the broker, as the trainer does."""
    from contract.broker import RedisBroker
    from trainer.queries import seed_queries

    if not re.fullmatch(r"[a-z0-9][a-z0-9_-]{0,63}", experiment):
        fail(f"experiment must be a URL-safe slug (a-z, 0-9, '-', '_'), got {experiment!r}")
    broker = RedisBroker(redis_url, prefix=key_prefix)
    if not broker.ping():
        fail(f"Redis is not reachable at {redis_url}; start it or pass --redis-url")
    try:
        sent = seed_queries(broker, experiment=experiment, env_name=env, env_kwargs=_env_kwargs(env_kwargs),
                            count=count, seed=seed)
    except (TaskError, KeyError) as exc:
        fail(str(exc.args[0]) if exc.args else str(exc))
    console.print(f"pushed {sent} queries to experiment {experiment!r} ({env}); queue depth "
                  f"{broker.queue_depth(experiment)}")


@app.command()
def up(
    port: Annotated[int, typer.Option(min=1, max=65535)] = 8000,
    host: Annotated[str, typer.Option(help="Address to bind (0.0.0.0 to label from a phone on your network).")] =
        "127.0.0.1",
    crowd: Annotated[int, typer.Option(min=0, max=200, help="Simulated annotators (0: people only).")] = 0,
    crowd_mix: Annotated[str, typer.Option(help="Their profiles: PROFILE:FRACTION,... of oracle, adversarial, "
                                                "lazy, random.")] = "oracle:1",
    noise: Annotated[float, typer.Option(min=0.0, help="Simulated annotators' noise sigma.")] = 0.3,
    skip_prob: Annotated[float, typer.Option(min=0.0, max=1.0)] = 0.1,
    max_env_steps: Annotated[int, typer.Option("--max-env-steps", "-n", min=1)] = 100_000,
    seed: Annotated[int, typer.Option()] = 0,
    label_timeout: Annotated[float, typer.Option(min=0.0)] = 30.0,
    out: Annotated[Path, typer.Option("--out", "-o")] = Path("runs/up"),
    exit_when_done: Annotated[bool, typer.Option(help="Stop the server when training ends.")] = False,
    env: Annotated[str, typer.Option("--env", "-e", help=ENV_HELP, callback=_env_name)] = "four_rooms",
    env_kwargs: EnvKwargs = None,
) -> None:
    """The embedded demo in one process: server + trainer (SQLite, in-process broker), on FourRooms
    or --env."""
    from huge.embedded import start_embedded
    from trainer.feedback import parse_crowd_mix

    try:
        mix = parse_crowd_mix(crowd_mix)
    except ValueError as exc:
        fail(str(exc))
    try:
        run = start_embedded(port=port, host=host, out=out, crowd=crowd, noise=noise, skip_prob=skip_prob,
                             max_env_steps=max_env_steps, seed=seed, label_timeout_s=label_timeout, console=console,
                             env=env, env_kwargs=_env_kwargs(env_kwargs), crowd_mix=mix)
    except OSError as exc:
        fail(f"cannot start the server on {host}:{port} ({exc.strerror or exc}); pick another --port")
    except (TaskError, KeyError, LayoutError) as exc:
        fail(str(exc.args[0]) if exc.args else str(exc))
    summary = _train_with_progress(run, quiet=False)
    _print_summary(summary, out / "run")
    if not exit_when_done:
        console.print("training finished; the server stays up for labelling and the dashboard (Ctrl-C to stop)")
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass


@app.command()
def crowd(
    url: Annotated[str, typer.Option(help="The server, e.g. http://127.0.0.1:8000 (loopback only).")],
    experiment: Annotated[str, typer.Option(help="Experiment to label.")],
    annotators: Annotated[int, typer.Option(min=1, max=500)] = 20,
    crowd_mix: Annotated[str, typer.Option(help="Their profiles: PROFILE:FRACTION,... of oracle, adversarial, "
                                                "lazy, random.")] = "oracle:1",
    env: Annotated[str, typer.Option("--env", "-e", help="Env whose shaped distance answers. " + ENV_HELP,
                                     callback=_env_name)] = "four_rooms",
    env_kwargs: EnvKwargs = None,
    admin_token: Annotated[str, typer.Option(envvar="HUGE_ADMIN_TOKEN", help="To read query states.")] = "",
    noise: Annotated[float, typer.Option(min=0.0)] = 0.3,
    skip_prob: Annotated[float, typer.Option(min=0.0, max=1.0)] = 0.1,
    think_s: Annotated[float, typer.Option(min=0.0, help="Mean seconds per answer.")] = 0.0,
    seconds: Annotated[float, typer.Option(min=1.0, max=24 * 3600)] = 600.0,
    max_labels: Annotated[int, typer.Option(min=1)] = 100_000,
) -> None:
    """Simulated annotators answering through the public HTTP API (stop after --seconds or --max-labels)."""
    if urlparse(url).hostname not in ("127.0.0.1", "localhost", "::1"):
        fail(f"huge crowd only targets this machine (127.0.0.1 / localhost), got {url}")
    if not admin_token:
        fail("pass --admin-token (or set HUGE_ADMIN_TOKEN): the simulated annotators read query states through "
             "the admin query endpoint")
    from huge.crowd import run_crowd
    from trainer.feedback import parse_crowd_mix

    try:
        mix = parse_crowd_mix(crowd_mix)
        stats = run_crowd(url=url, experiment=experiment, env_name=env, env_kwargs=_env_kwargs(env_kwargs),
                          annotators=annotators, admin_token=admin_token, noise=noise, skip_prob=skip_prob,
                          think_s=think_s, seconds=seconds, max_labels=max_labels, mix=mix)
    except (TaskError, KeyError, ValueError) as exc:
        fail(str(exc.args[0]) if exc.args else str(exc))
    console.print(f"{stats.labels} labels ({stats.skipped} 'I don't know'), {stats.empty_polls} empty polls, "
                  f"errors {stats.errors or 0}")
    if len(mix) > 1 or "oracle" not in mix:
        counts = {name: sum(p == name for p in stats.profiles.values()) for name in mix}
        console.print("profiles: " + ", ".join(f"{name} {n}" for name, n in counts.items()) + "; by annotator id: "
                      + ", ".join(f"{a[:8]} {p}" for a, p in sorted(stats.profiles.items())))


DatabaseUrl = Annotated[str, typer.Option("--database-url", envvar="HUGE_DATABASE_URL",
                                         help="SQLAlchemy URL (postgresql+psycopg://... or sqlite:///FILE).")]


@db_app.command("upgrade")
def db_upgrade(database_url: DatabaseUrl = "sqlite:///huge.db",
               revision: Annotated[str, typer.Argument()] = "head") -> None:
    """Apply the migrations up to REVISION (default head)."""
    _run_db(lambda db: db.upgrade(database_url, revision), database_url)
    console.print(f"database at revision {_db_current(database_url)}")


@db_app.command("downgrade")
def db_downgrade(revision: Annotated[str, typer.Argument(help="Target revision, e.g. base.")],
                 database_url: DatabaseUrl = "sqlite:///huge.db") -> None:
    """Revert the migrations down to REVISION."""
    _run_db(lambda db: db.downgrade(database_url, revision), database_url)
    console.print(f"database at revision {_db_current(database_url)}")


@db_app.command("current")
def db_current(database_url: DatabaseUrl = "sqlite:///huge.db") -> None:
    """Print the database's current revision."""
    console.print(_db_current(database_url))


def _run_db(action, database_url: str) -> None:
    from server import db

    try:
        action(db)
    except Exception as exc:  # noqa: BLE001 - one line with the password masked: a traceback would show it
        said = (str(exc).splitlines() or [""])[0] or type(exc).__name__
        fail(f"cannot migrate {_without_password(database_url, database_url)}: "
             f"{_without_password(said, database_url)}")


def _without_password(text: str, database_url: str) -> str:
    """``text`` with the database URL's password, and that of any URL in it, shown as ***."""
    from urllib.parse import unquote

    try:
        password = urlparse(database_url).password
    except ValueError:  # not a URL at all
        password = None
    for form in {password, unquote(password)} if password else ():
        if len(form) >= 3:  # a shorter one would mask letters of the message, not a secret
            text = text.replace(form, "***")
    return re.sub(r"(://[^/:@\s]*:)[^@\s]*@", r"\1***@", text)


def _db_current(database_url: str) -> str:

    holder: list[str | None] = []
    _run_db(lambda d: holder.append(d.current_revision(database_url)), database_url)
    return holder[0] or "base (empty)"


@bench_app.command("server")
def bench_server(
    levels: Annotated[str, typer.Option(help="Concurrent annotators per level, comma-separated.")] = "50,200,500",
    seconds: Annotated[float, typer.Option(min=1, max=300, help="Duration of each level.")] = 20,
    workers: Annotated[int, typer.Option(min=1, max=8, help="uvicorn worker processes.")] = 2,
    think: Annotated[float, typer.Option(min=0, max=60, help="Seconds each annotator looks at a pair before "
                                         "answering (mean; 0 = answer at once, the stress test).")] = 0.0,
    port: Annotated[int, typer.Option(min=0, max=65535, help="0 picks a free port.")] = 0,
    database_admin_url: Annotated[str, typer.Option(help="PostgreSQL DSN used to create a fresh database.")] =
        "postgresql://postgres@127.0.0.1:5432/postgres",
    redis_url: Annotated[str, typer.Option()] = "redis://127.0.0.1:6379/0",
    benchmarks_file: Annotated[Path, typer.Option()] = Path("BENCHMARKS.md"),
    kept: BenchKept = Path("docs/benchmarks/runs"),
) -> None:
    """Load-test uvicorn + PostgreSQL + Redis on 127.0.0.1 with simulated annotators; record in BENCHMARKS.md."""
    from huge.bench.server import run_server_bench

    try:
        level_list = [int(x) for x in levels.split(",") if x.strip()]
    except ValueError:
        fail(f"--levels expects numbers like 50,200,500, got {levels!r}")
    if any(n < 1 or n > 2000 for n in level_list):
        fail("each level must be between 1 and 2000 concurrent annotators")
    run_server_bench(levels=level_list, seconds=seconds, workers=workers, port=port, think_seconds=think,
                     database_admin_url=database_admin_url, redis_url=redis_url, kept=kept, benchmarks_file=benchmarks_file,
                     console=console)


@bench_app.command("crowd-abuse")
def bench_crowd_abuse(
    annotators: Annotated[int, typer.Option(min=20, max=2000, help="Simulated annotators: 80% honest, 5% each "
                                            "hoarders, abandoners, replayers and hostile clients.")] = 1000,
    seconds: Annotated[float, typer.Option(min=10, max=900, help="How long they run.")] = 300,
    workers: Annotated[int, typer.Option(min=1, max=8, help="uvicorn worker processes.")] = 2,
    lease_seconds: Annotated[float, typer.Option(min=1, max=120, help="HUGE_LEASE_SECONDS: short, so leases "
                                                 "lapse within the run.")] = 10,
    think: Annotated[str, typer.Option(help="Seconds an honest annotator looks at a pair, min-max.")] = "1-5",
    per_ip_limit: Annotated[int, typer.Option(min=0, help="HUGE_RATE_LIMIT_PER_IP (127.0.0.1 is exempt).")] = 600,
    per_annotator_limit: Annotated[int, typer.Option(min=0, help="HUGE_RATE_LIMIT_PER_ANNOTATOR.")] = 240,
    sessions_limit: Annotated[int, typer.Option(min=0, help="HUGE_RATE_LIMIT_SESSIONS_PER_IP (127.0.0.1 is "
                                                "exempt).")] = 30,
    processes: Annotated[int, typer.Option(min=0, max=8, help="Load-generator processes; 0: one up to 250 "
                                           "annotators, else two.")] = 0,
    port: Annotated[int, typer.Option(min=0, max=65535, help="0 picks a free port.")] = 0,
    database_admin_url: Annotated[str, typer.Option(help="PostgreSQL DSN used to create a fresh database.")] =
        "postgresql://postgres@127.0.0.1:5432/postgres",
    redis_url: Annotated[str, typer.Option()] = "redis://127.0.0.1:6379/0",
    benchmarks_file: Annotated[Path, typer.Option()] = Path("BENCHMARKS.md"),
    kept: Annotated[Path, typer.Option("--keep", help="Where the table's runs are kept (run-NN.json).")] = Path("docs/benchmarks/runs"),
) -> None:
    """Honest annotators beside hoarders, abandoners, replayers and hostile clients against uvicorn +
    PostgreSQL + Redis on 127.0.0.1; exits 1 when something was lost or doubled, a 5xx was sent or a limit
    was bypassed. Records in BENCHMARKS.md."""
    from huge.bench.abuse import Limits, run_abuse_bench

    low, _, high = think.partition("-")
    try:
        think_range = (float(low), float(high or low))
    except ValueError:
        fail(f"--think expects min-max seconds such as 1-5, got {think!r}")
    if not 0 <= think_range[0] <= think_range[1] < lease_seconds:
        fail(f"--think {think} must be a range within the lease ({lease_seconds:g} s), or honest answers lapse")
    record = run_abuse_bench(annotators=annotators, seconds=seconds, workers=workers, lease_seconds=lease_seconds,
                             think=think_range, limits=Limits(per_ip=per_ip_limit, per_annotator=per_annotator_limit,
                                                              sessions_per_ip=sessions_limit),
                             processes=processes, port=port, database_admin_url=database_admin_url,
                             redis_url=redis_url, kept=kept, benchmarks_file=benchmarks_file, console=console)
    if record["missed"]:
        console.print("[yellow]targets missed: " + "; ".join(record["missed"]) + "[/yellow]")
    if record["failures"]:
        fail("correctness checks failed: " + "; ".join(record["failures"]), code=1)


@bench_app.command("robots")
def bench_robots(
    envs: Annotated[str, typer.Option(help="Comma-separated robot tasks.")] = "pusher,kitchen,block_stacking,bandu",
    seeds: Annotated[str, typer.Option(help="e.g. 0-2 or 0,3.")] = "0",
    max_minutes: Annotated[float, typer.Option(min=0.1, help="Wall-clock budget per run.")] = 60.0,
    jobs: Annotated[int, typer.Option(min=1, max=16, help="Runs side by side.")] = 2,
    out: Annotated[Path, typer.Option()] = Path("runs/bench-robots"),
    reuse: Annotated[bool, typer.Option(help="Rebuild the table from finished runs in --out.")] = False,
    workers: Annotated[int, typer.Option(min=0, max=64, help="RolloutWorker actors (on Ray) per run.")] = 0,
    benchmarks_file: Annotated[Path, typer.Option()] = Path("BENCHMARKS.md"),
    kept: BenchKept = Path("docs/benchmarks/runs"),
    ray_address: BenchRayAddress = None,
    crowd: Annotated[str | None, typer.Option(
        help="Train under a condition of `huge bench labels` (e.g. adversarial30, careless40, sigma1) instead of "
             "the clean synthetic human: the runs go to the page's robots:crowd table.", show_default=False)] = None,
    variant: Annotated[str | None, typer.Option(
        help="With --crowd: the reliability model, query selection and slip floor, plain-random, model-random, "
             "plain-disagreement, model-disagreement, plain-floor-random or model-floor-random (default: "
             "model-random for a crowd of annotators, "
             "plain-random for one synthetic human).", show_default=False)] = None,
) -> None:
    """HuGE (oracle labels) on the robot tasks under the robot table's protocol (the paper's budget as the
    reference counts steps, or --max-minutes, whichever ends first; no early stop), beside the paper."""
    from huge.bench.common import KeptRunMismatch
    from huge.bench.robots import PAPER_BUDGET, UnknownLabels, default_variant, run_robot_bench
    from trainer.cluster import ClusterError

    names = [e.strip() for e in envs.split(",") if e.strip()]
    unknown = [n for n in names if n not in PAPER_BUDGET]
    if unknown:
        fail(f"unknown robot task(s) {', '.join(unknown)}; expected some of: {', '.join(PAPER_BUDGET)}")
    try:
        seed_list = _parse_seeds(seeds)
    except ValueError as exc:
        fail(str(exc))
    if crowd is not None and variant is None:
        variant = default_variant(crowd)
    try:
        run_robot_bench(envs=names, seeds=seed_list, max_minutes=max_minutes, jobs=jobs, out=out, kept=kept,
                        benchmarks_file=benchmarks_file, console=console, reuse=reuse, workers=workers,
                        ray_address=ray_address, crowd=crowd, variant=variant)
    except (KeptRunMismatch, ClusterError, UnknownLabels) as exc:
        fail(str(exc))


@bench_app.command("rollouts")
def bench_rollouts(
    env: Annotated[str, typer.Option("--env", "-e", help=ENV_HELP, callback=_env_name)] = "kitchen",
    workers: Annotated[str, typer.Option(help="Worker counts to compare, comma-separated (0: no workers).")] = "0,1,2",
    episodes: Annotated[int, typer.Option(min=1, max=10_000, help="Episodes per repeat (each kind).")] = 8,
    repeats: Annotated[int, typer.Option(min=1, max=20)] = 3,
    ray_address: Annotated[str | None, typer.Option("--ray-address", show_default=False,
                                                    help="The Ray cluster the workers run on (default: a local Ray).")] = None,
    benchmarks_file: BenchmarksFile = Path("BENCHMARKS.md"),
    kept: Annotated[Path, typer.Option("--keep", help="Where the run's record is kept (ENV.json).")] = Path(
        "docs/benchmarks/runs/rollouts"),
) -> None:
    """Exploration and evaluation env steps/s without and with RolloutWorker actors, a round's costs, the
    learner's time per episode and a scaling model; recorded in BENCHMARKS.md."""
    from huge.bench.rollouts import run_rollout_bench
    from trainer.cluster import ClusterError

    if env == "nav2d":
        fail("bench rollouts needs an env with its own map; nav2d needs --layout")
    try:
        counts = [int(x) for x in workers.split(",") if x.strip()]
    except ValueError:
        fail(f"--workers expects counts like 0,1,2, got {workers!r}")
    if not counts or any(n < 0 or n > 64 for n in counts):
        fail("each --workers count must be between 0 and 64")
    try:
        run_rollout_bench(env=str(env), workers=counts, episodes=episodes, repeats=repeats,
                          benchmarks_file=benchmarks_file, console=console, kept=kept, ray_address=ray_address)
    except ClusterError as exc:
        fail(str(exc))


@bench_app.command("envs")
def bench_envs(
    envs: Annotated[str, typer.Option(help="Comma-separated env names.")] = (
        "four_rooms,maze,pusher,kitchen,block_stacking,bandu"),
    steps: Annotated[int, typer.Option(min=10)] = 3000,
    renders: Annotated[int, typer.Option(min=10)] = 300,
    repeats: Annotated[int, typer.Option(min=1, max=20)] = 5,
    benchmarks_file: Annotated[Path, typer.Option()] = Path("BENCHMARKS.md"),
    kept: BenchKept = Path("docs/benchmarks/runs"),
) -> None:
    """Env steps/s and images/s (render_state) per env; record in BENCHMARKS.md."""
    from huge.bench.envs import run_env_bench

    names = [e.strip() for e in envs.split(",") if e.strip()]
    unknown = [n for n in names if n not in ENVS or n == "nav2d"]
    if unknown:
        fail(f"unknown env(s) {', '.join(unknown)}; expected some of: "
             f"{', '.join(n for n in ENVS if n != 'nav2d')}")
    run_env_bench(envs=names, steps=steps, renders=renders, repeats=repeats, kept=kept, benchmarks_file=benchmarks_file,
                  console=console)


@bench_app.command("crowd")
def bench_crowd(
    modes: Annotated[str, typer.Option(help="distributed and/or embedded, comma-separated.")] = "distributed,embedded",
    seeds: Annotated[str, typer.Option(help="e.g. 0-2 or 0,3.")] = "0-2",
    annotators: Annotated[int, typer.Option(min=1, max=200)] = 20,
    noise: Annotated[float, typer.Option(min=0.0)] = 0.3,
    skip_prob: Annotated[float, typer.Option(min=0.0, max=1.0)] = 0.1,
    max_env_steps: Annotated[int, typer.Option("--max-env-steps", min=1)] = 60_000,
    workers: Annotated[int, typer.Option(min=1, max=8, help="distributed: server processes.")] = 1,
    database_admin_url: Annotated[str, typer.Option(help="PostgreSQL DSN used to create a fresh database.")] =
        "postgresql://postgres@127.0.0.1:5432/postgres",
    redis_url: Annotated[str, typer.Option()] = "redis://127.0.0.1:6379/0",
    out: Annotated[Path, typer.Option("--out", "-o")] = Path("runs/bench-crowd"),
    benchmarks_file: Annotated[Path, typer.Option()] = Path("BENCHMARKS.md"),
    kept: BenchKept = Path("docs/benchmarks/runs"),
) -> None:
    """FourRooms end to end with simulated annotators over HTTP (distributed and embedded); record in BENCHMARKS.md."""
    from huge.bench.crowd import run_crowd_bench

    mode_list = [m.strip() for m in modes.split(",") if m.strip()]
    if not mode_list or any(m not in ("distributed", "embedded") for m in mode_list):
        fail(f"--modes expects distributed and/or embedded, got {modes!r}")
    try:
        seed_list = _parse_seeds(seeds)
    except ValueError:
        fail(f"--seeds expects 0-2 or 0,3, got {seeds!r}")
    run_crowd_bench(modes=mode_list, seeds=seed_list, annotators=annotators, noise=noise, skip_prob=skip_prob,
                    max_env_steps=max_env_steps, database_admin_url=database_admin_url, redis_url=redis_url,
                    workers=workers, out=out, kept=kept, benchmarks_file=benchmarks_file, console=console)


@bench_app.command("report")
def bench_report(
    benchmarks_file: Annotated[list[Path], typer.Option(help="A page to rebuild (give it again for more pages).")] = [  # noqa: B006
        Path("BENCHMARKS.md"), Path("docs/benchmarks/tables.md")],
    kept: BenchKept = Path("docs/benchmarks/runs"),
    check: Annotated[bool, typer.Option(help="Change nothing; exit 1 if a table differs from its kept runs.")] = False,
    plots: Annotated[bool, typer.Option(help="Also redraw the curves of the nav and robot tables.")] = False,
) -> None:
    """Rebuild every table of BENCHMARKS.md and of the page of further tables from the runs kept under --keep."""
    from huge.bench.common import KeptRunMismatch
    from huge.bench.report import UnknownSection, draw_pictures, rebuild

    for page in benchmarks_file:
        if not page.exists():
            fail(f"{page} does not exist; run from the repository's root or pass --benchmarks-file")
    for page in benchmarks_file:
        try:
            text = rebuild(page, kept)
        except (KeptRunMismatch, UnknownSection) as exc:
            fail(str(exc))
        if check:
            if text != page.read_text():
                fail(f"{page} differs from what its kept runs give; run huge bench report to rebuild it", code=1)
            console.print(f"{page}: every table matches its kept runs")
            continue
        page.write_text(text)
        drawn = draw_pictures(page, kept) if plots else []
        console.print(f"rebuilt {page} from {kept}" + (f"; drew {len(drawn)} pictures" if drawn else ""))


def _parse_seeds(text: str) -> list[int]:
    if "-" in text and "," not in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",") if s.strip()]


def main() -> None:  # pragma: no cover - console-script entry
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
