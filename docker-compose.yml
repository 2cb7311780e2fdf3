# HuGE Crowd, distributed: PostgreSQL + Redis + migrations + server + trainer (+ an optional
# simulated crowd). Settings come from .env (copy .env.example). Usage:
#   docker compose up                   # people label at http://localhost:${HUGE_PORT}
#   docker compose --profile crowd up   # plus 20 simulated annotators
#   docker compose --profile tls up     # a public study: Caddy with automatic HTTPS for HUGE_DOMAIN
#                                       # in front (see the README's "Run a study"; .env.example)
#   docker compose --profile distributed up --scale ray-worker=4
#                                       # a Ray cluster (a head and 4 worker nodes) that the trainer's
#                                       # rollout workers run on: set HUGE_TRAIN_WORKERS in .env
x-server-env: &server-env
  HUGE_ENV: production
  HUGE_DATABASE_URL: postgresql+psycopg://huge:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (see .env.example)}@postgres:5432/huge
  HUGE_REDIS_URL: redis://redis:6379/0
  HUGE_SECRET_KEY: ${HUGE_SECRET_KEY:?set HUGE_SECRET_KEY in .env (see .env.example)}
  HUGE_ADMIN_TOKEN: ${HUGE_ADMIN_TOKEN:?set HUGE_ADMIN_TOKEN in .env (see .env.example)}
  HUGE_TRAINER_TOKEN: ${HUGE_TRAINER_TOKEN:?set HUGE_TRAINER_TOKEN in .env (see .env.example)}
  HUGE_LEASE_SECONDS: ${HUGE_LEASE_SECONDS:-30}
  HUGE_RATE_LIMIT_PER_IP: ${HUGE_RATE_LIMIT_PER_IP:-600}
  HUGE_RATE_LIMIT_PER_ANNOTATOR: ${HUGE_RATE_LIMIT_PER_ANNOTATOR:-240}
  HUGE_RATE_LIMIT_SESSIONS_PER_IP: ${HUGE_RATE_LIMIT_SESSIONS_PER_IP:-30}
  # the crowd profile's simulated annotators share the server's network namespace and come from its
  # loopback, where nobody else can (the host's port and the proxy arrive over the network): the
  # per-IP limits do not count that address, so 20 bots are not one client over its limits
  HUGE_RATE_LIMIT_EXEMPT_IPS: ${HUGE_RATE_LIMIT_EXEMPT_IPS:-127.0.0.1,::1}
  HUGE_COOKIE_SECURE: ${HUGE_COOKIE_SECURE:-false}
  # behind a TLS reverse proxy: the origin people open, and the proxy's address (see .env.example)
  HUGE_PUBLIC_ORIGIN: ${HUGE_PUBLIC_ORIGIN:-}
  # the proxy service's fixed address: only it may set X-Forwarded-For / -Proto
  HUGE_FORWARDED_ALLOW_IPS: ${HUGE_FORWARDED_ALLOW_IPS:-172.28.0.10}
  HUGE_ALLOWED_ORIGINS: ${HUGE_ALLOWED_ORIGINS:-}
  # the trainer reaches the server as http://server:8000
  HUGE_ALLOWED_HOSTS: server
  HUGE_RUN_DIR: /runs/${HUGE_EXPERIMENT:-four-rooms}

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: huge
      POSTGRES_DB: huge
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (see .env.example)}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U huge -d huge"]
      interval: 5s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  migrate:  # one-shot: alembic upgrade head, then exits
    build:
      context: .
      dockerfile: docker/server.Dockerfile
    image: huge-crowd-server
    command: ["huge", "db", "upgrade", "head"]
    environment: *server-env
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  server:
    image: huge-crowd-server
    command: ["huge", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "${HUGE_SERVER_WORKERS:-2}"]
    environment: *server-env
    ports:
      # with the tls profile set HUGE_SERVER_BIND=127.0.0.1: then the world reaches it only through the proxy
      - "${HUGE_SERVER_BIND:-0.0.0.0}:${HUGE_PORT:-8000}:8000"
    volumes:
      - runs:/runs:ro  # the trainer's curves and heat map, for the admin dashboard
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 5s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  trainer:
    build:
      context: .
      dockerfile: docker/trainer.Dockerfile
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
    image: huge-crowd-trainer
    # HUGE_TRAIN_ENV: a shipped env, gym:ID, or MODULE:ATTR of a module in ./tasks (mounted below)
    command: ["huge", "train", "--env", "${HUGE_TRAIN_ENV:-four_rooms}",
              "--env-kwargs", "${HUGE_TRAIN_ENV_KWARGS:-null}", "--mode", "huge", "--feedback", "crowd",
              "--experiment", "${HUGE_EXPERIMENT:-four-rooms}", "--redis-url", "redis://redis:6379/0",
              "--server-url", "http://server:8000", "--max-env-steps", "${HUGE_MAX_ENV_STEPS:-100000}",
              "--label-timeout", "${HUGE_LABEL_TIMEOUT:-30}", "--stop-on-success",
              "--workers", "${HUGE_TRAIN_WORKERS:-0}",
              "--out", "/runs/${HUGE_EXPERIMENT:-four-rooms}"]
    environment:
      HUGE_TRAINER_TOKEN: ${HUGE_TRAINER_TOKEN:?set HUGE_TRAINER_TOKEN in .env (see .env.example)}
      # with HUGE_TRAIN_WORKERS > 0 the rollout workers join this Ray cluster (the distributed
      # profile's head; the trainer waits up to HUGE_RAY_WAIT_S for it); empty: a local Ray
      RAY_ADDRESS: ${HUGE_RAY_ADDRESS:-}
      RAY_AUTH_TOKEN: ${HUGE_RAY_AUTH_TOKEN:-}  # the distributed profile's cluster token (empty: a local Ray)
      HUGE_RAY_WAIT_S: ${HUGE_RAY_WAIT_S:-120}
    working_dir: /tasks  # (so that --env MODULE:ATTR finds the modules in ./tasks)
    volumes:
      - runs:/runs
      - ./tasks:/tasks:ro
    depends_on:
      server:
        condition: service_healthy
    restart: "no"

  crowd:  # optional: docker compose --profile crowd up
    profiles: ["crowd"]
    image: huge-crowd-server
    # shares the server's network namespace, so it reaches the server at 127.0.0.1 like a load test
    network_mode: "service:server"
    command: ["huge", "crowd", "--url", "http://127.0.0.1:8000", "--experiment", "${HUGE_EXPERIMENT:-four-rooms}",
              "--env", "${HUGE_TRAIN_ENV:-four_rooms}", "--env-kwargs", "${HUGE_TRAIN_ENV_KWARGS:-null}",
              "--annotators", "${HUGE_CROWD_ANNOTATORS:-20}",
              "--noise", "${HUGE_CROWD_NOISE:-0.3}", "--skip-prob", "${HUGE_CROWD_SKIP_PROB:-0.1}",
              "--think-s", "1.0", "--seconds", "86400"]
    environment:
      HUGE_ADMIN_TOKEN: ${HUGE_ADMIN_TOKEN:?set HUGE_ADMIN_TOKEN in .env (see .env.example)}
    working_dir: /tasks  # (its answers come from the task's goal distance: the same import path as the trainer's)
    volumes:
      - ./tasks:/tasks:ro
    depends_on:
      server:
        condition: service_healthy

  # the distributed profile: a Ray head and worker nodes that scale (--scale ray-worker=N), each
  # running the trainer's image, so every node has the project, torch and the envs; the trainer
  # joins with HUGE_RAY_ADDRESS=ray-head:6380 and HUGE_TRAIN_WORKERS=N in .env
  ray-head:
    profiles: ["distributed"]
    image: huge-crowd-trainer
    # no CPUs on the head for workers (--num-cpus 0): they go to the worker nodes
    command: ["ray", "start", "--head", "--port", "6380", "--num-cpus", "${HUGE_RAY_HEAD_CPUS:-0}",
              "--include-dashboard", "false", "--disable-usage-stats", "--block"]
    environment: &ray-env
      RAY_worker_niceness: "0"  # Ray's default (nice 15) starves workers beside any other busy process
      OMP_NUM_THREADS: "1"
      # the cluster's authentication token (Ray refuses to start a head without one: set
      # HUGE_RAY_AUTH_TOKEN in .env, e.g. openssl rand -hex 32); the trainer gets the same one
      RAY_AUTH_TOKEN: ${HUGE_RAY_AUTH_TOKEN:-}
    working_dir: /tasks  # a user's task module, as the trainer finds it
    volumes:
      - ./tasks:/tasks:ro
    shm_size: "2gb"  # Ray's object store lives in /dev/shm
    restart: unless-stopped

  ray-worker:
    profiles: ["distributed"]
    image: huge-crowd-trainer
    command: ["ray", "start", "--address", "ray-head:6380", "--num-cpus", "${HUGE_RAY_WORKER_CPUS:-2}",
              "--disable-usage-stats", "--block"]
    environment: *ray-env
    working_dir: /tasks
    volumes:
      - ./tasks:/tasks:ro
    shm_size: "2gb"
    depends_on:
      - ray-head
    restart: unless-stopped

  proxy:  # optional: docker compose --profile tls up (HUGE_DOMAIN, HUGE_PUBLIC_ORIGIN, HUGE_COOKIE_SECURE in .env)
    profiles: ["tls"]
    image: caddy:2
    ports:
      - "80:80"
      - "443:443"
    environment:
      HUGE_DOMAIN: ${HUGE_DOMAIN:-localhost}
    volumes:
      - ./deploy/Caddyfile:/etc/caddy/Caddyfile:ro
      - caddydata:/data  # its certificates: kept, so a restart does not ask for new ones
      - caddyconfig:/config
    networks:
      default:
        ipv4_address: 172.28.0.10
    depends_on:
      server:
        condition: service_healthy
    restart: unless-stopped

networks:
  default:
    ipam:
      config:
        - subnet: 172.28.0.0/24  # fixed, so that the server knows the proxy's address

volumes:
  pgdata:
  redisdata:
  runs:
  caddydata:
  caddyconfig:
