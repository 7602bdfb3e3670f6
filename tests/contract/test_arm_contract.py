"""The Arm contract: lifecycle gating, servo streaming, stop and state, for every implementation."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from drivers.errors import DriverStateError
from drivers.protocols import Arm, DeviceState
from tests.contract.conftest import factories, wait

pytestmark = pytest.mark.parametrize(
    "device", [f for _, f in factories("arm")], ids=[n for n, _ in factories("arm")], indirect=True
)


@pytest.mark.asyncio
async def test_lifecycle_and_gating(device: Any) -> None:
    assert isinstance(device, Arm)
    info = await device.connect()
    assert info.role == "arm" and device.state is DeviceState.CONNECTED
    assert device.servo_rate_hz in (125.0, 500.0)
    state = await device.read_state()
    with pytest.raises(DriverStateError):
        await device.servo_l(state.tcp_position_base_m, state.tcp_rotation_base)
    await device.enable()
    assert device.state is DeviceState.ENABLED
    await device.disable()
    assert device.state is DeviceState.CONNECTED


@pytest.mark.asyncio
async def test_servo_streaming_moves_the_tool_and_stop_halts_it(device: Any) -> None:
    await device.connect()
    await device.enable()
    start = await device.read_state()
    target = start.tcp_position_base_m + np.array([0.0, 0.0, 0.01])
    for _ in range(100):
        await device.servo_l(target, start.tcp_rotation_base)
        await wait(device, 1.0 / device.servo_rate_hz * 5)
    moved = await device.read_state()
    np.testing.assert_allclose(moved.tcp_position_base_m, target, atol=1e-3)
    await device.stop()
    assert not moved.protective_stop


@pytest.mark.asyncio
async def test_state_is_a_proper_pose(device: Any) -> None:
    await device.connect()
    state = await device.read_state()
    R = state.tcp_rotation_base
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    assert state.tcp_position_base_m.shape == (3,)
