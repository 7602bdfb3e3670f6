"""The daemon's command → arm/motor mapping: the shaft is kept the way round the arm holds it;
the registered geometry against the simulator's and the registration's own models."""

from __future__ import annotations

import math

import numpy as np
import pytest

from algorithms.actuation_force import ActuationStrategy
from algorithms.calibration import ActuatorRegistration, rotation_from_rotvec
from server.config import GeometryConfig
from server.daemon.kinematics import ActuatorMapping, RegisteredKinematics, nominal_kinematics
from simulators.actuator import ActuatorKinematics
from simulators.parameters import ArmParams, PhysicsParams, SensorParams


def test_a_reversed_shaft_is_recognised_in_the_world_frame_of_a_yawed_base() -> None:
    # Yawed 150°: a shaft judged in the base frame instead of the world's is taken the wrong
    # way round (at the default −90° the two frames' answers differed only by the sign of a
    # rounding error, so either passed).
    kinematics = nominal_kinematics(GeometryConfig(base_yaw_deg=150.0))
    mapping = ActuatorMapping(kinematics, math.radians(720.0))
    capsule = np.array([0.0, 0.0, 0.09])
    center = capsule + np.array([0.0, 0.0, 0.15])
    # The arm holds the shaft along world +x ...
    _, held = kinematics.flange_for(center, np.array([1.0, 0.0, 0.0]))
    command = ActuationStrategy().command(0.3, capsule, np.array([1.0, 0.0, 0.0]), None, center)
    # ... and straight above a capsule lying along x the strategy asks for −x (ref §3.2).
    assert command.spin_axis @ np.array([1.0, 0.0, 0.0]) < -0.99
    served = mapping.served(command, held)
    assert np.allclose(served.spin_axis, -command.spin_axis)
    assert served.motor_target == -command.motor_target
    assert np.allclose(served.moment_dir, command.moment_dir)
    # Held the same way round as commanded: served as it is.
    _, aligned = kinematics.flange_for(center, command.spin_axis)
    assert mapping.served(command, aligned) is command


# ---------------------------------------------------------------------- registered geometry
def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


def _askew_registration(rng: np.random.Generator) -> ActuatorRegistration:
    """A station whose geometry the [geometry] keys cannot hold: the base rolled and pitched
    as well as yawed, the magnet off the flange axis, glued 2° askew, the encoder's zero off."""
    return ActuatorRegistration(
        base_rotation=rotation_from_rotvec([0.03, -0.02, math.radians(-88.0)]),
        base_translation_m=np.array([0.01, 0.47, 0.13]),
        magnet_offset_m=np.array([0.002, -0.0015, 0.091]),
        shaft_tilt_rad=np.radians([1.5, -1.2]),
        motor_zero_rad=0.7,
        moment_Am2=68.1,
    )


def test_the_geometry_keys_give_the_nominal_geometry_of_the_simulated_station() -> None:
    """Two implementations of the same nominal geometry: the registration model built from the
    [geometry] keys, and the simulator's yaw-and-offset kinematics with no errors."""
    geometry = GeometryConfig(
        base_position_m=(0.02, 0.45, 0.11), base_yaw_deg=-75.0, magnet_offset_m=0.08
    )
    registered = nominal_kinematics(geometry)
    reference = ActuatorKinematics(
        PhysicsParams(magnet_offset_mm=80.0),
        ArmParams(base_position_m=(0.02, 0.45, 0.11), base_yaw_deg=-75.0),
        SensorParams(
            arm_position_error_mm=0.0, arm_rotation_error_deg=0.0, actuator_moment_error_pct=0.0
        ),
        np.random.default_rng(0),
    )
    rng = np.random.default_rng(3)
    for _ in range(20):
        p, r, psi = rng.normal(0.0, 0.3, 3), _random_rotation(rng), float(rng.uniform(-4, 4))
        a, b = registered.reported_pose(p, r, psi), reference.reported_pose(p, r, psi)
        assert np.allclose(a.center_m, b.center_m, atol=1e-12)
        assert np.allclose(a.spin_axis, b.spin_axis, atol=1e-12)
        # The moment scales with the keys' |m| (the simulator's comes from its sphere).
        assert np.allclose(
            a.moment_Am2 / np.linalg.norm(a.moment_Am2),
            b.moment_Am2 / np.linalg.norm(b.moment_Am2),
            atol=1e-12,
        )
        assert np.allclose(registered.shaft_world(r), reference.shaft_world(r), atol=1e-12)
        center, axis, ref = rng.normal(0.0, 0.2, 3), rng.normal(size=3), _random_rotation(rng)
        ours, theirs = (
            registered.flange_for(center, axis, ref),
            reference.flange_for(center, axis, ref),
        )
        for x, y in zip(ours, theirs, strict=True):
            assert np.allclose(x, y, atol=1e-12)
        moment = rng.normal(size=3)
        assert registered.motor_angle_for(r, moment, 10.0) == pytest.approx(
            reference.motor_angle_for(r, moment, 10.0), abs=1e-12
        )


