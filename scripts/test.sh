#!/usr/bin/env bash
# The whole test suite. Starts PostgreSQL and Redis when they are not running (later suites use them).
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v pg_ctlcluster >/dev/null 2>&1 && ! pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null; then
    pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -n 1)" main start || true
fi
if command -v redis-server >/dev/null 2>&1 && ! (command -v redis-cli >/dev/null && redis-cli -h 127.0.0.1 ping >/dev/null 2>&1); then
    redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no || true
fi
export OMP_NUM_THREADS=1 MPLBACKEND=Agg
# the layers (docs/architecture.md): each package imports only those below it, and no module cycles
.venv/bin/lint-imports --no-cache
exec .venv/bin/python -m pytest "$@"
