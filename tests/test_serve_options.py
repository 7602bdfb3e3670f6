"""``capnav serve``'s command-line overrides of the station configuration."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from server.commands.serve import configure

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "station.example.toml"


def _args(**overrides: object) -> argparse.Namespace:
    values: dict[str, object] = {
        "config": None,
        "host": None,
        "port": None,
        "pace": None,
        "scenario": None,
        "data": None,
        "motor_bus": None,
    }
    values.update(overrides)
    return argparse.Namespace(**values)


def test_the_simulated_motor_goes_on_the_virtual_bus_when_asked() -> None:
    assert configure(_args()).rotator.bus == "none"  # type: ignore[union-attr]
    config = configure(_args(motor_bus="virtual", pace=2.0))
    assert config.rotator.implementation == "sim"
    assert config.rotator.bus == "virtual"
    assert config.simulation.pace == 2.0


def test_a_hardware_station_refuses_the_simulated_bus_and_the_pace() -> None:
    with pytest.raises(ValueError, match="--motor-bus"):
        configure(_args(config=EXAMPLE, motor_bus="virtual"))
    with pytest.raises(ValueError, match="--pace"):
        configure(_args(config=EXAMPLE, pace=2.0))
