"""The one place where actuator commands meet the arm and the motor, both ways.

Forward: the arm's reported flange pose and the motor's reported angle give the actuator's
dipole in the array frame (what the localizer needs, per sensor instant). Inverse: a
Navigator :class:`~algorithms.actuation_force.ActuatorCommand` (magnet centre, shaft axis,
motor target) gives a flange pose for ``servo_l`` and a motor command. Both use the nominal
(calibrated) geometry, never a simulator's truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation import nearest_turn
from algorithms.actuation_force import ActuatorCommand, reversed_shaft
from server.config import GeometryConfig
from simulators.actuator import ActuatorKinematics, MagnetPose
from simulators.parameters import ArmParams, PhysicsParams, SensorParams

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


def nominal_kinematics(geometry: GeometryConfig) -> ActuatorKinematics:
    """Nominal geometry for the hardware station: every error spread is zero, so the "true"
    and "reported" poses of :class:`ActuatorKinematics` coincide."""
    # |m| = Br·V/µ0 with Br 1.3 T: V = |m|·µ0/Br; the sphere's diameter follows.
    volume = geometry.actuator_moment_Am2 * 4e-7 * math.pi / 1.3
    diameter_mm = 2e3 * (3.0 * volume / (4.0 * math.pi)) ** (1.0 / 3.0)
    physics = PhysicsParams(
        magnet_offset_mm=geometry.magnet_offset_m * 1e3, actuator_diameter_mm=diameter_mm
    )
    arm = ArmParams(base_position_m=geometry.base_position_m, base_yaw_deg=geometry.base_yaw_deg)
    sensors = SensorParams(
        arm_position_error_mm=0.0, arm_rotation_error_deg=0.0, actuator_moment_error_pct=0.0
    )
    return ActuatorKinematics(physics, arm, sensors, np.random.default_rng(0))


class ActuatorMapping:
    """Commands to device targets and device reports to actuator poses.

    Parameters
    ----------
    kinematics : ActuatorKinematics
        Only its nominal methods are used (``reported_pose``, ``flange_for``,
        ``motor_angle_for``).
    max_motor_speed_rad_s : float
        Speed limit passed with position commands.
    """

    def __init__(self, kinematics: ActuatorKinematics, max_motor_speed_rad_s: float) -> None:
        self.kinematics = kinematics
        self.max_motor_speed_rad_s = max_motor_speed_rad_s
        self._psi0: float | None = None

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
