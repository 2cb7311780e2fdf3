"""The end-to-end claim, kept small: HuGE with a noiseless synthetic human solves FourRooms."""

import pytest

from trainer.config import TrainConfig
from trainer.loop import HuGE


@pytest.mark.slow
def test_huge_solves_four_rooms(tmp_path):
    cfg = TrainConfig.for_env("four_rooms", mode="huge", seed=0, max_env_steps=30_000, stop_on_success=True)
    summary = HuGE(cfg, tmp_path).train()
    assert summary["solved"], summary
    assert summary["success_rate"] >= 0.9 and summary["final_distance"] <= 0.05
    assert summary["env_steps_to_success"] <= 30_000 and 0 < summary["labels_used"] <= 600
