"""Actuator registration on the live station: the arm carries the magnet through a set of poses
above the array, the array measures the actuator alone, and the fit
(:func:`algorithms.calibration.register_actuator`) gives the geometry the station then uses.

Why the station needs it: the localizer corrects the reported actuator pose only within its
prior (0.2 mm, 0.1°, 0.5 %, :class:`~algorithms.localization.types.ArrayModel`). A geometry
measured with a tape (millimetres, degrees) is far outside that: every frame would fail the
tracker's "actuator correction beyond its prior" check. The [geometry] keys are the start
point; the registration measures the rest, including what the keys cannot hold (a base
rotated about more than z, a magnet off the flange axis or glued askew, the motor's zero).

The procedure, with the patient and the capsule away (the operator confirms it; on the
simulated station the capsule is taken out of the world for the duration):

1. the poses of :func:`~algorithms.calibration.propose_calibration_poses` from the geometry in
   force, each checked by the safety supervisor (patient plane, arm envelope) before any
   motion;
2. for each pose: the arm streams to it through the station's shaped setpoints (the same speed,
   acceleration and shaft-turn limits as an examination), the motor turns to its angle, the
   station waits until both report arrival and then :data:`SETTLE_S`, and records
   ``frames_per_pose`` frames with the arm's and the motor's reported pose, which must not
   move meanwhile;
3. the actuator is brought back to where it started and stopped;
4. the fit runs off the event loop; it is put in force and stored only if it passes
   :func:`rejection_reason`.

An e-stop, a fault, an abort or the daemon's shutdown ends the procedure at once (while the
fit runs too: its result is then dropped): nothing measured is applied. A device that does not
arrive or hold still is a fault (the devices stopped, the reason latched).
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation import nearest_turn
from algorithms.calibration import (
    ActuatorRegistration,
    CalibrationPoses,
    RegistrationResult,
    propose_calibration_poses,
    register_actuator,
    rotation_angle_between,
)
from algorithms.localization import ArrayModel
from server.daemon.kinematics import ArmTarget, MotorTarget, registration_of

if TYPE_CHECKING:
    from server.daemon.station import Station

FloatArray = NDArray[np.float64]

DEFAULT_HEIGHTS_M = (0.18, 0.24, 0.30)
"""Magnet-centre heights of the pose layers (why: :func:`propose_calibration_poses`)."""
ARRIVAL_DISTANCE_M = 0.5e-3
"""The reported magnet centre within this of the pose's [A]."""
ARRIVAL_ANGLE_RAD = math.radians(0.2)
"""The reported spin axis and motor angle within this of the pose's [A]."""
SETTLE_S = 0.5
"""Wait after arrival before measuring: the arm's residual sway dies out [A]."""
POSE_TIMEOUT_S = 30.0
"""Longest wait for one pose (a 0.3 m move at 0.05 m/s takes 6 s) [A]."""
HELD_DISTANCE_M = 0.05e-3
HELD_ANGLE_RAD = math.radians(0.02)
"""The arm's and the motor's reported pose may move at most this much while a pose is
measured (they are held still: more is a loose joint or a servo still settling) [A]."""
POLL_S = 0.02
"""Station time between looks at the devices' reports."""

MAX_RESIDUAL_T = 10e-6
"""A fit whose RMS field residual exceeds this is refused: a magnet or steel near the array,
the capsule left in, or a wrong start geometry. The simulated station's residual floor, from the
sensors' own gain, alignment and placement errors, is ~2.4 µT (``capnav calibrate
registration``) [A]."""
MAX_CONDITION = 1e4
"""Above this some combination of the parameters is not determined by the poses."""
MAX_SHIFT_M = 0.05
MAX_TURN_RAD = math.radians(10.0)
MAX_MOMENT_CHANGE = 0.20
"""How far a fit may move the geometry from the configured one (base translation and
magnet offset, base rotation and tilt, |m|): an installer's tape measure and eye, and a magnet's
data sheet, are good to well within these; a fit beyond them has found something else (steel
bending the field, a local minimum) [A]."""


