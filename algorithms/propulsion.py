"""Automatic propulsion (AP, the paper's Algorithm 2): keep the actuator leaning ahead of the
capsule in its direction of travel, adapt that direction to the capsule's estimated motion, and
recover when it stalls (ref §6 [A law]; the paper's own law was not retrievable).

Each step takes the *estimated* capsule pose and velocity (from the localizer, never the truth):

1. **Heading.** The estimated heading ĥ has an arbitrary sign; it is flipped to agree with the
   previous forward axis (continuity), and the travel direction is d̂ = ±ĥ (forward/backward).
   With v_h = v·d̂ the speed along it and w = clip(v_h/v_ref, 0, 1), the actuator heading is
   ĥ_a = normalize((1−w) d̂ + w v̂): it follows the actual motion when the capsule moves (round
   a bend) and the axis when it does not. Backward motion relative to d̂ gives w = 0.
2. **Speed governor.** Above v_max the lead angle β falls, below v_slow it rises, at a rate.
   Under CRMA the lean is not what drives the capsule: the spin screws it along whatever β
   is, so above v_max the spin rate falls too (a fraction of the strategy's, at its own
   rate), and it comes back at that rate once the capsule is at or below v_max.
3. **Stall.** If v_h stays below the stall speed for the stall time, β rises by a step (up to
   β_max); once at β_max, the heading is swept ±15° (alternating) about the vertical, a new
   offset every stall time, until the capsule moves again, when the sweep ends.
4. **Command.** p_a = p_c + d[sin β ĥ_a + cos β ẑ] (:func:`lead_placement`); the strategy
   (RRMA by default) gives the shaft axis that rolls the capsule about its own axis and the
   motor target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation import lead_placement
from algorithms.actuation_force import ActuationStrategy, ActuatorCommand
from algorithms.settings_checks import check_fields, finite_vector3

FloatArray = NDArray[np.float64]

PropulsionState = Literal["propel", "stalled", "sweep"]

_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class PropulsionSettings:
    """Parameters of the AP law; all [A] (ref §6 gives the form, not the values)."""

    distance_m: float = 0.15
    """[A] actuator–capsule centre distance (ref §3.2: 12–20 cm)."""
    lead_angle_deg: float = 30.0
    """[A] initial lead angle β (ref §3.2 table: 30° gives (18, 46) mN at 15 cm)."""
    min_lead_angle_deg: float = 0.0
    """[A] the governor never leans the actuator backward."""
    max_lead_angle_deg: float = 45.0
    """[A] largest lead angle (ref §6: "raise β by 10° (up to 45°)")."""
    v_ref_mm_s: float = 2.0
    """[A] speed along the travel direction at which the actuator heading fully follows the
    velocity direction: comfortably above the velocity filter's ~0.4 mm/s noise."""
    v_max_mm_s: float = 10.0
    """[A] above this speed the governor lowers β (the oracle's speed cap next to a patient)."""
    v_slow_mm_s: float = 1.0
    """[A] below this speed the governor raises β."""
    governor_rate_deg_s: float = 2.0
    """[A] rate at which the governor changes β, deg/s: slow next to the stall step, so the
    steps dominate recovery and the governor only trims."""
    spin_governor_rate_per_s: float = 0.1
    """[A] under CRMA, the share of the strategy's spin rate the governor takes off per second
    above v_max (and gives back at or below it): the whole spin in 10 s, the time the lean
    takes from 30° to 10° at its own rate."""
    stall_speed_mm_s: float = 0.5
    """[A] ref §6: the capsule counts as stalled below 0.5 mm/s along the travel direction..."""
    stall_time_s: float = 2.0
    """[A] ...for this long (ref §6); also the dwell at each sweep heading."""
    stall_lead_step_deg: float = 10.0
    """[A] ref §6: β rises by this much at each stall."""
    sweep_deg: float = 15.0
    """[A] ref §6: the heading sweep offset, alternating +/−."""
    max_actuator_speed_mm_s: float = 10.0
    """[A] ref §6: "cap the arm speed". The actuator centre moves toward its placement no
    faster than this, so a capsule freed by rolling cannot be thrown down the lumen by a lean
    taken all at once. It starts straight above the capsule, where the station parks it."""
    max_step_gap_s: float = 0.25
    """Longest time between two steps counted as time in control (five 20 Hz control
    periods, as the follower's). Beyond it AP was not stepped (a pause, a hold while
    localization was lost) and the rest is left out: the arm speed cap and the governor's
    rate apply to the time in control only (after a minute's pause the lean would otherwise
    be taken in one step), and the stall timer does not count the hold as a stall."""
    strategy: ActuationStrategy = field(default_factory=ActuationStrategy)
    """The actuation method (RRMA, ±90° at 1 Hz by default [A], ref §4)."""

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=(
                "distance_m",
                "v_ref_mm_s",
                "v_max_mm_s",
                "v_slow_mm_s",
                "governor_rate_deg_s",
                "spin_governor_rate_per_s",
                "stall_time_s",
                "max_actuator_speed_mm_s",
                "max_step_gap_s",
            ),
            non_negative=("stall_speed_mm_s", "stall_lead_step_deg", "sweep_deg"),
            finite=("lead_angle_deg", "min_lead_angle_deg", "max_lead_angle_deg"),
        )
        if not 0.0 <= self.min_lead_angle_deg <= self.max_lead_angle_deg < 90.0:
            raise ValueError("lead angles: need 0 <= min_lead_angle_deg <= max_lead_angle_deg < 90")
        if not self.min_lead_angle_deg <= self.lead_angle_deg <= self.max_lead_angle_deg:
            raise ValueError(
                "PropulsionSettings.lead_angle_deg: expected a value in [min_lead_angle_deg, "
                f"max_lead_angle_deg] = [{self.min_lead_angle_deg}, {self.max_lead_angle_deg}], "
                f"got {self.lead_angle_deg!r}"
            )
        if not self.v_slow_mm_s < self.v_max_mm_s:
            raise ValueError(
                "PropulsionSettings: need v_slow_mm_s < v_max_mm_s (the governor raises the "
                f"lean below the one and lowers it above the other), got {self.v_slow_mm_s} "
                f"and {self.v_max_mm_s}"
            )


