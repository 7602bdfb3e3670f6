"""The simulated world: one tube, the capsule, the arm-held actuator and the sensor array.

The world is stepped in lock-step (``step``/``advance_to``), never by a wall clock, so the same
code serves a paced demo, the daemon's simulated station and the evaluation harness. Each
physics step records the true poses; each magnetometer frame samples every sensor at its own
instant within the sweep, with the poses interpolated to that instant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from drivers.types import MagFrame
from simulators.actuator import ActuatorKinematics, MagnetPose
from simulators.arm import SimArm
from simulators.environments import Scenario
from simulators.magnetometers import SimMagnetometerArray
from simulators.motor import SimMotor
from simulators.parameters import ArmParams, MotorParams
from simulators.physics import CapsulePhysics, CapsuleState
from simulators.ring import RingMagnet

_HISTORY_STEPS = 32
"""Physics steps kept for interpolating sensor sample instants (64 ms at 2 ms)."""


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


@dataclass(frozen=True)
class TrueSnapshot:
    """True poses at one physics step (world frame)."""

    t_s: float
    capsule: CapsuleState
    actuator: MagnetPose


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
        self.ring = RingMagnet.from_params(scenario.physics)
        self.sensors = SimMagnetometerArray(scenario.sensors, self.ring, sensor_rng)
        self.frame_period_s = 1.0 / scenario.sensors.rate_hz
        self._next_frame_t = 0.0
        self._frame_latency_s = scenario.sensors.sweep_s + 5.0 * scenario.sensors.sample_jitter_s
        self._history: list[TrueSnapshot] = []
        self._record()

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

    @property
    def history(self) -> list[TrueSnapshot]:
        """The most recent true snapshots, oldest first."""
        return self._history

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """Advance the arm, the motor and the capsule by one physics step."""
        dt = self.dt_s
        self.arm.step(dt)
        self.motor.step(dt)
        pose = self.actuator_pose()
        self.capsule.step(dt, pose.center_m, pose.moment_Am2)
        self._record(pose)

    def advance_to(self, t_s: float, frames: bool = True) -> list[MagFrame]:
        """Step until ``t_s``; return the magnetometer frames completed on the way."""
        completed: list[MagFrame] = []
        while self.t_s + 0.5 * self.dt_s < t_s:
            self.step()
            if frames:
                while self.t_s >= self._next_frame_t + self._frame_latency_s:
                    completed.append(self._measure(self._next_frame_t))
                    self._next_frame_t += self.frame_period_s
            else:
                self._next_frame_t = math.ceil(self.t_s / self.frame_period_s) * self.frame_period_s
        return completed

    def _record(self, pose: MagnetPose | None = None) -> None:
        snapshot = TrueSnapshot(self.t_s, self.capsule.state(), pose or self.actuator_pose())
        self._history.append(snapshot)
        if len(self._history) > _HISTORY_STEPS:
            del self._history[0]

    def _measure(self, frame_t_s: float) -> MagFrame:
        sample_t = self.sensors.sample_times(frame_t_s)
        times = np.array([h.t_s for h in self._history])
        # Each sensor's instant between two recorded steps: linear blend of the poses.
        idx = np.clip(np.searchsorted(times, sample_t) - 1, 0, len(times) - 2)
        span = times[idx + 1] - times[idx]
        w = np.clip((sample_t - times[idx]) / np.where(span > 0, span, 1.0), 0.0, 1.0)[:, None]

        def blend(values: np.ndarray) -> np.ndarray:
            return (1.0 - w) * values[idx] + w * values[idx + 1]

        def blend_unit(values: np.ndarray) -> np.ndarray:
            v = blend(values)
            return v / np.linalg.norm(v, axis=1, keepdims=True)

        caps = [h.capsule for h in self._history]
        acts = [h.actuator for h in self._history]
        return self.sensors.measure(
            frame_t_s,
            sample_t,
            capsule_center=blend(np.array([c.position for c in caps])),
            capsule_axis=blend_unit(np.array([c.axis for c in caps])),
            capsule_moment_dir=blend_unit(np.array([c.moment_dir for c in caps])),
            actuator_center=blend(np.array([a.center_m for a in acts])),
            actuator_moment=blend(np.array([a.moment_Am2 for a in acts])),
        )
