"""The one place where actuator commands meet the arm and the motor, both ways.

Forward: the arm's reported flange pose and the motor's reported angle give the actuator's
dipole in the array frame (what the localizer needs, per sensor instant). Inverse: a
Navigator :class:`~algorithms.actuation_force.ActuatorCommand` (magnet centre, shaft axis,
motor target) gives a flange pose for ``servo_l`` and a motor command. Both use the geometry
the station believes: the [geometry] keys (or the simulated station's nominal one) until a
registration (:mod:`server.daemon.registration`) measures it, never a simulator's truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.actuation import nearest_turn
from algorithms.actuation_force import ActuatorCommand, reversed_shaft
from algorithms.calibration import ActuatorRegistration
from server.config import GeometryConfig
from simulators.actuator import ActuatorKinematics, MagnetPose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ArmTarget:
    """A flange pose in the robot base frame, and the magnet centre it puts in the world."""

    position_base_m: FloatArray
    rotation_base: FloatArray
    center_m: FloatArray
    spin_axis: FloatArray


@dataclass(frozen=True)
class MotorTarget:
    mode: Literal["position", "speed"]
    value: float
    """rad (position) or rad/s (speed)."""
    max_speed_rad_s: float


class ActuatorGeometry(Protocol):
    """What the mapping needs of a geometry: the simulated station's nominal
    :class:`~simulators.actuator.ActuatorKinematics`, or a :class:`RegisteredKinematics`."""

    def reported_pose(
        self,
        flange_position_base: ArrayLike,
        flange_rotation_base: ArrayLike,
        motor_angle_rad: float,
    ) -> MagnetPose: ...

    def shaft_world(self, rotation_base: ArrayLike) -> FloatArray: ...

    def flange_for(
        self,
        magnet_center_world: ArrayLike,
        spin_axis_world: ArrayLike,
        reference_rotation_base: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]: ...

    def motor_angle_for(
        self,
        flange_rotation_base: ArrayLike,
        moment_dir_world: ArrayLike,
        near_rad: float | None = None,
    ) -> float: ...


class RegisteredKinematics:
    """The actuator geometry of a registration, both ways (the model of
    :mod:`algorithms.calibration`)::

        c = R_b (p + R o) + t_b,    m = |m| R_b R T [cos(ψ + ψ0), sin(ψ + ψ0), 0],

    with the spin axis ``R_b R T e_z``. Unlike the nominal geometry of
    :class:`~simulators.actuator.ActuatorKinematics` (a base yawed about z, the magnet on the
    flange z axis, no tilt, encoder zero on flange x), it holds everything a registration
    measures: a base rotated about any axis, a magnet centre off the flange axis, a magnet
    glued askew on its shaft (T) and the motor's zero (ψ0).

    Parameters
    ----------
    registration : ActuatorRegistration
    """

    def __init__(self, registration: ActuatorRegistration) -> None:
        self.registration = registration
        self._base_rotation = registration.base_rotation
        self._base_translation = registration.base_translation_m
        self._offset = registration.magnet_offset_m
        self._tilt = registration.tilt_rotation
        self._motor_zero = float(registration.motor_zero_rad)
        self._moment = float(registration.moment_Am2)

    def reported_pose(
        self,
        flange_position_base: ArrayLike,
        flange_rotation_base: ArrayLike,
        motor_angle_rad: float,
    ) -> MagnetPose:
        """The actuator's dipole for a reported flange pose (base frame, m) and encoder angle
        ψ (rad)."""
        p = _vector(flange_position_base, "flange_position_base")
        r = _rotation(flange_rotation_base, "flange_rotation_base")
        spin_frame = self._base_rotation @ r @ self._tilt  # world from the magnet's spin frame
        center = self._base_rotation @ (p + r @ self._offset) + self._base_translation
        angle = float(motor_angle_rad) + self._motor_zero
        moment = self._moment * (
            math.cos(angle) * spin_frame[:, 0] + math.sin(angle) * spin_frame[:, 1]
        )
        return MagnetPose(center_m=center, moment_Am2=moment, spin_axis=spin_frame[:, 2].copy())

    def shaft_world(self, rotation_base: ArrayLike) -> FloatArray:
        """The magnet's spin axis (the shaft, with the registered tilt) of a flange rotation,
        as a world direction (unit)."""
        r = _rotation(rotation_base, "rotation_base")
        axis: FloatArray = self._base_rotation @ (r @ self._tilt[:, 2])
        return axis

    def flange_for(
        self,
        magnet_center_world: ArrayLike,
        spin_axis_world: ArrayLike,
        reference_rotation_base: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """The flange pose that puts the magnet centre on a point with its spin axis along a
        direction (same contract as :meth:`~simulators.actuator.ActuatorKinematics.flange_for`:
        the twist about the axis is the one closest to ``reference_rotation_base``).

        The spin frame S = R T has its z column along R_bᵀ ŝ; and ‖Ref − R‖ = ‖Ref T − S‖
        (T is a rotation), so the closest flange rotation is S closest to Ref T, then R = S Tᵀ.
        """
        center = _vector(magnet_center_world, "magnet_center_world")
        axis = _vector(spin_axis_world, "spin_axis_world")
        length = float(np.linalg.norm(axis))
        if not length > 1e-12:
            raise ValueError("spin_axis_world: must not be zero")
        z = self._base_rotation.T @ (axis / length)
        reference = (
            np.eye(3)
            if reference_rotation_base is None
            else _rotation(reference_rotation_base, "reference_rotation_base")
        )
        spin_frame = _frame_about(z, reference @ self._tilt)
        rotation = spin_frame @ self._tilt.T
        position = (
            self._base_rotation.T @ (center - self._base_translation) - rotation @ self._offset
        )
        return position, rotation

    def motor_angle_for(
        self,
        flange_rotation_base: ArrayLike,
        moment_dir_world: ArrayLike,
        near_rad: float | None = None,
    ) -> float:
        """The encoder angle ψ (rad) that points the moment along a world direction (its part
        along the spin axis ignored): in (−π, π], or the equivalent nearest ``near_rad``."""
        r = _rotation(flange_rotation_base, "flange_rotation_base")
        direction = _vector(moment_dir_world, "moment_dir_world")
        local = (self._base_rotation @ r @ self._tilt).T @ direction
        norm = float(np.linalg.norm(direction))
        if norm == 0.0 or not math.hypot(local[0], local[1]) > 1e-9 * norm:
            raise ValueError(
                "moment_dir_world: has no component perpendicular to the shaft (it is zero "
                "or along the spin axis)"
            )
        psi = math.remainder(math.atan2(local[1], local[0]) - self._motor_zero, 2.0 * math.pi)
        if near_rad is not None:
            if not math.isfinite(near_rad):
                raise ValueError(f"near_rad: expected a finite angle, got {near_rad!r}")
            psi += 2.0 * math.pi * round((near_rad - psi) / (2.0 * math.pi))
        return psi


def _vector(value: ArrayLike, name: str) -> FloatArray:
    out = np.asarray(value, dtype=float)
    if out.shape != (3,) or not np.isfinite(out).all():
        raise ValueError(f"{name}: expected 3 finite coordinates, got {value!r}")
    return out


def _rotation(value: ArrayLike, name: str) -> FloatArray:
    out = np.asarray(value, dtype=float)
    if out.shape != (3, 3) or not np.isfinite(out).all():
        raise ValueError(f"{name}: expected a finite 3 x 3 rotation matrix")
    return out


def _frame_about(z: FloatArray, reference: FloatArray) -> FloatArray:
    """The rotation with unit z column ``z`` closest (Frobenius norm) to ``reference``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x0 = helper - (helper @ z) * z
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(z, x0)
    # R = [x0 y0 z] Rz(φ), φ maximising tr(Refᵀ R).
    phi = math.atan2(
        reference[:, 0] @ y0 - reference[:, 1] @ x0, reference[:, 0] @ x0 + reference[:, 1] @ y0
    )
    c, s = math.cos(phi), math.sin(phi)
    return np.column_stack((c * x0 + s * y0, c * y0 - s * x0, z))