class RegistrationAbortedError(Exception):
    """The procedure was stopped (the message says by what); nothing is applied."""


class RegistrationMotionError(RuntimeError):
    """The arm or the motor did not do what the procedure asked (an obstruction, a device
    that does not follow): a fault of the station."""


@dataclass
class RegistrationProgress:
    """What the procedure is doing, for the status and the page."""

    state: str = "none"
    """none, running, applied, rejected, failed or aborted."""
    pose: int = 0
    poses: int = 0
    phase: str = ""
    """moving, measuring, returning or fitting while running."""
    message: str = ""
    figures: dict[str, Any] | None = None
    """The fit's figures (:meth:`RegistrationResult.as_dict`) once there is one."""

    def as_dict(self, figures: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "state": self.state,
            "pose": self.pose,
            "poses": self.poses,
            "phase": self.phase,
            "message": self.message,
        }
        if figures:
            out["figures"] = self.figures
        return out


@dataclass(frozen=True)
class PlannedPose:
    """One pose of the plan: where the magnet goes and the motor angle to hold."""

    center_m: FloatArray
    spin_axis: FloatArray
    motor_angle_rad: float
    target: ArmTarget


@dataclass(frozen=True)
class MeasuredPose:
    flange_position_base_m: FloatArray
    flange_rotation_base: FloatArray
    motor_angle_rad: float
    frames_T: FloatArray
    """shape (F, S, 3), raw readings."""
    usable: NDArray[np.bool_]
    """shape (F, S)."""


def plan(station: Station, heights_m: tuple[float, ...]) -> list[PlannedPose]:
    """The poses, from the geometry in force, each allowed by the safety supervisor.

    Raises
    ------
    ValueError
        If a pose is not allowed (naming it and why) or too few poses are reachable.
    """
    nominal = registration_of(station.mapping.kinematics)
    poses: CalibrationPoses = propose_calibration_poses(
        nominal,
        heights_m=heights_m,
        reach_m=station.limits.arm_reach_m,
        min_reach_m=station.limits.arm_min_reach_m,
    )
    planned = []
    for i in range(len(poses)):
        center = poses.magnet_centers_m[i]
        axis = poses.shaft_directions[i]
        target = station.mapping.arm_target(center, axis, poses.flange_rotations_base[i])
        reason = station.supervisor.check_target(target.center_m, target.position_base_m, None)
        if reason is not None:
            raise ValueError(f"registration pose {i + 1} of {len(poses)}: {reason}")
        planned.append(PlannedPose(center, axis, float(poses.motor_angles_rad[i]), target))
    return planned


def return_pose(station: Station) -> PlannedPose | None:
    """Where the procedure brings the actuator back to: where it is now (None before the
    devices have reported).

    Raises
    ------
    RegistrationAbortedError
        If the safety supervisor does not allow that pose (the arm was moved by hand?).
    """
    pose = station.actuator_pose_now()
    arm, motor = station.arm_state, station.motor_state
    if pose is None or arm is None or motor is None:
        return None
    target = station.mapping.arm_target(pose.center_m, pose.spin_axis, arm.tcp_rotation_base)
    reason = station.supervisor.check_target(target.center_m, target.position_base_m, None)
    if reason is not None:
        raise RegistrationAbortedError(f"the pose to return to is not allowed: {reason}")
    return PlannedPose(pose.center_m, pose.spin_axis, motor.angle_rad, target)


