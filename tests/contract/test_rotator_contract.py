"""The Rotator contract: lifecycle gating, motion, stop and state, for every implementation."""

from __future__ import annotations

import math
from typing import Any

import pytest

from drivers.errors import DriverStateError
from drivers.protocols import DeviceState, Rotator
from tests.contract.conftest import factories, wait

pytestmark = pytest.mark.parametrize(
    "device",
    [f for _, f in factories("rotator")],
    ids=[n for n, _ in factories("rotator")],
    indirect=True,
)


@pytest.mark.asyncio
async def test_lifecycle_and_gating(device: Any) -> None:
    assert isinstance(device, Rotator)
    assert device.state is DeviceState.DISCONNECTED
    info = await device.connect()
    assert info.role == "rotator" and device.state is DeviceState.CONNECTED
    with pytest.raises(DriverStateError):
        await device.command_speed(1.0)
    await device.enable()
    assert device.state is DeviceState.ENABLED
    await device.disable()
    assert device.state is DeviceState.CONNECTED
    await device.disconnect()
    assert device.state is DeviceState.DISCONNECTED


@pytest.mark.asyncio
async def test_speed_then_stop_holds_the_shaft(device: Any) -> None:
    await device.connect()
    await device.enable()
    start = (await device.read_state()).angle_rad
    await device.command_speed(math.radians(90.0))
    await wait(device, 1.0)
    moving = await device.read_state()
    assert moving.angle_rad - start > math.radians(30.0)
    await device.stop()
    await wait(device, 0.5)
    held = (await device.read_state()).angle_rad
    await wait(device, 0.5)
    assert (await device.read_state()).angle_rad == pytest.approx(held, abs=math.radians(0.5))


@pytest.mark.asyncio
async def test_position_with_a_speed_limit(device: Any) -> None:
    await device.connect()
    await device.enable()
    start = (await device.read_state()).angle_rad
    target = start + math.radians(45.0)
    await device.command_position(target, math.radians(180.0))
    await wait(device, 1.0)
    state = await device.read_state()
    assert state.angle_rad == pytest.approx(target, abs=math.radians(1.0))
    assert abs(state.speed_rad_s) < math.radians(5.0)


@pytest.mark.asyncio
async def test_bad_command_changes_nothing(device: Any) -> None:
    await device.connect()
    await device.enable()
    before = (await device.read_state()).angle_rad
    with pytest.raises(ValueError, match="speed"):
        await device.command_speed(float("nan"))
    assert (await device.read_state()).angle_rad == pytest.approx(before, abs=1e-6)
