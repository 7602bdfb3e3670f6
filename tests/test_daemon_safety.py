"""The safety supervisor: each watchdog path ends in a safe state (motor stopped, arm
stopped, a latched fault with its reason) with everything recorded on the disk; the
workspace and force rules; the setpoint shapers."""

from __future__ import annotations

import asyncio
import math
import os
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from algorithms.magnetics import dipole_field
from server.config import SafetyConfig
from server.daemon.recorder import read_recording
from server.daemon.safety import (
    AxisShaper,
    Limits,
    SafetySupervisor,
    SetpointShaper,
    StallLedger,
    Verdict,
    WatchInputs,
    max_dipole_force_N,
)
from tests.daemon.harness import (
    BUS_ROTATOR,
    OBSERVER,
    OPERATOR,
    PACE,
    act,
    config,
    running,
    start_inserting,
    until,
)

FAULTS = [
    ("sensor_silence", "magnetometers", False),
    ("arm_disconnect", "arm", False),
    ("arm_protective_stop", "protective stop", False),
    ("motor_fault", "over_temperature", False),
    # The drive on the virtual bus raises its over-temperature bit; the real driver reads it.
    ("motor_fault", "over_temperature", True),
    ("localization", "localization lost", False),
]


@pytest.mark.asyncio
@pytest.mark.parametrize(("fault", "words", "on_bus"), FAULTS)
async def test_each_watchdog_ends_in_a_safe_stop_with_nothing_lost(
    tmp_path: Path, fault: str, words: str, on_bus: bool
) -> None:
    # The writer's own periodic flush out of the way: only the stop's flush puts it on disk.
    slow = {"flush_s": 10.0}
    cfg = (
        config(tmp_path, rotator=BUS_ROTATOR, storage=slow)
        if on_bus
        else config(tmp_path, storage=slow)
    )
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        assert (await act(client, "start_insertion")).status_code == 200
        sim = station.devices.sim
        assert sim is not None
        await until(
            lambda: station.arm_goal is not None or station.workflow.latch is not None,
            10.0,
            "the first command",
        )
        assert station.workflow.latch is None, station.workflow.latch
        if fault == "localization":
            for index in range(75):  # too few usable sensors: no estimate at all
                sim.inject(f"sensor_dead:{index}")
        else:
            sim.inject(fault)
        await until(lambda: station.workflow.latch is not None, 6.0 * PACE, "the latch")
        # The latch comes first (nothing new is commanded), then the stops and the flush.
        await until(lambda: station.safe_stops_completed >= 1, 2.0, "the safe stop")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault"
        assert words in latch.reason
        status = (await client.get("/api/status", headers=OPERATOR)).json()
        assert status["state"] == "fault" and words in status["fault"]["reason"]
        # Safe: the motor got its stop (0x81, or is off by its own fault), the arm its stopL.
        assert sim.world.motor.mode in ("stopped", "off")
        assert sim.world.arm.target_position_base is None
        assert station.stopped and station.arm_goal is None
        # Held: the Navigator is paused, nothing is commanded while latched.
        assert station.workflow.paused
        # Nothing recorded is lost: the fault event and every frame read are on the disk.
        assert station.recorder is not None
        path = station.recorder.path
        frames_read = station.frames_read_at_stop
        messages = list(read_recording(path))
        events = [m.data["message"] for m in messages if m.topic == "/workflow/event"]
        assert any(words in e for e in events), events
        raw = sum(m.topic == "/mag/raw" for m in messages)
        assert frames_read > 0 and raw >= frames_read
        # Acknowledge is refused while the cause persists (except the estimate, which
        # cannot come back before motion resumes), and clears once it is gone.
        if fault != "localization":
            refused = await act(client, "acknowledge")
            assert refused.status_code == 409 and "cannot acknowledge" in refused.json()["detail"]
        sim.clear()
        await until(
            lambda: station.clock.now() - (station.watch.last_frame_t_s or -1e9) < 0.1,
            5.0,
            "frames again",
        )
        assert (await act(client, "acknowledge")).status_code == 200
        assert station.workflow.state == "insertion"