def rejection_reason(
    result: RegistrationResult, model: ArrayModel, start: ActuatorRegistration
) -> str | None:
    """Why a fit is not fit to be used, or None: the limits above (its change from ``start``,
    the configured geometry, included: measured from the configuration, not from an earlier
    registration, so that registrations cannot walk away from it one after the other), and
    standard errors of the base translation and rotation within the localizer's prior on the
    actuator pose (``model.actuator_position_sigma_m``, ``actuator_rotation_sigma_rad``).

    The standard errors bound the fit's noise, not its systematic error (the sensors' own
    calibration residual): in simulation the registered magnet centre is 0.2–0.5 mm from the
    truth, one to two of the prior's σ, which the tracker's actuator correction then absorbs.
    """
    max_translation = model.actuator_position_sigma_m
    max_rotation = model.actuator_rotation_sigma_rad
    if not result.converged:
        return "the fit did not converge"
    if not result.residual_T <= MAX_RESIDUAL_T:
        return (
            f"residual {result.residual_T * 1e6:.1f} µT RMS exceeds "
            f"{MAX_RESIDUAL_T * 1e6:.0f} µT (a magnet or steel near the array, or the capsule "
            "left in?)"
        )
    if not result.condition_number <= MAX_CONDITION:
        return f"condition number {result.condition_number:.3g}: the poses do not determine it"
    translation = float(result.base_translation_se_m.max())
    if not translation <= max_translation:
        return (
            f"base translation known to {translation * 1e3:.2f} mm only "
            f"(limit {max_translation * 1e3:.2f} mm)"
        )
    rotation = float(result.base_rotation_se_rad.max())
    if not rotation <= max_rotation:
        return (
            f"base rotation known to {math.degrees(rotation):.3f}° only "
            f"(limit {math.degrees(max_rotation):.3f}°)"
        )
    fitted = result.registration
    shift = max(
        float(np.linalg.norm(fitted.base_translation_m - start.base_translation_m)),
        float(np.linalg.norm(fitted.magnet_offset_m - start.magnet_offset_m)),
    )
    turn = max(
        rotation_angle_between(fitted.base_rotation, start.base_rotation),
        rotation_angle_between(fitted.tilt_rotation, start.tilt_rotation),
    )
    change = abs(fitted.moment_Am2 / start.moment_Am2 - 1.0)
    if shift > MAX_SHIFT_M or turn > MAX_TURN_RAD or change > MAX_MOMENT_CHANGE:
        return (
            f"the fit moves the geometry {shift * 1e3:.1f} mm, {math.degrees(turn):.2f}° and "
            f"|m| by {change * 100:.1f} % from the configured one (limits "
            f"{MAX_SHIFT_M * 1e3:.0f} mm, {math.degrees(MAX_TURN_RAD):.0f}°, "
            f"{MAX_MOMENT_CHANGE * 100:.0f} %): check the [geometry] keys and the area around the "
            "array"
        )
    return None