def test_a_registered_geometry_is_the_model_the_registration_fits() -> None:
    """The daemon's forward geometry against the registration's own (vectorised) model."""
    registration = _askew_registration(np.random.default_rng(0))
    kinematics = RegisteredKinematics(registration)
    rng = np.random.default_rng(4)
    p = rng.normal(0.0, 0.3, (10, 3))
    r = np.stack([_random_rotation(rng) for _ in range(10)])
    psi = rng.uniform(-6.0, 6.0, 10)
    centers, moments = registration.magnet_pose(p, r, psi)
    for i in range(10):
        pose = kinematics.reported_pose(p[i], r[i], float(psi[i]))
        assert np.allclose(pose.center_m, centers[i], atol=1e-12)
        assert np.allclose(pose.moment_Am2, moments[i], atol=1e-10)
        assert abs(pose.spin_axis @ moments[i]) < 1e-9  # the moment turns about the spin axis


def test_a_registered_geometry_inverts_itself_with_the_twist_closest_to_the_reference() -> None:
    kinematics = RegisteredKinematics(_askew_registration(np.random.default_rng(0)))
    rng = np.random.default_rng(5)
    for _ in range(20):
        center = np.array([0.0, 0.0, 0.2]) + rng.normal(0.0, 0.05, 3)
        axis = rng.normal(size=3)
        reference = _random_rotation(rng)
        position, rotation = kinematics.flange_for(center, 2.5 * axis, reference)
        assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        wanted = rng.normal(size=3)
        psi = kinematics.motor_angle_for(rotation, wanted, near_rad=20.0)
        assert abs(psi - 20.0) <= math.pi
        pose = kinematics.reported_pose(position, rotation, psi)
        unit = axis / np.linalg.norm(axis)
        assert np.allclose(pose.center_m, center, atol=1e-12)
        assert np.allclose(pose.spin_axis, unit, atol=1e-12)
        assert np.allclose(kinematics.shaft_world(rotation), unit, atol=1e-12)
        perpendicular = wanted - (wanted @ unit) * unit
        assert np.allclose(
            pose.moment_Am2 / np.linalg.norm(pose.moment_Am2),
            perpendicular / np.linalg.norm(perpendicular),
            atol=1e-9,
        )
        # No other twist about the spin axis is nearer the reference.
        distance = np.linalg.norm(rotation - reference)
        for angle in np.linspace(-math.pi, math.pi, 73):
            spun = rotation_from_rotvec(angle * (kinematics._base_rotation.T @ unit))
            assert np.linalg.norm(spun @ rotation - reference) >= distance - 1e-9


def test_a_registered_geometry_refuses_what_it_cannot_serve() -> None:
    kinematics = RegisteredKinematics(_askew_registration(np.random.default_rng(0)))
    _, rotation = kinematics.flange_for(np.array([0.0, 0.0, 0.2]), np.array([0.0, 0.0, -1.0]))
    with pytest.raises(ValueError, match="spin_axis_world: must not be zero"):
        kinematics.flange_for(np.array([0.0, 0.0, 0.2]), np.zeros(3))
    with pytest.raises(ValueError, match="moment_dir_world: has no component perpendicular"):
        kinematics.motor_angle_for(rotation, kinematics.shaft_world(rotation))
    with pytest.raises(ValueError, match="flange_position_base: expected 3 finite"):
        kinematics.reported_pose([0.0, math.nan, 0.0], rotation, 0.0)
    with pytest.raises(ValueError, match="near_rad: expected a finite angle"):
        kinematics.motor_angle_for(rotation, np.array([1.0, 0.0, 0.0]), math.inf)
