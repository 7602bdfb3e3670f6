"""The simulated UR5: servoL tracking within its limits, servo rates, protective stop, stopL,
rotations, and the UR rotation-vector helpers (checked against scipy's Rotation)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from simulators.arm import ArmFault, SimArm, rotation_to_rotvec, rotvec_to_rotation
from simulators.parameters import ArmParams

DT = 0.002  # the world's physics step
PARAMS = ArmParams()
START = np.array([0.40, 0.0, 0.30])
# Round-off slack on the limits: the velocities are sums of a few dozen float operations.
REL = 1e-9


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _arm(rate_hz: float = 500.0) -> SimArm:
    params = dataclasses.replace(PARAMS, servo_rate_hz=rate_hz)
    return SimArm(params, START, np.eye(3))


def _trapezoid_time(distance: float, v_max: float, a_max: float) -> float:
    """Least time to cover ``distance`` from rest to rest under speed and acceleration caps."""
    if distance >= v_max * v_max / a_max:
        return distance / v_max + v_max / a_max
    return 2.0 * math.sqrt(distance / a_max)


@pytest.mark.parametrize("rate_hz", [500.0, 125.0])
def test_reaches_target_and_settles_in_a_time_its_limits_allow(rate_hz: float) -> None:
    arm = _arm(rate_hz)
    target = START + np.array([0.0, 0.25, -0.10])
    distance = float(np.linalg.norm(target - START))
    arm.servo_l(target, np.eye(3))
    tol = 1e-3
    t, t_within, t_steady = 0.0, None, None
    while t < 5.0:
        arm.step(DT)
        t += DT
        if t_within is None and np.linalg.norm(arm.position_base - target) < tol:
            t_within = t
        if t_steady is None and arm.steady:
            t_steady = t
    assert t_within is not None and t_steady is not None
    v, a, tau = PARAMS.max_speed_m_s, PARAMS.max_accel_m_s2, PARAMS.servo_lookahead_s
    # Lower bounds: no motion under these caps covers distance − tol from rest faster, nor
    # goes from rest to rest over the distance faster.
    assert t_within >= (distance - tol) / v + v / (2 * a)
    assert t_steady >= _trapezoid_time(distance, v, a)
    # Upper bound: the rest-to-rest trapezoid, then the look-ahead's exponential tail from
    # where it takes over from the braking curve (e = 2aτ², speed e/τ = √(2ae)) down to tol,
    # and two servo periods of reaction (the command applies from the next tick).
    tail = tau * math.log(2.0 * a * tau * tau / tol)
    assert t_within <= _trapezoid_time(distance, v, a) + tail + 2.0 / rate_hz
    # It comes to rest exactly on the target and stays there.
    assert arm.steady
    np.testing.assert_array_equal(arm.position_base, target)
    np.testing.assert_array_equal(arm.velocity_base, np.zeros(3))
    arm.step(DT)
    np.testing.assert_array_equal(arm.position_base, target)


@pytest.mark.parametrize("rate_hz", [500.0, 125.0])
def test_never_exceeds_its_speed_and_acceleration_caps(rate_hz: float) -> None:
    rng = np.random.default_rng(7)
    arm = _arm(rate_hz)
    v_prev, w_prev = arm.velocity_base, arm.angular_velocity_base
    for i in range(3000):
        if i % 400 == 0:
            # A new far target every 0.8 s: long moves, reversals and large rotations.
            target = START + rng.uniform(-0.2, 0.2, size=3)
            rotation = rotvec_to_rotation(rng.normal(size=3) * 1.5)
        if 1200 <= i < 1800:
            # A streamed moving target with a jump every step (harsher than any planner).
            target = START + 0.1 * np.array([math.sin(i * 0.05), math.cos(i * 0.03), 0.0])
        arm.servo_l(target, rotation)
        arm.step(DT)
        v, w = arm.velocity_base, arm.angular_velocity_base
        assert np.linalg.norm(v) <= PARAMS.max_speed_m_s * (1 + REL)
        assert np.linalg.norm(w) <= PARAMS.max_angular_speed_rad_s * (1 + REL)
        assert np.linalg.norm(v - v_prev) / DT <= PARAMS.max_accel_m_s2 * (1 + REL)
        assert np.linalg.norm(w - w_prev) / DT <= PARAMS.max_angular_accel_rad_s2 * (1 + REL)
        v_prev, w_prev = v, w


def test_a_125_hz_controller_reacts_later_and_changes_its_command_less_often() -> None:
    fast, slow = _arm(500.0), _arm(125.0)
    for arm in (fast, slow):
        arm.step(DT)  # both idle for one step: the 125 Hz tick is now 6 ms away
        # A short move, mostly in the look-ahead's proportional regime, where the command
        # changes at every servo tick.
        arm.servo_l(START + np.array([0.005, 0.0, 0.0]), np.eye(3))
    moving_after: dict[float, float] = {}
    accels: dict[float, list[np.ndarray]] = {500.0: [], 125.0: []}
    for k in range(1, 201):
        for arm in (fast, slow):
            v0 = arm.velocity_base
            arm.step(DT)
            accels[arm.servo_rate_hz].append((arm.velocity_base - v0) / DT)
            if arm.servo_rate_hz not in moving_after and np.any(arm.velocity_base != 0.0):
                moving_after[arm.servo_rate_hz] = k * DT
    # 500 Hz ticks at every step; 125 Hz only at its next tick, 6 ms after the command.
    assert moving_after[500.0] == pytest.approx(DT)
    assert moving_after[125.0] == pytest.approx(4 * DT)
    # The 125 Hz acceleration is constant over each 8 ms servo period (4 physics steps).
    slow_acc = np.array(accels[125.0][3:])  # from the first tick on (the 4th step)
    blocks = slow_acc[: len(slow_acc) // 4 * 4].reshape(-1, 4, 3)
    np.testing.assert_allclose(blocks, np.repeat(blocks[:, :1], 4, axis=1), atol=1e-9)
    changes = {
        rate: int(np.sum(np.linalg.norm(np.diff(np.array(a), axis=0), axis=1) > 1e-9))
        for rate, a in accels.items()
    }
    n = len(accels[500.0])
    assert changes[500.0] > n / 2  # a new command at nearly every step
    assert changes[125.0] <= n / 4  # one at most every fourth step


def test_step_size_does_not_change_the_trajectory() -> None:
    # Servo ticks sit on the controller's time line, not on the caller's steps.
    a, b = _arm(125.0), _arm(125.0)
    target = START + np.array([0.05, -0.12, 0.03])
    a.servo_l(target, _rz(0.8))
    b.servo_l(target, _rz(0.8))
    for _ in range(100):
        a.step(0.01)
        for _ in range(5):
            b.step(DT)
    np.testing.assert_allclose(a.position_base, b.position_base, atol=1e-12)
    np.testing.assert_allclose(a.rotation_base, b.rotation_base, atol=1e-12)


@pytest.mark.parametrize("distance", [PARAMS.reach_m + 0.05, PARAMS.min_reach_m - 0.05])
def test_unreachable_target_gives_a_protective_stop_and_the_arm_stays_stopped(
    distance: float,
) -> None:
    arm = _arm()
    arm.servo_l(START + np.array([0.0, 0.4, 0.0]), np.eye(3))
    for _ in range(500):  # 1 s: cruising at full speed by now
        arm.step(DT)
    speed = float(np.linalg.norm(arm.velocity_base))
    assert speed == pytest.approx(PARAMS.max_speed_m_s)
    where = arm.position_base
    bad = np.array([distance, 0.0, 0.0])
    arm.servo_l(bad, np.eye(3))  # raises nothing
    assert arm.protective_stop
    assert arm.fault_reason is not None
    assert f"{distance:.3f} m" in arm.fault_reason
    assert "reachable" in arm.fault_reason
    with pytest.raises(ArmFault, match="reachable"):
        arm.check()
    # It decelerates to rest at its limit, and ignores targets until unlocked.
    for _ in range(500):
        arm.servo_l(START, np.eye(3))
        arm.step(DT)
    assert arm.steady
    assert arm.protective_stop
    travelled = float(np.linalg.norm(arm.position_base - where))
    a = PARAMS.max_accel_m_s2
    assert travelled <= speed**2 / (2 * a) + speed / PARAMS.servo_rate_hz
    rest = arm.position_base
    for _ in range(100):
        arm.step(DT)
    np.testing.assert_array_equal(arm.position_base, rest)
    # Once unlocked, it follows again.
    arm.unlock_protective_stop()
    assert not arm.protective_stop and arm.fault_reason is None
    arm.check()
    arm.servo_l(START, np.eye(3))
    for _ in range(2000):
        arm.step(DT)
    np.testing.assert_array_equal(arm.position_base, START)


def test_leaving_the_shell_on_the_way_faults_and_the_arm_can_be_brought_back() -> None:
    arm = _arm()
    far_side = np.array([-0.40, 0.0, 0.05])
    start = np.array([0.40, 0.0, 0.05])
    arm.servo_l(start, np.eye(3))
    for _ in range(2000):
        arm.step(DT)
    assert arm.reachable(far_side)
    arm.servo_l(far_side, np.eye(3))  # the straight line runs through the base column
    for _ in range(2000):
        arm.step(DT)
    assert arm.protective_stop
    assert arm.fault_reason is not None and "flange reached" in arm.fault_reason
    assert not arm.reachable(arm.position_base)
    arm.unlock_protective_stop()
    arm.servo_l(start, np.eye(3))
    for _ in range(3000):
        arm.step(DT)
    assert not arm.protective_stop
    np.testing.assert_array_equal(arm.position_base, start)


def test_stop_decelerates_at_the_limit_and_drops_the_target() -> None:
    arm = _arm(125.0)
    arm.servo_l(START + np.array([-0.25, 0.1, 0.0]), _rz(1.5))
    for _ in range(400):
        arm.step(DT)
    v0 = float(np.linalg.norm(arm.velocity_base))
    w0 = float(np.linalg.norm(arm.angular_velocity_base))
    assert v0 > 0.2 and w0 > 0.5
    arm.stop()
    assert arm.target_position_base is None
    a, alpha = PARAMS.max_accel_m_s2, PARAMS.max_angular_accel_rad_s2
    period = 1.0 / 125.0
    speeds, t = [v0], 0.0
    v_prev = arm.velocity_base
    while not arm.steady:
        arm.step(DT)
        t += DT
        v = arm.velocity_base
        assert np.linalg.norm(v - v_prev) / DT <= a * (1 + REL)
        v_prev = v
        speeds.append(float(np.linalg.norm(v)))
        assert t < 1.0
    assert np.all(np.diff(speeds) <= 1e-12)  # it only slows down
    # At the full deceleration, ending within one servo period (the braking starts at the
    # next tick) of the slower of the two.
    assert t <= max(v0 / a, w0 / alpha) + period + 1e-9
    assert t >= max(v0 / a, w0 / alpha) - 1e-9
    np.testing.assert_array_equal(arm.angular_velocity_base, np.zeros(3))


def _z_angle(rotation: np.ndarray) -> float:
    return math.atan2(rotation[1, 0], rotation[0, 0])


def test_rotation_beyond_180_degrees_goes_the_short_way() -> None:
    arm = _arm()
    target = _rz(math.radians(270.0))  # the same as −90°
    arm.servo_l(START, target)
    angles, t = [], 0.0
    while not arm.steady:
        arm.step(DT)
        t += DT
        angles.append(_z_angle(arm.rotation_base))
        assert arm.angular_velocity_base[2] <= 0.0
        assert t < 5.0
    assert min(angles) >= -math.pi / 2 - 1e-9
    assert max(angles) <= 1e-12
    np.testing.assert_allclose(arm.rotation_base, target, atol=1e-12)
    w, alpha = PARAMS.max_angular_speed_rad_s, PARAMS.max_angular_accel_rad_s2
    assert t >= _trapezoid_time(math.pi / 2 - _SNAP, w, alpha)


_SNAP = 1e-6


@pytest.mark.parametrize("seed", range(5))
def test_tracks_arbitrary_large_rotations_with_translation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    start_rot = rotvec_to_rotation(rng.normal(size=3))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    turn = rotvec_to_rotation(axis * rng.uniform(2.5, 3.1))
    target_rot = turn @ start_rot
    target_pos = START + rng.uniform(-0.1, 0.1, size=3)
    arm = SimArm(PARAMS, START, start_rot)
    arm.servo_l(target_pos, target_rot)
    for _ in range(3000):
        arm.step(DT)
    assert arm.steady
    np.testing.assert_allclose(arm.rotation_base, target_rot, atol=1e-12)
    np.testing.assert_array_equal(arm.position_base, target_pos)
    r = arm.rotation_base
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)


def test_rotvec_round_trip_against_scipy() -> None:
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    special = [0.0, 1e-12, 1e-7, 1e-3, math.pi / 2, 2.8, math.pi - 1e-3, math.pi - 1e-9]
    angles = np.concatenate([rng.uniform(0.0, math.pi, size=200 - len(special)), special])
    for axis, angle in zip(axes, angles, strict=True):
        rv = axis * angle
        R = rotvec_to_rotation(rv)
        np.testing.assert_allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-14)
        back = rotation_to_rotvec(R)
        tol = 1e-9 if angle < math.pi - 1e-6 else 1e-6  # the axis is ill-conditioned at π
        np.testing.assert_allclose(back, rv, atol=tol)
        np.testing.assert_allclose(back, Rotation.from_matrix(R).as_rotvec(), atol=tol)
    # Exactly π: either sign of the axis is the same rotation.
    R = rotvec_to_rotation([0.0, math.pi, 0.0])
    np.testing.assert_allclose(rotvec_to_rotation(rotation_to_rotvec(R)), R, atol=1e-14)
    assert np.linalg.norm(rotation_to_rotvec(R)) == pytest.approx(math.pi)
    # Angles beyond π come back as the equivalent short rotation.
    long = np.array([0.0, 0.0, 1.5 * math.pi])
    np.testing.assert_allclose(
        rotation_to_rotvec(rotvec_to_rotation(long)), [0.0, 0.0, -0.5 * math.pi], atol=1e-12
    )


def test_bad_input_is_rejected_with_a_clear_error() -> None:
    arm = _arm()
    with pytest.raises(ValueError, match="position_base"):
        arm.servo_l([0.1, 0.2], np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        arm.servo_l(START, 2 * np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        arm.servo_l(START, np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="finite"):
        arm.servo_l([math.nan, 0.2, 0.3], np.eye(3))
    with pytest.raises(ValueError, match="initial_position_base"):
        SimArm(PARAMS, [0.0, 0.0, 0.05], np.eye(3))
    with pytest.raises(ValueError, match="servo_rate_hz"):
        SimArm(dataclasses.replace(PARAMS, servo_rate_hz=0.0), START, np.eye(3))
    with pytest.raises(ValueError, match="dt_s"):
        arm.step(-DT)
    with pytest.raises(ValueError, match="rotvec"):
        rotvec_to_rotation([1.0, 2.0])
    assert arm.reachable(START)
    assert not arm.reachable([1.0, 0.0, 0.0])
    assert not arm.reachable([0.0, 0.1, 0.0])


def test_stopping_with_steps_that_do_not_align_with_servo_ticks() -> None:
    """Regression: a step ending after the last braking interval must rest, not tick again."""
    arm = SimArm(ArmParams(), np.array([0.3, 0.1, 0.3]), np.eye(3))
    arm.servo_l(np.array([0.35, 0.1, 0.3]), np.eye(3))
    for _ in range(20):
        arm.step(0.0013)
    arm.stop()
    for _ in range(2000):
        arm.step(0.0013)
    np.testing.assert_allclose(arm.velocity_base, 0.0, atol=0.0)
    assert not arm.protective_stop
