"""RMDMotor against SimRMDDevice on python-can's virtual bus, in both protocol generations.

Every test runs the driver's real encode/send/receive/decode path against a simulated motor
that answers frame by frame. Time is a SimClock paced at real time, because the bus and the
reply timeouts are real. Tolerances: angles and speeds are quantised by the protocol (0.01°
for 0x92, 1 dps for 0x9C); the simulated shaft follows its speed and acceleration limits
exactly; time windows allow ``SLACK_S`` for scheduling on a loaded shared host, and never let
an early answer pass. Outside the tests of the watchdogs themselves, the motor's watchdog and
the host-silence window are set wide (1 s, 2 s): a stalled test process would otherwise trip
them, as it would trip a real motor.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import can
import pytest
import pytest_asyncio
from can.interfaces import virtual as can_virtual

from drivers import rmd_protocol as rp
from drivers.clock import perf_seconds
from drivers.errors import (
    DeviceFaultError,
    DriverConnectionError,
    DriverProtocolError,
    DriverStateError,
    DriverTimeoutError,
)
from drivers.protocols import DeviceState, Rotator
from drivers.rmd import _ENCODER_READ_WITHIN_S, RMDMotor
from simulators.clock import SimClock
from simulators.motor import SimMotor
from simulators.parameters import MotorParams
from simulators.rmd_device import SimRMDDevice
from tests.contract import test_rotator_contract as contract

GENERATIONS = pytest.mark.parametrize("generation", ["v1", "v4"])
PARAMS = MotorParams()
A_MAX = math.radians(PARAMS.max_accel_dps2)
LSB_92 = math.radians(0.01)  # 0x92 multi-turn angle resolution
LSB_9C = math.radians(1.0)  # 0x9C speed resolution
REPLY_TIMEOUT_S = 0.25  # far above the sub-ms answer, so host hiccups never fail a test
SLACK_S = 0.25  # scheduling latency allowed on a loaded 2-core host (stalls of 0.15 s seen)
_numbers = itertools.count()


@dataclass
class Rig:
    sim: SimRMDDevice
    motor: RMDMotor
    clock: SimClock
    channel: str

    async def wait(self, seconds: float) -> None:
        await self.clock.sleep_until(self.clock.now() + seconds)

    def commands(self) -> list[int]:
        return [data[0] for _, data in self.sim.requests]


RigFactory = Callable[..., Awaitable[Rig]]


@pytest_asyncio.fixture
async def rig_factory(request: pytest.FixtureRequest) -> AsyncIterator[RigFactory]:
    """Makes (sim, driver) pairs on unique virtual channels; closes them and checks for leaks."""
    made: list[Rig] = []

    async def make(generation: str, sim_kwargs: dict[str, Any] | None = None, **kw: Any) -> Rig:
        channel = f"rmd-{request.node.nodeid}-{next(_numbers)}"
        clock = SimClock(pace=1.0)
        sim = SimRMDDevice(channel, generation, clock, **(sim_kwargs or {}))  # type: ignore[arg-type]
        await sim.start()
        kw.setdefault("reply_timeout_s", REPLY_TIMEOUT_S)
        kw.setdefault("watchdog_ms", 1000)
        kw.setdefault("host_silence_s", 2.0)
        motor = RMDMotor(channel, interface="virtual", clock=clock, **kw)
        rig = Rig(sim, motor, clock, channel)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        await rig.motor.disconnect()
        await rig.sim.close()
    assert [r.channel for r in made if r.channel in can_virtual.channels] == []  # buses closed
    readers = [t.name for t in threading.enumerate() if any(r.channel in t.name for r in made)]
    assert readers == []  # every Notifier reader thread joined
    others = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
    assert others == []  # no background task outlives its device


async def enabled(make: RigFactory, generation: str, **kw: Any) -> Rig:
    rig = await make(generation, **kw)
    await rig.motor.connect()
    await rig.motor.enable()
    return rig


# --- connect -------------------------------------------------------------------------------


@GENERATIONS
@pytest.mark.asyncio
async def test_connect_detects_the_generation(rig_factory: RigFactory, generation: str) -> None:
    rig = await rig_factory(generation)
    assert isinstance(rig.motor, Rotator)
    info = await rig.motor.connect()
    assert rig.motor.state is DeviceState.CONNECTED
    assert info.role == "rotator" and info.implementation == "rmd"
    assert info.details["generation"] == generation == rig.motor.generation
    assert rig.commands()[0] == rp.Command.READ_STATUS_1
    if generation == "v4":
        assert info.details["firmware"] == "2022-02-06"
        assert info.details["model"] == "L90SIM"
        assert rig.commands() == [0x9A, 0xB2, 0xB5]
    else:
        assert info.details["firmware"].startswith("unknown")
        assert rig.commands() == [0x9A]  # no V4-only command sent to a V1 motor


@GENERATIONS
@pytest.mark.asyncio
async def test_connect_times_out_naming_id_and_channel(
    rig_factory: RigFactory, generation: str
) -> None:
    timeout = 0.05
    rig = await rig_factory(generation, reply_timeout_s=timeout)
    rig.sim.silent = True
    t0 = perf_seconds()
    with pytest.raises(DriverTimeoutError, match="motor id 1") as raised:
        await rig.motor.connect()
    elapsed = perf_seconds() - t0
    assert rig.channel in str(raised.value) and "0x141" in str(raised.value)
    assert timeout <= elapsed <= timeout + SLACK_S
    assert rig.motor.state is DeviceState.DISCONNECTED
    assert rig.channel in can_virtual.channels  # only the sim's bus is still open
    await rig.sim.close()
    assert rig.channel not in can_virtual.channels  # the driver closed its bus on failure


@pytest.mark.asyncio
async def test_connect_to_a_motor_with_error_flags_faults(rig_factory: RigFactory) -> None:
    rig = await rig_factory("v4")
    rig.sim.inject_over_temperature()
    info = await rig.motor.connect()
    assert info.details["errors"] == "over_temperature"
    assert rig.motor.state is DeviceState.FAULT


# --- motion --------------------------------------------------------------------------------


@GENERATIONS
@pytest.mark.asyncio
async def test_speed_turns_the_shaft_counter_clockwise(
    rig_factory: RigFactory, generation: str
) -> None:
    rig = await enabled(rig_factory, generation)
    speed = 2.0
    t0 = rig.clock.now()
    await rig.motor.command_speed(speed)
    await rig.wait(0.2)
    state = await rig.motor.read_state()
    elapsed = rig.clock.now() - t0
    # The wire carries clockwise-positive 0.01 dps: a CCW command is a negative count.
    sent = next(data for _, data in rig.sim.requests if data[0] == rp.Command.SPEED)
    assert int.from_bytes(sent[4:8], "little", signed=True) == round(-math.degrees(speed) * 100)
    sent_speed = math.radians(round(math.degrees(speed) * 100) / 100)  # in 0.01 dps steps
    assert rig.sim.motor.mode == "speed"
    assert rig.sim.motor.speed_rad_s == pytest.approx(sent_speed, abs=1e-12)
    assert state.speed_rad_s == pytest.approx(speed, abs=0.5 * LSB_9C)
    ramp = speed / A_MAX  # the shaft accelerates at the limit from rest
    assert speed * (0.2 - ramp) - LSB_92 <= state.angle_rad <= speed * elapsed + LSB_92
    assert state.temperature_c == 35.0 and state.voltage_v == pytest.approx(24.0)
    assert state.errors == () and state.error_flags == 0


@pytest.mark.asyncio
async def test_the_angle_is_stamped_between_its_request_and_its_reply(
    rig_factory: RigFactory,
) -> None:
    # The drive reads its encoder when the request arrives; the reply comes later (on a real
    # bus the host's receive path adds more). Stamped at the reply, a shaft rocking at
    # 12 rad/s was reported 0.4° (p90) from where it had been at the stamp.
    rig = await enabled(rig_factory, "v4")
    for _ in range(5):
        before = rig.clock.now()
        state = await rig.motor.read_state()
        after = rig.clock.now()
        asked = [t for t, d in rig.sim.requests if d[0] == rp.Command.READ_MULTI_TURN_ANGLE][-1]
        # The request left before it arrived, so the stamp is no later than the middle of
        # arrival and return, nor more than the drive's reading time after the arrival.
        latest = min(0.5 * (asked + after), asked + _ENCODER_READ_WITHIN_S)
        assert before <= state.t_s <= latest, (before, state.t_s, asked, after)


class _CoarseWorld:
    """Steps a shaft in whole 4 ms physics steps, as the simulated world does."""

    STEP_S = 0.004

    def __init__(self, motor: SimMotor) -> None:
        self.motor = motor
        self.t_s = 0.0

    def advance(self, t_s: float) -> None:
        while self.t_s + 0.5 * self.STEP_S < t_s:
            self.motor.step(self.STEP_S)
            self.t_s += self.STEP_S


@pytest.mark.asyncio
async def test_a_drive_in_a_stepped_world_reports_the_shaft_at_the_present(
    rig_factory: RigFactory,
) -> None:
    # The world's state is its last physics step's, up to 2 ms from the present; a real
    # encoder is read at the present. So the reported angle is where the shaft is when asked.
    motor = SimMotor(PARAMS)
    world = _CoarseWorld(motor)
    rig = await enabled(
        rig_factory,
        "v4",
        sim_kwargs={"motor": motor, "advance_to": world.advance, "state_t": lambda: world.t_s},
    )
    world.t_s = rig.clock.now()
    speed = 10.0
    await rig.motor.command_speed(speed)
    await rig.wait(speed / A_MAX + 0.05)  # past the ramp: turning at the speed
    for _ in range(20):
        state = await rig.motor.read_state()
        after = rig.clock.now()
        # The drive read its encoder between the 0x92 request's arrival and our receipt of the
        # reply (the last exchange of read_state: the world was not advanced after it). Where
        # the shaft was at those two instants, from the world's last step and the steady
        # speed: judged at the drive's instants, not at the driver's stamp, which a loaded
        # host's scheduling moves about.
        asked = [t for t, d in rig.sim.requests if d[0] == rp.Command.READ_MULTI_TURN_ANGLE][-1]
        lowest = motor.angle_rad + motor.speed_rad_s * (asked - world.t_s) - 0.5 * LSB_92
        highest = motor.angle_rad + motor.speed_rad_s * (after - world.t_s) + 0.5 * LSB_92
        assert lowest <= state.angle_rad <= highest, (lowest, state.angle_rad, highest)


@GENERATIONS
@pytest.mark.asyncio
async def test_position_reaches_the_target_within_the_speed_limit(
    rig_factory: RigFactory, generation: str
) -> None:
    rig = await enabled(rig_factory, generation, host_silence_s=2.0)
    target, limit = -1.5, 6.0
    t0 = rig.clock.now()
    await rig.motor.command_position(target, limit)
    # It lands on the target as sent (0.01° steps) and reports it exactly.
    expected = math.radians(round(math.degrees(target) * 100) / 100)
    top_speed, arrived = 0.0, math.nan
    while rig.clock.now() - t0 < 1.5:
        state = await rig.motor.read_state()
        top_speed = max(top_speed, abs(state.speed_rad_s))
        if state.speed_rad_s == 0.0 and abs(state.angle_rad - expected) < 1e-9:
            arrived = state.t_s - t0
            break
        await rig.wait(0.01)
    assert state.angle_rad == pytest.approx(expected, abs=1e-9)
    assert rig.sim.motor.encoder_angle_rad() == pytest.approx(expected, abs=1e-9)
    assert top_speed <= limit + 0.5 * LSB_9C
    # The limit held: no move is faster than the trapezoid at that speed and acceleration.
    assert arrived >= abs(target) / limit + limit / A_MAX


@GENERATIONS
@pytest.mark.asyncio
async def test_stop_holds_and_off_cuts_torque(rig_factory: RigFactory, generation: str) -> None:
    rig = await enabled(rig_factory, generation)
    await rig.motor.command_speed(3.0)
    await rig.wait(0.05)
    await rig.motor.stop()
    await rig.wait(0.1)  # 3 rad/s stops in 24 ms at the acceleration limit
    held = await rig.motor.read_state()
    assert held.speed_rad_s == 0.0 and rig.sim.motor.mode == "stopped"
    await rig.wait(0.05)
    assert (await rig.motor.read_state()).angle_rad == held.angle_rad
    await rig.motor.off()
    assert rig.sim.motor.mode == "off"
    assert rig.commands().count(rp.Command.MOTOR_STOP) == 1
    if generation == "v1":
        assert rp.Command.MOTOR_RUN in rig.commands()  # 0x88 at enable


@GENERATIONS
@pytest.mark.asyncio
async def test_motion_is_refused_outside_enabled(rig_factory: RigFactory, generation: str) -> None:
    rig = await rig_factory(generation)
    with pytest.raises(DriverStateError):
        await rig.motor.command_speed(1.0)
    with pytest.raises(DriverStateError):
        await rig.motor.stop()  # not even stop while disconnected
    await rig.motor.connect()
    with pytest.raises(DriverStateError, match="ENABLED"):
        await rig.motor.command_speed(1.0)
    with pytest.raises(DriverStateError, match="ENABLED"):
        await rig.motor.command_position(1.0, 1.0)
    await rig.motor.stop()  # allowed while CONNECTED
    await rig.motor.read_state()  # so is reading
    assert rp.Command.SPEED not in rig.commands()
    assert rp.Command.POSITION not in rig.commands()
    assert rig.sim.motor.mode == "stopped"


# --- faults --------------------------------------------------------------------------------


@GENERATIONS
@pytest.mark.asyncio
async def test_error_flags_fault_until_disable(rig_factory: RigFactory, generation: str) -> None:
    rig = await enabled(rig_factory, generation, status_period_s=0.0)
    await rig.motor.command_speed(2.0)
    rig.sim.inject_over_temperature()
    state = await rig.motor.read_state()
    assert state.errors == ("over_temperature",)
    assert state.temperature_c == 90.0
    assert rig.motor.state is DeviceState.FAULT
    assert "over_temperature" in str(rig.motor.fault_reason)
    with pytest.raises(DeviceFaultError, match="over_temperature"):
        await rig.motor.command_speed(1.0)
    with pytest.raises(DriverStateError, match="disable"):
        await rig.motor.enable()
    if generation == "v4":
        # The condition persists: disable acknowledges, but enable refuses again.
        await rig.motor.disable()
        assert rig.motor.state is DeviceState.CONNECTED
        with pytest.raises(DeviceFaultError, match="over_temperature"):
            await rig.motor.enable()
        rig.sim.clear_error_flags()  # it cooled down
        await rig.motor.disable()
    else:
        await rig.motor.disable()  # V1: 0x9B clears the flags
        assert rig.commands()[-1] == rp.Command.CLEAR_ERRORS
    assert rig.motor.state is DeviceState.CONNECTED and rig.motor.fault_reason is None
    await rig.motor.enable()
    await rig.motor.command_speed(1.0)
    assert rig.sim.motor.mode == "speed"


@GENERATIONS
@pytest.mark.asyncio
async def test_no_reply_times_out_within_the_timeout(
    rig_factory: RigFactory, generation: str
) -> None:
    timeout = 0.05
    rig = await rig_factory(generation, reply_timeout_s=timeout)
    await rig.motor.connect()
    rig.sim.silent = True
    t0 = perf_seconds()
    with pytest.raises(DriverTimeoutError, match="no reply to 0x9C"):
        await rig.motor.read_state()
    assert timeout <= perf_seconds() - t0 <= timeout + SLACK_S
    assert rig.motor.state is DeviceState.CONNECTED  # read-only: nothing moved
    rig.sim.silent = False
    await rig.motor.enable()
    rig.sim.silent = True
    with pytest.raises(DriverTimeoutError, match="no reply to 0xA2"):
        await rig.motor.command_speed(1.0)
    assert rig.motor.state is DeviceState.FAULT  # a motion command's fate is unknown


@pytest.mark.asyncio
async def test_a_reply_on_a_wrong_id_is_ignored(rig_factory: RigFactory) -> None:
    rig = await rig_factory("v4", reply_timeout_s=0.05)
    await rig.motor.connect()
    rig.sim.reply_id_offset = 1  # another motor's id (0x242)
    with pytest.raises(DriverTimeoutError):
        await rig.motor.read_state()
    rig.sim.reply_id_offset = 0
    state = await rig.motor.read_state()  # the late, wrong-id frames did not confuse it
    assert state.errors == ()


@pytest.mark.asyncio
async def test_a_reply_with_another_command_byte_is_a_protocol_error(
    rig_factory: RigFactory,
) -> None:
    rig = await enabled(rig_factory, "v1")
    rig.sim.wrong_command_byte = True
    with pytest.raises(DriverProtocolError, match=r"reply to 0xA2 .* command byte 0xA3"):
        await rig.motor.command_speed(1.0)
    assert rig.motor.state is DeviceState.ENABLED
    rig.sim.wrong_command_byte = False
    await rig.motor.command_speed(1.0)


@GENERATIONS
@pytest.mark.asyncio
async def test_a_bus_off_error_frame_is_a_connection_error(
    rig_factory: RigFactory, generation: str
) -> None:
    rig = await enabled(rig_factory, generation)
    rig.sim.error_frame_class = 0x040  # CAN_ERR_BUSOFF
    t0 = perf_seconds()
    with pytest.raises(DriverConnectionError, match="bus_off"):
        await rig.motor.command_speed(1.0)
    assert perf_seconds() - t0 < REPLY_TIMEOUT_S  # at once, not after the timeout
    assert rig.motor.state is DeviceState.FAULT
    assert "bus_off" in str(rig.motor.fault_reason)


@pytest.mark.asyncio
async def test_unacknowledged_frames_then_silence_is_a_connection_error(
    rig_factory: RigFactory,
) -> None:
    rig = await rig_factory("v4", reply_timeout_s=0.05)
    await rig.motor.connect()
    rig.sim.error_frame_class = 0x020  # CAN_ERR_ACK: nobody acknowledged
    with pytest.raises(DriverConnectionError, match=r"no reply .* no_acknowledgement"):
        await rig.motor.read_state()


@pytest.mark.asyncio
async def test_a_can_error_on_send_is_a_connection_error(
    rig_factory: RigFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = await enabled(rig_factory, "v4")
    original = can_virtual.VirtualBus.send

    def failing_send(self: can_virtual.VirtualBus, msg: can.Message, timeout: Any = None) -> None:
        if msg.arbitration_id == rp.request_id(1):  # the driver's requests, not the replies
            raise can.CanOperationError("Transmit buffer full")
        original(self, msg, timeout)

    monkeypatch.setattr(can_virtual.VirtualBus, "send", failing_send)
    with pytest.raises(DriverConnectionError, match="Transmit buffer full"):
        await rig.motor.command_speed(1.0)
    assert rig.motor.state is DeviceState.FAULT
    await rig.motor.disconnect()  # every frame fails: still no exception
    assert rig.motor.state is DeviceState.DISCONNECTED


# --- the watchdogs -------------------------------------------------------------------------


@GENERATIONS
@pytest.mark.asyncio
async def test_host_silence_stops_the_motor(
    rig_factory: RigFactory, monkeypatch: pytest.MonkeyPatch, generation: str
) -> None:
    silence = 0.5
    # The last exchange is slow: its reply reaches the host this long after the call (a
    # loaded host, a busy bus). More than SLACK_S, so a window counted from the reply instead
    # of the call ends after the bound below whatever the scheduling; less than the window,
    # so the stop still falls due while nothing is in flight.
    delay = SLACK_S + 0.05
    rig = await enabled(rig_factory, generation, host_silence_s=silence)
    for _ in range(8):  # a host streaming set-points well inside the window is never stopped
        await rig.motor.command_speed(1.0)
        await rig.wait(0.02)
    assert rig.motor.host_silence_stops == 0 and rig.sim.motor.mode == "speed"
    slow_reply = True
    reply_within = RMDMotor._reply_within

    async def delayed(self: RMDMotor, reader: Any, command: int, timeout_s: float) -> bytes:
        data = await reply_within(self, reader, command, timeout_s)
        if slow_reply and command == rp.Command.SPEED:
            await asyncio.sleep(delay)
        return data

    monkeypatch.setattr(RMDMotor, "_reply_within", delayed)
    # The silence runs from the host's last call, not from when that exchange ended.
    last_call = rig.clock.now()
    await rig.motor.command_speed(1.0)
    slow_reply = False
    assert rig.clock.now() - last_call >= delay
    await rig.wait(silence + SLACK_S + 0.05)
    assert rig.motor.host_silence_stops == 1
    assert rig.sim.motor.mode == "stopped" and rig.motor.state is DeviceState.ENABLED
    last_speed = max(t for t, data in rig.sim.requests if data[0] == rp.Command.SPEED)
    stop_t = max(t for t, data in rig.sim.requests if data[0] == rp.Command.MOTOR_STOP)
    assert last_call <= last_speed < stop_t
    assert silence - 0.005 <= stop_t - last_call <= silence + SLACK_S
    await rig.motor.command_speed(1.0)  # the host is back: motion resumes
    assert rig.sim.motor.mode == "speed"


@pytest.mark.asyncio
async def test_v4_watchdog_is_armed_at_enable_and_disarmed_at_disable(
    rig_factory: RigFactory,
) -> None:
    rig = await rig_factory("v4", watchdog_ms=300, host_silence_s=None)
    await rig.motor.connect()
    assert rig.sim.watchdog_settings == []
    await rig.motor.enable()
    assert rig.sim.watchdog_settings == [300]
    await rig.wait(0.75)  # idle but ENABLED: the driver's keep-alive holds the watchdog off
    assert rig.sim.watchdog_trips == 0 and rig.motor.state is DeviceState.ENABLED
    await rig.motor.disable()
    assert rig.sim.watchdog_settings == [300, 0]
    v1 = await rig_factory("v1", watchdog_ms=200)
    await v1.motor.connect()
    await v1.motor.enable()
    await v1.motor.disable()
    assert rp.Command.COMM_WATCHDOG not in v1.commands()


@GENERATIONS
@pytest.mark.asyncio
async def test_a_host_stall_past_a_reply_deadline_does_not_fault_a_healthy_motor(
    rig_factory: RigFactory, generation: str
) -> None:
    timeout = 0.05
    rig = await enabled(rig_factory, generation, reply_timeout_s=timeout)
    reading = asyncio.create_task(rig.motor.read_state())
    await asyncio.sleep(0)  # the request is on the bus; its reply deadline runs
    rig.clock.wait_until(rig.clock.now() + 3 * timeout)  # the process is away: nothing is read
    state = await reading
    assert rig.motor.state is DeviceState.ENABLED, rig.motor.fault_reason
    assert state.error_flags == 0
    rig.sim.silent = True  # a motor that is really silent still faults, one deadline later
    commanding = asyncio.create_task(rig.motor.command_speed(1.0))
    await asyncio.sleep(0)
    rig.clock.wait_until(rig.clock.now() + 3 * timeout)
    with pytest.raises(DriverTimeoutError, match="no reply to 0xA2"):
        await commanding
    assert rig.motor.state is DeviceState.FAULT


@GENERATIONS
@pytest.mark.asyncio
async def test_a_stop_does_not_wait_behind_a_request_in_flight(
    rig_factory: RigFactory, generation: str
) -> None:
    rig = await enabled(rig_factory, generation, reply_timeout_s=0.1)
    await rig.motor.command_speed(2.0)
    rig.sim.silent = True  # the next request gets no reply: it holds the bus's turn
    reading = asyncio.create_task(rig.motor.read_state())
    await asyncio.sleep(0)
    stopping = asyncio.create_task(rig.motor.stop())
    await rig.wait(0.02)
    # The stop's frame reached the motor while the read still waited for its reply.
    assert not reading.done() and not stopping.done()
    assert rig.commands()[-2:] == [0x9C, 0x81]
    rig.sim.silent = False
    with pytest.raises(DriverTimeoutError, match="no reply to 0x9C"):
        await reading
    await stopping  # sent again in turn, and answered
    assert rig.commands()[-1] == 0x81
    assert rig.sim.motor.mode == "stopped"


@pytest.mark.asyncio
async def test_v4_watchdog_cuts_the_output_when_the_host_freezes(
    rig_factory: RigFactory,
) -> None:
    rig = await enabled(rig_factory, "v4", watchdog_ms=150, host_silence_s=None)
    await rig.motor.command_speed(2.0)
    rig.clock.wait_until(rig.clock.now() + 0.4)  # the whole process stalls (blocks the loop)
    with pytest.raises(DeviceFaultError, match="watchdog"):
        await rig.motor.command_speed(2.0)
    assert rig.sim.watchdog_trips == 1
    assert rig.sim.motor.mode == "off"  # output cut, and the echoed command not executed
    assert rig.motor.state is DeviceState.FAULT
    await rig.motor.disable()
    await rig.motor.enable()
    assert rig.sim.watchdog_settings == [150, 0, 150]
    await rig.motor.command_speed(2.0)
    assert rig.sim.motor.mode == "speed"


# A real drive may lose its 0xF1 notice on the bus, or not send one (firmwares differ): each
# sign of the trip alone makes the driver FAULT.


@pytest.mark.asyncio
async def test_v4_watchdog_trip_is_caught_from_the_echo_alone_when_no_0xf1_comes(
    rig_factory: RigFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = await enabled(rig_factory, "v4", watchdog_ms=150, host_silence_s=None)
    send = rig.sim._send

    def no_notice(payload: bytes, *, notice: bool = False) -> None:
        if not notice:
            send(payload)

    monkeypatch.setattr(rig.sim, "_send", no_notice)
    await rig.motor.command_speed(2.0)
    rig.clock.wait_until(rig.clock.now() + 0.4)  # the whole process stalls
    with pytest.raises(DeviceFaultError, match="only echoed the command"):
        await rig.motor.command_speed(2.0)
    assert rig.sim.watchdog_trips == 1 and rig.sim.motor.mode == "off"
    assert rig.motor.state is DeviceState.FAULT


@pytest.mark.asyncio
async def test_v4_watchdog_trip_is_caught_from_0xf1_alone_when_the_command_is_answered(
    rig_factory: RigFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = await enabled(rig_factory, "v4", watchdog_ms=150, host_silence_s=None)
    send = rig.sim._send

    def answer_instead_of_echo(payload: bytes, *, notice: bool = False) -> None:
        # The drive answers the first command after the trip with an ordinary status reply
        # (without executing it) instead of echoing it.
        if not notice and payload[0] == rp.Command.SPEED and payload == rig.sim.requests[-1][1]:
            payload = rig.sim._status2(rp.Command.SPEED)
            assert not rp.is_echo(rig.sim.requests[-1][1], payload)
        send(payload, notice=notice)

    monkeypatch.setattr(rig.sim, "_send", answer_instead_of_echo)
    await rig.motor.command_speed(2.0)
    rig.clock.wait_until(rig.clock.now() + 0.4)  # the whole process stalls
    with pytest.raises(DeviceFaultError, match=r"0xF1 received"):
        await rig.motor.command_speed(2.0)
    assert rig.sim.watchdog_trips == 1 and rig.sim.motor.mode == "off"
    assert rig.motor.state is DeviceState.FAULT


@pytest.mark.asyncio
async def test_sim_v4_watchdog_frames(rig_factory: RigFactory) -> None:
    """The simulator alone, driven by hand: trip, 0xF1, echo of the first frame, recovery."""
    rig = await rig_factory("v4")
    bus = can.Bus(interface="virtual", channel=rig.channel)
    reader = can.AsyncBufferedReader()
    notifier = can.Notifier(bus, [reader], timeout=0.02, loop=asyncio.get_running_loop())

    async def ask(payload: bytes) -> bytes:
        bus.send(can.Message(arbitration_id=0x141, is_extended_id=False, data=payload))
        async with asyncio.timeout(REPLY_TIMEOUT_S):
            msg = await reader.get_message()
        assert msg.arbitration_id == 0x241
        return bytes(msg.data)

    try:
        assert await ask(rp.encode_watchdog(100)) == rp.encode_watchdog(100)
        speed = rp.encode_speed(1.0)
        assert (await ask(speed))[0] == rp.Command.SPEED and rig.sim.motor.mode == "speed"
        async with asyncio.timeout(0.1 + SLACK_S):
            notice = await reader.get_message()  # silence > 100 ms: the output is cut
        assert bytes(notice.data)[0] == rp.Command.WATCHDOG_TRIPPED
        assert rig.sim.motor.mode == "off" and rig.sim.watchdog_tripped
        assert await ask(speed) == speed  # only echoed...
        assert rig.sim.motor.mode == "off"  # ...not executed
        reply = await ask(speed)  # the next one, within 100 ms, is served
        assert reply != speed and rig.sim.motor.mode == "speed"
        assert await ask(rp.encode_watchdog(0)) == rp.encode_watchdog(0)
    finally:
        notifier.stop()
        bus.shutdown()


# --- disconnect ----------------------------------------------------------------------------


@GENERATIONS
@pytest.mark.asyncio
async def test_disconnect_makes_safe_and_never_raises(
    rig_factory: RigFactory, generation: str
) -> None:
    rig = await rig_factory(generation)
    await rig.motor.disconnect()  # never connected: nothing to do
    await rig.motor.connect()
    await rig.motor.enable()
    await rig.motor.command_speed(3.0)
    await rig.motor.disconnect()
    assert rig.motor.state is DeviceState.DISCONNECTED
    assert rig.sim.motor.mode == "off" and rig.sim.motor.speed_rad_s == 0.0  # stopped, then off
    tail = [rp.Command.MOTOR_OFF] + ([rp.Command.COMM_WATCHDOG] if generation == "v4" else [])
    assert rig.commands()[-len(tail) :] == tail  # torque off last (then 0xB3 disarmed)
    await rig.motor.disconnect()  # twice is fine

    silent = await rig_factory(generation, reply_timeout_s=0.05)
    await silent.motor.connect()
    await silent.motor.enable()
    silent.sim.silent = True
    t0 = perf_seconds()
    await silent.motor.disconnect()  # every request times out: logged, not raised
    assert perf_seconds() - t0 < 4 * 0.05 + SLACK_S
    assert silent.motor.state is DeviceState.DISCONNECTED

    bus_off = await rig_factory(generation)
    await bus_off.motor.connect()
    bus_off.sim.error_frame_class = 0x040
    with pytest.raises(DriverConnectionError):
        await bus_off.motor.read_state()
    await bus_off.motor.disconnect()
    assert bus_off.motor.state is DeviceState.DISCONNECTED


def test_constructor_refuses_bad_configuration() -> None:
    for kwargs, match in (
        ({"motor_id": 0}, "motor_id"),
        ({"motor_id": 33}, "motor_id"),
        ({"reply_timeout_s": 0.0}, "reply_timeout_s"),
        ({"watchdog_ms": 5}, "watchdog_ms"),
        ({"host_silence_s": -1.0}, "host_silence_s"),
    ):
        with pytest.raises(ValueError, match=match):
            RMDMotor("can0", **kwargs)


# --- the Rotator contract suite, run on this driver in both generations ---------------------


@pytest_asyncio.fixture(params=["v1", "v4"])
async def device(request: pytest.FixtureRequest, rig_factory: RigFactory) -> RMDMotor:
    # The contract lets a speed command run 1 s unattended: the factory's 2 s host-silence
    # window allows it (the driver's default, 0.3 s, would stop the motor after 0.3 s).
    rig = await rig_factory(request.param)
    return rig.motor


test_contract_lifecycle_and_gating = contract.test_lifecycle_and_gating
test_contract_speed_then_stop_holds_the_shaft = contract.test_speed_then_stop_holds_the_shaft
test_contract_position_with_a_speed_limit = contract.test_position_with_a_speed_limit
test_contract_bad_command_changes_nothing = contract.test_bad_command_changes_nothing