def _supervisor(**overrides: float) -> SafetySupervisor:
    limits = Limits(
        patient_plane_z_m=0.11,
        arm_reach_m=0.85,
        arm_min_reach_m=0.15,
        actuator_moment_Am2=67.7,
        capsule_moment_Am2=0.96,
    )
    return SafetySupervisor(SafetyConfig(**overrides), limits, 0.0)  # type: ignore[arg-type]


def test_workspace_and_force_rules() -> None:
    sup = _supervisor()
    flange_ok = np.array([0.3, 0.2, 0.1])
    capsule = np.array([0.0, 0.0, 0.09])
    floor = 0.11 + 0.025 + 0.005
    assert sup.check_target(np.array([0.0, 0.0, 0.24]), flange_ok, capsule) is None
    assert "patient-plane" in (
        sup.check_target(np.array([0.0, 0.0, floor - 1e-4]), flange_ok, None) or ""
    )
    assert sup.check_target(np.array([0.0, 0.0, floor + 1e-4]), flange_ok, None) is None
    assert "envelope" in (
        sup.check_target(np.array([0.0, 0.0, 0.24]), np.array([0.9, 0, 0]), None) or ""
    )
    assert "envelope" in (
        sup.check_target(np.array([0.0, 0.0, 0.24]), np.array([0.1, 0, 0]), None) or ""
    )
    near = sup.check_target(np.array([0.0, 0.0, 0.185]), flange_ok, capsule)
    assert near is not None and "closer than" in near
    strict = _supervisor(max_force_N=0.2, min_capsule_distance_m=0.05)
    # 0.2 N is reached at d = (3 µ0 ma mc / (2π 0.2))^(1/4) ≈ 118 mm.
    d = (3 * 4e-7 * math.pi * 67.7 * 0.96 / (2 * math.pi * 0.2)) ** 0.25
    assert strict.check_target(capsule + np.array([0, 0, d + 1e-3]), flange_ok, capsule) is None
    too_strong = strict.check_target(capsule + np.array([0, 0, d - 1e-3]), flange_ok, capsule)
    assert too_strong is not None and "force" in too_strong
    assert sup.rejected == 4 and strict.rejected == 1


def test_the_force_bound_is_the_largest_dipole_force() -> None:
    """Against an independent computation: −∇(−m_c·B_a) by central differences of the
    actuator's field, over random orientations; the bound holds and is attained on axis."""
    rng = np.random.default_rng(3)
    distance = 0.12
    ma, mc = 67.7, 0.96
    bound = max_dipole_force_N(distance, ma, mc)
    h = 1e-6
    worst = 0.0
    for k in range(300):
        m_a = rng.normal(size=3)
        m_c = rng.normal(size=3)
        if k == 0:
            m_a, m_c = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])  # on the line
        m_a *= ma / np.linalg.norm(m_a)
        m_c *= mc / np.linalg.norm(m_c)
        r = np.array([0.0, 0.0, distance])
        force = np.zeros(3)
        for axis in range(3):
            step = np.zeros(3)
            step[axis] = h
            up = float(m_c @ dipole_field((r + step)[None, :], m_a[None, :])[0])
            down = float(m_c @ dipole_field((r - step)[None, :], m_a[None, :])[0])
            force[axis] = (up - down) / (2 * h)
        worst = max(worst, float(np.linalg.norm(force)))
        assert np.linalg.norm(force) <= bound * (1 + 1e-6)
    assert worst == pytest.approx(bound, rel=1e-4)


def test_setpoint_shaper_keeps_speed_and_acceleration() -> None:
    shaper = SetpointShaper(max_speed_m_s=0.05, max_accel_m_s2=0.5)
    dt = 0.002
    shaper.reset(np.zeros(3))
    previous, velocity = np.zeros(3), np.zeros(3)
    target = np.array([0.03, -0.02, 0.01])
    for _ in range(3000):
        p = shaper.step(target, dt)
        v = (p - previous) / dt
        assert np.linalg.norm(v) <= 0.05 + 1e-9
        assert np.linalg.norm(v - velocity) / dt <= 0.5 + 1e-6
        previous, velocity = p, v
    assert np.allclose(previous, target, atol=1e-6)


