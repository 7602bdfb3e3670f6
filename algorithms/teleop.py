"""Tele-operation: jog commands mapped to actuator motion, with a dead-man timeout.

The physician watches the capsule and the planned path on screen and clicks (or holds) jog
buttons. A :class:`JogCommand` asks for motion in one direction at one speed for a short
duration; a hold-to-move client re-sends it every ~100 ms, so the motion lasts as long as the
button is held and stops within one command duration of the client going silent (the
dead-man: no renewal, no motion).

:class:`JogMapper` turns the active jog into an actuator target with the same geometry as
automatic propulsion (ref §3.2, ``simulators.oracle``): the actuator sits ``d`` from the
capsule, leaning toward a *lead point* L at the capsule's level,

    p_a = p_c + d [sin β ĥ_L + cos β ẑ],   tan β = |L − p_c|_horizontal / d,

(:func:`algorithms.actuation.lead_placement`), and its spin axis makes the field at the
capsule turn about the capsule's axis (:func:`algorithms.actuation.actuator_spin_axis`). A jog
moves the lead point at the jog speed: forward/backward along the capsule heading, left/right
perpendicular to it in the horizontal plane; up/down changes ``d`` (the actuator's height above
the capsule) within limits. A free capsule follows the lead point, so the capsule moves at the
jog speed; a stuck one makes the actuator lean further, up to ``max_lead_angle``, and no
further (so the actuator never runs away from the capsule). When the dead-man expires the
target holds where it was, whatever the capsule does next.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation import actuator_spin_axis, lead_placement
from algorithms.settings_checks import finite_vector3

FloatArray = NDArray[np.float64]

MAX_JOG_SPEED_M_S = 0.005
"""[A] 5 mm/s: twice the RRMA propulsion speed measured in pig colon (2.48 mm/s, ref §4) and
half the AP speed cap (``OracleSettings.speed_mm_s``); a hand-driven capsule need go no faster
than automatic propulsion does, and the paper's tele-op ran at 0.5–0.74 mm/s (Table III)."""
MAX_JOG_DURATION_S = 0.5
"""[A] the longest one command may move: a lost client (network drop, frozen browser) stops
the motion within 0.5 s, i.e. within 2.5 mm at the maximum speed."""

DIRECTION_NAMES = ("forward", "backward", "left", "right", "up", "down")
_UNIT_TOLERANCE = 1e-6
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class JogCommand:
    """One jog request from the operator.

    Attributes
    ----------
    direction : str or ndarray, shape (3,)
        One of ``"forward"``, ``"backward"`` (along the capsule heading), ``"left"``,
        ``"right"`` (⟂ to it, horizontal; left is ẑ × heading), ``"up"``, ``"down"`` (the
        actuator's distance above the capsule), or a unit vector in the array frame whose
        horizontal part moves the lead point and whose z part the distance.
    speed_m_s : float
        Speed of the lead point (or of the distance), m/s, in (0, ``MAX_JOG_SPEED_M_S``].
    duration_s : float
        How long the command moves if not renewed, s, in (0, ``MAX_JOG_DURATION_S``].
    issued_t_s : float
        Clock time at which the command was issued, s.
    """

    direction: str | FloatArray
    speed_m_s: float
    duration_s: float
    issued_t_s: float

    def __post_init__(self) -> None:
        validate_jog(self, MAX_JOG_SPEED_M_S, MAX_JOG_DURATION_S)
        if not isinstance(self.direction, str):
            vector = np.array(self.direction, dtype=float)
            vector.setflags(write=False)
            object.__setattr__(self, "direction", vector)

    @property
    def end_t_s(self) -> float:
        """Clock time at which the command stops moving unless renewed, s."""
        return self.issued_t_s + self.duration_s


