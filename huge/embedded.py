"""``huge up``: the whole system in one process with no external services.

SQLite + the in-process broker; the server (uvicorn) in a thread, the trainer on FourRooms in the
main thread, and optionally simulated annotators (``--crowd N``) answering through the same public
HTTP API as people do.
"""

from __future__ import annotations

import secrets
import threading
import time
from pathlib import Path

import uvicorn

from contract.broker import InProcessBroker
from envs.task import signature
from huge.crowd import CrowdStats, run_crowd
from server import db
from server.app import create_app
from server.settings import Settings
from trainer.config import TrainConfig
from trainer.loop import HuGE


def start_embedded(*, port: int, host: str, out: Path, crowd: int, noise: float, skip_prob: float,
                   max_env_steps: int, seed: int, label_timeout_s: float, console, env: str = "four_rooms",
                   env_kwargs: dict | None = None, crowd_mix: dict[str, float] | None = None):
    """Start the server (and the crowd); return the trainer, ready to ``train()``. The task is made
    (and checked: it must draw its states) before the server starts."""
    env_kwargs = dict(env_kwargs or {})
    out.mkdir(parents=True, exist_ok=True)
    database_url = f"sqlite:///{(out / 'huge.db').resolve()}"
    db.upgrade(database_url)
    admin_token = secrets.token_urlsafe(24)
    settings = Settings(_env_file=None, env="development", database_url=database_url, redis_url=None,
                        admin_token=admin_token, secret_key=secrets.token_urlsafe(32), run_dir=str(out.resolve()),
                        rate_limit_per_ip=0, rate_limit_sessions_per_ip=0)  # --crowd N: N sessions from loopback
    broker = InProcessBroker(lease_seconds=settings.lease_seconds)
    experiment = signature(env)
    cfg = TrainConfig.for_env(env, env_kwargs=env_kwargs, feedback="crowd", experiment=experiment, seed=seed,
                              max_env_steps=max_env_steps, stop_on_success=True, label_timeout_s=label_timeout_s,
                              plot_every=1)
    run = HuGE(cfg, out / "run", broker=broker)  # (makes the task, and refuses one that cannot draw its states)
    app = create_app(settings, broker=broker)
    # no proxy in front: X-Forwarded-For/-Proto are believed from no one (uvicorn's default trusts loopback)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", proxy_headers=False))
    thread = threading.Thread(target=server.run, name="server", daemon=True)
    thread.start()
    deadline = time.monotonic() + 15
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise OSError(f"the server could not listen on {host}:{port} (is the port in use?)")
        time.sleep(0.05)
    broker.announce_experiment(experiment, env)  # the labelling page is open before the trainer's first query
    base = f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}"
    console.print(f"[bold]labelling page:[/] {base}/e/{experiment}")
    console.print(f"[bold]admin dashboard:[/] {base}/admin   (admin token: {admin_token})")

    if crowd:
        stats = CrowdStats()
        run.annotator_profiles = stats.profiles  # filled as they start: summary.json ranks the estimates by them
        threading.Thread(target=run_crowd, name="crowd", daemon=True, kwargs=dict(
            url=base, experiment=experiment, env_name=env, env_kwargs=env_kwargs, annotators=crowd,
            admin_token=admin_token, noise=noise, skip_prob=skip_prob, think_s=0.5, seconds=24 * 3600,
            max_labels=10**9, mix=crowd_mix, stats=stats)).start()
        mix = ", ".join(f"{name} {share:.0%}" for name, share in (crowd_mix or {"oracle": 1.0}).items())
        console.print(f"{crowd} simulated annotators are labelling ({mix}; noise {noise}, "
                      f"'I don't know' {skip_prob:.0%})")
    else:
        console.print("waiting for people to label: open the labelling page on a phone or a laptop")
    return run
