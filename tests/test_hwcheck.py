"""`capnav hw check` and the station configuration it reads."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from server.cli import main
from server.config import ConfigError, load_config, parse_config
from server.daemon.station import Station
from tests.daemon.harness import config

ROOT = Path(__file__).resolve().parent.parent


def test_the_simulated_station_checks_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "check.json"
    assert main(["hw", "check", "--json", str(out)]) == 0
    reports = json.loads(out.read_text())
    assert [r["role"] for r in reports] == ["arm", "rotator", "magnetometers"]
    assert all(r["ok"] for r in reports)
    assert reports[2]["details"]["alive"] == "80/80"
    assert "ok" in capsys.readouterr().out


def test_unreachable_hardware_fails_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "station.toml"
    # Nothing listens on the loopback RTDE port, the CAN channel is a virtual one with no motor.
    config.write_text(
        '[arm]\nimplementation = "ur"\nhost = "127.0.0.1"\nconnect_timeout_s = 2.0\n'
        '[rotator]\nimplementation = "rmd"\ninterface = "virtual"\nchannel = "hwcheck-empty"\n'
        "reply_timeout_s = 0.05\n"
        "[magnetometers]\n"
        f'implementation = "ak8963"\nlayout = "{ROOT / "deploy" / "magnetometer-layout.json"}"\n'
    )
    assert main(["hw", "check", "--config", str(config)]) == 1
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert len(lines) == 3 and all("FAIL" in line for line in lines)
    assert "arm, rotator, magnetometers" in captured.err


def test_the_example_hardware_config_is_valid() -> None:
    config = load_config(ROOT / "deploy" / "station.example.toml")
    assert config.arm.implementation == "ur"
    assert config.rotator.implementation == "rmd"
    assert not config.simulated


@pytest.mark.parametrize(
    ("data", "where"),
    [
        ({"arm": {"implementation": "ur"}}, "host"),
        ({"rotator": {"implementation": "rmd", "motor_id": 40}}, "motor_id"),
        ({"rotator": {"implementation": "rmd", "chanel": "can0"}}, "chanel"),
        ({"simulation": {"pace": 0}}, "pace"),
        ({"magnetometers": {"implementation": "spi"}}, "magnetometers"),
        ({"extra": {}}, "extra"),
        # NaN compares false with every limit: a NaN plane would switch its check off.
        ({"safety": {"patient_plane_z_m": math.nan}}, "safety.patient_plane_z_m"),
        ({"safety": {"frame_age_s": math.inf}}, "safety.frame_age_s"),
        ({"safety": {"max_force_N": math.inf}}, "safety.max_force_N"),
        ({"safety": {"arm_reach_m": -1.0}}, "safety.arm_reach_m"),
        ({"safety": {"arm_min_reach_m": 0.9, "arm_reach_m": 0.8}}, "arm_min_reach_m"),
        ({"simulation": {"pace": math.inf}}, "simulation.pace"),
        ({"geometry": {"base_position_m": [math.nan, 0.0, 0.0]}}, "geometry.base_position_m"),
        ({"storage": {"directory": "/data/exams,2026"}}, "must not contain a comma"),
    ],
)
def test_bad_configs_name_the_key(data: dict[str, object], where: str) -> None:
    with pytest.raises(ConfigError, match=where):
        parse_config(data, "station.toml")


def test_a_closest_reach_beyond_the_arms_reach_is_refused(tmp_path: Path) -> None:
    # Only one end given: the config cannot judge it; the station does, with the arm's own
    # reach (the simulated UR5's 0.85 m), when the station is built, before it starts.
    with pytest.raises(ValueError, match="arm_min_reach_m must be below arm_reach_m"):
        Station(config(tmp_path, safety={"arm_min_reach_m": 0.9}))


def test_mixing_simulated_and_real_devices_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "mixed.toml"
    config.write_text('[arm]\nimplementation = "ur"\nhost = "127.0.0.1"\n')
    assert main(["hw", "check", "--config", str(config)]) == 2
    assert "mixing simulated and real" in capsys.readouterr().err