def validate_jog(cmd: JogCommand, max_speed_m_s: float, max_duration_s: float) -> None:
    """Raise ValueError naming the field of ``cmd`` that is out of range or unknown."""
    if isinstance(cmd.direction, str):
        if cmd.direction not in DIRECTION_NAMES:
            raise ValueError(
                f"direction {cmd.direction!r} is unknown; expected one of {DIRECTION_NAMES} "
                "or a unit 3-vector"
            )
    else:
        vector = np.asarray(cmd.direction, dtype=float)
        if vector.shape != (3,) or not np.all(np.isfinite(vector)):
            raise ValueError(f"direction must be a finite 3-vector, got shape {vector.shape}")
        if abs(float(np.linalg.norm(vector)) - 1.0) > _UNIT_TOLERANCE:
            raise ValueError(
                f"direction must be a unit vector, |direction| = {np.linalg.norm(vector)}"
            )
    if not (math.isfinite(cmd.speed_m_s) and 0.0 < cmd.speed_m_s <= max_speed_m_s):
        raise ValueError(f"speed_m_s = {cmd.speed_m_s} is outside (0, {max_speed_m_s}] m/s")
    if not (math.isfinite(cmd.duration_s) and 0.0 < cmd.duration_s <= max_duration_s):
        raise ValueError(f"duration_s = {cmd.duration_s} is outside (0, {max_duration_s}] s")
    if not math.isfinite(cmd.issued_t_s):
        raise ValueError(f"issued_t_s = {cmd.issued_t_s} is not finite")


@dataclass(frozen=True)
class TeleopSettings:
    """Limits and geometry of tele-operation; all [A]."""

    max_speed_m_s: float = MAX_JOG_SPEED_M_S
    """[A] see ``MAX_JOG_SPEED_M_S``; a deployment may lower it, never raise it past it."""
    max_duration_s: float = MAX_JOG_DURATION_S
    """[A] see ``MAX_JOG_DURATION_S``."""
    min_distance_m: float = 0.12
    """[A] lower end of the actuator–capsule distance range of ref §3.2 (12–20 cm): closer,
    the 1/r⁴ attraction grows fast and presses the capsule on the lumen roof."""
    max_distance_m: float = 0.20
    """[A] upper end of ref §3.2's range: further, the field at the capsule (≈ 1 mT) is too
    weak for RRMA to hold the capsule in step."""
    max_lead_angle_deg: float = 45.0
    """[A] the largest lean toward the lead point, as in ``OracleSettings`` (ref §3.2: 0–45°)."""
    rotate_while_holding: bool = False
    """[A] whether the actuator keeps rocking (RRMA) once the dead-man has expired. Off: a
    capsule that the operator stopped should stay put, and rocking without a drag can creep."""
    max_catch_up_s: float = 0.1
    """[A] longest stretch of a jog that one update may carry out. When updates stop (the
    controller holds while the capsule is not localized) the jog's time passes unused rather
    than being caught up at the next update: otherwise a late update would move the actuator
    by the rest of the jog's window after the dead-man had expired (measured in the daemon:
    0.6–2.7 mm). Two control periods at 20 Hz."""

    def __post_init__(self) -> None:
        if not 0.0 < self.max_speed_m_s <= MAX_JOG_SPEED_M_S:
            raise ValueError(f"max_speed_m_s must be in (0, {MAX_JOG_SPEED_M_S}]")
        if not 0.0 < self.max_duration_s <= MAX_JOG_DURATION_S:
            raise ValueError(f"max_duration_s must be in (0, {MAX_JOG_DURATION_S}]")
        if not 0.0 < self.min_distance_m <= self.max_distance_m:
            raise ValueError("min_distance_m must be positive and at most max_distance_m")
        if not 0.0 <= self.max_lead_angle_deg < 90.0:
            raise ValueError("max_lead_angle_deg must be in [0, 90)")
        if not (math.isfinite(self.max_catch_up_s) and self.max_catch_up_s > 0.0):
            raise ValueError("max_catch_up_s must be a positive number of seconds")


@dataclass(frozen=True)
class TeleopTarget:
    """What the tele-operation asks of the actuator at one instant.

    Attributes
    ----------
    actuator_center : ndarray, shape (3,)
        Actuator (magnet) centre, m, array frame.
    spin_axis : ndarray, shape (3,)
        Unit actuator spin axis that turns the field at the capsule about its heading.
    lead_point : ndarray, shape (3,)
        The point the jog moves, m (only its horizontal offset from the capsule matters).
    distance_m : float
        Actuator–capsule centre distance d, m.
    rotate : bool
        Whether the motor should rock (RRMA) now.
    moving : bool
        Whether a jog is moving the lead point now.
    deadman_expired : bool
        True once the last command ran out without renewal: the target holds.
    command : JogCommand or None
        The command in force (the expired one while holding).
    """

    actuator_center: FloatArray
    spin_axis: FloatArray
    lead_point: FloatArray
    distance_m: float
    rotate: bool
    moving: bool
    deadman_expired: bool
    command: JogCommand | None = field(default=None)