def test_axis_shaper_turns_at_its_rate() -> None:
    shaper = AxisShaper(0.5)
    shaper.reset(np.array([1.0, 0.0, 0.0]))
    dt = 0.01
    axis = np.array([1.0, 0.0, 0.0])
    steps = 0
    while not np.allclose(axis, [0.0, 1.0, 0.0], atol=1e-9):
        new = shaper.step(np.array([0.0, 2.0, 0.0]), dt)
        assert math.acos(min(1.0, float(new @ axis))) <= 0.5 * dt + 1e-9
        axis = new
        steps += 1
    assert steps == math.ceil((math.pi / 2) / (0.5 * dt))


def test_the_stall_ledger_counts_the_time_the_loop_was_away() -> None:
    ledger = StallLedger(period_s=0.02, threshold_s=0.05, keep_s=10.0)
    assert ledger.note(1.00) == 0.0
    assert ledger.note(1.02) == pytest.approx(0.0)
    # 180 ms between two ticks of a 20 ms watchdog: 160 ms away. (Also what a pause inside a
    # tick looks like: the loop skips the ticks it missed and the next one is "on time".)
    assert ledger.note(1.20) == pytest.approx(0.16)
    ledger.note(1.22)
    ledger.note(2.00)  # 760 ms away
    assert ledger.note(2.05) == pytest.approx(0.03)  # jitter: not a stall
    assert (ledger.count, ledger.longest_s) == (2, pytest.approx(0.76))
    assert ledger.away_s(0.0, 3.0) == pytest.approx(0.16 + 0.76)
    assert ledger.away_s(1.10, 1.50) == pytest.approx(0.10 + 0.26)  # the overlaps only
    assert ledger.away_s(2.00, 3.00) == 0.0
    ledger.note(20.0)  # a stall itself, from 2.07 s; the old ones are forgotten
    assert ledger.away_s(0.0, 2.05) == 0.0


def _watched(**overrides: float) -> SafetySupervisor:
    sup = _supervisor(**overrides)
    return SafetySupervisor(sup.config, sup.limits, 0.0, watch_period_s=0.02)


def _moving_inputs() -> WatchInputs:
    """Everything fresh at 1.0 s, in a motion phase that began at 0.5 s."""
    return WatchInputs(
        last_frame_t_s=1.0,
        arm_state_t_s=1.0,
        motor_state_t_s=1.0,
        last_good_estimate_t_s=1.0,
        moving_since_t_s=0.5,
    )


def _tick(sup: SafetySupervisor, t: float, inputs: WatchInputs, moving: bool = False) -> Verdict:
    """One watchdog tick, as the station runs it."""
    sup.note_tick(t)
    return sup.watch(t, inputs, moving)


def test_frame_and_device_ages_count_only_the_time_the_loop_ran() -> None:
    sup = _watched(frame_age_s=0.15, device_stale_s=0.25, host_stall_s=0.05)
    inputs = WatchInputs(last_frame_t_s=1.0, arm_state_t_s=1.0, motor_state_t_s=1.0)
    assert _tick(sup, 1.00, inputs, moving=False).level == "ok"
    # The machine is away for 420 ms: the frame and the devices' state are 440 ms old, of
    # which the loop ran 20 ms.
    assert _tick(sup, 1.44, inputs, moving=False).level == "ok"
    # The devices come back (their loops run after the watchdog's); the frames do not.
    t = 1.44
    verdict = _tick(sup, t, inputs, moving=False)
    while verdict.level == "ok":
        t += 0.02
        inputs.arm_state_t_s = inputs.motor_state_t_s = t
        verdict = _tick(sup, t, inputs, moving=False)
    assert "sensor loss" in verdict.reason
    # Found after frame_age_s of running time: 560 ms of clock, 420 ms of it away.
    assert t == pytest.approx(1.58)