@dataclass(frozen=True)
class PropulsionStep:
    """What one AP step decided, besides the command (for logs and the UI)."""

    command: ActuatorCommand
    state: PropulsionState
    lead_angle_rad: float
    heading: FloatArray
    """(3,) actuator heading ĥ_a actually used (after the sweep offset)."""
    travel_dir: FloatArray
    """(3,) travel direction d̂ (forward axis times the direction)."""
    speed_along_m_s: float
    """v_h, m/s."""
    sweep_offset_rad: float
    spin_fraction: float = 1.0
    """The share of the strategy's spin rate commanded (CRMA; 1 for the other methods)."""


def _limit_step(previous: FloatArray, desired: FloatArray, max_step_m: float) -> FloatArray:
    """``desired``, or the point ``max_step_m`` from ``previous`` toward it."""
    step = desired - previous
    length = float(np.linalg.norm(step))
    if length <= max_step_m:
        return desired
    return previous + step * (max_step_m / length)


def _rotate_about_up(v: FloatArray, angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _unit_or_none(v: FloatArray | None, name: str) -> FloatArray | None:
    if v is None:
        return None
    a = finite_vector3(v, name)
    n = float(np.linalg.norm(a))
    return a / n if n > 1e-12 else None


class AutomaticPropulsion:
    """The AP state machine; step it at the control rate (10–50 Hz).

    Parameters
    ----------
    initial_direction : ndarray, shape (3,)
        The capsule's forward axis before the localizer has a heading (and the reference that
        fixes the heading's sign).
    direction : {+1, −1}
        Forward or backward along the forward axis.
    settings : PropulsionSettings, optional
    """

    def __init__(
        self,
        initial_direction: FloatArray,
        direction: int = 1,
        settings: PropulsionSettings | None = None,
    ) -> None:
        if direction not in (1, -1):
            raise ValueError(f"direction: expected +1 or -1, got {direction!r}")
        axis = _unit_or_none(initial_direction, "initial_direction")
        if axis is None:
            raise ValueError("initial_direction: must not be zero")
        self.settings = settings or PropulsionSettings()
        self.direction = direction
        self._forward = axis
        cfg = self.settings
        self._beta = math.radians(cfg.lead_angle_deg)
        self._center: FloatArray | None = None
        self._beta_min = math.radians(cfg.min_lead_angle_deg)
        self._beta_max = math.radians(cfg.max_lead_angle_deg)
        self._state: PropulsionState = "propel"
        self._slow_since: float | None = None
        self._sweep_index = 0
        self._last_t: float | None = None
        self._moment_sign: int | None = None
        self._spin_fraction = 1.0

    @property
    def state(self) -> PropulsionState:
        return self._state

    @property
    def lead_angle_rad(self) -> float:
        return self._beta

    @property
    def travel_axis(self) -> FloatArray:
        """The unit direction of travel now: the forward axis times the direction (±1)."""
        return float(self.direction) * self._forward

    def set_direction(self, direction: int) -> None:
        """Switch between forward (+1) and backward (−1); the stall history restarts."""
        if direction not in (1, -1):
            raise ValueError(f"direction: expected +1 or -1, got {direction!r}")
        if direction != self.direction:
            self.direction = direction
            self._slow_since = None
            self._sweep_index = 0
            self._state = "propel"

    def _rate_limited(self, desired: FloatArray, p_c: FloatArray, dt: float) -> FloatArray:
        """The actuator centre moved toward ``desired`` at most at the arm speed cap."""
        if self._center is None:
            self._center = p_c + self.settings.distance_m * _UP
        max_step = 1e-3 * self.settings.max_actuator_speed_mm_s * dt
        self._center = _limit_step(self._center, desired, max_step)
        return self._center

    def step(
        self,
        t_s: float,
        position: FloatArray,
        moment_dir: FloatArray | None,
        heading: FloatArray | None,
        velocity: FloatArray | None,
    ) -> PropulsionStep:
        """One AP step from the estimated capsule state.

        Parameters
        ----------
        t_s : float
            Time, s (monotonic between calls).
        position : ndarray, shape (3,)
            Estimated capsule centre, m.
        moment_dir : ndarray, shape (3,), or None
            Estimated capsule moment direction (for the actuator moment's sign).
        heading : ndarray, shape (3,), or None
            Estimated capsule axis (either sign), or None while unknown.
        velocity : ndarray, shape (3,), or None
            Estimated capsule velocity, m/s, or None while unknown (taken as zero).

        Returns
        -------
        PropulsionStep
        """
        cfg = self.settings
        p_c = finite_vector3(position, "position")
        if not math.isfinite(t_s):
            raise ValueError(f"t_s: expected a finite time, got {t_s!r}")
        if self._last_t is not None and t_s < self._last_t:
            raise ValueError(f"t_s: went backward ({t_s} < {self._last_t})")
        h = _unit_or_none(heading, "heading")
        v = np.zeros(3) if velocity is None else finite_vector3(velocity, "velocity")
        if moment_dir is not None:
            finite_vector3(moment_dir, "moment_dir")
        # Everything is checked: from here on the step changes state.
        gap = 0.0 if self._last_t is None else t_s - self._last_t
        held = max(0.0, gap - cfg.max_step_gap_s)
        if held > 0.0 and self._slow_since is not None:
            self._slow_since += held
        dt = gap - held
        self._last_t = t_s

        if h is not None:
            # The localizer's axis has no sign of its own: keep the one that continues ours.
            self._forward = h if h @ self._forward >= 0.0 else -h
        travel = self.direction * self._forward
        v_h = float(v @ travel)
        speed = float(np.linalg.norm(v))

        # 1. heading adaptation
        w = float(np.clip(v_h / (1e-3 * cfg.v_ref_mm_s), 0.0, 1.0))
        blended = (1.0 - w) * travel + (w * v / speed if speed > 0.0 else 0.0)
        n = float(np.linalg.norm(blended))
        h_a = blended / n if n > 1e-9 else travel

        # 2. speed governor
        rate = math.radians(cfg.governor_rate_deg_s) * dt
        spin_rate = cfg.spin_governor_rate_per_s * dt
        if v_h > 1e-3 * cfg.v_max_mm_s:
            self._beta = max(self._beta_min, self._beta - rate)
            self._spin_fraction = max(0.0, self._spin_fraction - spin_rate)
        else:
            self._spin_fraction = min(1.0, self._spin_fraction + spin_rate)
            if v_h < 1e-3 * cfg.v_slow_mm_s:
                self._beta = min(self._beta_max, self._beta + rate)

        # 3. stall detection and recovery
        if v_h >= 1e-3 * cfg.stall_speed_mm_s:
            self._slow_since = None
            self._sweep_index = 0
            self._state = "propel"
        else:
            if self._slow_since is None:
                self._slow_since = t_s
            elif t_s - self._slow_since >= cfg.stall_time_s:
                self._slow_since = t_s
                if self._beta < self._beta_max - 1e-9:
                    step = math.radians(cfg.stall_lead_step_deg)
                    self._beta = min(self._beta_max, self._beta + step)
                    self._state = "stalled"
                else:
                    self._sweep_index += 1
                    self._state = "sweep"
        offset = 0.0
        if self._sweep_index > 0:
            sign = 1.0 if self._sweep_index % 2 == 1 else -1.0
            offset = sign * math.radians(cfg.sweep_deg)
            h_a = _rotate_about_up(h_a, offset)

        # 4. command
        if abs(float(h_a @ _UP)) > 0.999:
            h_a = travel  # a vertical velocity says nothing about where to lean
        center = self._rate_limited(lead_placement(p_c, h_a, cfg.distance_m, self._beta), p_c, dt)
        # Roll about the capsule's axis, oriented along the travel (sets the CRMA screw sense).
        command = cfg.strategy.command(
            t_s, p_c, travel, moment_dir, center, moment_sign_hint=self._moment_sign
        )
        self._moment_sign = command.moment_sign
        spin_fraction = 1.0
        if command.motor_mode == "speed":
            spin_fraction = self._spin_fraction
            command = replace(command, motor_target=command.motor_target * spin_fraction)
        return PropulsionStep(
            command=command,
            state=self._state,
            lead_angle_rad=self._beta,
            heading=h_a,
            travel_dir=travel,
            speed_along_m_s=v_h,
            sweep_offset_rad=offset,
            spin_fraction=spin_fraction,
        )