def nominal_registration(geometry: GeometryConfig) -> ActuatorRegistration:
    """The [geometry] keys as a registration: the base yawed about z, the magnet on the
    flange z axis, no tilt, the encoder's zero on flange x."""
    return ActuatorRegistration.nominal(
        math.radians(geometry.base_yaw_deg),
        geometry.base_position_m,
        geometry.magnet_offset_m,
        geometry.actuator_moment_Am2,
    )


def nominal_kinematics(geometry: GeometryConfig) -> RegisteredKinematics:
    """The hardware station's geometry from its [geometry] keys (until it is registered)."""
    return RegisteredKinematics(nominal_registration(geometry))


def registration_of(geometry: ActuatorGeometry) -> ActuatorRegistration:
    """The registration a geometry stands for (the starting point of a new registration)."""
    if isinstance(geometry, RegisteredKinematics):
        return geometry.registration
    if isinstance(geometry, ActuatorKinematics):
        return geometry.nominal_registration()
    raise TypeError(f"no registration for a {type(geometry).__name__}")


class ActuatorMapping:
    """Commands to device targets and device reports to actuator poses.

    Parameters
    ----------
    kinematics : ActuatorGeometry
        The geometry in force (nominal, or registered); :meth:`use` replaces it.
    max_motor_speed_rad_s : float
        Speed limit passed with position commands.
    """

    def __init__(self, kinematics: ActuatorGeometry, max_motor_speed_rad_s: float) -> None:
        self.kinematics = kinematics
        self.max_motor_speed_rad_s = max_motor_speed_rad_s
        self._psi0: float | None = None

    def use(self, kinematics: ActuatorGeometry) -> None:
        """Put another geometry in force (a registration); the next position command starts
        from the encoder."""
        self.kinematics = kinematics
        self._psi0 = None

    def pose(
        self, flange_position_base: FloatArray, flange_rotation_base: FloatArray, angle_rad: float
    ) -> MagnetPose:
        """The actuator's dipole from the reported flange pose and motor angle."""
        return self.kinematics.reported_pose(flange_position_base, flange_rotation_base, angle_rad)

    def arm_target(
        self,
        center_m: FloatArray,
        spin_axis: FloatArray,
        reference_rotation_base: FloatArray | None,
    ) -> ArmTarget:
        position, rotation = self.kinematics.flange_for(
            center_m, spin_axis, reference_rotation_base
        )
        return ArmTarget(
            position, rotation, np.asarray(center_m, float), np.asarray(spin_axis, float)
        )

    def served(
        self, command: ActuatorCommand, current_rotation_base: FloatArray | None
    ) -> ActuatorCommand:
        """``command`` with its shaft the way round the arm holds it now.

        A magnet turned by ψ about ω̂ is the magnet turned by −ψ about −ω̂
        (:func:`~algorithms.actuation_force.reversed_shaft`), so a command can be served with
        the shaft either way; the arm keeps the way it has instead of turning the tool over
        (the magnet, out on the shaft, would swing through the patient's space). The present
        shaft is the flange z axis taken into the world frame (the base is yawed).
        """
        if current_rotation_base is None:
            return command
        shaft = self.kinematics.shaft_world(current_rotation_base)
        if float(shaft @ np.asarray(command.spin_axis, float)) < 0.0:
            return reversed_shaft(command)
        return command

    def motor_target(
        self,
        command: ActuatorCommand,
        flange_rotation_base: FloatArray,
        encoder_rad: float,
    ) -> MotorTarget:
        """The motor command for ``command`` with the flange at ``flange_rotation_base``.

        Position targets are relative to the swing centre: the centre direction becomes a
        motor angle kept on the turn of the previous centre (not of the encoder, which swings
        about it), so the centre never jumps a turn.
        """
        if command.motor_mode == "speed":
            self._psi0 = None
            return MotorTarget("speed", float(command.motor_target), self.max_motor_speed_rad_s)
        psi0 = self.kinematics.motor_angle_for(flange_rotation_base, command.moment_center_dir)
        reference = self._psi0 if self._psi0 is not None else encoder_rad
        self._psi0 = float(nearest_turn(psi0, reference))
        return MotorTarget(
            "position",
            self._psi0 + float(command.motor_target),
            self.max_motor_speed_rad_s,
        )

    def forget_turn(self) -> None:
        """After a stop the next position command starts from the encoder again."""
        self._psi0 = None
