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
# unbuffered: a process that quits at once (Ray's core worker ends its process with _exit(1) when it
# loses its node) still shows which test it was in, where a buffered report was lost with it
export OMP_NUM_THREADS=1 MPLBACKEND=Agg PYTHONUNBUFFERED=1
# the layers (docs/architecture.md): each package imports only those below it, and no module cycles
.venv/bin/lint-imports --no-cache
# pytest's verdict is written before the interpreter exits: a crash in the GL library's teardown
# after that (a segfault once seen after every test passed) is reported, not taken for a failure
status_file="$(mktemp)"
trap 'rm -f "$status_file"' EXIT
rc=0
HUGE_TEST_STATUS_FILE="$status_file" .venv/bin/python -m pytest "$@" || rc=$?
verdict="$(cat "$status_file" 2>/dev/null || true)"
if [ "$rc" -ge 128 ] && [ "$verdict" = "0" ]; then
    echo "warning: pytest passed (exit 0) but the interpreter then died on signal $((rc - 128)) during its teardown" >&2
    exit 0
fi
exit "$rc"
