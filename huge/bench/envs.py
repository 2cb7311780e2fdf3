"""``huge bench envs``: env steps per second and images per second (``render_state``), per env."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from envs import make_env
from envs.actions import random_action
from huge.bench.common import (
    machine_description,
    read_record,
    record_note,
    update_section,
    write_record,
)


def measure(env_name: str, *, steps: int, renders: int, repeats: int) -> dict:
    env = make_env(env_name)
    rng = np.random.default_rng(0)
    step_rates, render_rates = [], []
    try:
        for r in range(repeats):
            obs, _ = env.reset(seed=r)
            states = []
            t0 = time.perf_counter()
            for _ in range(steps):
                obs, _, terminated, truncated, _ = env.step(random_action(env.action_space, rng))
                states.append(obs["observation"])
                if terminated or truncated:
                    obs, _ = env.reset()
            step_rates.append(steps / (time.perf_counter() - t0))
            goal = obs["desired_goal"]
            env.render_state(states[0], goal)  # the first image builds the renderer
            t0 = time.perf_counter()
            for i in range(renders):
                env.render_state(states[i % len(states)], goal)
            render_rates.append(renders / (time.perf_counter() - t0))
        size = env.render_state(states[0], goal).shape
    finally:
        env.close()
    return {"env": env_name, "steps_per_s": statistics.median(step_rates),
            "renders_per_s": statistics.median(render_rates), "image": f"{size[1]}x{size[0]}"}


def run_env_bench(*, envs: list[str], steps: int, renders: int, repeats: int, kept: Path, benchmarks_file: Path,
                  console) -> list:
    rows = []
    for name in envs:
        rows.append(measure(name, steps=steps, renders=renders, repeats=repeats))
        r = rows[-1]
        console.print(f"  {name}: {r['steps_per_s']:,.0f} steps/s, {r['renders_per_s']:,.0f} images/s ({r['image']})")
    command = f"huge bench envs --envs {','.join(envs)} --steps {steps} --renders {renders} --repeats {repeats}"
    write_record(kept / "envs", {"bench": "envs", "command": command, "repeats": repeats,
                                 "date": time.strftime("%Y-%m-%d"), "machine": machine_description(), "rows": rows})
    section = envs_table(kept / "envs")
    update_section(benchmarks_file, "envs", section)
    console.print(section)
    return rows


def envs_table(folder: Path) -> str:
    """The page's env-speed section, from the kept record alone."""
    record = read_record(folder)
    if record is None:
        return f"### envs: step and render speed\n\nNo kept record in `{folder}`.\n"
    lines = [
        "### envs: step and render speed",
        "",
        f"`{record['command']}` ({record['date']}; {record['machine']}; one process, medians over "
        f"{record['repeats']} repeats). Steps take random actions (no rendering); images are `render_state` of "
        "stored states (MuJoCo: offscreen EGL, shadows and multisampling off; PyBullet: ER_TINY_RENDERER on the "
        "CPU). A block-task step is a whole pick or place (a place runs 0.25 s of physics); a kitchen step is 16 "
        "physics steps (0.032 s) with the hand's mocap led along the action, as in the reference."
        + record_note(record),
        "",
        "| env | env steps/s | images/s | image size |",
        "|---|---|---|---|",
        *[f"| {r['env']} | {r['steps_per_s']:,.0f} | {r['renders_per_s']:,.0f} | {r['image']} |"
          for r in record["rows"]],
    ]
    return "\n".join(lines) + "\n"
