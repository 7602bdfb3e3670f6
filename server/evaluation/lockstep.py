"""A simulated station stepped in lock-step with its controller, for the evaluation harness.

It closes the loop the way the daemon does, without a clock: the simulated world's
magnetometer frames go to the real localizer (:class:`algorithms.localization.Tracker`) with
the arm's and motor's *reported* poses at each sensor's sample instant; at the control rate the
controller gets the newest estimate and returns an actuator command (or ``None``: hold); the
command goes to the simulated arm (``servoL`` to the flange pose) and motor. The true capsule
pose, only for scoring, is read from the world's own history of physics steps.

While the tracker has no fresh estimate no command is sent (the controller gets ``None``'s
estimate status and holds): the arm stays and the motor keeps its last angle, the safe
behaviour of a station that does not know where the capsule is; a motor turning on at a speed
(CRMA) is brought to rest, as the daemon does (``Station._hold_motor``).

A station can be copied (:func:`copy.deepcopy`) between phases, so several withdrawal
methods start from the same insertion.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation_force import ActuatorCommand
from algorithms.localization import Tracker
from algorithms.localization.report_history import ActuatorReportHistory
from algorithms.localization.types import Estimate
from server.daemon.kinematics import ActuatorMapping
from server.station_model import array_model_for
from simulators.environments import Scenario
from simulators.world import Actuation, World

FloatArray = NDArray[np.float64]

CONTROL_RATE_HZ = 20.0
"""Rate of controller steps (new arm targets and motor commands); the AP's range is 10–50 Hz
and the MPC solves every other step (its Δt is 0.1 s)."""
BACKGROUND_SWEEPS = 20
"""Frames averaged for the background capture (station with no magnets), as the tests do."""

Controller = Callable[[float, Estimate | None, FloatArray], ActuatorCommand | None]
"""(t_s, newest estimate or None, reported actuator centre (3,)) → command or None (hold)."""


class _ActuatorLink:
    """Turns actuator commands into arm and motor commands, from reported angles only, with
    the daemon's mapping (:class:`server.daemon.kinematics.ActuatorMapping`)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._mapping = ActuatorMapping(
            world.kinematics, math.radians(world.motor_params.max_speed_dps)
        )
        self._spin_rad_s = 0.0  # the speed last commanded (speed mode), rad/s

    def send(self, command: ActuatorCommand) -> None:
        world = self.world
        command = self._mapping.served(command, world.arm.rotation_base)
        target = self._mapping.arm_target(
            command.center_m, command.spin_axis, world.arm.rotation_base
        )
        world.arm.servo_l(target.position_base_m, target.rotation_base)
        motor = self._mapping.motor_target(
            command, target.rotation_base, world.motor.encoder_angle_rad()
        )
        if motor.mode == "speed":
            world.motor.command_speed(motor.value)
        else:
            world.motor.command_position(motor.value, motor.max_speed_rad_s)
        self._spin_rad_s = motor.value if motor.mode == "speed" else 0.0

    def hold(self) -> None:
        """No command: the arm stays, the motor keeps its angle (a speed becomes 0)."""
        if self._spin_rad_s != 0.0:
            self.world.motor.command_speed(0.0)
            self._spin_rad_s = 0.0


class LockStepStation:
    """World + localizer + actuator link, advanced together.

    Parameters
    ----------
    scenario : Scenario
    actuation : Actuation or {"dma", "crma", "rrma"}
        Which capsule is in the tube (threaded for CRMA).
    seed : int
        Fixes the station's errors, the tissue and all noise.
    """

    def __init__(self, scenario: Scenario, actuation: Actuation | str, seed: int) -> None:
        self.scenario = scenario
        self.actuation = Actuation(actuation)
        self.seed = seed
        self.world = World(scenario, self.actuation, seed=seed)
        self.tracker = Tracker(array_model_for(self.world, BACKGROUND_SWEEPS))
        self.tracker.hint_direction(scenario.tube.sample(0.0).tangent)
        self._link = _ActuatorLink(self.world)
        self._reports = ActuatorReportHistory(capacity=512)
        self.latest: Estimate | None = None
        self.frames = 0
        self.lost_frames = 0
        self._square_error = 0.0
        self._scored = 0
        self._t_control = self.world.t_s
        self._record()

    # ------------------------------------------------------------------------- scoring

    @property
    def t_s(self) -> float:
        return self.world.t_s

    def true_position(self) -> FloatArray:
        """The true capsule centre now, m (scoring only)."""
        return np.asarray(self.world.capsule.state().position, dtype=float)

    @property
    def position_rmse_m(self) -> float:
        """RMS of |estimate − truth| over the frames with a fresh estimate, m."""
        return math.sqrt(self._square_error / self._scored) if self._scored else math.nan

    # --------------------------------------------------------------------------- loop

    def _record(self) -> None:
        world = self.world
        reported = world.reported_actuator_pose()
        self._reports.add(world.t_s, reported.center_m, reported.moment_Am2)

    def run(
        self,
        controller: Controller,
        until: Callable[[], bool],
        time_limit_s: float,
        on_control: Callable[[float], None] | None = None,
    ) -> bool:
        """Step until ``until()`` is true (checked after every world step) or the time limit.

        Parameters
        ----------
        controller : Controller
            Called at :data:`CONTROL_RATE_HZ`.
        until : callable
            Ends the run when it returns True.
        time_limit_s : float
            Absolute simulated time at which the run stops anyway, s.
        on_control : callable, optional
            Called with the time before each controller step (an evaluation's observer, such
            as a simulated tele-operator watching the screen).

        Returns
        -------
        bool
            True if ``until`` ended the run, False at the time limit.
        """
        world = self.world
        period = 1.0 / CONTROL_RATE_HZ
        while world.t_s < time_limit_s:
            if world.t_s >= self._t_control - 1e-9:
                self._t_control += period
                if on_control is not None:
                    on_control(world.t_s)
                fresh = self.latest if self.latest is not None else None
                reported = world.reported_actuator_pose().center_m
                command = controller(world.t_s, fresh, np.asarray(reported, dtype=float))
                if command is not None:
                    self._link.send(command)
                else:
                    self._link.hold()
            new_frames = world.advance_to(world.t_s + world.dt_s)
            self._record()
            for frame in new_frames:
                centers, moments = self._reports.at(frame.sample_t_s)
                self.latest = self.tracker.update(
                    frame.t_s, frame.B_T, frame.usable, centers, moments
                )
                self.frames += 1
                if self.latest.status.has_estimate:
                    truth = world.true_capsule_position_at(float(frame.sample_t_s.mean()))
                    error = self.latest.position_m - truth
                    self._square_error += float(np.sum(np.square(error)))
                    self._scored += 1
                else:
                    self.lost_frames += 1
            if until():
                return True
        return False
