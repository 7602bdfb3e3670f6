"""Device factories for the contract suites.

Each suite runs against every implementation listed here: the simulated station's devices
always; real hardware only when an environment variable names it (CAPNAV_HW_ARM=<host>,
CAPNAV_HW_ROTATOR=<socketcan channel>[:id], CAPNAV_HW_MAGNETOMETERS=<layout.json>), because a
contract test on hardware moves it.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
import pytest_asyncio

from simulators.clock import SimClock
from simulators.environments import load_scenario
from simulators.station import SimArmDevice, SimMagnetometerDevice, SimRotatorDevice, SimStation

Factory = Callable[[], Any]


def _sim(kind: type) -> Factory:
    def make() -> Any:
        station = SimStation(load_scenario("pvc-straight"), SimClock(pace=4.0), seed=0)
        return kind(station)

    return make


def hardware_factories(role: str) -> list[tuple[str, Factory]]:
    """Real devices named by the environment (none in CI)."""
    variable = {
        "arm": "CAPNAV_HW_ARM",
        "rotator": "CAPNAV_HW_ROTATOR",
        "magnetometers": "CAPNAV_HW_MAGNETOMETERS",
    }[role]
    if not os.environ.get(variable):
        return []
    from server.devices import hardware_device_from_env

    return [(f"hw-{role}", lambda: hardware_device_from_env(role, os.environ[variable]))]


async def wait(device: Any, seconds: float) -> None:
    """Let ``seconds`` pass on the device's time line (the station's clock, or real time)."""
    station = getattr(device, "station", None)
    if station is not None:
        await station.clock.sleep_until(station.clock.now() + seconds)
    else:
        await asyncio.sleep(seconds)


def factories(role: str) -> list[tuple[str, Factory]]:
    sims = {
        "arm": SimArmDevice,
        "rotator": SimRotatorDevice,
        "magnetometers": SimMagnetometerDevice,
    }
    return [("sim", _sim(sims[role])), *hardware_factories(role)]


@pytest_asyncio.fixture
async def device(request: pytest.FixtureRequest) -> AsyncIterator[Any]:
    """The device under test, connected-and-cleaned-up by the suite itself."""
    dev = request.param()
    try:
        yield dev
    finally:
        await dev.disconnect()
        station = getattr(dev, "station", None)
        if station is not None:
            await station.stop()