def test_a_sensor_loss_is_found_through_repeated_stalls_within_the_cap() -> None:
    sup = _watched(frame_age_s=0.15, host_stall_s=0.05, max_host_stall_s=0.5)
    inputs = WatchInputs(last_frame_t_s=0.98, arm_state_t_s=0.98, motor_state_t_s=0.98)
    t, verdict = 1.0, _tick(sup, 1.0, inputs, moving=False)
    while verdict.level == "ok":
        # The machine is away 120 ms in every 140, and the frames have stopped at 0.98 s.
        inputs.arm_state_t_s = inputs.motor_state_t_s = t
        t += 0.14
        verdict = _tick(sup, t, inputs, moving=False)
        assert t < 3.0, "never found"
    assert "sensor loss" in verdict.reason
    # Running time alone would take until ~2 s; the discount is capped at 0.5 s.
    assert t - 0.98 <= 0.15 + 0.5 + 0.14


def test_a_stall_beyond_the_limit_is_a_stop_after_any_device_error() -> None:
    sup = _watched(max_host_stall_s=0.5)
    inputs = WatchInputs(last_frame_t_s=1.0, arm_state_t_s=1.0, motor_state_t_s=1.0)
    _tick(sup, 1.0, inputs, moving=False)
    verdict = _tick(sup, 1.62, inputs, moving=False)
    assert verdict.level == "stop" and "stalled for 600 ms" in verdict.reason
    sup = _watched(max_host_stall_s=0.5)
    _tick(sup, 1.0, inputs, moving=False)
    inputs.arm_error = "link down"
    assert _tick(sup, 1.62, inputs, moving=False).reason == "arm: link down"


def test_ticks_while_latched_are_not_a_stall() -> None:
    # A latched station notes its ticks but judges nothing; after the acknowledgement the
    # first judgement must not take the whole latch for a stall.
    sup = _watched(max_host_stall_s=0.5)
    inputs = WatchInputs(last_frame_t_s=1.0, arm_state_t_s=1.0, motor_state_t_s=1.0)
    assert _tick(sup, 1.0, inputs).level == "ok"
    for k in range(1, 150):
        sup.note_tick(1.0 + 0.02 * k)
    inputs.last_frame_t_s = inputs.arm_state_t_s = inputs.motor_state_t_s = 4.0
    assert _tick(sup, 4.0, inputs).level == "ok"
    assert sup.stalls is not None and sup.stalls.count == 0


def test_the_watchdogs_own_safe_stop_is_not_a_stall() -> None:
    sup = _watched(max_host_stall_s=0.5)
    inputs = WatchInputs(last_frame_t_s=1.0, arm_state_t_s=1.0, motor_state_t_s=1.0)
    _tick(sup, 1.0, inputs)
    sup.note_own_work(1.8)  # the tick's safe stop took 800 ms; the other loops ran
    sup.note_tick(1.82)
    assert sup.stalls is not None and sup.stalls.count == 0


def test_while_moving_a_stall_longer_than_the_frame_age_stops() -> None:
    # The capsule and the magnet do not pause with the host: while moving, a stall the old
    # frame-age rule would have stopped on still stops; idle, it is left out of the ages.
    for moving, expected in ((False, "ok"), (True, "stop")):
        sup = _watched(frame_age_s=0.15, host_stall_s=0.05, max_host_stall_s=0.5)
        inputs = _moving_inputs()
        _tick(sup, 1.0, inputs, moving=moving)
        verdict = _tick(sup, 1.22, inputs, moving=moving)  # 200 ms away
        assert verdict.level == expected, verdict
        if moving:
            assert "stalled for 200 ms (limit 150 ms while moving)" in verdict.reason
    # A shorter stall while moving is left out of the frame age (150 ms + 20 ms of running).
    sup = _watched(frame_age_s=0.15, host_stall_s=0.05, max_host_stall_s=0.5)
    inputs = _moving_inputs()
    _tick(sup, 1.0, inputs, moving=True)
    assert _tick(sup, 1.17, inputs, moving=True).level == "ok"


def test_localization_while_moving_is_judged_on_the_clock() -> None:
    # The capsule and the turning magnet do not pause with the host: a stall while moving
    # holds once the estimate is older than the hold time, stall or not.
    sup = _watched(frame_age_s=0.4, host_stall_s=0.05, max_host_stall_s=0.5)
    inputs = _moving_inputs()
    assert _tick(sup, 1.0, inputs, moving=True).level == "ok"
    verdict = _tick(sup, 1.37, inputs, moving=True)  # 350 ms away
    assert verdict.level == "hold" and "localization" in verdict.reason


