"""The safety supervisor: every actuator target passes here, and the watchdogs judge the station.

Two jobs, kept apart:

- :meth:`SafetySupervisor.check_target` judges one commanded actuator placement against the
  workspace (patient plane, capsule distance, the arm's reach shell) and the force limit; a
  violation makes the control loop hold (send nothing) and says why.
- :meth:`SafetySupervisor.watch` judges the station from what the loops last saw: frame age,
  localization quality, the arm's and motor's connection and protective stop, loop overruns.
  Its verdict is ``ok``, ``hold`` (stop commanding, keep the pose) or ``stop`` (a safe stop:
  motor stop, arm stop, latched fault).

:class:`SetpointShaper` limits the speed and acceleration of the setpoint streamed to the arm.
The force limit uses the largest force two dipoles can exert at distance d,
``F_max = 3·µ0·|m_a|·|m_c| / (2π·d⁴)`` (both moments along the line between them): a bound that
holds whatever the orientations, so it needs no model of the swing.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from server.config import SafetyConfig

FloatArray = NDArray[np.float64]
MU0 = 4e-7 * math.pi
_HOLD_AFTER_S = 0.3
"""Without a usable estimate this long while moving, the status says the station holds (the
Navigator already sends nothing without a fresh estimate)."""


def max_dipole_force_N(distance_m: float, m_a_Am2: float, m_c_Am2: float) -> float:
    """The largest force between two point dipoles ``distance_m`` apart, N."""
    return 3.0 * MU0 * m_a_Am2 * m_c_Am2 / (2.0 * math.pi * distance_m**4)


@dataclass(frozen=True)
class Verdict:
    level: Literal["ok", "hold", "stop"]
    reason: str = ""


OK = Verdict("ok")


@dataclass
class WatchInputs:
    """What the loops last saw (clock seconds); the station fills it in.

    Every time here is stamped on the event loop, with the station's clock, when the data
    are taken in (not a device's or a thread's own time stamp): that is what lets the
    watchdogs leave the event loop's stalls out of the ages (:class:`StallLedger`).
    """

    last_frame_t_s: float | None = None
    sensor_error: str | None = None
    last_good_estimate_t_s: float | None = None
    moving_since_t_s: float | None = None
    """When the current motion phase began (the localization-loss clock starts there)."""
    arm_state_t_s: float | None = None
    arm_error: str | None = None
    arm_protective_stop: bool = False
    motor_state_t_s: float | None = None
    motor_error: str | None = None
    motor_errors: tuple[str, ...] = ()
    control_consecutive_missed: int = 0
    extra: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Limits:
    """The resolved limits of one station (config plus the station's own numbers)."""

    patient_plane_z_m: float
    arm_reach_m: float
    arm_min_reach_m: float
    actuator_moment_Am2: float
    capsule_moment_Am2: float

    def __post_init__(self) -> None:
        # The config checks each number; only here do its reach meet the arm's own.
        if not 0.0 <= self.arm_min_reach_m < self.arm_reach_m:
            raise ValueError(
                f"safety: the arm's reach {self.arm_min_reach_m}-{self.arm_reach_m} m is "
                "empty (arm_min_reach_m must be below arm_reach_m)"
            )


class StallLedger:
    """When the event loop was away: the gaps between watchdog ticks beyond their period.

    The watchdog runs every ``period_s``. A gap much longer than that means the event loop
    ran nothing for the excess (a pause of the whole machine, or of this process), and in
    particular not the loops that read the sensors and the devices and stamp their data
    (:class:`WatchInputs`). A device's silence over that time says nothing about the device,
    so the watchdogs judge ages in the time the loop ran: age − :meth:`away_s`, with the
    discount capped by the supervisor. A device that is really gone is still found.

    The gap is measured between the watchdog's own observations, not against its schedule:
    a pause that lands while a tick runs makes the loop skip the ticks it missed, so the next
    tick is on time by the schedule yet comes a pause after the last observation.

    Parameters
    ----------
    period_s : float
        The watchdog's period, s.
    threshold_s : float
        A gap beyond the period shorter than this is the loops' ordinary jitter.
    keep_s : float
        How long a stall is remembered (longer than any age the watchdogs judge).
    """

    def __init__(self, period_s: float, threshold_s: float, keep_s: float) -> None:
        self.period_s = period_s
        self.threshold_s = threshold_s
        self.keep_s = keep_s
        self._intervals: deque[tuple[float, float]] = deque()
        self._last_s: float | None = None
        self.count = 0
        """Stalls seen."""
        self.longest_s = 0.0
        """The longest stall seen, s."""

    def note(self, now_s: float) -> float:
        """Record a watchdog observation at ``now_s``; returns how much longer than the
        period the gap since the last one was, s (0 for the first)."""
        excess = 0.0 if self._last_s is None else now_s - self._last_s - self.period_s
        self._last_s = now_s
        if excess > self.threshold_s:
            # Where in the gap the loop was away is unknown. At its end is the generous
            # choice for a time stamped inside the gap; the supervisor's cap bounds it.
            self._intervals.append((now_s - excess, now_s))
            self.count += 1
            self.longest_s = max(self.longest_s, excess)
        while self._intervals and self._intervals[0][1] < now_s - self.keep_s:
            self._intervals.popleft()
        return excess

    def resync(self, now_s: float) -> None:
        """The watchdog's own awaited work (a safe stop) ended at ``now_s``: the next gap
        counts from here (the other loops ran meanwhile; that was no stall)."""
        self._last_s = now_s

    def away_s(self, since_s: float, now_s: float) -> float:
        """How much of (``since_s``, ``now_s``) the loop was away, s."""
        return sum(
            max(0.0, min(end, now_s) - max(start, since_s)) for start, end in self._intervals
        )


class SafetySupervisor:
    """Workspace, force and watchdog rules of one station."""

    def __init__(
        self,
        config: SafetyConfig,
        limits: Limits,
        start_t_s: float,
        watch_period_s: float | None = None,
        clock_pace: float = 1.0,
    ) -> None:
        self.config = config
        self.clock_pace = clock_pace
        """Simulated seconds per real second (a simulated station's paced clock; 1 else)."""
        self.limits = limits
        self.start_t_s = start_t_s
        self.rejected = 0
        self.last_rejection: str | None = None
        self.stalls: StallLedger | None = None
        """Given the watchdog's period, the stalls of the event loop (:meth:`note_tick`;
        else None: no stall accounting, for callers that do not watch periodically)."""
        self._stalled_s = 0.0
        if watch_period_s is not None:
            self.stalls = StallLedger(
                watch_period_s,
                config.host_stall_s,
                keep_s=10.0
                * max(config.frame_age_s, config.device_stale_s, config.localization_loss_s),
            )

    # ------------------------------------------------------------------ targets
    def check_target(
        self,
        center_m: FloatArray,
        flange_position_base_m: FloatArray,
        capsule_m: FloatArray | None,
    ) -> str | None:
        """Why this placement is not allowed, or None."""
        cfg, lim = self.config, self.limits
        reason = None
        if not np.all(np.isfinite(center_m)):
            reason = "actuator target is not finite"
        else:
            floor = lim.patient_plane_z_m + cfg.actuator_radius_m + cfg.min_patient_clearance_m
            reach = float(np.linalg.norm(flange_position_base_m))
            if center_m[2] < floor:
                reason = (
                    f"actuator centre z {center_m[2] * 1e3:.1f} mm is below the patient-plane "
                    f"limit {floor * 1e3:.1f} mm"
                )
            elif not lim.arm_min_reach_m <= reach <= lim.arm_reach_m:
                reason = (
                    f"flange at {reach * 1e3:.0f} mm from the arm base, outside the envelope "
                    f"{lim.arm_min_reach_m * 1e3:.0f}-{lim.arm_reach_m * 1e3:.0f} mm"
                )
            elif capsule_m is not None and np.all(np.isfinite(capsule_m)):
                distance = float(np.linalg.norm(center_m - capsule_m))
                force = max_dipole_force_N(
                    max(distance, 1e-3), lim.actuator_moment_Am2, lim.capsule_moment_Am2
                )
                if distance < cfg.min_capsule_distance_m:
                    reason = (
                        f"actuator {distance * 1e3:.1f} mm from the capsule, closer than "
                        f"{cfg.min_capsule_distance_m * 1e3:.0f} mm"
                    )
                elif force > cfg.max_force_N:
                    reason = (
                        f"possible force on the capsule {force:.2f} N exceeds {cfg.max_force_N} N"
                    )
        if reason is not None:
            self.rejected += 1
            self.last_rejection = reason
        return reason

    # ------------------------------------------------------------------ watchdogs
    def note_tick(self, now_s: float) -> None:
        """The watchdog's tick at ``now_s``: every tick, a latched one too (the stall
        accounting measures the gaps between ticks)."""
        if self.stalls is not None:
            self._stalled_s = self.stalls.note(now_s)

    def note_own_work(self, now_s: float) -> None:
        """The tick's own awaited work (a safe stop) ended at ``now_s``: not a stall."""
        if self.stalls is not None:
            self.stalls.resync(now_s)

    def watch(
        self, now_s: float, inputs: WatchInputs, moving: bool, localized: bool | None = None
    ) -> Verdict:
        """The station's verdict now. ``moving``: a phase that commands motion is running;
        ``localized`` (default: ``moving``): that motion needs the capsule's estimate (not so
        for the actuator registration, which runs with the capsule away).

        With stall accounting (``watch_period_s``, and :meth:`note_tick` on every tick), the
        ages of the sensor frames and of the arm's and motor's state leave out the time the
        event loop was away (:class:`StallLedger`), by at most ``max_host_stall_s``, and a
        single stall longer than that (the gap before this tick) is a stop. While moving the
        capsule and the turning magnet did not pause with the host: the limit is then also
        ``frame_age_s`` (a stall the old frame-age rule would have stopped on still stops),
        and the localization clock is not discounted.
        """
        cfg = self.config
        stalled, self._stalled_s = self._stalled_s, 0.0
        stall_limit = min(cfg.max_host_stall_s, cfg.frame_age_s) if moving else cfg.max_host_stall_s

        def age(t: float | None) -> float:
            since_t = t if t is not None else self.start_t_s
            raw = now_s - since_t
            if self.stalls is None:
                return raw
            return raw - min(self.stalls.away_s(since_t, now_s), stall_limit)

        since = age(self.start_t_s)
        if inputs.arm_error:
            return Verdict("stop", f"arm: {inputs.arm_error}")
        if inputs.arm_protective_stop:
            return Verdict("stop", "arm: protective stop")
        if inputs.motor_error:
            return Verdict("stop", f"motor: {inputs.motor_error}")
        if inputs.motor_errors:
            return Verdict("stop", f"motor reports {', '.join(inputs.motor_errors)}")
        if inputs.sensor_error:
            return Verdict("stop", f"magnetometers: {inputs.sensor_error}")
        if stalled > stall_limit:
            return Verdict(
                "stop",
                f"this host stalled for {stalled * 1e3:.0f} ms (limit "
                f"{stall_limit * 1e3:.0f} ms{' while moving' if moving else ''}): the station "
                "went unsupervised",
            )
        for name, t in (("arm", inputs.arm_state_t_s), ("motor", inputs.motor_state_t_s)):
            state_age = age(t)
            if state_age > cfg.device_stale_s and since > cfg.device_stale_s:
                return Verdict(
                    "stop", f"{name}: no state for {state_age * 1e3:.0f} ms (connection lost)"
                )
        frame_age = age(inputs.last_frame_t_s)
        if frame_age > cfg.frame_age_s and since > cfg.frame_age_s:
            return Verdict(
                "stop", f"magnetometers: newest frame is {frame_age * 1e3:.0f} ms old (sensor loss)"
            )
        if inputs.control_consecutive_missed >= cfg.max_missed_control:
            reason = f"control loop missed {inputs.control_consecutive_missed} deadlines in a row"
            if self.clock_pace > 1.0:
                # The deadlines are in simulated time: a faster clock leaves the controller
                # (the MPC's solves) a fraction of the real time it has at pace 1.
                reason += (
                    f" (the simulated clock runs at {self.clock_pace:g} x real time, which "
                    "shrinks every deadline as much: lower the pace, --pace or "
                    "[simulation] pace)"
                )
            return Verdict("stop", reason)
        if moving if localized is None else localized:
            good = inputs.last_good_estimate_t_s
            since_t = inputs.moving_since_t_s if inputs.moving_since_t_s is not None else now_s
            lost_for = now_s - max(good if good is not None else -math.inf, since_t)
            if lost_for > cfg.localization_loss_s:
                shown = f"for {lost_for:.2f} s"
                return Verdict("stop", f"localization lost ({shown})")
            if lost_for > _HOLD_AFTER_S:
                return Verdict("hold", f"localization: no usable estimate for {lost_for:.2f} s")
        return OK


class SetpointShaper:
    """Moves a streamed setpoint toward a target within a speed and an acceleration limit.

    Each tick the setpoint velocity aims at the target with ``min(v_max, sqrt(2·a·|e|))``
    (the speed from which it can still stop at the target) and changes by at most ``a·dt``.
    """

    def __init__(self, max_speed_m_s: float, max_accel_m_s2: float) -> None:
        self.max_speed = max_speed_m_s
        self.max_accel = max_accel_m_s2
        self.position: FloatArray | None = None
        self.velocity = np.zeros(3)

    def reset(self, position: FloatArray) -> None:
        self.position = np.array(position, dtype=float)
        self.velocity = np.zeros(3)

    def step(self, target: FloatArray, dt_s: float) -> FloatArray:
        if self.position is None:
            self.reset(target)
            assert self.position is not None
            return self.position.copy()
        error = target - self.position
        distance = float(np.linalg.norm(error))
        if distance < 1e-7 and float(np.linalg.norm(self.velocity)) < self.max_accel * dt_s:
            self.position = np.array(target, dtype=float)
            self.velocity = np.zeros(3)
            return self.position.copy()
        speed = min(self.max_speed, math.sqrt(2.0 * self.max_accel * distance), distance / dt_s)
        wanted = error / distance * speed if distance > 0 else np.zeros(3)
        change = wanted - self.velocity
        norm = float(np.linalg.norm(change))
        limit = self.max_accel * dt_s
        if norm > limit:
            change *= limit / norm
        self.velocity = self.velocity + change
        self.position = self.position + self.velocity * dt_s
        return self.position.copy()


class AxisShaper:
    """Turns a streamed shaft direction toward a target at a limited angular rate.

    Turning the shaft swings the flange about the magnet centre (the magnet sits on the
    shaft, ``magnet_offset`` from the flange); limiting the rate keeps the flange's
    compensating motion slow enough for the arm to hold the centre in place.
    """

    def __init__(self, max_rate_rad_s: float) -> None:
        self.max_rate = max_rate_rad_s
        self.axis: FloatArray | None = None

    def reset(self, axis: FloatArray) -> None:
        self.axis = _unit(np.asarray(axis, dtype=float))

    def step(self, target: FloatArray, dt_s: float) -> FloatArray:
        goal = _unit(np.asarray(target, dtype=float))
        if self.axis is None:
            self.axis = goal
            return goal.copy()
        cos = float(np.clip(self.axis @ goal, -1.0, 1.0))
        angle = math.acos(cos)
        limit = self.max_rate * dt_s
        if angle <= limit:
            self.axis = goal
            return goal.copy()
        normal = np.cross(self.axis, goal)
        norm = float(np.linalg.norm(normal))
        if norm < 1e-12:
            # Opposite directions: turn about any axis perpendicular to the current one.
            helper = np.array([1.0, 0.0, 0.0]) if abs(self.axis[0]) < 0.9 else np.eye(3)[1]
            normal = np.cross(self.axis, helper)
            norm = float(np.linalg.norm(normal))
        k = normal / norm
        c, s = math.cos(limit), math.sin(limit)
        a = self.axis
        self.axis = _unit(a * c + np.cross(k, a) * s + k * float(k @ a) * (1.0 - c))
        return self.axis.copy()


def _unit(v: FloatArray) -> FloatArray:
    n = float(np.linalg.norm(v))
    if not (math.isfinite(n) and n > 0.0):
        raise ValueError("axis: expected a finite nonzero vector")
    return np.asarray(v / n, dtype=float)
