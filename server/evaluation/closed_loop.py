"""One closed-loop insertion: simulated sensors → localization → automatic propulsion →
simulated arm and motor → physics, stepped in lock-step.

The controller sees only what a real station would: the magnetometer frames, the arm's and
motor's *reported* poses, and the tube's start tangent (the operator knows which way the lumen
runs at the entry, so it signs the heading estimator and seeds the AP's forward axis). The true
capsule pose is read only to score the run (reached the end, path covered) and to end it the
way :func:`simulators.oracle.run_oracle` does (reached, stalled, or out of time).

While the tracker has no fresh estimate (before the first fit, or while it is lost) no new
command is sent: the arm holds its pose and the motor its last set-point — the safe behaviour
of a station that does not know where the capsule is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from algorithms.actuation import nearest_turn
from algorithms.actuation_force import ActuationStrategy, ActuatorCommand, StrategyKind
from algorithms.localization import Tracker
from algorithms.localization.report_history import ActuatorReportHistory
from algorithms.propulsion import AutomaticPropulsion, PropulsionSettings
from server.station_model import array_model_for
from simulators.environments import Scenario
from simulators.oracle import InsertionReferee, time_limit_for
from simulators.world import Actuation, World

CONTROL_RATE_HZ = 20.0
"""Rate of AP steps (new arm targets and motor commands); within the AP's 10–50 Hz range."""
BACKGROUND_SWEEPS = 20
"""Frames averaged for the background capture (station with no magnets), as the tests do."""
_STRATEGY_KIND: dict[Actuation, StrategyKind] = {
    Actuation.DMA: "DMA",
    Actuation.CRMA: "CRMA",
    Actuation.RRMA: "RRMA",
}


@dataclass(frozen=True)
class InsertionResult:
    """What one closed-loop insertion did (truth-based scores)."""

    scenario: str
    actuation: str
    seed: int
    reached_end: bool
    stalled: bool
    time_s: float
    """Simulated time at the end of the run, s."""
    distance_m: float
    """Path length covered along the tube, m."""
    length_m: float
    frames: int
    """Magnetometer frames given to the tracker."""
    lost_frames: int
    """Frames without a fresh estimate (no command was sent from them)."""
    position_rmse_m: float
    """RMS distance between the estimate and the true capsule centre over the frames with an
    estimate, m (the truth at the frame's mean sample instant)."""

    @property
    def speed_mm_s(self) -> float:
        """Average speed: path length covered over the time taken (the paper's definition)."""
        return 1e3 * self.distance_m / self.time_s if self.time_s > 0 else 0.0


class _Actuator:
    """Turns AP commands into arm and motor commands, from reported angles only."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._psi0: float | None = None

    def send(self, command: ActuatorCommand) -> None:
        world = self.world
        flange_position, flange_rotation = world.kinematics.flange_for(
            command.center_m, command.spin_axis, world.arm.rotation_base
        )
        world.arm.servo_l(flange_position, flange_rotation)
        max_speed = math.radians(world.motor_params.max_speed_dps)
        if command.motor_mode == "speed":
            world.motor.command_speed(command.motor_target)
            self._psi0 = None
            return
        # The AP's position target is relative to the swing centre (psi0 = 0 in the strategy):
        # turn the centre direction into a motor angle, kept on the turn of the previous
        # centre (not of the encoder, which swings ±A about it) so the centre never jumps.
        psi0 = world.kinematics.motor_angle_for(flange_rotation, command.moment_center_dir)
        reference = self._psi0 if self._psi0 is not None else world.motor.encoder_angle_rad()
        self._psi0 = nearest_turn(psi0, reference)
        world.motor.command_position(self._psi0 + command.motor_target, max_speed)


def run_insertion(
    scenario: Scenario,
    actuation: Actuation | str,
    seed: int,
    time_limit_s: float | None = None,
) -> InsertionResult:
    """Run one closed-loop AP insertion until the end, a stall or the time limit.

    Parameters
    ----------
    scenario : Scenario
        Tube, material and station parameters.
    actuation : Actuation or {"dma", "crma", "rrma"}
        The method; the AP uses it as its strategy, with every other AP setting at its default.
    seed : int
        Fixes the station's errors, the tissue and all noise.
    time_limit_s : float, optional
        Simulated seconds; defaults to :func:`simulators.oracle.time_limit_for` the length.

    Returns
    -------
    InsertionResult
    """
    method = Actuation(actuation)
    if time_limit_s is not None and not time_limit_s > 0.0:
        raise ValueError(f"time_limit_s: expected a positive number, got {time_limit_s}")
    world = World(scenario, method, seed=seed)
    tube = scenario.tube
    limit = time_limit_s if time_limit_s is not None else time_limit_for(tube.length_m)
    start_tangent = tube.sample(0.0).tangent

    tracker = Tracker(array_model_for(world, BACKGROUND_SWEEPS))
    tracker.hint_direction(start_tangent)
    propulsion = AutomaticPropulsion(
        start_tangent,
        settings=PropulsionSettings(strategy=ActuationStrategy(kind=_STRATEGY_KIND[method])),
    )
    actuator = _Actuator(world)
    reports = ActuatorReportHistory(capacity=512)
    truth = ActuatorReportHistory(capacity=512)  # the true capsule centre, for scoring only

    def record() -> None:
        reported = world.reported_actuator_pose()
        reports.add(world.t_s, reported.center_m, reported.moment_Am2)
        state = world.capsule.state()
        truth.add(world.t_s, state.position, state.moment_dir)

    record()
    period = 1.0 / CONTROL_RATE_HZ
    t_control = world.t_s
    latest = None
    frames = lost = 0
    square_error = 0.0
    scored = 0
    s_start = world.capsule.s_m
    referee = InsertionReferee(tube.length_m, s_start, world.t_s)
    while world.t_s < limit:
        if world.t_s >= t_control - 1e-9:
            t_control += period
            if latest is not None and latest.status.has_estimate:
                step = propulsion.step(
                    world.t_s,
                    latest.position_m,
                    latest.moment_dir,
                    latest.heading,
                    latest.velocity_m_s,
                )
                actuator.send(step.command)
        new_frames = world.advance_to(world.t_s + world.dt_s)
        record()
        for frame in new_frames:
            centers, moments = reports.at(frame.sample_t_s)
            latest = tracker.update(frame.t_s, frame.B_T, frame.usable, centers, moments)
            frames += 1
            if latest.status.has_estimate:
                true_position, _ = truth.at(np.array([frame.sample_t_s.mean()]))
                square_error += float(np.sum(np.square(latest.position_m - true_position[0])))
                scored += 1
            else:
                lost += 1
        if referee.over(world.capsule.s_m, world.t_s):
            break
    return InsertionResult(
        scenario=scenario.name,
        actuation=method.value,
        seed=seed,
        reached_end=referee.reached,
        stalled=referee.stalled,
        time_s=world.t_s,
        distance_m=world.capsule.s_m - s_start,
        length_m=tube.length_m,
        frames=frames,
        lost_frames=lost,
        position_rmse_m=math.sqrt(square_error / scored) if scored else math.nan,
    )
