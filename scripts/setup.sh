#!/usr/bin/env bash
# One-time (idempotent) setup of a fresh machine: a virtualenv in .venv with the project installed.
set -euo pipefail
cd "$(dirname "$0")/.."
# System packages (Debian's): Chromium for the browser tests (Playwright never downloads one),
# docker-compose, which validates docker-compose.yml (no Docker engine is needed for that), Caddy,
# the TLS reverse proxy the tests put in front of the server, and the offscreen GL libraries
# MuJoCo renders with.
missing=""
command -v chromium >/dev/null 2>&1 || missing="$missing chromium"
command -v docker-compose >/dev/null 2>&1 || missing="$missing docker-compose"
command -v caddy >/dev/null 2>&1 || missing="$missing caddy"
# offscreen OpenGL for the MuJoCo envs' images: EGL (Mesa), with OSMesa as the fallback
ldconfig -p 2>/dev/null | grep -q "libEGL.so.1" || missing="$missing libegl1"
ldconfig -p 2>/dev/null | grep -q "libOSMesa.so" || missing="$missing libosmesa6"
if [ -n "$missing" ] && command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q $missing >/dev/null \
        || { $SUDO apt-get update -q >/dev/null && $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q $missing >/dev/null; } \
        || echo "warning: could not install$missing; the tests that need them will fail" >&2
fi
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.huge-setup-stamp
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt scripts/setup.sh ]; then
    exit 0
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch first and pinned: the CPU wheel of 2.13.0 lies on disk; anything else pulls a CUDA build.
.venv/bin/python -m pip install --quiet "torch==2.13.0"
.venv/bin/python -m pip install --quiet -e ".[trainer,distributed,dev]"
touch "$stamp"
echo "setup done: .venv ready (activate with 'source .venv/bin/activate')"
