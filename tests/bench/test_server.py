"""A tiny `huge bench server` run: real uvicorn + PostgreSQL + Redis, bounded and on loopback."""

import pytest
from rich.console import Console

from huge.bench.server import run_server_bench
from tests.utils.live_server import free_port
from tests.utils.services import PG_ADMIN_DSN, REDIS_URL, redis_or_fail


@pytest.mark.slow
def test_bench_server_counts_every_label_once(tmp_path):
    redis_or_fail()
    bench_file = tmp_path / "BENCH.md"
    results = run_server_bench(levels=[5], seconds=3, workers=1, port=free_port(), database_admin_url=PG_ADMIN_DSN,
                               redis_url=REDIS_URL, kept=tmp_path / "kept", benchmarks_file=bench_file,
                               console=Console(quiet=True))
    assert results[0].labels > 0 and not results[0].errors
    text = bench_file.read_text()
    assert "Count check (passed)" in text and "| 5 |" in text
