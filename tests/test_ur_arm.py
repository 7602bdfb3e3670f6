"""URArm against the fake UR controller, with ur_rtde's REAL clients in the worker process.

The fake (:mod:`simulators.fake_ur`) listens on 127.0.0.1:30004 (RTDE), 29999 (dashboard) and
30003 (script), the ports ur_rtde hard-codes, so one module-scoped fixture owns them and
every test resets it. The read path runs the real ``RTDEReceiveInterface``; the control path
runs the real ``RTDEControlInterface`` against the fake's emulation of the control script's
register handshake (the script itself cannot run here: what the controller does with a
command is the fake's :class:`SimArm`), and once with the worker's ``--fake-control``
stand-in, which tests the worker protocol one layer up. Every arm is disconnected and its
child checked gone by the ``arms`` fixture.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
import math
import os
import signal
import statistics
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import numpy as np
import pytest
import pytest_asyncio
from scipy.spatial.transform import Rotation

from drivers.clock import RealClock, perf_seconds
from drivers.errors import (
    DeviceFaultError,
    DriverConnectionError,
    DriverStateError,
    DriverTimeoutError,
)
from drivers.protocols import Arm, ArmState, DeviceState
from drivers.ur_arm import URArm, matrix_to_rotvec, rotvec_to_matrix
from simulators.arm import SimArm
from simulators.fake_ur import FakeURController
from simulators.parameters import ArmParams

HOST = "127.0.0.1"
# A pose with no symmetry, so a swapped or mis-typed field cannot pass unnoticed.
START_POSITION = np.array([0.12, -0.43, 0.31])
START_ROTVEC = np.array([0.3, -1.2, 2.0])
E_SERIES = (5, 11, 1, 108318)
LOCK_PATH = os.path.join(tempfile.gettempdir(), "capnav-fake-ur-ports.lock")
# Tight supervision for tests: the fake answers in microseconds.
FAST: dict[str, Any] = {"connect_timeout_s": 3.0, "stale_after_s": 0.15}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@contextlib.contextmanager
def _port_lock(timeout_s: float = 60.0) -> Iterator[None]:
    """Serialise test runs that need the fixed UR ports (two pytest runs on one machine)."""
    with open(LOCK_PATH, "w") as lock:
        t0 = time.monotonic()
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() - t0 > timeout_s:
                    pytest.fail(f"another test run held {LOCK_PATH} for {timeout_s:g} s")
                time.sleep(0.1)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@pytest.fixture(scope="module")
def fake_server() -> Iterator[FakeURController]:
    arm = SimArm(ArmParams(), START_POSITION, Rotation.from_rotvec(START_ROTVEC).as_matrix())
    fake = FakeURController(HOST, controller_version=E_SERIES, arm=arm)
    with _port_lock():
        try:
            fake.start()
        except OSError as error:
            pytest.fail(f"the fake UR controller needs ports 30004/29999/30003 free: {error}")
        try:
            yield fake
        finally:
            fake.stop()


@pytest.fixture
def fake(fake_server: FakeURController) -> Iterator[FakeURController]:
    fake_server.controller_version = E_SERIES
    fake_server.reset()
    yield fake_server
    assert fake_server.errors == []


@pytest_asyncio.fixture
async def arms() -> AsyncIterator[Callable[..., URArm]]:
    made: list[URArm] = []

    def make(**options: Any) -> URArm:
        arm = URArm(HOST, **{**FAST, **options})
        made.append(arm)
        return arm

    try:
        yield make
    finally:
        for arm in made:
            pid = arm.worker_pid
            await arm.disconnect()
            assert arm.state is DeviceState.DISCONNECTED and arm.worker_pid is None
            if pid is not None:
                assert not _pid_alive(pid), f"worker {pid} left behind"


async def _stream(
    arm: URArm, position: np.ndarray, rotation: np.ndarray, seconds: float
) -> list[float]:
    """servo_l at the servo rate for ``seconds``; the per-call times, s."""
    clock = RealClock()
    period = 1.0 / arm.servo_rate_hz
    t_next = clock.now()
    costs = []
    for _ in range(round(seconds / period)):
        t0 = perf_seconds()
        await arm.servo_l(position, rotation)
        costs.append(perf_seconds() - t0)
        t_next += period
        await clock.sleep_until(t_next)
    return costs


# --- reading ------------------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_read_only_connect_reads_the_pose_the_fake_streams(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    arm = arms()
    assert isinstance(arm, Arm)
    info = await arm.connect()
    assert arm.state is DeviceState.CONNECTED
    assert info.role == "arm" and info.implementation == "ur"
    assert info.details["controller_version"] == "5.11.1.108318"
    assert info.details["generation"] == "e-Series"
    assert arm.servo_rate_hz == 500.0
    assert info.details["robot_mode"] == "RUNNING" and info.details["safety_mode"] == "NORMAL"
    # The real client asked for the TCP pose at the e-Series rate, and nothing of control.
    assert fake.requested_frequencies == [500.0]
    assert "actual_TCP_pose" in fake.requested_outputs[0]
    assert fake.requested_inputs == [] and fake.scripts == []

    state = await arm.read_state()
    # Doubles cross the wire unchanged: the position is bit-exact; the rotation goes through
    # the fake's rotation vector and back (round-off only).
    np.testing.assert_array_equal(state.tcp_position_base_m, fake.arm.position_base)
    np.testing.assert_allclose(state.tcp_rotation_base, fake.arm.rotation_base, atol=1e-12)
    assert (state.robot_mode, state.safety_mode) == ("RUNNING", "NORMAL")
    assert not state.protective_stop and not state.emergency_stop
    with pytest.raises(DriverStateError):
        await arm.servo_l(state.tcp_position_base_m, state.tcp_rotation_base)


@pytest.mark.asyncio
async def test_a_cb3_controller_is_streamed_at_125_hz(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    fake.controller_version = (3, 15, 8, 106339)
    arm = arms()
    info = await arm.connect()
    assert arm.servo_rate_hz == 125.0 and info.details["generation"] == "CB3"
    # ur_rtde chose its RTDE frequency from the version the fake sent.
    assert fake.requested_frequencies == [125.0]


# --- failures of the link -------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_refused_connection_fails_quickly(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    fake.set_mode("refuse")
    arm = arms()
    t0 = perf_seconds()
    with pytest.raises(DriverConnectionError, match=r"127\.0\.0\.1.*refused"):
        await arm.connect()
    # Python start-up and the import of ur_rtde, then an immediate RST: well under a second.
    assert perf_seconds() - t0 < 1.0
    assert arm.state is DeviceState.DISCONNECTED and arm.worker_pid is None


async def _tick(counter: list[int]) -> None:
    while True:
        await asyncio.sleep(0.01)
        counter[0] += 1


@pytest.mark.asyncio
@pytest.mark.parametrize("probe", [True, False], ids=["probe", "ur_rtde-constructor-hangs"])
async def test_a_hanging_peer_times_out_while_the_loop_runs(
    fake: FakeURController, arms: Callable[..., URArm], probe: bool
) -> None:
    """With the probe the worker notices the silent peer itself; without it, ur_rtde's
    constructor hangs holding the worker's GIL and only the parent's timeout and kill save
    us. Either way the test's event loop keeps ticking."""
    fake.set_mode("hang")
    timeout = 1.0
    arm = arms(connect_timeout_s=timeout, probe=probe)
    ticks = [0]
    ticker = asyncio.get_running_loop().create_task(_tick(ticks))
    t0 = perf_seconds()
    try:
        with pytest.raises(DriverTimeoutError, match=r"127\.0\.0\.1"):
            await arm.connect()
    finally:
        ticker.cancel()
    elapsed = perf_seconds() - t0
    assert elapsed < timeout + 0.5
    if not probe:
        assert elapsed >= timeout  # it really hung until the parent gave up
    # A loop blocked for the whole wait would have ticked once at most; a live one ticks
    # every 10 ms (half of that allows for a loaded host).
    assert ticks[0] >= 0.5 * elapsed / 0.01
    assert arm.state is DeviceState.DISCONNECTED and arm.worker_pid is None


