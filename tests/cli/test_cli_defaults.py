"""The CLI's choices and defaults come from their one source (envs.registry, Mode, TrainConfig)."""

import inspect

import pytest
import typer

from envs import ENVS
from huge.cli import ModeName, _env_name, train
from trainer.breadcrumbs import Mode
from trainer.config import TrainConfig


def test_env_and_mode_choices_are_the_registry_and_the_mode_enum():
    assert all(_env_name(name) == name for name in ENVS)
    assert _env_name("examples.reacher:ReacherEnv") and _env_name("gym:FetchReach-v4")  # a user's task
    with pytest.raises(typer.Exit):
        _env_name("fourrooms")
    assert [m.value for m in ModeName] == [m.value for m in Mode]


def test_train_defaults_are_train_configs():
    defaults = {name: p.default for name, p in inspect.signature(train).parameters.items()}
    config = TrainConfig()
    assert defaults["max_env_steps"] == config.max_env_steps == 40_000
    assert defaults["env"] is None and defaults["mode"] == config.mode  # (no --env: the config's, else four_rooms)
    for cli, field in (("feedback", "feedback"), ("seed", "seed"), ("stop_on_success", "stop_on_success"),
                       ("noise", "noise_std"), ("mistake_prob", "mistake_prob"), ("skip_prob", "skip_prob"),
                       ("redis_url", "redis_url"), ("label_timeout", "label_timeout_s")):
        assert defaults[cli] == getattr(config, field), cli
