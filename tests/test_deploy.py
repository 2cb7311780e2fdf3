"""What the deployment files declare: docker-compose.yml (validated by docker-compose itself),
the images, and a server side that runs without torch."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compose() -> dict:
    if shutil.which("docker-compose") is None:
        pytest.fail("docker-compose is not installed; scripts/setup.sh installs Debian's docker-compose package")
    done = subprocess.run(["docker-compose", "-f", "docker-compose.yml", "--env-file", ".env.example", "config"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return yaml.safe_load(done.stdout)


def test_compose_declares_the_services_with_healthchecks(compose):
    services = compose["services"]
    assert set(services) == {"postgres", "redis", "migrate", "server", "trainer", "crowd", "proxy", "ray-head",
                             "ray-worker"}
    for name in ("postgres", "redis", "server"):
        assert services[name]["healthcheck"]["test"], name
    assert "pg_isready" in " ".join(services["postgres"]["healthcheck"]["test"])
    assert services["redis"]["healthcheck"]["test"][-1] == "ping"
    assert "/readyz" in " ".join(services["server"]["healthcheck"]["test"])
    assert {v["target"] if isinstance(v, dict) else v.split(":")[1]
            for v in services["postgres"]["volumes"]} == {"/var/lib/postgresql/data"}
    assert services["crowd"]["profiles"] == ["crowd"]
    assert services["proxy"]["profiles"] == ["tls"]


def test_compose_orders_startup_and_runs_the_right_commands(compose):
    s = compose["services"]
    assert s["migrate"]["command"] == ["huge", "db", "upgrade", "head"]
    assert s["migrate"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert s["server"]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert s["trainer"]["depends_on"]["server"]["condition"] == "service_healthy"
    assert s["server"]["command"][:2] == ["huge", "serve"] and "0.0.0.0" in s["server"]["command"]
    assert s["server"]["ports"] in ([{"published": 8000, "target": 8000, "host_ip": "0.0.0.0"}],
                                    ["0.0.0.0:8000:8000/tcp"])  # (docker-compose 1.x writes the short form)
    train = s["trainer"]["command"]
    for flag, value in (("--feedback", "crowd"), ("--experiment", "four-rooms"), ("--redis-url", "redis://redis:6379/0"),
                        ("--server-url", "http://server:8000")):
        assert train[train.index(flag) + 1] == value
    assert s["server"]["environment"]["HUGE_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert s["trainer"]["environment"]["HUGE_TRAINER_TOKEN"] == s["server"]["environment"]["HUGE_TRAINER_TOKEN"]


def test_compose_refuses_to_run_without_the_secrets(tmp_path):
    if shutil.which("docker-compose") is None:
        pytest.fail("docker-compose is not installed")
    empty = tmp_path / "empty.env"
    empty.write_text("")
    done = subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), "--env-file", str(empty),
                           "--project-directory", str(tmp_path), "config"], capture_output=True, text=True, timeout=60)
    assert done.returncode != 0
    assert ".env.example" in done.stderr


def test_torch_is_installed_only_in_the_trainer_image():
    server = (ROOT / "docker" / "server.Dockerfile").read_text()
    trainer = (ROOT / "docker" / "trainer.Dockerfile").read_text()
    assert "torch" not in server.replace("No torch here", "") and "[trainer]" not in server
    assert "torch==2.13.0" in trainer and ".[trainer," in trainer


def test_the_server_side_runs_without_torch(tmp_path):
    code = f"""
import sys
sys.modules['torch'] = None  # any import of torch now fails
from server import db
from server.app import create_app
from server.settings import Settings
import huge.crowd, huge.cli, contract.broker
url = 'sqlite:///{tmp_path / "t.db"}'
db.upgrade(url)
app = create_app(Settings(_env_file=None, env='development', database_url=url, allowed_hosts=['testserver']))
from fastapi.testclient import TestClient
with TestClient(app) as client:
    assert client.get('/readyz').status_code == 200
    assert client.post('/api/v1/annotators', headers={{'Origin': 'http://testserver'}}).status_code == 201
print('ok')
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-2000:]


