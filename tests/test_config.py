from __future__ import annotations

import pytest

from robot.config import Config, load_config, sim_config
from robot.errors import ConfigError


def write(tmp_path, text):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def test_defaults_load_and_a_file_overrides_only_what_it_names(tmp_path):
    assert load_config() == Config()
    cfg = load_config(write(tmp_path, "[safety]\nstop_distance_m = 0.4\n[path]\nhsv_low = [1, 2, 3]\n"))
    assert cfg.safety.stop_distance_m == 0.4
    assert cfg.path.hsv_low == (1, 2, 3)
    assert cfg.control == Config().control


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[safety]\nstop_distanc_m = 0.4\n", r"unknown key 'safety.stop_distanc_m' \(did you mean 'stop_distance_m'\?\)"),
        ("[saftey]\n", r"unknown key 'saftey' \(did you mean 'safety'\?\)"),
        ("[safety]\nstop_distance_m = -1\n", r"`safety.stop_distance_m` must be a number in \[0.05, 2\] m; got -1"),
        ("[loop]\nworkers = 2.5\n", r"`loop.workers` must be an integer in \[1, 8\]; got 2.5"),
        ("[loop]\ncamera_hz = true\n", r"`loop.camera_hz` must be a number"),
        ("[drivers]\nmotors = 'gpoi'\n", r"`drivers.motors` must be one of 'gpio', 'serial', 'sim'; got 'gpoi' \(did you mean 'gpio'\?\)"),
        ("[path]\nhsv_low = [1, 2]\n", r"`path.hsv_low` must be a list of 3 numbers"),
        ("[path]\nhsv_low = [1, 2, 300]\n", r"`path.hsv_low\[2\]` must be an integer in \[0, 255\]; got 300"),
        ("[safety]\nstop_distance_m = nan\n", r"got nan"),
        ("safety = 3\n", r"safety must be a table; got 3"),
        ("[safety\n", r"cannot read config"),
    ],
)
def test_bad_config_names_file_key_value_and_what_is_allowed(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml: config file not found"):
        load_config(tmp_path / "nope.toml")


def test_sim_config_selects_the_simulated_twins():
    drivers = sim_config().drivers
    assert (drivers.camera, drivers.sonar, drivers.motors) == ("sim", "sim", "sim")


def test_docs_config_page_lists_every_key_as_the_code_has_it():
    from pathlib import Path

    from robot.config import describe_markdown

    page = Path(__file__).resolve().parents[1] / "docs" / "config.md"
    assert page.read_text() == describe_markdown() + "\n", "regenerate docs/config.md (see its header)"
