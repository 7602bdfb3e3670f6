"""The simulated RMD-L-90: speed ramps, trapezoidal position moves without overshoot, stop and
hold, torque-off coasting, encoder quantisation, and a streamed ±90° 1 Hz rocking."""

from __future__ import annotations

import dataclasses
import math

import pytest

from simulators.motor import SimMotor
from simulators.parameters import MotorParams

DT = 0.002  # the world's physics step
PARAMS = MotorParams()
V_MAX = math.radians(PARAMS.max_speed_dps)
A_MAX = math.radians(PARAMS.max_accel_dps2)
LSB = math.radians(PARAMS.encoder_lsb_deg)
REL = 1e-9  # float round-off on the limits


def _trapezoid_time(distance: float, v_max: float, a_max: float) -> float:
    """Least rest-to-rest time over ``distance`` under speed and acceleration caps."""
    if distance >= v_max * v_max / a_max:
        return distance / v_max + v_max / a_max
    return 2.0 * math.sqrt(distance / a_max)


def test_starts_off_and_any_motion_command_enables_it() -> None:
    motor = SimMotor(PARAMS, initial_angle_rad=1.25)
    assert motor.mode == "off" and not motor.enabled
    assert motor.angle_rad == 1.25 and motor.speed_rad_s == 0.0
    motor.command_speed(1.0)
    assert motor.mode == "speed" and motor.enabled
    motor.command_position(0.0, 1.0)
    assert motor.mode == "position" and motor.enabled


@pytest.mark.parametrize("command", [10.0, -4.0, 100.0, -100.0])
def test_speed_mode_ramps_at_the_acceleration_limit_to_the_clipped_speed(command: float) -> None:
    motor = SimMotor(PARAMS)
    motor.command_speed(command)
    goal = max(-V_MAX, min(V_MAX, command))
    t, prev = 0.0, 0.0
    while t + DT <= abs(goal) / A_MAX:
        motor.step(DT)
        t += DT
        assert abs(motor.speed_rad_s - prev) <= A_MAX * DT * (1 + REL)
        prev = motor.speed_rad_s
        # Uniform acceleration from rest: v = a t, angle = a t²/2.
        assert motor.speed_rad_s == pytest.approx(math.copysign(A_MAX * t, goal), rel=1e-9)
        assert motor.angle_rad == pytest.approx(math.copysign(A_MAX * t * t / 2, goal), rel=1e-9)
    for _ in range(10):
        motor.step(DT)
        assert abs(motor.speed_rad_s - prev) <= A_MAX * DT * (1 + REL)
        prev = motor.speed_rad_s
    assert motor.speed_rad_s == goal


@pytest.mark.parametrize(
    ("start_deg", "target_deg", "limit_dps"),
    [(0.0, 200.0, 500.0), (30.0, -1000.0, 720.0), (0.0, 3.0, 720.0), (5.0, 4.2, 100.0)],
)
def test_position_mode_reaches_the_target_without_overshoot_within_max_speed(
    start_deg: float, target_deg: float, limit_dps: float
) -> None:
    motor = SimMotor(PARAMS, initial_angle_rad=math.radians(start_deg))
    target = math.radians(target_deg)
    limit = math.radians(limit_dps)
    direction = math.copysign(1.0, target - motor.angle_rad)
    distance = abs(target - motor.angle_rad)
    motor.command_position(target, limit)
    t, t_lsb, t_exact, prev_angle, prev_speed = 0.0, None, None, motor.angle_rad, 0.0
    while t < 3.0:
        motor.step(DT)
        t += DT
        angle = motor.angle_rad
        assert (target - angle) * direction >= 0.0  # never past the target
        assert (angle - prev_angle) * direction >= 0.0  # never backs up
        assert abs(motor.speed_rad_s) <= min(limit, V_MAX) * (1 + REL)
        assert abs(motor.speed_rad_s - prev_speed) <= A_MAX * DT * (1 + REL)
        prev_angle, prev_speed = angle, motor.speed_rad_s
        if t_lsb is None and abs(target - angle) < LSB:
            t_lsb = t
        if t_exact is None and angle == target:
            t_exact = t
    assert t_lsb is not None and t_exact is not None
    assert motor.speed_rad_s == 0.0
    assert motor.encoder_angle_rad() == pytest.approx(target, abs=LSB / 2)
    v = min(limit, V_MAX)
    assert t_exact >= _trapezoid_time(distance, v, A_MAX)
    # Upper bound: the trapezoid, then the position loop's exponential tail from where it
    # takes over (gain·e = braking speed √(2ae), e = 2a/gain²) down to one encoder LSB.
    k = PARAMS.position_gain_per_s
    tail = max(0.0, math.log(2.0 * A_MAX / k**2 / LSB) / k)
    assert t_lsb <= _trapezoid_time(distance, v, A_MAX) + tail + 2 * DT


def test_stop_decelerates_at_the_limit_and_holds() -> None:
    motor = SimMotor(PARAMS)
    motor.command_speed(10.0)
    for _ in range(200):
        motor.step(DT)
    assert motor.speed_rad_s == 10.0
    angle0 = motor.angle_rad
    motor.stop()
    assert motor.mode == "stopped" and motor.enabled
    t = 0.0
    while motor.speed_rad_s != 0.0:
        before = motor.speed_rad_s
        motor.step(DT)
        t += DT
        assert 0.0 <= motor.speed_rad_s < before
        assert before - motor.speed_rad_s <= A_MAX * DT * (1 + REL)
        assert t < 1.0
    assert t == pytest.approx(10.0 / A_MAX, abs=DT)
    # Braking at the full deceleration covers v²/2a.
    assert motor.angle_rad - angle0 == pytest.approx(100.0 / (2 * A_MAX), abs=10.0 * DT)
    held = motor.angle_rad
    for _ in range(500):
        motor.step(DT)
    assert motor.angle_rad == held and motor.speed_rad_s == 0.0