@pytest.mark.asyncio
async def test_a_crashed_worker_faults_the_arm(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    arm = arms()
    await arm.connect()
    pid = arm.worker_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    for _ in range(200):
        if arm.state is DeviceState.FAULT:
            break
        await asyncio.sleep(0.01)
    assert arm.state is DeviceState.FAULT
    assert "exited" in (arm.fault_reason or "")
    with pytest.raises(DriverConnectionError):
        await arm.read_state()
    with pytest.raises(DriverConnectionError):
        await arm.stop()
    # disable() from FAULT opens the link again with a new worker.
    await arm.disable()
    assert arm.state is DeviceState.CONNECTED and arm.worker_pid not in (None, pid)


@pytest.mark.asyncio
async def test_a_lost_link_faults_and_reconnect_recovers(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    arm = arms()
    await arm.connect()
    fake.drop_connections()
    await asyncio.sleep(0.05)
    with pytest.raises(DriverConnectionError, match="lost"):
        await arm.read_state()
    assert arm.state is DeviceState.FAULT
    await arm.reconnect()
    assert arm.state is DeviceState.CONNECTED
    state = await arm.read_state()
    np.testing.assert_array_equal(state.tcp_position_base_m, fake.arm.position_base)


@pytest.mark.asyncio
async def test_a_lost_link_while_streaming_faults_the_arm(
    fake: FakeURController, arms: Callable[..., URArm], caplog: pytest.LogCaptureFixture
) -> None:
    """ur_rtde's control interface reconnects (and re-uploads its script) by itself after a
    lost connection; its receive interface does not, and the worker refuses to stream on."""
    caplog.set_level(logging.DEBUG, logger="drivers.ur_arm")
    arm = arms(watchdog_hz=2.0)
    await arm.connect()
    await arm.enable()
    start = await arm.read_state()
    await _stream(arm, start.tcp_position_base_m, start.tcp_rotation_base, 0.02)
    fake.drop_connections()
    # The worker reports the lost link ("connection lost"); or ur_rtde's own reconnect
    # crashes it first (seen: status -11 inside "Robot is disconnected, reconnecting..."),
    # and the fault carries its last words ("Lost connection to robot"). Either way the arm
    # is faulted and says why: the reason the worker is a process of its own.
    with pytest.raises(DeviceFaultError, match=r"connection lost|Lost connection to robot"):
        await _stream(arm, start.tcp_position_base_m, start.tcp_rotation_base, 2.0)
    assert arm.state is DeviceState.FAULT
    # ur_rtde's reconnect chatter ("Reconnecting...", partly on std::cout) reached stderr,
    # and no reply line was corrupted.
    for _ in range(100):
        if any("reconnect" in r.getMessage().lower() for r in caplog.records):
            break
        await asyncio.sleep(0.01)
    assert any("reconnect" in r.getMessage().lower() for r in caplog.records)
    assert not [r for r in caplog.records if "bad line" in r.getMessage()]
    await arm.disable()  # a fresh child, read-only
    assert arm.state is DeviceState.CONNECTED
    assert not (await arm.read_state()).protective_stop


@pytest.mark.asyncio
async def test_stale_data_is_a_lost_link(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    arm = arms()
    await arm.connect()
    await arm.read_state()
    fake.set_streaming(False)
    await asyncio.sleep(0.3)  # twice stale_after_s
    with pytest.raises(DriverConnectionError, match="no fresh RTDE data"):
        await arm.read_state()
    assert arm.state is DeviceState.FAULT


@pytest.mark.asyncio
async def test_disconnect_never_raises(fake: FakeURController, arms: Callable[..., URArm]) -> None:
    arm = arms()
    await arm.disconnect()  # never connected
    fake.set_mode("refuse")
    with pytest.raises(DriverConnectionError):
        await arm.connect()
    await arm.disconnect()  # after a failed connect
    fake.set_mode("normal")
    await arm.connect()
    await arm.disconnect()
    await arm.disconnect()  # twice
    assert arm.state is DeviceState.DISCONNECTED


# --- safety ---------------------------------------------------------------------------------------


async def _state_once(arm: URArm, shown: Callable[[ArmState], bool]) -> ArmState:
    """The arm's state once it shows ``shown`` (the fake's change comes a few RTDE packages
    later, 2 ms apart; the host may pause for a hundred milliseconds), or after 1 s."""
    for _ in range(100):
        state = await arm.read_state()
        if shown(state):
            break
        await asyncio.sleep(0.01)
    return state


@pytest.mark.asyncio
async def test_a_protective_stop_faults_the_arm_with_the_reason(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    arm = arms()
    await arm.connect()
    await arm.enable()
    start = await arm.read_state()
    fake.trigger_protective_stop()
    state = await _state_once(arm, lambda s: s.protective_stop)
    assert state.protective_stop and state.safety_mode == "PROTECTIVE_STOP"
    assert arm.state is DeviceState.FAULT
    assert "protective stop" in (arm.fault_reason or "")
    assert "PROTECTIVE_STOP" in (arm.fault_reason or "")
    with pytest.raises(DeviceFaultError, match="protective stop"):
        await arm.servo_l(start.tcp_position_base_m, start.tcp_rotation_base)
    # Acknowledged once the robot is released: back to CONNECTED and healthy.
    fake.unlock_protective_stop()
    await _state_once(arm, lambda s: not s.protective_stop)
    await arm.disable()
    assert arm.state is DeviceState.CONNECTED
    assert not (await arm.read_state()).protective_stop
    assert arm.state is DeviceState.CONNECTED


@pytest.mark.asyncio
async def test_an_emergency_stop_faults_the_arm(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    arm = arms()
    await arm.connect()
    fake.set_emergency_stop(True)
    state = await _state_once(arm, lambda s: s.emergency_stop)
    assert state.emergency_stop and state.safety_mode == "ROBOT_EMERGENCY_STOP"
    assert arm.state is DeviceState.FAULT and "emergency stop" in (arm.fault_reason or "")
    with pytest.raises(DeviceFaultError):
        await arm.enable()


@pytest.mark.asyncio
async def test_a_protective_stop_during_streaming_stops_the_stream(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    """servoL itself keeps returning True while the paused script shows "ready": the worker's
    own safety check must refuse the target and fault the arm."""
    arm = arms()
    await arm.connect()
    await arm.enable()
    start = await arm.read_state()
    await _stream(arm, start.tcp_position_base_m, start.tcp_rotation_base, 0.02)
    fake.trigger_protective_stop("protective stop: collision (test)")
    with pytest.raises(DeviceFaultError, match="PROTECTIVE_STOP"):
        await _stream(arm, start.tcp_position_base_m, start.tcp_rotation_base, 0.5)
    assert arm.state is DeviceState.FAULT


# --- the control path -----------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_servo_streaming_through_the_real_control_interface(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    # A lenient watchdog: on a loaded CI host the worker can stall for 100+ ms, which a real
    # controller would (rightly) stop for; this test is about the stream, the next about that.
    arm = arms(watchdog_hz=2.0)
    await arm.connect()
    await arm.enable()
    assert arm.state is DeviceState.ENABLED
    # ur_rtde uploaded its script and armed the watchdog at our rate.
    assert len(fake.scripts) == 1 and "def " in fake.scripts[0]
    assert fake.program_running and fake.watchdog_hz == 2.0
    start = await arm.read_state()
    target = start.tcp_position_base_m + np.array([0.0, 0.0, 0.005])
    d0 = float(np.linalg.norm(target - fake.arm.position_base))

    costs = await _stream(arm, target, start.tcp_rotation_base, 0.4)
    await arm.kick_watchdog()  # a request after the stream: every servo reply has been read
    assert arm.state is DeviceState.ENABLED

    # The targets crossed the real client and the wire intact (doubles), with our servo
    # parameters, each followed by a watchdog kick.
    np.testing.assert_array_equal(fake.arm.target_position_base, target)
    # Targets still waiting when a newer one arrives are dropped by the worker (how many
    # depends on the host's load); the newest always goes out.
    servo = [c for c in fake.commands if c.name == "servoL"]
    assert 1 <= len(servo) <= len(costs)
    pose, (_speed, _accel, t_servo, lookahead, gain) = servo[-1].values[:6], servo[-1].values[6:]
    np.testing.assert_array_equal(pose[:3], target)
    np.testing.assert_allclose(rotvec_to_matrix(pose[3:]), start.tcp_rotation_base, atol=1e-12)
    assert (t_servo, lookahead, gain) == (1.0 / 500.0, 0.1, 300.0)
    names = fake.command_names()
    assert names[0] == "setWatchdog"
    assert names.count("kickWatchdog") >= len(servo)
    assert not fake.events  # the watchdog never expired while we streamed
    # The controller's arm tracks the target (SimArm: 0.1 s look-ahead, so within ~0.3 s;
    # polled, so a loaded host only slows the test), and read_state sees it move.
    for _ in range(100):
        moved = await arm.read_state()
        if np.linalg.norm(target - moved.tcp_position_base_m) < 0.5 * d0:
            break
        await asyncio.sleep(0.02)
    assert np.linalg.norm(target - moved.tcp_position_base_m) < 0.5 * d0

    # stop: servoStop then stopL reach the controller; the arm stops tracking.
    await arm.stop()
    names = fake.command_names()
    assert names[-2:] == ["servoStop", "stopL"]
    assert fake.arm.target_position_base is None
    # disable: the script is stopped, the watchdog with it.
    await arm.disable()
    assert arm.state is DeviceState.CONNECTED
    assert fake.command_names()[-1] == "stopScript" and not fake.program_running

    # servo_l must cost the control loop a small fraction of the 2 ms period: 10 % of it.
    assert statistics.median(costs) < 200e-6, statistics.median(costs)
    print(
        f"servo_l call: median {statistics.median(costs) * 1e6:.0f} µs, "
        f"p99 {sorted(costs)[int(0.99 * len(costs))] * 1e6:.0f} µs over {len(costs)} calls"
    )


@pytest.mark.asyncio
async def test_the_watchdog_stops_the_program_when_the_stream_stops(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    # 10 Hz: a 100 ms watchdog, so that only a stall of the test itself longer than that (not
    # a busy machine's scheduling) could trip it while the stream still runs.
    arm = arms(watchdog_hz=10.0)
    await arm.connect()
    await arm.enable()
    start = await arm.read_state()
    await _stream(arm, start.tcp_position_base_m, start.tcp_rotation_base, 0.05)
    assert fake.program_running
    await asyncio.sleep(0.4)  # four watchdog periods of silence
    assert not fake.program_running
    assert any("watchdog expired" in e for e in fake.events)
    with pytest.raises(DeviceFaultError, match="not running"):
        await _stream(arm, start.tcp_position_base_m, start.tcp_rotation_base, 0.2)
    assert arm.state is DeviceState.FAULT


@pytest.mark.asyncio
async def test_the_worker_protocol_with_the_fake_control_object(
    fake: FakeURController, arms: Callable[..., URArm]
) -> None:
    arm = arms(fake_control=True)
    info = await arm.connect()
    assert info.details["control"] == "fake"
    await arm.enable()
    start = await arm.read_state()
    targets = [start.tcp_position_base_m + np.array([0.0, 0.0, 1e-4 * k]) for k in range(1, 201)]
    for target in targets:  # back to back, no yield: the worker may drop superseded ones
        await arm.servo_l(target, start.tcp_rotation_base)
    await arm.stop()
    await arm.disable()
    log = await arm.fake_control_log()
    names = [name for _, name, _ in log]
    assert names[0] == "setWatchdog" and log[0][2] == [10.0]
    servo = [args for _, name, args in log if name == "servoL"]
    assert 1 <= len(servo) <= len(targets)
    # The newest target always wins, with our parameters (pose, speed, accel, time, ...).
    last_pose, params = servo[-1][0], servo[-1][1:]
    np.testing.assert_array_equal(last_pose[:3], targets[-1])
    assert params[2:] == [1.0 / 500.0, 0.1, 300.0]
    for i, name in enumerate(names):
        if name == "servoL":
            assert names[i + 1] == "kickWatchdog"
    # stop(): servoStop, stopL; disable(): the same, then the script and the interface.
    assert names[-6:] == ["servoStop", "stopL", "servoStop", "stopL", "stopScript", "disconnect"]
    # The real control interface was never touched.
    assert fake.commands == [] and fake.scripts == []


# --- poses ----------------------------------------------------------------------------------------


def test_rotation_vectors_match_scipy() -> None:
    rng = np.random.default_rng(7)
    vectors = [*rng.normal(size=(50, 3)), np.zeros(3), np.array([0.0, math.pi, 0.0])]
    vectors += [np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25) * (math.pi - 1e-7)]
    for v in vectors:
        v = Rotation.from_rotvec(v).as_rotvec()  # angle in [0, π]
        R = Rotation.from_rotvec(v).as_matrix()
        np.testing.assert_allclose(rotvec_to_matrix(v), R, atol=1e-12)
        back = np.asarray(matrix_to_rotvec(R))
        np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), R, atol=1e-9)
    with pytest.raises(ValueError, match="proper rotation"):
        matrix_to_rotvec(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="shape"):
        matrix_to_rotvec(np.eye(2))
