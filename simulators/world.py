"""The simulated world: one tube, the capsule, the arm-held actuator and the sensor array.

The world is stepped in lock-step (``step``/``advance_to``), never by a wall clock, so the same
code serves a paced demo, the daemon's simulated station and the evaluation harness. Each
physics step records the true poses; each magnetometer frame samples every sensor at its own
instant within the sweep, with the poses interpolated to that instant.
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np

from algorithms.magnetics import dipole_field
from drivers.types import MagFrame
from simulators.actuator import ActuatorKinematics, MagnetPose
from simulators.arm import SimArm
from simulators.environments import Scenario
from simulators.magnetometers import SimMagnetometerArray
from simulators.motor import SimMotor
from simulators.parameters import ArmParams, MotorParams
from simulators.physics import CapsulePhysics
from simulators.ring import RingMagnet

_HISTORY_KEEP = 16
"""Physics steps kept across a wrap of the history buffer, for the sweeps still due (64 ms
at 4 ms; a sweep needs its 8 ms)."""
_HISTORY_CAPACITY = 512
"""Rows of the history buffer; when full, the newest :data:`_HISTORY_KEEP` move to the front."""
# Columns of a history row: t, capsule centre (3), axis (3), moment direction (3), actuator
# centre (3), actuator moment (3).
_T, _POS, _AXIS, _MDIR, _ACT, _AMOM = (
    0,
    slice(1, 4),
    slice(4, 7),
    slice(7, 10),
    slice(10, 13),
    slice(13, 16),
)


class Actuation(StrEnum):
    """The three actuation methods the paper compares."""

    DMA = "dma"
    """Dragging: a static actuator pulls a smooth capsule."""
    CRMA = "crma"
    """Continuous rotation of a threaded capsule."""
    RRMA = "rrma"
    """Reciprocal rotation of a smooth capsule."""

    @property
    def threaded_capsule(self) -> bool:
        """CRMA drives a threaded capsule; DMA and RRMA a smooth one (paper §II-B)."""
        return self is Actuation.CRMA


class World:
    """The simulated world of one scenario.

    Parameters
    ----------
    scenario : Scenario
        Tube, material and parameter overrides.
    actuation : Actuation
        Chooses the capsule (threaded for CRMA).
    seed : int
        Fixes the station's calibration errors, the tissue's folds and all noise.
    arm : ArmParams, optional
        Arm parameters (servo rate 500 or 125 Hz, limits).
    motor : MotorParams, optional
        Motor parameters.
    initial_actuator : tuple of (centre (3,), spin axis (3,)), optional
        Where the actuator starts; by default straight above the capsule's start, 15 cm up.
    """

    def __init__(
        self,
        scenario: Scenario,
        actuation: Actuation,
        seed: int,
        arm: ArmParams | None = None,
        motor: MotorParams | None = None,
        initial_actuator: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.scenario = scenario
        self.actuation = actuation
        self.seed = seed
        self.dt_s = scenario.physics.physics_dt_s
        env_rng, station_rng, sensor_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
        )
        self.arm_params = arm or ArmParams()
        self.motor_params = motor or MotorParams()
        self.capsule = CapsulePhysics(
            scenario.tube, scenario.physics, actuation.threaded_capsule, env_rng
        )
        self.kinematics = ActuatorKinematics(
            scenario.physics, self.arm_params, scenario.sensors, station_rng
        )
        if initial_actuator is None:
            start = self.capsule.state().position
            initial_actuator = (start + np.array([0.0, 0.0, 0.15]), np.array([1.0, 0.0, 0.0]))
        flange_position, flange_rotation = self.kinematics.flange_for(*initial_actuator)
        self.arm = SimArm(self.arm_params, flange_position, flange_rotation)
        self.motor = SimMotor(self.motor_params)
        self.ring = RingMagnet.from_params(
            scenario.physics, dipole_beyond_m=scenario.physics.ring_dipole_beyond_mm * 1e-3
        )
        self.sensors = SimMagnetometerArray(scenario.sensors, self.ring, sensor_rng)
        self.frame_period_s = 1.0 / scenario.sensors.rate_hz
        self._next_frame_t = 0.0
        # A frame is swept once its last sample instant has a recorded step after it.
        self._frame_latency_s = (
            scenario.sensors.sweep_s + 5.0 * scenario.sensors.sample_jitter_s + self.dt_s
        )
        self._rows = np.zeros((_HISTORY_CAPACITY, 16))
        self._count = 0
        self.capsule_removed = False
        """The capsule is out of the tube (an actuator registration): the array does not see
        it and the actuator does not pull it; it waits where it was for its return."""

    # ------------------------------------------------------------------ state
    @property
    def t_s(self) -> float:
        return self.capsule.t_s

    def actuator_pose(self) -> MagnetPose:
        """The actuator's true dipole now."""
        return self.kinematics.true_pose(
            self.arm.position_base, self.arm.rotation_base, self.motor.angle_rad
        )

    def reported_actuator_pose(self) -> MagnetPose:
        """The actuator's dipole as the arm and motor report it (nominal geometry)."""
        return self.kinematics.reported_pose(
            self.arm.position_base, self.arm.rotation_base, self.motor.encoder_angle_rad()
        )

    def recent_history(self) -> np.ndarray:
        """The recorded true poses, oldest first, shape (K, 16): t, capsule centre, axis,
        moment direction, actuator centre, actuator moment (SI, world frame)."""
        return self._rows[: self._count]

    def true_capsule_position_at(self, t_s: float) -> np.ndarray:
        """The true capsule centre at an instant the recorded history covers, shape (3,), m
        (interpolated between physics steps; for scoring)."""
        rows = self._rows[: self._count]
        return np.array([np.interp(t_s, rows[:, _T], rows[:, column]) for column in (1, 2, 3)])

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """Advance the arm, the motor and the capsule by one physics step."""
        dt = self.dt_s
        t = self.t_s
        # Everything is recorded at the step's start, the instant the capsule's step acted
        # on: its pose then (pose_floats) and the actuator's then, which drives the step.
        pose = self.actuator_pose()
        if self.capsule_removed:
            self.capsule.step(dt, None, None)
        else:
            self.capsule.step(dt, pose.center_m, pose.moment_Am2)
        self._record(t, self.capsule.pose_floats, pose)
        self.arm.step(dt)
        self.motor.step(dt)

    def advance_to(self, t_s: float, frames: bool = True) -> list[MagFrame]:
        """Step until ``t_s``; return the magnetometer frames completed on the way."""
        due: list[float] = []
        while self.t_s + 0.5 * self.dt_s < t_s:
            self.step()
            if frames:
                while self.t_s >= self._next_frame_t + self._frame_latency_s:
                    due.append(self._next_frame_t)
                    self._next_frame_t += self.frame_period_s
                if self._count == _HISTORY_CAPACITY and due:
                    # The history is about to wrap: sweep what it still holds.
                    return self._measure_many(np.array(due)) + self.advance_to(t_s, frames)
            else:
                self._next_frame_t = math.ceil(self.t_s / self.frame_period_s) * self.frame_period_s
        return self._measure_many(np.array(due)) if due else []

    def _record(self, t_s: float, capsule: tuple[float, ...], pose: MagnetPose) -> None:
        if self._count == _HISTORY_CAPACITY:
            self._rows[:_HISTORY_KEEP] = self._rows[-_HISTORY_KEEP:]
            self._count = _HISTORY_KEEP
        self._rows[self._count] = (
            t_s,
            *capsule,
            *pose.center_m.tolist(),
            *pose.moment_Am2.tolist(),
        )
        self._count += 1

    def _measure(self, frame_t_s: float) -> MagFrame:
        return self._measure_many(np.array([frame_t_s]))[0]

    def _measure_many(self, frame_t_s: np.ndarray) -> list[MagFrame]:
        """Sweep the array for F frames whose sample instants the history covers."""
        frames = len(frame_t_s)
        sample_t = self.sensors.sample_times_many(frame_t_s).ravel()
        rows = self._rows[: self._count]
        # Steps are uniform, so the bracketing rows follow from the first row's time.
        last = self._count - 2
        idx = np.minimum(
            np.maximum(((sample_t - rows[0, _T]) / self.dt_s).astype(np.intp), 0), last
        )
        lo = rows[idx]
        hi = rows[idx + 1]
        w = ((sample_t - lo[:, 0]) / (hi[:, 0] - lo[:, 0]))[:, None]
        w = np.minimum(np.maximum(w, 0.0), 1.0)
        blended = lo + w * (hi - lo)
        axis = blended[:, _AXIS]
        axis /= np.sqrt(np.einsum("ij,ij->i", axis, axis))[:, None]
        moment = blended[:, _MDIR]
        # Blending two poses tilts the moment off the blended axis by up to a step's turn;
        # project it back so the ring stays diametrically magnetised.
        moment -= np.einsum("ij,ij->i", moment, axis)[:, None] * axis
        moment /= np.sqrt(np.einsum("ij,ij->i", moment, moment))[:, None]
        positions = np.tile(self.sensors.true_positions_m, (frames, 1))
        field = dipole_field(positions - blended[:, _ACT], blended[:, _AMOM])
        if not self.capsule_removed:
            field += self.ring.field_unchecked(positions - blended[:, _POS], axis, moment)
        n = self.sensors.n_sensors
        return self.sensors.read_fields(
            frame_t_s, sample_t.reshape(frames, n), field.reshape(frames, n, 3)
        )
