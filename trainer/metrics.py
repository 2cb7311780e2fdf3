"""Metrics to CSV (one row per evaluation) and TensorBoard, with namespaced keys."""

from __future__ import annotations

import csv
from pathlib import Path

EVAL_COLUMNS = [
    "time/env_steps", "time/episodes", "time/wall_seconds",
    "eval/success_rate", "eval/final_distance", "eval/final_distance_median", "eval/reported_distance",
    "labels/used", "labels/answered", "labels/skipped",
    "goal_selector/accuracy", "losses/goal_selector", "losses/policy",
    "explore/reached_breadcrumb", "explore/stuck", "explore/breadcrumb_distance",
]


class MetricsLogger:
    """Appends evaluation rows to ``metrics.csv`` and every scalar to TensorBoard under ``tb/``."""

    def __init__(self, out_dir: Path, *, tensorboard: bool = True):
        self.csv_path = out_dir / "metrics.csv"
        self._tb_dir = out_dir / "tb"
        self._use_tb = tensorboard
        self._writer = None
        # a new run starts a new file; a resumed run rewrites it from its checkpoint's history
        with self.csv_path.open("w", newline="") as f:
            csv.writer(f).writerow(EVAL_COLUMNS)

    def _tb(self):
        if self._writer is None and self._use_tb:
            # imported on first use: slow to import, and readers of metrics.csv (the benches) need no torch
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self._tb_dir))
        return self._writer

    def scalars(self, values: dict[str, float], step: int) -> None:
        writer = self._tb()
        if writer is not None:
            for key, value in values.items():
                if value is not None:
                    writer.add_scalar(key, value, step)

    def eval_row(self, values: dict[str, float]) -> None:
        with self.csv_path.open("a", newline="") as f:
            csv.writer(f).writerow(["" if values.get(k) is None else values[k] for k in EVAL_COLUMNS])
        self.scalars(values, int(values["time/env_steps"]))

    def rewrite(self, rows: list[dict[str, float]]) -> None:
        with self.csv_path.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(EVAL_COLUMNS)
            for values in rows:
                writer.writerow(["" if values.get(k) is None else values[k] for k in EVAL_COLUMNS])

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def read_metrics(path: Path) -> list[dict[str, float]]:
    """The rows of metrics.csv; if an older file holds several runs, only the last one."""
    with path.open() as f:
        rows = [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(f)]
    start = 0
    for i in range(1, len(rows)):
        if rows[i]["time/env_steps"] < rows[i - 1]["time/env_steps"]:
            start = i
    return rows[start:]
