"""The safety supervisor: each watchdog path ends in a safe state (motor stopped, arm
stopped, a latched fault with its reason) with everything recorded on the disk; the
workspace and force rules; the setpoint shapers."""

from __future__ import annotations

import math
from pathlib import Path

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
    max_dipole_force_N,
)
from tests.daemon.harness import BUS_ROTATOR, OPERATOR, PACE, act, config, running, until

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
    cfg = config(tmp_path, rotator=BUS_ROTATOR) if on_bus else config(tmp_path)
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