def test_a_motion_without_the_capsule_is_watched_as_motion_but_not_for_localization() -> None:
    """The actuator registration: the arm moves, the capsule is away."""
    sup = _watched(frame_age_s=0.4, host_stall_s=0.05, max_host_stall_s=0.5)
    inputs = _moving_inputs()
    inputs.last_good_estimate_t_s = None  # nothing localized, ever
    sup.note_tick(1.0)
    verdict = sup.watch(1.0, inputs, moving=True)
    assert verdict.level == "hold" and "localization" in verdict.reason
    sup = _watched(frame_age_s=0.4, host_stall_s=0.05, max_host_stall_s=0.5)
    sup.note_tick(1.0)
    assert sup.watch(1.0, inputs, moving=True, localized=False).level == "ok"
    # A stall longer than the frame age still stops it, as any motion.
    sup.note_tick(1.45)
    verdict = sup.watch(1.45, inputs, moving=True, localized=False)
    assert verdict.level == "stop" and "while moving" in verdict.reason


def test_without_a_watch_period_there_is_no_stall_accounting() -> None:
    sup = _supervisor()
    inputs = WatchInputs(last_frame_t_s=1.0, arm_state_t_s=1.0, motor_state_t_s=1.0)
    assert sup.stalls is None
    assert sup.watch(1.0, inputs, moving=False).level == "ok"
    inputs.last_frame_t_s = inputs.arm_state_t_s = inputs.motor_state_t_s = 5.0
    assert sup.watch(5.0, inputs, moving=False).level == "ok"
    assert "sensor loss" in sup.watch(5.2, inputs, moving=False).reason


def test_the_stall_limits_must_be_in_order() -> None:
    with pytest.raises(ValueError, match=r"host_stall_s \(0\.5\) must be below max_host_stall_s"):
        SafetyConfig(host_stall_s=0.5, max_host_stall_s=0.2)


@pytest.mark.asyncio
async def test_a_slow_safe_stop_is_not_a_stall_and_an_acknowledgement_waits_for_it(
    tmp_path: Path,
) -> None:
    cfg = config(tmp_path)
    stop_real_s = 1.5 * cfg.safety.max_host_stall_s / PACE
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        arm = station.devices.arm
        fast_stop = arm.stop

        async def slow_stop() -> None:  # the UR's stopL may take seconds to answer
            await asyncio.sleep(stop_real_s)
            await fast_stop()

        arm.stop = slow_stop  # type: ignore[method-assign]
        sim = station.devices.sim
        assert sim is not None
        sim.inject("sensor_silence")
        await until(lambda: station.safe_stops_running > 0, 10.0 * PACE, "the safe stop")
        # Not while the devices are still being stopped (the latch came first).
        sim.clear()
        await until(
            lambda: station.clock.now() - (station.watch.last_frame_t_s or -1e9) < 0.1,
            5.0,
            "frames again",
        )
        assert station.safe_stops_running > 0  # the arm is still stopping
        # An acknowledgement now waits for the stop to be done before it judges anything.
        response = await act(client, "acknowledge")
        assert station.safe_stops_completed >= 1
        assert response.status_code == 200, response.text
        assert station.workflow.latch is None
        await asyncio.sleep(0.2)  # a few more watchdog ticks
        stalls = station.supervisor.stalls
        assert stalls is not None
        assert stalls.longest_s < 0.5 * stop_real_s * PACE, stalls.longest_s
        assert station.workflow.latch is None  # the stop was not taken for a stall either


