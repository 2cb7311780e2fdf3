# The two entry points of the README. Both run the (idempotent) setup first.
.PHONY: setup up demo test lint

setup:
	./scripts/setup.sh

up: setup
	.venv/bin/huge up --crowd 20

demo: setup
	.venv/bin/huge train --env four_rooms --mode huge --feedback oracle --seed 0 \
		--max-env-steps 40000 --stop-on-success --out runs/demo

test: setup
	./scripts/test.sh

lint: setup
	.venv/bin/ruff check . && .venv/bin/mypy
