"""``huge crowd``: simulated annotators that answer through the public HTTP API.

Each one starts a session, leases queries like a person would, reads the query's states through
the admin query endpoint and answers from the env's shaped distance, with Gaussian noise and a
rate of "I don't know". With a crowd mix, each is drawn once with a profile (trainer/feedback.py's
PROFILES): an ``oracle`` answers so, an ``adversarial`` one the other side, a ``lazy`` one always
the same side, a ``random`` one by a coin. Bounded: it stops after ``seconds`` or ``max_labels``.
"""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass, field

import httpx
import numpy as np

from envs import make_env
from trainer.feedback import assign_profiles


@dataclass
class CrowdStats:
    labels: int = 0
    skipped: int = 0
    empty_polls: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    profiles: dict[str, str] = field(default_factory=dict)
    """Each simulated annotator's server-side id -> its profile."""


def _choice(profile: str, distances: np.ndarray, rng: random.Random, lazy_side: str, skip_prob: float) -> str:
    if profile == "lazy":
        return lazy_side
    if profile == "random":
        return "right" if rng.random() < 0.5 else "left"
    if rng.random() < skip_prob:
        return "unknown"
    right = bool(distances[1] < distances[0]) != (profile == "adversarial")
    return "right" if right else "left"


async def _person(index: int, *, url: str, experiment: str, env, admin_token: str, noise: float, skip_prob: float,
                  think_s: float, stop_at: float, budget: list[int], stats: CrowdStats, profile: str = "oracle") -> None:
    rng = random.Random(index)
    lazy_side = "left" if rng.random() < 0.5 else "right"
    admin = {"Authorization": f"Bearer {admin_token}"}
    async with httpx.AsyncClient(base_url=url, timeout=30.0, headers={"Origin": url}) as client:
        delay = 0.2
        while time.monotonic() < stop_at and budget[0] > 0:
            try:
                if "huge_annotator" not in client.cookies:
                    started = await client.post("/api/v1/annotators")
                    if started.status_code in (200, 201):
                        stats.profiles[started.json()["annotator_id"]] = profile
                got = await client.get(f"/api/v1/experiments/{experiment}/queries/next")
                if got.status_code == 204 or got.status_code == 404:
                    stats.empty_polls += 1
                    await asyncio.sleep(delay)
                    delay = min(delay * 1.5, 2.0)
                    continue
                if got.status_code == 401:
                    client.cookies.clear()
                    continue
                got.raise_for_status()
                delay = 0.2
                query_id = got.json()["query_id"]
                q = (await client.get(f"/api/v1/admin/queries/{query_id}", headers=admin)).json()
                d = env.goal_distances(np.array([q["left_state"], q["right_state"]]), np.array(q["goal"]))
                d = d + np.array([rng.gauss(0, noise), rng.gauss(0, noise)]) if noise > 0 else d
                choice = _choice(profile, d, rng, lazy_side, skip_prob)
                if think_s > 0:
                    await asyncio.sleep(rng.uniform(0.5, 1.5) * think_s)
                posted = await client.post(f"/api/v1/queries/{query_id}/label",
                                           json={"choice": choice, "response_ms": int(1000 * think_s)})
                if posted.status_code == 201:
                    budget[0] -= 1
                    stats.labels += 1
                    stats.skipped += choice == "unknown"
                else:
                    stats.errors[str(posted.status_code)] = stats.errors.get(str(posted.status_code), 0) + 1
            except (httpx.HTTPError, KeyError, ValueError) as exc:
                stats.errors[type(exc).__name__] = stats.errors.get(type(exc).__name__, 0) + 1
                await asyncio.sleep(0.5)


def run_crowd(*, url: str, experiment: str, env_name: str, annotators: int, admin_token: str, noise: float,
              skip_prob: float, think_s: float, seconds: float, max_labels: int,
              env_kwargs: dict | None = None, mix: dict[str, float] | None = None,
              stats: CrowdStats | None = None) -> CrowdStats:
    """``annotators`` simulated people; with ``mix`` (PROFILE: fraction) each gets a profile, drawn
    once (seeded, so the same command gives the same crowd)."""
    env = make_env(env_name, **(env_kwargs or {}))
    stats = stats if stats is not None else CrowdStats()
    profiles = assign_profiles(annotators, mix or {"oracle": 1.0}, np.random.default_rng(0))
    budget = [max_labels]
    stop_at = time.monotonic() + seconds

    async def main() -> None:
        await asyncio.gather(*(_person(i, url=url.rstrip("/"), experiment=experiment, env=env,
                                       admin_token=admin_token, noise=noise, skip_prob=skip_prob, think_s=think_s,
                                       stop_at=stop_at, budget=budget, stats=stats, profile=profiles[i])
                               for i in range(annotators)))

    asyncio.run(main())
    return stats