@pytest.mark.asyncio
async def test_a_pause_of_the_whole_host_is_not_a_sensor_loss(tmp_path: Path) -> None:
    # The hypervisor pauses the whole machine for up to 170 ms (measured): every loop, the
    # sensors' included, comes back late at once. Blocking the event loop does the same.
    cfg = config(tmp_path)
    frame_age_real_s = cfg.safety.frame_age_s / PACE
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        watchdog = station.loops["safety"].stats
        await until(lambda: watchdog.ticks > 0, 5.0 * PACE, "the watchdog")
        for _ in range(6):
            time.sleep(1.3 * frame_age_real_s)  # noqa: ASYNC251 - the event loop is away
            await asyncio.sleep(0.3)
            assert station.workflow.latch is None, station.workflow.latch
        assert station.supervisor.stalls is not None
        assert station.supervisor.stalls.count >= 6
        # A real sensor loss is still a stop.
        sim = station.devices.sim
        assert sim is not None
        sim.inject("sensor_silence")
        await until(lambda: station.workflow.latch is not None, 6.0 * PACE, "the latch")
        assert station.workflow.latch is not None
        assert "sensor loss" in station.workflow.latch.reason


@pytest.mark.asyncio
async def test_a_recording_that_fails_stops_the_station_and_a_new_part_resumes_it(
    tmp_path: Path,
) -> None:
    async with running(config(tmp_path)) as (client, station):
        await start_inserting(client, station)
        recorder = station.recorder
        assert recorder is not None
        # The disk fills up: every write to the recording's file now fails with ENOSPC.
        full = os.open("/dev/full", os.O_WRONLY)
        try:
            os.dup2(full, recorder._stream.fileno())
        finally:
            os.close(full)
        await until(lambda: station.workflow.latch is not None, 5.0, "the fault")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault"
        assert "recording failed" in latch.reason and "No space left" in latch.reason
        sim = station.devices.sim
        assert sim is not None
        await until(lambda: sim.world.motor.mode == "stopped", 2.0, "the motor stopped")
        assert station.stopped and station.arm_goal is None
        # Nothing more piles up in memory behind the dead writer.
        queued = recorder._queue.qsize()
        await asyncio.sleep(0.3)
        # (A message or two may have passed the check as the writer died.)
        assert recorder._queue.qsize() <= queued + 2 and recorder.dropped > 10
        # Acknowledged, the examination goes on in a new recording part.
        reply = await act(client, "acknowledge")
        assert reply.status_code == 200, reply.text
        assert station.recorder is not recorder and station.recorder is not None
        assert station.recorder.path != recorder.path and station.recorder.failed is None


