"""The config tree composes for every profile and refuses bad keys and bad values by name."""

from __future__ import annotations

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ValidationError

from bihil.config import compose_config, to_dict


@pytest.mark.parametrize("profile", ["test", "quick", "paper"])
def test_every_profile_composes(profile):
    cfg = to_dict(compose_config([f"profile={profile}", "task=balls"]))
    assert cfg["profile"] == profile
    assert cfg["task"]["name"] == "balls"
    assert len(cfg["task"]["subtasks"]) == 12


def test_default_is_quick_balls():
    cfg = compose_config([])
    assert cfg.profile == "quick" and cfg.task.name == "balls"


def test_unknown_key_is_refused_by_name():
    with pytest.raises(ConfigCompositionException) as err:
        compose_config(["sim.not_a_key=1"])
    assert "not_a_key" in str(err.value.__cause__ or err.value)


def test_bad_value_type_is_refused_by_name():
    with pytest.raises((ConfigCompositionException, ValidationError)) as err:
        compose_config(["sim.camera.width=wide"])
    assert "width" in str(err.value.__cause__ or err.value)


def test_unknown_task_is_refused():
    with pytest.raises(ConfigCompositionException) as err:
        compose_config(["task=not_a_task"])
    assert "not_a_task" in str(err.value)
