"""Actuator kinematics: flange pose and motor angle to the magnet's dipole, the nominal
inverses, and the per-seed model mismatch between the true and the reported pose."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from simulators.actuator import ActuatorKinematics
from simulators.parameters import ArmParams, PhysicsParams, SensorParams

PHYSICS = PhysicsParams()
ARM = ArmParams()
SENSORS = SensorParams()
EXACT = dataclasses.replace(
    SENSORS, arm_position_error_mm=0.0, arm_rotation_error_deg=0.0, actuator_moment_error_pct=0.0
)
OFFSET = PHYSICS.magnet_offset_mm * 1e-3


def _kin(
    sensors: SensorParams = SENSORS, seed: int = 0, arm: ArmParams = ARM
) -> ActuatorKinematics:
    return ActuatorKinematics(PHYSICS, arm, sensors, np.random.default_rng(seed))


def _random_flange(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    position = rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 0.6])
    rotation = Rotation.random(random_state=rng).as_matrix()
    return position, rotation, float(rng.uniform(-20.0, 20.0))


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_reported_pose_follows_the_stated_geometry() -> None:
    # An independent evaluation of the card's formulas with numpy.
    kin = _kin()
    rng = np.random.default_rng(1)
    B = _rz(math.radians(ARM.base_yaw_deg))
    t = np.array(ARM.base_position_m)
    for _ in range(50):
        p, R, psi = _random_flange(rng)
        pose = kin.reported_pose(p, R, psi)
        np.testing.assert_allclose(pose.center_m, B @ (p + R @ [0, 0, OFFSET]) + t, atol=1e-15)
        m = PHYSICS.actuator_moment_Am2 * (B @ R @ [math.cos(psi), math.sin(psi), 0.0])
        np.testing.assert_allclose(pose.moment_Am2, m, atol=1e-12)
        np.testing.assert_allclose(pose.spin_axis, B @ R[:, 2], atol=1e-15)
        assert np.linalg.norm(pose.moment_Am2) == pytest.approx(PHYSICS.actuator_moment_Am2)
        assert abs(np.dot(pose.moment_Am2, pose.spin_axis)) < 1e-12


def test_true_pose_equals_reported_pose_without_errors() -> None:
    kin = _kin(EXACT, seed=5)
    np.testing.assert_array_equal(kin.base_translation, kin.nominal_base_translation)
    rng = np.random.default_rng(2)
    for _ in range(50):
        p, R, psi = _random_flange(rng)
        true, reported = kin.true_pose(p, R, psi), kin.reported_pose(p, R, psi)
        np.testing.assert_allclose(true.center_m, reported.center_m, atol=1e-15)
        np.testing.assert_allclose(true.moment_Am2, reported.moment_Am2, atol=1e-13)
        np.testing.assert_allclose(true.spin_axis, reported.spin_axis, atol=1e-15)


@pytest.mark.parametrize("with_reference", [False, True])
def test_flange_for_puts_the_magnet_on_target_with_the_shaft_along_the_axis(
    with_reference: bool,
) -> None:
    kin = _kin(EXACT)
    rng = np.random.default_rng(3)
    for _ in range(50):
        center = rng.uniform([-0.2, -0.15, 0.15], [0.2, 0.15, 0.35])
        axis = rng.normal(size=3) * rng.uniform(0.1, 10.0)
        reference = Rotation.random(random_state=rng).as_matrix() if with_reference else None
        position, rotation = kin.flange_for(center, axis, reference)
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-14)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        pose = kin.true_pose(position, rotation, 0.3)
        np.testing.assert_allclose(pose.center_m, center, atol=1e-14)
        np.testing.assert_allclose(pose.spin_axis, axis / np.linalg.norm(axis), atol=1e-14)
        # The twist about the shaft is the one closest to the reference: no other twist
        # brings the rotation nearer (Frobenius norm).
        ref = np.eye(3) if reference is None else reference
        best = np.linalg.norm(rotation - ref)
        for phi in np.linspace(-math.pi, math.pi, 73):
            assert best <= np.linalg.norm(rotation @ _rz(phi) - ref) + 1e-12


def test_flange_for_keeps_a_reference_that_already_fits() -> None:
    kin = _kin(EXACT)
    reference = Rotation.from_rotvec([0.4, -1.1, 0.3]).as_matrix()
    axis_world = kin.nominal_base_rotation @ reference[:, 2]
    _, rotation = kin.flange_for([0.0, 0.0, 0.25], axis_world, reference)
    np.testing.assert_allclose(rotation, reference, atol=1e-14)


def test_motor_angle_for_points_the_moment() -> None:
    kin = _kin(EXACT)
    rng = np.random.default_rng(4)
    for _ in range(50):
        p, R, _ = _random_flange(rng)
        wanted = rng.normal(size=3)
        psi = kin.motor_angle_for(R, wanted)
        assert -math.pi < psi <= math.pi
        pose = kin.reported_pose(p, R, psi)
        shaft = pose.spin_axis
        perp = wanted - np.dot(wanted, shaft) * shaft
        np.testing.assert_allclose(
            pose.moment_Am2 / np.linalg.norm(pose.moment_Am2),
            perp / np.linalg.norm(perp),
            atol=1e-12,
        )
        near = float(rng.uniform(-50.0, 50.0))
        psi_near = kin.motor_angle_for(R, wanted, near_rad=near)
        assert abs(psi_near - near) <= math.pi + 1e-12
        assert (psi_near - psi) / (2 * math.pi) == pytest.approx(
            round((psi_near - psi) / (2 * math.pi)), abs=1e-9
        )
    with pytest.raises(ValueError, match="perpendicular"):
        R = np.eye(3)
        kin.motor_angle_for(R, kin.nominal_base_rotation @ [0.0, 0.0, 2.0])


def test_error_draw_has_the_configured_spreads_on_the_poses() -> None:
    n = 3000
    sigma_p = SENSORS.arm_position_error_mm * 1e-3
    sigma_r = math.radians(SENSORS.arm_rotation_error_deg)
    sigma_m = SENSORS.actuator_moment_error_pct * 1e-2
    flange_p = np.array([0.1, -0.4, 0.3])
    flange_R = Rotation.from_rotvec([0.5, 2.0, -0.3]).as_matrix()
    dp, angles, dm = np.empty((n, 3)), np.empty(n), np.empty(n)
    for seed in range(n):
        kin = _kin(seed=seed)
        true = kin.true_pose(flange_p, flange_R, 0.0)
        reported = kin.reported_pose(flange_p, flange_R, 0.0)
        true_y = kin.true_pose(flange_p, flange_R, math.pi / 2).moment_Am2
        rep_y = kin.reported_pose(flange_p, flange_R, math.pi / 2).moment_Am2
        dp[seed] = true.center_m - reported.center_m
        # The orientation error, from the magnet frames (moment at ψ = 0 and π/2, shaft).
        frame_t = np.column_stack((true.moment_Am2, true_y, true.spin_axis))
        frame_r = np.column_stack((reported.moment_Am2, rep_y, reported.spin_axis))
        frame_t[:, :2] /= np.linalg.norm(true.moment_Am2)
        frame_r[:, :2] /= np.linalg.norm(reported.moment_Am2)
        angles[seed] = np.linalg.norm(Rotation.from_matrix(frame_t @ frame_r.T).as_rotvec())
        dm[seed] = np.linalg.norm(true.moment_Am2) / np.linalg.norm(reported.moment_Am2) - 1
    # Sample spreads of n normal draws scatter by σ/√(2n) (2.6 %); allow 5 of those.
    tol = 5.0 / math.sqrt(2 * n)
    np.testing.assert_allclose(dp.std(axis=0), sigma_p, rtol=tol)
    np.testing.assert_allclose(np.abs(dp.mean(axis=0)), 0.0, atol=5 * sigma_p / math.sqrt(n))
    assert math.sqrt(np.mean(angles**2)) == pytest.approx(sigma_r, rel=tol)
    assert dm.std() == pytest.approx(sigma_m, rel=tol)
    assert abs(dm.mean()) < 5 * sigma_m / math.sqrt(n)


def test_the_same_seed_draws_the_same_errors() -> None:
    a, b, c = _kin(seed=11), _kin(seed=11), _kin(seed=12)
    np.testing.assert_array_equal(a.position_error_m, b.position_error_m)
    np.testing.assert_array_equal(a.rotation_error, b.rotation_error)
    assert a.moment_error == b.moment_error
    assert not np.array_equal(a.position_error_m, c.position_error_m)
    p, R = np.array([0.2, 0.1, 0.3]), np.eye(3)
    np.testing.assert_array_equal(
        a.true_pose(p, R, 1.0).moment_Am2, b.true_pose(p, R, 1.0).moment_Am2
    )


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -90.0, 30.0])
def test_base_yaw_is_honoured(yaw_deg: float) -> None:
    arm = dataclasses.replace(ARM, base_yaw_deg=yaw_deg, base_position_m=(0.1, 0.5, 0.12))
    kin = _kin(EXACT, arm=arm)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    # Flange 0.5 m along base x, tool axes = base axes, motor at zero.
    pose = kin.true_pose([0.5, 0.0, 0.2], np.eye(3), 0.0)
    np.testing.assert_allclose(
        pose.center_m, [0.1 + 0.5 * c, 0.5 + 0.5 * s, 0.12 + 0.2 + OFFSET], atol=1e-15
    )
    # The moment lies along the base x axis, turned by the yaw in the world.
    np.testing.assert_allclose(
        pose.moment_Am2 / PHYSICS.actuator_moment_Am2, [c, s, 0.0], atol=1e-15
    )
    np.testing.assert_allclose(kin.base_rotation, _rz(math.radians(yaw_deg)), atol=1e-15)


def test_bad_input_is_rejected_with_a_clear_error() -> None:
    kin = _kin()
    with pytest.raises(ValueError, match="flange pose"):
        kin.true_pose([0.1, 0.2], np.eye(3), 0.0)
    with pytest.raises(ValueError, match="spin_axis_world"):
        kin.flange_for([0.0, 0.0, 0.2], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="reference_rotation_base"):
        kin.flange_for([0.0, 0.0, 0.2], [0.0, 0.0, 1.0], 3 * np.eye(3))
    with pytest.raises(ValueError, match="arm_rotation_error_deg"):
        _kin(dataclasses.replace(SENSORS, arm_rotation_error_deg=-1.0))
