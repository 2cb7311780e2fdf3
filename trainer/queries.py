"""Turning state pairs into broker queries: PNG rendering, and seeding queries without a trainer."""

from __future__ import annotations

import io
import uuid

import numpy as np
from PIL import Image

from contract.broker import Broker
from contract.wire import Choice, QueryCreate
from envs import make_env
from envs.actions import random_action
from envs.base import HuGEEnvLike
from envs.task import check_renders
from trainer.types import Query


def png(image: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(out, format="PNG", optimize=False)
    return out.getvalue()


def oracle_choice(env: HuGEEnvLike, query: Query) -> Choice:
    """The shaped distance's answer, sent along for agreement statistics only."""
    d_left, d_right = env.goal_distances(np.stack([query.left_state, query.right_state]), query.goal)
    return Choice.RIGHT if d_right < d_left else Choice.LEFT


def publish(broker: Broker, env: HuGEEnvLike, query: Query, *, experiment: str) -> None:
    """Render goal, left and right with the env's own renderer and push the query."""
    images = {
        "goal": png(env.render_state(env.goal_state(query.goal), query.goal)),  # the task done
        "left": png(env.render_state(query.left_state, query.goal)),
        "right": png(env.render_state(query.right_state, query.goal)),
    }
    wire = QueryCreate(query_id=query.query_id, experiment=experiment,
                       left_state=[float(v) for v in query.left_state],
                       right_state=[float(v) for v in query.right_state],
                       goal=[float(v) for v in query.goal], oracle_choice=oracle_choice(env, query))
    broker.publish_query(wire, images)


def seed_queries(broker: Broker, *, experiment: str, env_name: str, count: int, seed: int = 0,
                 env_kwargs: dict | None = None) -> int:
    """COUNT queries from pairs of states visited by random rollouts of the real env (mixed with
    the env's scripted expert where it has one, so that manipulated objects move too)."""
    env = make_env(env_name, **(env_kwargs or {}))
    check_renders(env, env_name)
    rng = np.random.default_rng(seed)
    broker.announce_experiment(experiment, env_name)
    states: list[np.ndarray] = []
    obs, _ = env.reset(seed=seed)
    goal = obs["desired_goal"]
    while len(states) < max(2 * count, 200):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        for _ in range(int(env.max_episode_steps)):
            expert = env.expert_action(obs)  # robot envs: a noisy expert moves the objects; None elsewhere
            act = expert if expert is not None and rng.random() < 0.6 else random_action(env.action_space, rng)
            obs, *_ = env.step(act)
            states.append(obs["observation"].copy())
    pool = np.asarray(states)
    for _ in range(count):
        i, j = rng.choice(len(pool), size=2, replace=False)
        publish(broker, env, Query(str(uuid.uuid4()), pool[i], pool[j], goal), experiment=experiment)
    return count