class Registration:
    """One run of the procedure on ``station`` (the module docstring)."""

    def __init__(
        self,
        station: Station,
        poses: list[PlannedPose],
        frames_per_pose: int,
        progress: RegistrationProgress,
    ) -> None:
        self.station = station
        self.poses = poses
        self.frames_per_pose = frames_per_pose
        self.progress = progress
        self._epoch = station.command_epoch
        self.start = registration_of(station.mapping.kinematics)
        """The geometry the registration starts from (the one in force)."""

    async def run(self) -> RegistrationResult:
        """Measure every pose, return, fit.

        Raises
        ------
        RegistrationAbortedError
            When stopped (also while fitting: a stop then means the result is not wanted).
        RegistrationMotionError
            When a device does not arrive, does not hold still, or no frames come.
        """
        station = self.station
        back = return_pose(station)  # checked again: the arm may have been moved meanwhile
        measured = []
        for i, pose in enumerate(self.poses):
            self.progress.pose = i + 1
            measured.append(await self._measure(pose))
        self.progress.phase = "returning"
        if back is not None:
            await self._go(back)
        station.halt_commands()
        self._epoch = station.command_epoch
        self.progress.phase = "fitting"
        result = await asyncio.to_thread(self._fit, measured)
        self._check()
        return result

    # ------------------------------------------------------------------ motion
    def _check(self) -> None:
        station = self.station
        latch = station.workflow.latch
        if latch is not None:
            raise RegistrationAbortedError(f"{latch.kind}: {latch.reason}")
        if station.shutting_down:
            raise RegistrationAbortedError("the daemon is shutting down")
        if station.command_epoch != self._epoch:
            raise RegistrationAbortedError("motion was stopped")

    async def _go(self, pose: PlannedPose) -> None:
        """Stream to ``pose`` and wait until the arm and the motor report it, then settle."""
        station = self.station
        self._check()
        motor = station.motor_state
        encoder = motor.angle_rad if motor is not None else 0.0
        angle = float(nearest_turn(pose.motor_angle_rad, encoder))
        station.arm_goal = pose.target
        station.motor_pending = MotorTarget(
            "position", angle, station.mapping.max_motor_speed_rad_s
        )
        station.stopped = False
        deadline = station.clock.now() + POSE_TIMEOUT_S
        while not self._arrived(pose, angle):
            self._check()
            if station.clock.now() > deadline:
                raise RegistrationMotionError(
                    f"pose {self.progress.pose}: the actuator did not arrive within "
                    f"{POSE_TIMEOUT_S:.0f} s"
                )
            await station.clock.sleep_until(station.clock.now() + POLL_S)
        await station.clock.sleep_until(station.clock.now() + SETTLE_S)
        self._check()

    def _arrived(self, pose: PlannedPose, angle: float) -> bool:
        present = self.station.actuator_pose_now()
        motor = self.station.motor_state
        if present is None or motor is None:
            return False
        return (
            float(np.linalg.norm(present.center_m - pose.center_m)) <= ARRIVAL_DISTANCE_M
            and _angle_between(present.spin_axis, pose.spin_axis) <= ARRIVAL_ANGLE_RAD
            and abs(motor.angle_rad - angle) <= ARRIVAL_ANGLE_RAD
        )

    async def _measure(self, pose: PlannedPose) -> MeasuredPose:
        station = self.station
        self.progress.phase = "moving"
        await self._go(pose)
        self.progress.phase = "measuring"
        before = station.arm_state, station.motor_state
        try:
            frames = await station.capture_frames(self.frames_per_pose)
        except TimeoutError as error:
            raise RegistrationMotionError(
                f"pose {self.progress.pose}: no frames from the array"
            ) from error
        self._check()
        after = station.arm_state, station.motor_state
        arm0, motor0 = before
        arm1, motor1 = after
        assert arm0 is not None and arm1 is not None and motor0 is not None
        assert motor1 is not None
        moved = float(np.linalg.norm(arm1.tcp_position_base_m - arm0.tcp_position_base_m))
        turned = rotation_angle_between(arm1.tcp_rotation_base, arm0.tcp_rotation_base)
        if (
            moved > HELD_DISTANCE_M
            or turned > HELD_ANGLE_RAD
            or abs(motor1.angle_rad - motor0.angle_rad) > HELD_ANGLE_RAD
        ):
            raise RegistrationMotionError(
                f"pose {self.progress.pose}: the actuator moved while it was measured "
                f"({moved * 1e3:.3f} mm, {math.degrees(turned):.3f}°, motor "
                f"{math.degrees(abs(motor1.angle_rad - motor0.angle_rad)):.3f}°)"
            )
        return MeasuredPose(
            flange_position_base_m=arm1.tcp_position_base_m,
            flange_rotation_base=arm1.tcp_rotation_base,
            motor_angle_rad=motor1.angle_rad,
            frames_T=np.stack([f.B_T for f in frames]),
            usable=np.stack([f.usable for f in frames]),
        )

    # ------------------------------------------------------------------ fit
    def _fit(self, measured: list[MeasuredPose]) -> RegistrationResult:
        model = self.station.model
        if model is None:
            raise RuntimeError("no background: calibrate first")
        return register_actuator(
            np.stack([m.flange_position_base_m for m in measured]),
            np.stack([m.flange_rotation_base for m in measured]),
            np.array([m.motor_angle_rad for m in measured]),
            np.stack([m.frames_T for m in measured]),
            np.stack([m.usable for m in measured]),
            model.sensor_positions_m,
            model.noise_T,
            self.start,
            background_T=model.background_T,
        )


def _angle_between(a: FloatArray, b: FloatArray) -> float:
    cosine = float(a @ b) / (float(np.linalg.norm(a)) * float(np.linalg.norm(b)))
    return math.acos(max(-1.0, min(1.0, cosine)))
