"""PNG plots of a run: learning curves, and for 2-D maps the goal-selector heat map.

The plots draw plain records (``RunPlots``, ``MapPlot``) that the training loop builds; they know
nothing of the loop itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from envs.layout import World  # noqa: E402


@dataclass(frozen=True)
class MapPlot:
    """What the heat map of a run on a 2-D map draws."""

    world: World
    goal: np.ndarray  # (2,) the task's goal of the newest episode (the map's G before any episode)
    distance: Callable[[np.ndarray, np.ndarray], np.ndarray]  # f(states (N, 2), goal) -> (N,), lower = closer
    distance_label: str  # what ``distance`` is, for the colour bar
    visited: np.ndarray  # (N, 2) the states in the replay buffer
    breadcrumbs: list[np.ndarray]  # (2,) each: the breadcrumbs after the random episodes, oldest first


@dataclass(frozen=True)
class RunPlots:
    """What the plots of one run draw, as of now (built by ``HuGE.plot_record``)."""

    out_dir: Path  # curves.png and heatmap.png go here
    env: str
    mode: str
    seed: int
    history: list[dict]  # the evaluation rows, as in metrics.csv
    success_threshold: float
    env_steps: int
    labels_used: int
    map: MapPlot | None  # None: the env is not a 2-D map (no heat map)


def write_run_plots(run: RunPlots) -> None:
    plot_curves({f"{run.mode} seed {run.seed}": run.history}, run.out_dir / "curves.png",
                title=f"{run.env}: {run.mode}", threshold=run.success_threshold)
    if run.map is not None:
        plot_heatmap(run.map, run.out_dir / "heatmap.png",
                     title=f"{run.env} / {run.mode}: {run.env_steps} env steps, {run.labels_used} labels")


def plot_curves(runs: dict[str, list[dict]], path: Path, *, title: str, threshold: float | None = None) -> None:
    """Success rate and final distance against env steps, one line per run."""
    fig, (ax_s, ax_d) = plt.subplots(1, 2, figsize=(11, 4))
    styles = line_groups(list(runs))
    labelled: set[str] = set()
    for name, rows in runs.items():
        if not rows:
            continue
        group, colour = styles[name]
        label = group if group not in labelled else None
        labelled.add(group)
        steps = [r["time/env_steps"] for r in rows]
        ax_s.plot(steps, [r["eval/success_rate"] for r in rows], label=label, lw=1.1, color=colour, alpha=0.8)
        ax_d.plot(steps, [max(r["eval/final_distance"], 1e-3) for r in rows], label=label, lw=1.1, color=colour,
                  alpha=0.8)
    ax_s.set(xlabel="env steps", ylabel="eval success rate", ylim=(-0.03, 1.03), title=f"{title}: success")
    ax_d.set(xlabel="env steps", ylabel="final shaped distance (mean; trainer units)", title=f"{title}: distance")
    if threshold is not None:
        ax_d.axhline(threshold, color="gray", ls="--", lw=1, label="success threshold")
    ax_d.set_yscale("log")
    for ax in (ax_s, ax_d):
        ax.grid(alpha=0.3)
    handles, labels = ax_s.get_legend_handles_labels()
    if len(labels) <= 12:
        ax_d.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def line_groups(names: list[str]) -> dict[str, tuple[str, str]]:
    """Each run's legend group and colour. Runs named "MODE sSEED" share their mode's colour when
    several modes are compared; the seeds of a single mode get a colour each."""
    modes = list(dict.fromkeys(name.split(" ")[0] for name in names))
    by_mode = 1 < len(modes) < len(names)
    groups = {name: name.split(" ")[0] if by_mode else name for name in names}
    colours = {g: f"C{i % 10}" for i, g in enumerate(dict.fromkeys(groups.values()))}
    return {name: (group, colours[group]) for name, group in groups.items()}


def plot_heatmap(drawn: MapPlot, path: Path, *, title: str, resolution: int = 120) -> None:
    """f(s, g) over the map (goal selector; true distance for oracle), visited states, breadcrumbs."""
    world = drawn.world
    x_max, y_max = world.extent
    xs = np.linspace(0, x_max, resolution)
    ys = np.linspace(0, y_max, int(resolution * y_max / x_max))
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2).astype(np.float32)
    goal = np.asarray(drawn.goal, np.float32)
    values, label = drawn.distance(grid, goal), drawn.distance_label
    values = np.where(world.is_free(grid), values, np.nan).reshape(len(ys), len(xs))

    fig, ax = plt.subplots(figsize=(6.2, 5.4))
    mesh = ax.pcolormesh(xs, ys, values, cmap="viridis_r", shading="auto")
    fig.colorbar(mesh, ax=ax, label=label, shrink=0.85)
    walls = np.where(world.walls[::-1], 1.0, np.nan)
    ax.imshow(walls, extent=(0, x_max, 0, y_max), origin="lower", cmap="Greys", vmin=0, vmax=1.2,
              interpolation="nearest", zorder=2)
    visited = drawn.visited
    if len(visited):
        pick = np.random.default_rng(0).choice(len(visited), size=min(4000, len(visited)), replace=False)
        ax.scatter(visited[pick, 0], visited[pick, 1], s=1.5, c="white", alpha=0.35, lw=0, zorder=3,
                   label="visited states")
    crumbs = np.asarray(drawn.breadcrumbs[-150:])
    if len(crumbs):
        ax.scatter(crumbs[:, 0], crumbs[:, 1], s=14, marker="x", c="orange", lw=1, zorder=4,
                   label="breadcrumbs (last 150)")
    start = world.start_position
    ax.scatter([start[0]], [start[1]], s=90, c="royalblue", edgecolors="white", zorder=5, label="start")
    ax.scatter([goal[0]], [goal[1]], s=140, marker="*", c="limegreen", edgecolors="black", zorder=5, label="goal")
    ax.set(xlim=(0, x_max), ylim=(0, y_max), aspect="equal", xlabel="x", ylabel="y", title=title)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, fontsize=7, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
