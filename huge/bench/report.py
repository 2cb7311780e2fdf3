"""``huge bench report``: every table of the benchmark page rebuilt from the runs kept under
docs/benchmarks/runs/, so the page says nothing its kept runs do not."""

from __future__ import annotations

import re
from pathlib import Path

from huge.bench import abuse, crowd, envs, labels, nav, robots, rollouts, server, stability

MARKER = re.compile(r"<!-- bench:(?P<key>[^ ]+) -->\n.*?<!-- /bench:(?P=key) -->\n", re.S)


class UnknownSection(ValueError):
    """The page marks a section that no bench builds."""


def build_section(key: str, kept: Path, page: Path) -> str:
    """The text of the section marked ``key``, from the kept runs alone."""
    if key.startswith("nav:"):
        return nav.nav_table(kept / key.removeprefix("nav:"), page=page)
    if key == "robots":
        return robots.robots_table(kept, page=page)
    if key == "robots:crowd":
        return robots.robots_crowd_table(kept, page=page)
    if key == "server" or key.startswith("server-think"):
        return server.server_table(kept / key)
    if key == "crowd":
        return crowd.crowd_table(kept / "crowd")
    if key == abuse.KEY:
        return abuse.abuse_table(kept / abuse.KEY)
    if key == "envs":
        return envs.envs_table(kept / "envs")
    if key.startswith("rollouts:"):
        return rollouts.rollout_table(kept / "rollouts", key.removeprefix("rollouts:"))
    if key == stability.FOLDER:
        return stability.stability_table(kept)
    if key.startswith("labels:"):
        return labels.labels_table(kept / f"labels-{key.removeprefix('labels:')}")
    raise UnknownSection(f"{page} marks a section 'bench:{key}' that no bench builds; expected nav:<env>-noise<sigma>, "
                         "robots, robots:crowd, server, server-think<seconds>, crowd, crowd-abuse, envs, rollouts:<env>, labels:<env> or stability")


def rebuild(page: Path, kept: Path) -> str:
    """The page with each marked section rebuilt (the text between sections stays as written)."""
    text = page.read_text()
    return MARKER.sub(lambda m: f"<!-- bench:{m['key']} -->\n{build_section(m['key'], kept, page)}"
                                f"<!-- /bench:{m['key']} -->\n", text)


def sections(page: Path) -> list[str]:
    return [m["key"] for m in MARKER.finditer(page.read_text())]


def draw_pictures(page: Path, kept: Path) -> list[Path]:
    """Redraw the curves of every nav and robot table the page shows, from the kept metrics."""
    drawn = []
    for key in sections(page):
        if key.startswith("nav:") and (kept / key.removeprefix("nav:")).exists():
            table = key.removeprefix("nav:")
            drawn.append(kept.parent / f"{table}-curves.png")
            nav.draw(kept / table, drawn[-1])
        elif key == "robots":
            for env in robots.PAPER_HUGE:
                if (kept / env / "bench.json").exists():
                    drawn.append(kept.parent / f"{env}-curves.png")
                    robots.draw(kept / env, drawn[-1])
        elif key == "robots:crowd":
            for env in robots.PAPER_HUGE:
                for condition, variant in robots.crowd_cells(kept, env):
                    name = robots.folder_name(env, condition, variant)
                    drawn.append(kept.parent / f"{name}-curves.png")
                    robots.draw(kept / name, drawn[-1])
    return drawn
