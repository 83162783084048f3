"""The config tree composes for every profile and refuses bad keys and bad values by name."""

from __future__ import annotations

import re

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


@pytest.mark.parametrize(
    "override", ["n_episodes=-1", "n_episodes=0", "aggregate.rounds=-2", "low.schedule.steps=0", "eval.video.trial=-2"]
)
def test_counts_below_their_minimum_are_refused_by_name(override):
    from bihil.config.counts import ConfigValueError

    with pytest.raises(ConfigValueError, match=f"{re.escape(override)} \\(it must be at least"):
        compose_config(["profile=test", override])


def test_counts_at_their_minimum_compose():
    cfg = to_dict(compose_config(["profile=test", "n_episodes=1", "aggregate.rounds=0", "eval.video.trial=-1"]))
    assert cfg["n_episodes"] == 1 and cfg["eval"]["video"]["trial"] == -1


def test_every_integer_key_has_a_range():
    """A new integer key is checked too: at least 0 unless it is listed as signed (a seed) or has a minimum."""
    from bihil.config.counts import MINIMUMS, SIGNED, integer_keys, minimum
    from bihil.config.schema import Config

    keys = set(integer_keys(Config))
    assert {"n_episodes", "aggregate.rounds", "high.schedule.steps", "runner.max_workers"} <= keys
    assert set(MINIMUMS) <= keys and SIGNED <= keys  # no entry names a key that does not exist
    assert minimum("aggregate.rounds") == 0 and minimum("n_episodes") == 1 and minimum("seed") is None


@pytest.mark.parametrize("task", ["balls", "cups", "pegs"])
@pytest.mark.parametrize("profile", ["test", "quick", "paper"])
def test_every_task_composes_with_every_profile(task, profile):
    cfg = to_dict(compose_config([f"task={task}", f"profile={profile}"]))
    assert cfg["task"]["name"] == task and cfg["profile"] == profile
    assert len(cfg["task"]["subtasks"]) == (12 if task == "balls" else 8)


def test_a_task_profile_file_wins_over_the_profile_and_the_command_line_over_both():
    """conf/task_profile/pegs_quick.yaml: a one-configuration task gets 20 trials (and pegs 42 demonstrations) under
    the quick profile; balls keeps the profile's values but its own low-level loss weights; an override on the command
    line still wins."""
    from pathlib import Path

    import bihil

    conf = Path(bihil.__file__).resolve().parents[1] / "conf" / "task_profile"
    for path in conf.glob("*.yaml"):  # every file names a task and a profile that exist
        task, profile = path.stem.rsplit("_", 1)
        assert (conf.parent / "task" / f"{task}.yaml").exists(), path
        assert (conf.parent / "profile" / f"{profile}.yaml").exists(), path
    pegs = to_dict(compose_config(["task=pegs"]))
    balls = to_dict(compose_config(["task=balls"]))
    assert (pegs["eval"]["trials_per_configuration"], pegs["n_episodes"], pegs["aggregate"]["rounds"]) == (20, 42, 0)
    assert (balls["eval"]["trials_per_configuration"], balls["n_episodes"]) == (10, 22)
    cups = to_dict(compose_config(["task=cups"]))  # conf/task_profile/cups_quick.yaml: pegs' budget and low level
    assert (cups["n_episodes"], cups["low"]["backbone_output_stride"], cups["eval"]["stall_s"]) == (42, 16, 30.0)
    assert cups["sim"]["operator"]["wobble_idle_rad"] == 0.02 and pegs["sim"]["operator"]["wobble_idle_rad"] == 0.0
    assert balls["low"]["backbone_output_stride"] == 32 and balls["eval"]["stall_s"] == 0.0
    assert not balls["low"]["relative_position"] and not cups["low"]["relative_position"]
    # conf/task_profile/{balls,cups}_quick.yaml: the angles weighted in the low-level loss; pegs keeps them alike
    weighted = {"position": 4.0, "velocity": 1.0, "effort": 1.0}
    assert balls["low"]["loss_weights"] == cups["low"]["loss_weights"] == weighted
    assert pegs["low"]["loss_weights"] == {"position": 1.0, "velocity": 1.0, "effort": 1.0}
    assert to_dict(compose_config(["task=balls", "profile=test"]))["low"]["loss_weights"]["position"] == 1.0
    assert to_dict(compose_config(["task=pegs", "aggregate.rounds=1"]))["aggregate"]["rounds"] == 1
    assert to_dict(compose_config(["task=pegs", "n_episodes=30"]))["n_episodes"] == 30