@pytest.mark.asyncio
async def test_an_estop_with_the_database_locked_stops_at_once_and_answers(
    tmp_path: Path,
) -> None:
    async with running(config(tmp_path)) as (client, station):
        await start_inserting(client, station)
        assert station.storage is not None
        other = sqlite3.connect(station.storage.path, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")  # another program holds the write lock
        try:
            started = time.perf_counter()
            reply = await client.post("/api/estop", headers=OPERATOR)
            took = time.perf_counter() - started
        finally:
            other.execute("ROLLBACK")
            other.close()
        # It was a 500 after SQLite's 5 s busy wait, the loop frozen, the stop unfinished.
        assert reply.status_code == 200, reply.text
        assert took < 1.5, took
        sim = station.devices.sim
        assert sim is not None and sim.world.motor.mode == "stopped"
        assert station.safe_stops_completed >= 1


@pytest.mark.asyncio
async def test_the_same_estop_twice_stops_twice_and_is_announced_once(tmp_path: Path) -> None:
    # The page sends its STOP both ways (WebSocket and REST): one press, two requests. The
    # log, the recording and every client's event list showed two e-stops for it.
    async with running(config(tmp_path)) as (client, station):
        await start_inserting(client, station)
        announced: list[str] = []
        original = station.event

        def counting(name: str, message: str, level: int = 2, **extra: Any) -> None:
            announced.append(f"{name}: {message}")
            original(name, message, level, **extra)

        station.event = counting  # type: ignore[method-assign]
        stops: list[str] = []
        for name, device in (("rotator", station.devices.rotator), ("arm", station.devices.arm)):

            def wrap(name: str = name, stop: Any = device.stop) -> Any:
                async def counted() -> None:
                    stops.append(name)
                    await stop()

                return counted

            device.stop = wrap()  # type: ignore[method-assign]
        for _ in range(2):
            reply = await client.post("/api/estop", headers=OPERATOR)
            assert reply.status_code == 200, reply.text
        assert station.safe_stops_completed == 2  # both carried out
        assert sorted(stops) == ["arm", "arm", "rotator", "rotator"], stops
        assert announced.count("estop: e-stop by operator") == 1, announced
        reply = await client.post("/api/estop", headers=OBSERVER)  # someone else's: its own
        assert reply.status_code == 200, reply.text
        assert announced.count("estop: e-stop by observer") == 1, announced


@pytest.mark.asyncio
async def test_a_streamed_setpoint_below_the_patient_plane_is_refused(tmp_path: Path) -> None:
    """Every commanded target is checked, and so is every setpoint streamed on the way to one:
    a goal that got past the first check (here put straight in) does not reach the arm."""
    async with running(config(tmp_path)) as (client, station):
        await start_inserting(client, station)
        assert (await act(client, "pause")).status_code == 200
        await until(lambda: station.arm_goal is None, 5.0, "the pause")
        floor = (
            station.limits.patient_plane_z_m
            + station.config.safety.actuator_radius_m
            + station.config.safety.min_patient_clearance_m
        )
        assert station.arm_state is not None
        below = station.mapping.pose(
            station.arm_state.tcp_position_base_m, station.arm_state.tcp_rotation_base, 0.0
        ).center_m - np.array([0.0, 0.0, 0.2])
        assert below[2] < floor
        reference = station.arm_state.tcp_rotation_base
        sent: list[float] = []
        servo = station.devices.arm.servo_l

        async def watched(position: Any, rotation: Any) -> None:
            assert station.motor_state is not None
            flange = station.mapping.pose(position, rotation, station.motor_state.angle_rad)
            sent.append(float(flange.center_m[2]))
            await servo(position, rotation)

        station.devices.arm.servo_l = watched  # type: ignore[method-assign,assignment]
        station.arm_goal = station.mapping.arm_target(below, np.array([1.0, 0.0, 0.0]), reference)
        station.stopped = False
        await until(lambda: station.workflow.latch is not None, 5.0, "the refusal")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault"
        assert "streamed setpoint refused" in latch.reason and "patient-plane" in latch.reason
        # It stopped above the floor.
        state = station.arm_state
        assert state is not None and station.motor_state is not None
        centre = station.mapping.pose(
            state.tcp_position_base_m, state.tcp_rotation_base, station.motor_state.angle_rad
        ).center_m
        assert centre[2] > floor - 0.003
        assert sent and min(sent) >= floor, (min(sent) - floor, len(sent))


def test_missed_control_deadlines_on_a_fast_simulated_clock_say_so() -> None:
    # At pace N every deadline has 1/N of its real time: the stop must point at the pace,
    # which is the operator's to lower, not at the controller.
    for pace, hinted in ((1.0, False), (3.0, True)):
        base = _supervisor()
        sup = SafetySupervisor(base.config, base.limits, 0.0, watch_period_s=0.02, clock_pace=pace)
        inputs = _moving_inputs()
        inputs.control_consecutive_missed = base.config.max_missed_control
        verdict = sup.watch(1.0, inputs, moving=True)
        assert verdict.level == "stop" and "missed 5 deadlines in a row" in verdict.reason
        assert ("3 x real time" in verdict.reason and "--pace" in verdict.reason) is hinted


@pytest.mark.asyncio
async def test_a_long_latch_is_not_a_stall_after_the_acknowledgement(tmp_path: Path) -> None:
    # The watchdog notes its ticks while latched (it judges nothing then): a latch longer
    # than the stall limit, acknowledged, must not be taken for a host that was away.
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await start_inserting(client, station)
        assert (await client.post("/api/estop", headers=OPERATOR)).status_code == 200
        await asyncio.sleep(1.5 * cfg.safety.max_host_stall_s / PACE)
        assert (await act(client, "acknowledge")).status_code == 200
        ticks = station.loops["safety"].stats.ticks
        await until(lambda: station.loops["safety"].stats.ticks > ticks + 5, 5.0, "watchdog ticks")
        assert station.workflow.latch is None, station.workflow.latch
