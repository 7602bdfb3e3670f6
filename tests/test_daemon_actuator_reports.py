"""Actuator reports for the localizer: made at the motor's instants, the arm interpolated."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms.localization.report_history import ActuatorReportHistory
from server.config import GeometryConfig
from server.daemon.actuator_reports import _MOTOR_STATES_WAITING, ActuatorReporter
from server.daemon.kinematics import ActuatorMapping, nominal_kinematics

ROTATION = np.eye(3)
FLANGE_AT_0 = np.array([0.40, 0.05, 0.30])
FLANGE_VELOCITY = np.array([0.010, -0.004, 0.0])  # m/s, the arm's steady motion
MAX_ARM_GAP_S = 0.25  # the station's device_stale_s


def _mapping() -> ActuatorMapping:
    return ActuatorMapping(nominal_kinematics(GeometryConfig()), math.radians(720.0))


def _flange(t_s: float) -> np.ndarray:
    return FLANGE_AT_0 + FLANGE_VELOCITY * t_s


def _rocking_angle(t_s: float) -> float:
    """A shaft rocking ±90° at 2 Hz: up to 11 rad/s, reversing every 0.25 s."""
    return 0.5 * math.pi * math.sin(2.0 * math.pi * 2.0 * t_s)


ARM_T = np.arange(0.0, 1.0, 1 / 125)  # the servo rate
MOTOR_T = np.arange(0.0013, 0.99, 1 / 97)  # another rate, another phase
EVENTS = sorted([(t, "arm") for t in ARM_T] + [(t, "motor") for t in MOTOR_T])
"""One second of arm and motor states, in the order they come."""


def test_each_motor_state_is_a_report_at_its_instant_with_the_arm_between_its_states() -> None:
    mapping = _mapping()
    history = ActuatorReportHistory(capacity=512)
    reporter = ActuatorReporter(mapping, history, MAX_ARM_GAP_S)
    made = []
    for t, kind in EVENTS:
        if kind == "arm":
            made += reporter.arm(t, _flange(t), ROTATION)
        else:
            made += reporter.motor(t, _rocking_angle(t))
    # Every motor state but those after the last arm state became a report, in order.
    reported_t = [r.t_s for r in made]
    assert reported_t == [t for t in MOTOR_T if t <= ARM_T[-1]]
    assert reporter.newest_t_s == reported_t[-1]
    for report in made:
        exact = mapping.pose(_flange(report.t_s), ROTATION, _rocking_angle(report.t_s))
        np.testing.assert_allclose(report.center_m, exact.center_m, atol=1e-12)
        np.testing.assert_allclose(report.moment_Am2, exact.moment_Am2, atol=1e-9)
    # The history answers with them.
    centers, moments = history.at(np.array(reported_t[10:13]))
    np.testing.assert_allclose(centers, [r.center_m for r in made[10:13]], atol=1e-12)
    np.testing.assert_allclose(moments, [r.moment_Am2 for r in made[10:13]], atol=1e-9)


def test_a_motor_state_waits_for_the_arm_state_after_it() -> None:
    reporter = ActuatorReporter(_mapping(), ActuatorReportHistory(), MAX_ARM_GAP_S)
    assert reporter.motor(0.010, 0.3) == []  # no arm state yet
    assert reporter.newest_t_s == -math.inf
    first = reporter.arm(0.008, _flange(0.008), ROTATION)
    assert first == []  # the arm state before it: still waiting
    assert reporter.motor(0.020, 0.4) == []
    second = reporter.arm(0.016, _flange(0.016), ROTATION)
    assert [r.t_s for r in second] == [0.010]  # the arm states on either side of it came
    third = reporter.arm(0.024, _flange(0.024), ROTATION)
    assert [r.t_s for r in third] == [0.020]


def test_a_motor_state_before_the_first_arm_state_takes_that_arm_state() -> None:
    mapping = _mapping()
    reporter = ActuatorReporter(mapping, ActuatorReportHistory(), MAX_ARM_GAP_S)
    reporter.motor(0.002, 0.1)
    (report,) = reporter.arm(0.008, _flange(0.008), ROTATION)
    exact = mapping.pose(_flange(0.008), ROTATION, 0.1)
    np.testing.assert_allclose(report.center_m, exact.center_m, atol=1e-12)
    assert report.t_s == 0.002


def test_states_out_of_order_are_ignored() -> None:
    reporter = ActuatorReporter(_mapping(), ActuatorReportHistory(), MAX_ARM_GAP_S)
    reporter.arm(0.010, _flange(0.010), ROTATION)
    assert reporter.arm(0.010, _flange(0.010), ROTATION) == []
    assert len(reporter.motor(0.005, 0.2)) == 1
    assert reporter.motor(0.004, 0.2) == []  # older than the last report
    assert reporter.motor(0.005, 0.2) == []


def test_the_moment_between_reports_is_nearer_the_truth_than_extrapolated_reports() -> None:
    # The old rule: a report at each arm state, the motor's angle carried forward from its
    # last state by that state's speed; across every reversal of the rocking it was wrong.
    mapping = _mapping()
    history = ActuatorReportHistory(capacity=512)
    reporter = ActuatorReporter(mapping, history, MAX_ARM_GAP_S)
    old = ActuatorReportHistory(capacity=512)
    last_motor: tuple[float, float, float] | None = None
    for t, kind in EVENTS:
        if kind == "arm":
            reporter.arm(t, _flange(t), ROTATION)
            if last_motor is not None:
                t_m, angle, speed = last_motor
                pose = mapping.pose(_flange(t), ROTATION, angle + speed * (t - t_m))
                old.add(t, pose.center_m, pose.moment_Am2)
        else:
            reporter.motor(t, _rocking_angle(t))
            speed = 0.5 * math.pi * 4.0 * math.pi * math.cos(4.0 * math.pi * t)
            last_motor = (t, _rocking_angle(t), speed)
    # Sensor instants spread over the sweeps.
    sample_t = np.arange(0.05, 0.95, 0.0007)

    def worst_error_deg(h: ActuatorReportHistory) -> float:
        _, moments = h.at(sample_t)
        exact = np.array(
            [mapping.pose(_flange(t), ROTATION, _rocking_angle(t)).moment_Am2 for t in sample_t]
        )
        cos = np.sum(moments * exact, axis=1) / (
            np.linalg.norm(moments, axis=1) * np.linalg.norm(exact, axis=1)
        )
        return float(np.degrees(np.max(np.arccos(np.clip(cos, -1.0, 1.0)))))

    new_error, old_error = worst_error_deg(history), worst_error_deg(old)
    # Linear interpolation between exact samples h apart errs by at most max|θ''|·h²/8 (the
    # renormalised chord adds a hair for the ≤ 0.12 rad turned between reports).
    peak_accel = 0.5 * math.pi * (4.0 * math.pi) ** 2
    bound_deg = math.degrees(peak_accel * (1 / 97) ** 2 / 8)
    assert new_error <= 1.1 * bound_deg, (new_error, bound_deg)
    assert new_error < old_error / 2, (new_error, old_error)


@pytest.mark.parametrize("t_s", [0.0125, 0.0185])
def test_the_arm_position_is_interpolated_at_the_motor_instant(t_s: float) -> None:
    mapping = _mapping()
    reporter = ActuatorReporter(mapping, ActuatorReportHistory(), MAX_ARM_GAP_S)
    reporter.arm(0.008, _flange(0.008), ROTATION)
    reporter.motor(t_s, 0.0)
    (report,) = reporter.arm(0.024, _flange(0.024), ROTATION)
    exact = mapping.pose(_flange(t_s), ROTATION, 0.0)
    np.testing.assert_allclose(report.center_m, exact.center_m, atol=1e-12)


TURN_RATE_RAD_S = 0.5  # the flange's fastest turn (the reporter's stated bound)
TURN_AXIS = np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25)  # oblique: tilts and turns the shaft


def _flange_rotation(t_s: float) -> np.ndarray:
    """The flange turning steadily about an oblique base axis (scipy's rotation vector)."""
    return Rotation.from_rotvec(TURN_AXIS * TURN_RATE_RAD_S * t_s).as_matrix()


def test_the_arm_rotation_at_the_motor_instant_is_the_nearer_arm_states() -> None:
    mapping = _mapping()
    reporter = ActuatorReporter(mapping, ActuatorReportHistory(capacity=512), MAX_ARM_GAP_S)
    made = []
    for t, kind in EVENTS:
        if kind == "arm":
            made += reporter.arm(t, _flange(t), _flange_rotation(t))
        else:
            made += reporter.motor(t, _rocking_angle(t))
    assert len(made) > 90
    # The nearer arm state's rotation is at most half an arm period from the motor instant:
    # the flange has turned at most that much, and the magnet's centre (off the flange) and
    # its moment with it. The moment's angle and the centre's offset are rigid in the flange.
    half_period = 0.5 * float(np.max(np.diff(ARM_T)))
    bound_rad = TURN_RATE_RAD_S * half_period
    for report in made:
        exact = mapping.pose(
            _flange(report.t_s), _flange_rotation(report.t_s), _rocking_angle(report.t_s)
        )
        cosine = float(report.moment_Am2 @ exact.moment_Am2) / (
            float(np.linalg.norm(report.moment_Am2)) * float(np.linalg.norm(exact.moment_Am2))
        )
        # + floating point (acos near 1: ~1e-13 rad at these angles)
        assert math.acos(min(1.0, cosine)) <= bound_rad + 1e-9, report.t_s
        lever = float(np.linalg.norm(exact.center_m - _flange(report.t_s)))
        center_error = float(np.linalg.norm(report.center_m - exact.center_m))
        assert center_error <= lever * bound_rad + 1e-12, report.t_s


def test_no_pose_is_made_up_across_a_gap_in_the_arm_states() -> None:
    # The arm was away for a second (and may have been moved meanwhile): the motor states in
    # the gap make no report; after it, reports resume between the new arm states.
    reporter = ActuatorReporter(_mapping(), ActuatorReportHistory(), MAX_ARM_GAP_S)
    reporter.arm(0.000, _flange(0.0), ROTATION)
    reporter.arm(0.008, _flange(0.008), ROTATION)
    made = []
    for t in (0.5, 0.6, 1.003):
        made += reporter.motor(t, 0.2)
    made += reporter.arm(1.000, _flange(1.0) + 0.05, ROTATION)
    made += reporter.arm(1.008, _flange(1.008) + 0.05, ROTATION)
    assert [r.t_s for r in made] == [1.003]
    assert reporter.dropped == 2
    # A motor state long before the oldest arm state kept is not given that state's pose.
    late = ActuatorReporter(_mapping(), ActuatorReportHistory(), MAX_ARM_GAP_S)
    late.motor(0.1, 0.2)
    assert late.arm(1.0, _flange(1.0), ROTATION) == []
    assert late.dropped == 1


def test_motor_states_waiting_too_long_are_dropped_and_counted() -> None:
    reporter = ActuatorReporter(_mapping(), ActuatorReportHistory(), MAX_ARM_GAP_S)
    for k in range(100):  # no arm state at all: one second of motor states
        assert reporter.motor(0.01 * (k + 1), 0.0) == []
    assert reporter.dropped == 100 - _MOTOR_STATES_WAITING
