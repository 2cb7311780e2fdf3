"""``huge bench ...``: every benchmark, the runs they keep under docs/benchmarks/runs/, and the
page (BENCHMARKS.md) rebuilt from those runs."""
