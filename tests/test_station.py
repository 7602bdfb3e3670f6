"""The simulated station: one world behind three devices, and its injected faults."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from drivers.errors import DeviceFaultError, DriverConnectionError, DriverTimeoutError
from drivers.protocols import DeviceState
from drivers.types import SensorFlag
from simulators.clock import SimClock
from simulators.environments import load_scenario
from simulators.station import SimArmDevice, SimMagnetometerDevice, SimRotatorDevice, SimStation


def _station() -> SimStation:
    return SimStation(load_scenario("pvc-straight"), SimClock(pace=5.0), seed=2)


@pytest.mark.asyncio
async def test_the_three_devices_share_one_world() -> None:
    station = _station()
    motor, sensors = SimRotatorDevice(station), SimMagnetometerDevice(station)
    try:
        for device in (motor, sensors):
            await device.connect()
            await device.enable()
        before = await sensors.read_frame()
        await motor.command_speed(math.radians(360.0))
        await station.clock.sleep_until(station.clock.now() + 0.3)
        # read_frame() gives the OLDEST queued frame: the one after `before` may have been swept
        # before the command (a late background task queues several at once). The newest:
        after = await sensors.read_frame()
        for _ in range(sensors.frames_queued()):
            after = await sensors.read_frame()
        assert after.t_s > before.t_s + 0.25, (before.t_s, after.t_s)
        # The actuator turned: the field the array sees changed by far more than noise.
        assert abs(after.B_T - before.B_T).max() > 50e-6
        assert after.t_s > before.t_s
    finally:
        await station.stop()


@pytest.mark.asyncio
async def test_the_array_says_how_many_frames_wait_to_be_read() -> None:
    station = _station()
    sensors = SimMagnetometerDevice(station)
    try:
        await sensors.connect()
        await sensors.enable()
        first = await sensors.read_frame()
        await station.clock.sleep_until(station.clock.now() + 0.1)  # ten sweeps unread
        # Every sweep completed by now counts, whether or not the background task has run.
        # frames_queued() reads the clock itself, a moment after this line: bracket it.
        completed_before = int((station.clock.now() - first.t_s) / 0.01)
        queued = sensors.frames_queued()
        completed = int((station.clock.now() - first.t_s) / 0.01)
        # A frame is out a sweep and the sensors' jitter after its start, within a step.
        assert completed_before - 3 <= queued <= completed, (queued, completed_before, completed)
        frames = [await sensors.read_frame() for _ in range(queued)]
        assert [f.t_s for f in frames] == pytest.approx(
            [first.t_s + 0.01 * (k + 1) for k in range(queued)]
        )
    finally:
        await station.stop()


@pytest.mark.asyncio
async def test_injected_faults_reach_the_devices_with_a_reason() -> None:
    station = _station()
    arm, motor, sensors = (
        SimArmDevice(station),
        SimRotatorDevice(station),
        SimMagnetometerDevice(station, frame_timeout_s=0.2),
    )
    try:
        for device in (arm, motor, sensors):
            await device.connect()
            await device.enable()
        state = await arm.read_state()
        station.inject("arm_protective_stop")
        with pytest.raises(DeviceFaultError, match="protective stop"):
            await arm.servo_l(state.tcp_position_base_m, state.tcp_rotation_base)
        assert arm.state is DeviceState.FAULT
        station.inject("motor_fault")
        motor_state = await motor.read_state()
        assert motor_state.errors == ("over_temperature",)
        assert motor.state is DeviceState.FAULT and "over_temperature" in (motor.fault_reason or "")
        station.inject("sensor_dead:7")
        frame = await sensors.read_frame()
        while frame.flags[7] != SensorFlag.DEAD:  # frames queued before the fault
            frame = await sensors.read_frame()
        assert frame.B_T[7].tolist() == [0.0, 0.0, 0.0]
        station.inject("sensor_silence")
        sensors.station.frames.clear()
        with pytest.raises(DriverTimeoutError):
            await sensors.read_frame()
        station.inject("arm_disconnect")
        with pytest.raises(DriverConnectionError):
            await arm.read_state()
        station.clear()
        await arm.disable()
        assert arm.state is DeviceState.CONNECTED
    finally:
        await station.stop()


def test_unknown_faults_are_refused() -> None:
    station = _station()
    with pytest.raises(ValueError, match="fault"):
        station.inject("meteor")
    with pytest.raises(ValueError, match="sensor index"):
        station.inject("sensor_dead:80")
    assert station.faults == set() and station.dead_sensors == set()


@pytest.mark.asyncio
async def test_a_read_that_outlasts_its_timeout_in_a_host_pause_gets_the_frame_that_came() -> None:
    # The host pauses (a hypervisor, or a blocked event loop) while a read waits: when it
    # resumes, the read's timeout and the world's next sweep are due at once. The sweep is
    # there, so the read is no sensor loss.
    station = _station()
    sensors = SimMagnetometerDevice(station, frame_timeout_s=0.05)
    try:
        await sensors.connect()
        await sensors.enable()
        first = await sensors.read_frame()
        for _ in range(sensors.frames_queued()):
            first = await sensors.read_frame()
        read = asyncio.get_running_loop().create_task(sensors.read_frame())
        await asyncio.sleep(0)  # the read is waiting on an empty queue
        time.sleep(0.2)  # noqa: ASYNC251 - the pause: the event loop is away
        frame = await read
        assert frame.t_s > first.t_s
        # A real silence is still a timeout.
        station.inject("sensor_silence")
        for _ in range(sensors.frames_queued()):
            await sensors.read_frame()
        with pytest.raises(DriverTimeoutError, match=r"no frame within 0\.05 s"):
            await sensors.read_frame()
    finally:
        await station.stop()