def test_off_coasts_with_a_simple_decay() -> None:
    motor = SimMotor(PARAMS)
    motor.command_speed(-10.0)
    for _ in range(200):
        motor.step(DT)
    angle0 = motor.angle_rad
    motor.off()
    assert motor.mode == "off" and not motor.enabled
    tau = PARAMS.coast_time_constant_s
    n = round(tau / DT)
    for _ in range(n):
        before = motor.speed_rad_s
        motor.step(DT)
        assert before <= motor.speed_rad_s <= 0.0  # slows, never reverses
    t = n * DT
    assert motor.speed_rad_s == pytest.approx(-10.0 * math.exp(-t / tau), rel=1e-9)
    # Trapezoidal integration of the exponential: relative error (dt/τ)²/12 ≈ 1e-6.
    coasted = -10.0 * tau * (1.0 - math.exp(-t / tau))
    assert motor.angle_rad - angle0 == pytest.approx(coasted, rel=1e-5)
    for _ in range(round(40 * tau / DT)):
        motor.step(DT)
    assert motor.speed_rad_s == 0.0


@pytest.mark.parametrize("turns", [0.0, 3.0, -250.0])
def test_encoder_reports_the_angle_quantised_to_its_lsb(turns: float) -> None:
    for frac in (0.0, 0.26, 0.49, 0.51, 0.99, 1e-6):
        angle = 2 * math.pi * turns + (12345 + frac) * LSB
        motor = SimMotor(PARAMS, initial_angle_rad=angle)
        counts = motor.encoder_angle_rad() / LSB
        assert counts == pytest.approx(round(counts), abs=1e-6)  # a whole number of LSB
        assert abs(motor.encoder_angle_rad() - angle) <= LSB / 2 * (1 + 1e-6)
    coarse = dataclasses.replace(PARAMS, encoder_lsb_deg=1.0)
    motor = SimMotor(coarse, initial_angle_rad=math.radians(10.4))
    assert motor.encoder_angle_rad() == pytest.approx(math.radians(10.0))


def test_streamed_rocking_is_tracked_within_a_few_degrees() -> None:
    amplitude, freq, rate = math.pi / 2, 1.0, 100.0  # ±90° at 1 Hz, set-points at 100 Hz
    motor = SimMotor(PARAMS)
    every = round(1.0 / rate / DT)
    worst, t, prev_speed = 0.0, 0.0, 0.0
    for i in range(round(3.0 / DT)):
        if i % every == 0:
            motor.command_position(amplitude * math.sin(2 * math.pi * freq * t), V_MAX)
        motor.step(DT)
        t += DT
        assert abs(motor.speed_rad_s) <= V_MAX * (1 + REL)
        assert abs(motor.speed_rad_s - prev_speed) <= A_MAX * DT * (1 + REL)
        prev_speed = motor.speed_rad_s
        if t > 1.0:  # after the start-up period
            worst = max(worst, abs(motor.angle_rad - amplitude * math.sin(2 * math.pi * freq * t)))
    # A few degrees: the drive must do better than half a set-point interval's travel at the
    # peak speed, the average lag of merely holding each 100 Hz set-point (2.8°). A planner
    # that stops at each set-point would lag v²/2a = 22° at that speed.
    peak_speed = amplitude * 2 * math.pi * freq
    assert worst < peak_speed * (0.5 / rate)


def test_a_stream_that_stops_moving_ends_on_its_last_set_point() -> None:
    motor = SimMotor(PARAMS)
    every = round(0.01 / DT)
    last, prev_speed = 0.0, 0.0
    for i in range(round(1.0 / DT)):
        if i % every == 0 and i < round(0.3 / DT):
            last = 6.0 * i * DT  # a 6 rad/s ramp, cut off at full speed
            motor.command_position(last, V_MAX)
        motor.step(DT)
        # It runs past and comes back, but within its limits.
        assert abs(motor.speed_rad_s - prev_speed) <= A_MAX * DT * (1 + REL)
        prev_speed = motor.speed_rad_s
    assert motor.angle_rad == last and motor.speed_rad_s == 0.0
    # An isolated command after a pause is a plain trapezoid again: no overshoot.
    motor.command_position(last + 1.0, V_MAX)
    for _ in range(500):
        motor.step(DT)
        assert motor.angle_rad <= last + 1.0


def test_bad_input_is_rejected_with_a_clear_error() -> None:
    motor = SimMotor(PARAMS)
    with pytest.raises(ValueError, match="speed_rad_s"):
        motor.command_speed(math.nan)
    with pytest.raises(ValueError, match="max_speed_rad_s"):
        motor.command_position(1.0, 0.0)
    with pytest.raises(ValueError, match="angle_rad"):
        motor.command_position(math.inf, 1.0)
    with pytest.raises(ValueError, match="dt_s"):
        motor.step(-DT)
    with pytest.raises(ValueError, match="max_accel_dps2"):
        SimMotor(dataclasses.replace(PARAMS, max_accel_dps2=0.0))