def _unit(v: FloatArray, name: str) -> FloatArray:
    norm = float(np.linalg.norm(v))
    if not math.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"{name} has no direction (|{name}| = {norm})")
    return np.asarray(v / norm, dtype=float)


def jog_axes(heading: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Forward and left unit vectors for a capsule heading.

    Parameters
    ----------
    heading : ndarray, shape (3,)
        Capsule heading (need not be unit; must not be vertical).

    Returns
    -------
    forward : ndarray, shape (3,)
        The unit heading.
    left : ndarray, shape (3,)
        ẑ × heading, normalised: horizontal and ⟂ to the heading.
    """
    forward = _unit(finite_vector3(heading, "capsule_heading"), "capsule_heading")
    left = np.cross(_UP, forward)
    if np.linalg.norm(left) < 1e-9:
        raise ValueError("capsule_heading is vertical; left/right are undefined")
    return forward, _unit(left, "left")


class JogMapper:
    """Holds the active jog and turns it into actuator targets.

    Call :meth:`submit` whenever a command arrives and :meth:`update` at the control rate.
    A newer command replaces the older one (a resent hold-to-move command thus extends the
    motion); one issued before the command in force is stale and ignored.
    """

    def __init__(self, settings: TeleopSettings | None = None) -> None:
        self.settings = settings or TeleopSettings()
        self._max_tan = math.tan(math.radians(self.settings.max_lead_angle_deg))
        self._active: JogCommand | None = None
        self._pending: list[JogCommand] = []
        self._lead: FloatArray | None = None
        self._distance_m: float | None = None
        self._last_t_s: float | None = None
        self._held: FloatArray | None = None
        self._held_axis: FloatArray | None = None
        self._moving = False
        self._expired = False

    @property
    def deadman_expired(self) -> bool:
        """True while the target holds because the last command ran out without renewal."""
        return self._expired

    @property
    def active_command(self) -> JogCommand | None:
        """The newest command accepted (including one that has expired)."""
        return self._pending[-1] if self._pending else self._active

    def submit(self, cmd: JogCommand) -> bool:
        """Accept ``cmd`` as the command in force; False (ignored) if older than the newest.

        Raises
        ------
        ValueError
            If ``cmd`` exceeds this mapper's (possibly stricter) speed or duration limits.
        """
        validate_jog(cmd, self.settings.max_speed_m_s, self.settings.max_duration_s)
        newest = self.active_command
        if newest is not None and cmd.issued_t_s < newest.issued_t_s:
            return False
        self._pending.append(cmd)
        return True

    def update(
        self,
        t_s: float,
        capsule_position: FloatArray,
        capsule_heading: FloatArray,
        current_actuator_center: FloatArray,
    ) -> TeleopTarget | None:
        """The actuator target at clock time ``t_s``.

        Parameters
        ----------
        t_s : float
            Clock time, s; must not go backward.
        capsule_position : ndarray, shape (3,)
            Estimated capsule centre, m.
        capsule_heading : ndarray, shape (3,)
            Estimated capsule axis, pointing "forward" (not vertical).
        current_actuator_center : ndarray, shape (3,)
            Where the actuator is now, m; a jog that starts from rest starts from here.

        Returns
        -------
        TeleopTarget or None
            None before any command was ever submitted (nothing to command).
        """
        p_c = finite_vector3(capsule_position, "capsule_position")
        p_a = finite_vector3(current_actuator_center, "current_actuator_center")
        forward, left = jog_axes(capsule_heading)
        if not math.isfinite(t_s):
            raise ValueError("t_s is not finite")
        if self._last_t_s is not None and t_s < self._last_t_s:
            raise ValueError(f"t_s = {t_s} went backward (last {self._last_t_s})")
        if self._active is None and not self._pending:
            self._last_t_s = t_s
            return None

        last = t_s if self._last_t_s is None else self._last_t_s
        # Time the mapper was not updated is not caught up (``max_catch_up_s``).
        last = max(last, t_s - self.settings.max_catch_up_s)
        moved = False
        # Each command moves from max(last, issued) until min(now, its end, the next issue).
        while True:
            cmd = self._active
            nxt = self._pending[0] if self._pending else None
            stop = nxt.issued_t_s if nxt is not None and nxt.issued_t_s <= t_s else t_s
            if cmd is not None:
                start = max(last, cmd.issued_t_s)
                end = min(stop, cmd.end_t_s)
                if end > start:
                    if self._lead is None or (not moved and not self._moving):
                        self._start_from(p_c, p_a)
                    self._advance(cmd, end - start, p_c, forward, left)
                    moved = True
                last = max(last, stop)
            if nxt is None or nxt.issued_t_s > t_s:
                break
            self._active = self._pending.pop(0)
        self._last_t_s = t_s

        active = self._active
        in_force = active is not None and active.issued_t_s <= t_s < active.end_t_s
        if moved or in_force:
            if self._lead is None:
                self._start_from(p_c, p_a)
            self._held, self._held_axis = self._target(p_c, forward)
        elif self._held is None or self._held_axis is None:
            # Nothing moved yet: hold the actuator where it is.
            self._held = p_a.copy()
            self._held_axis = actuator_spin_axis(_unit(p_c - p_a, "capsule - actuator"), forward)
        self._moving = in_force
        # The dead-man: the newest command ran out and nothing renewed it.
        self._expired = active is not None and t_s >= active.end_t_s
        lead = self._lead.copy() if self._lead is not None else p_c.copy()
        distance = (
            self._distance_m if self._distance_m is not None else float(np.linalg.norm(p_a - p_c))
        )
        return TeleopTarget(
            self._held.copy(),
            self._held_axis.copy(),
            lead,
            distance,
            True if in_force else self.settings.rotate_while_holding,
            in_force,
            self._expired,
            active,
        )

    # -- internals ---------------------------------------------------------------------------

    def _start_from(self, p_c: FloatArray, p_a: FloatArray) -> None:
        """Place the lead point and distance so that the target starts where the actuator is."""
        s = self.settings
        r = p_a - p_c
        d = float(np.clip(np.linalg.norm(r), s.min_distance_m, s.max_distance_m))
        u = _unit(r, "current_actuator_center - capsule_position")
        horizontal = np.array([u[0], u[1], 0.0])
        # tan β = |u_h| / u_z; an actuator leaning past the limit (or beside/below the
        # capsule) starts at the limit.
        tan_beta = float(np.linalg.norm(horizontal)) / max(u[2], 1e-9)
        tan_beta = min(tan_beta, self._max_tan)
        offset = np.zeros(3)
        if np.linalg.norm(horizontal) > 1e-12:
            offset = d * tan_beta * horizontal / np.linalg.norm(horizontal)
        self._lead = p_c + offset
        self._distance_m = d

    def _advance(
        self, cmd: JogCommand, dt_s: float, p_c: FloatArray, forward: FloatArray, left: FloatArray
    ) -> None:
        assert self._lead is not None and self._distance_m is not None
        step = cmd.speed_m_s * dt_s
        lead_step = np.zeros(3)
        d_step = 0.0
        if isinstance(cmd.direction, str):
            name = cmd.direction
            if name in ("forward", "backward"):
                lead_step = (step if name == "forward" else -step) * forward
            elif name in ("left", "right"):
                lead_step = (step if name == "left" else -step) * left
            else:
                d_step = step if name == "up" else -step
        else:
            v = np.asarray(cmd.direction, dtype=float)
            lead_step = step * np.array([v[0], v[1], 0.0])
            d_step = step * float(v[2])
        s = self.settings
        self._distance_m = float(
            np.clip(self._distance_m + d_step, s.min_distance_m, s.max_distance_m)
        )
        lead = self._lead + lead_step
        # Never lean past the limit: a stuck capsule makes the lead point wait for it.
        offset = lead - p_c
        offset[2] = 0.0
        reach = self._distance_m * self._max_tan
        norm = float(np.linalg.norm(offset))
        if norm > reach:
            lead = p_c + offset * (reach / norm) + np.array([0.0, 0.0, lead[2] - p_c[2]])
        self._lead = lead

    def _target(self, p_c: FloatArray, forward: FloatArray) -> tuple[FloatArray, FloatArray]:
        assert self._lead is not None and self._distance_m is not None
        d = self._distance_m
        offset = self._lead - p_c
        offset[2] = 0.0
        norm = float(np.linalg.norm(offset))
        beta = math.atan2(norm, d)
        toward = offset if norm > 1e-12 else np.array([forward[0], forward[1], 0.0])
        center = lead_placement(p_c, toward, d, beta)
        # Roll the capsule about its own axis (ref §3.1).
        axis = actuator_spin_axis(_unit(p_c - center, "capsule - actuator"), forward)
        return center, axis