def test_compose_passes_the_reverse_proxy_settings_to_the_server(compose):
    """Behind a TLS proxy the server needs the public origin and the proxy's address from .env; the
    trainer reaches it by its service name."""
    server = compose["services"]["server"]["environment"]
    for name in ("HUGE_PUBLIC_ORIGIN", "HUGE_FORWARDED_ALLOW_IPS", "HUGE_ALLOWED_ORIGINS"):
        assert name in server and f"{name}=" in (ROOT / ".env.example").read_text(), name
    assert server["HUGE_ALLOWED_HOSTS"] == "server"


def test_the_tls_profile_puts_caddy_in_front_with_the_shipped_caddyfile(compose, tmp_path):
    """`docker compose --profile tls up`: Caddy on 80/443 with deploy/Caddyfile, at the fixed address
    the server trusts for X-Forwarded-For; the Caddyfile itself is valid for Caddy."""
    proxy, server = compose["services"]["proxy"], compose["services"]["server"]
    assert proxy["image"].startswith("caddy:")
    assert any("deploy/Caddyfile" in str(v) for v in proxy["volumes"])
    address = proxy["networks"]["default"]["ipv4_address"]
    assert server["environment"]["HUGE_FORWARDED_ALLOW_IPS"] == address
    assert {str(p.get("published") if isinstance(p, dict) else p.split(":")[0]) for p in proxy["ports"]} >= {"80", "443"}
    if shutil.which("caddy") is None:
        pytest.fail("caddy is not installed; scripts/setup.sh installs Debian's caddy package")
    done = subprocess.run(["caddy", "validate", "--adapter", "caddyfile", "--config", str(ROOT / "deploy" / "Caddyfile")],
                          capture_output=True, text=True, timeout=60,
                          env={"PATH": "/usr/bin:/bin", "HUGE_DOMAIN": "crowd.example.org", "HOME": str(tmp_path),
                               "XDG_DATA_HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path)})
    assert done.returncode == 0 and "Valid configuration" in done.stdout + done.stderr, done.stderr[-2000:]


def test_the_distributed_profile_is_a_ray_head_and_scalable_workers_the_trainer_joins(compose, tmp_path):
    """`docker compose --profile distributed up --scale ray-worker=4`: a head and worker nodes from
    the trainer's image (no fixed name or host port on the workers, so they scale), Ray's workers at
    normal priority; the trainer's --workers and RAY_ADDRESS come from .env."""
    s = compose["services"]
    head, worker, trainer = s["ray-head"], s["ray-worker"], s["trainer"]
    assert head["profiles"] == worker["profiles"] == ["distributed"]
    assert head["image"] == worker["image"] == trainer["image"] == "huge-crowd-trainer"
    assert head["command"][:3] == ["ray", "start", "--head"] and "--block" in head["command"]
    port = head["command"][head["command"].index("--port") + 1]
    assert worker["command"][worker["command"].index("--address") + 1] == f"ray-head:{port}"
    assert "container_name" not in worker and "ports" not in worker
    assert head["environment"]["RAY_worker_niceness"] == worker["environment"]["RAY_worker_niceness"] == "0"
    assert trainer["command"][trainer["command"].index("--workers") + 1] == "0"  # .env.example: no Ray
    assert "RAY_ADDRESS" in trainer["environment"]
    env = tmp_path / "distributed.env"
    env.write_text((ROOT / ".env.example").read_text()
                   + "\nHUGE_RAY_ADDRESS=ray-head:6380\nHUGE_TRAIN_WORKERS=8\nHUGE_RAY_AUTH_TOKEN=" + "ab" * 32 + "\n")
    done = subprocess.run(["docker-compose", "-f", "docker-compose.yml", "--env-file", str(env), "--profile",
                           "distributed", "config"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    trainer = yaml.safe_load(done.stdout)["services"]["trainer"]
    assert trainer["command"][trainer["command"].index("--workers") + 1] == "8"
    assert trainer["environment"]["RAY_ADDRESS"] == f"ray-head:{port}"
    services = yaml.safe_load(done.stdout)["services"]
    # one token for the cluster's nodes and the trainer (Ray starts no head without one)
    assert {services[n]["environment"]["RAY_AUTH_TOKEN"] for n in ("ray-head", "ray-worker", "trainer")} == {"ab" * 32}
    assert "distributed" in (ROOT / "docker" / "trainer.Dockerfile").read_text()
