"""A simulated UR5 streaming tool poses (servoL), with its speed limits and protective stop.

Poses are in the ROBOT BASE frame, as the real controller reports them; the daemon applies the
calibrated base->world transform. A pose is a flange position (3,) in m and a rotation matrix
(3, 3) whose columns are the tool axes in the base frame; :func:`rotation_to_rotvec` and
:func:`rotvec_to_rotation` convert to and from the UR rotation vector [rx, ry, rz] (axis × angle,
rad) of ``getActualTCPPose``.

Tracking model
--------------
The controller runs at ``servo_rate_hz`` (500 Hz e-Series, 125 Hz CB3) and only then changes
its command; the world steps the arm every physics step (2 ms). At each servo tick:

1. translation: the desired tool velocity points at the target with speed
   ``min(|e|/lookahead, max_speed, v_brake(|e|))``, where ``e`` is target − actual. The
   proportional part is servoL's look-ahead tracking; ``v_brake`` is the largest speed from
   which the arm can still stop at the target decelerating at ``max_accel`` (checked over the
   coming ticks), so a long move does not overshoot when the acceleration cap bites;
2. the change from the current velocity is limited to ``max_accel × T_tick`` (a vector norm);
3. the velocity ramps linearly to that command over the tick (constant acceleration), and the
   position integrates it exactly. So the velocity is continuous, and its rate never exceeds
   ``max_accel`` when sampled at any step;
4. rotation likewise, with the rotation vector ``log(R_target · R_actualᵀ)`` (base frame, so
   the short way round, ≤ 180°) as the error, ``max_angular_speed`` and
   ``max_angular_accel``; the orientation integrates ``R ← exp(ω̄ h) R``.

Once the error is below 0.1 µm and 1 µrad and the arm is all but still, it snaps onto the
target and rests there (the cheap path of :meth:`SimArm.step`), until a different target comes.
``servo_gain`` of :class:`ArmParams` is not used: the look-ahead time alone sets the stiffness
here, which is what matters at these speeds.

Faults
------
A target outside the reachable shell (its distance from the base origin beyond ``reach_m`` or
within ``min_reach_m``), or an actual position that leaves the shell on the way, raises
nothing: as on the real controller it triggers a protective stop. The reason names the
distance; the arm decelerates to rest at its limits; :meth:`SimArm.servo_l` is ignored until
:meth:`SimArm.unlock_protective_stop`. Only leaving the shell faults, so an arm that came to
rest outside it can be servoed back in after the unlock. :meth:`SimArm.check` raises
:class:`ArmFault` during a protective stop, for callers that want an exception.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.poses import proper_rotation_floats
from simulators.parameters import ArmParams

FloatArray = NDArray[np.float64]

# Snap-to-target thresholds: far below anything the magnetics can resolve (0.1 µm, 1 µrad);
# the velocity bounds keep the snap's velocity jump far inside the acceleration limits.
_SNAP_POSITION_M = 1e-7
_SNAP_ANGLE_RAD = 1e-6
_SNAP_SPEED_M_S = 1e-5
_SNAP_ANGULAR_SPEED_RAD_S = 1e-4
# Servo ticks closer than this to a step boundary count as on it (float round-off of k × T).
_TICK_EPS_S = 1e-9
# Re-orthonormalise the integrated rotation this often (round-off random walk is ~1e-16/step).
_RENORMALISE_EVERY = 256

_IDLE, _TRACK, _STOPPING, _SETTLED = 0, 1, 2, 3

Mat9 = tuple[float, float, float, float, float, float, float, float, float]


class ArmFault(Exception):  # noqa: N818 - the name of the project's contract
    """The arm is in a protective stop (raised by :meth:`SimArm.check`; the stop itself is a
    state, :attr:`SimArm.protective_stop`, as on the real controller)."""


# --- rotation helpers ----------------------------------------------------------------------


def _exp9(wx: float, wy: float, wz: float) -> Mat9:
    """Rodrigues: the rotation matrix (row-major 9 floats) of the rotation vector w."""
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-12:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    d = 1.0 - b * t2
    bxy = b * wx * wy
    bxz = b * wx * wz
    byz = b * wy * wz
    return (
        d + b * wx * wx,
        bxy - a * wz,
        bxz + a * wy,
        bxy + a * wz,
        d + b * wy * wy,
        byz - a * wx,
        bxz - a * wy,
        byz + a * wx,
        d + b * wz * wz,
    )


def _log9(
    r00: float,
    r01: float,
    r02: float,
    r10: float,
    r11: float,
    r12: float,
    r20: float,
    r21: float,
    r22: float,
) -> tuple[float, float, float]:
    """The rotation vector (angle in [0, π]) of a rotation matrix given row-major."""
    vx = 0.5 * (r21 - r12)
    vy = 0.5 * (r02 - r20)
    vz = 0.5 * (r10 - r01)
    c = 0.5 * (r00 + r11 + r22 - 1.0)
    s = math.sqrt(vx * vx + vy * vy + vz * vz)  # sin θ
    if c > -0.9:
        theta = math.atan2(s, c)
        k = 1.0 + theta * theta / 6.0 if s < 1e-8 else theta / s
        return vx * k, vy * k, vz * k
    # Near π the skew part vanishes and loses the axis; take it from the symmetric part,
    # S = cos θ I + (1 − cos θ) n nᵀ, and the sign from the skew part (sin θ · n).
    theta = math.atan2(s, c)
    one_c = 1.0 - max(c, -1.0)
    d0, d1, d2 = r00 - c, r11 - c, r22 - c
    if d0 >= d1 and d0 >= d2:
        nx = math.sqrt(max(d0, 0.0) / one_c)
        ny = 0.5 * (r01 + r10) / (one_c * nx)
        nz = 0.5 * (r02 + r20) / (one_c * nx)
    elif d1 >= d2:
        ny = math.sqrt(max(d1, 0.0) / one_c)
        nx = 0.5 * (r01 + r10) / (one_c * ny)
        nz = 0.5 * (r12 + r21) / (one_c * ny)
    else:
        nz = math.sqrt(max(d2, 0.0) / one_c)
        nx = 0.5 * (r02 + r20) / (one_c * nz)
        ny = 0.5 * (r12 + r21) / (one_c * nz)
    n = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nx * vx + ny * vy + nz * vz < 0.0:
        n = -n
    k = theta / n
    return nx * k, ny * k, nz * k


def _orthonormalise9(m: Mat9) -> Mat9:
    """Gram–Schmidt on the columns x, y; z = x × y (keeps a proper rotation)."""
    x0, x1, x2 = m[0], m[3], m[6]
    n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / n, x1 / n, x2 / n
    y0, y1, y2 = m[1], m[4], m[7]
    d = x0 * y0 + x1 * y1 + x2 * y2
    y0, y1, y2 = y0 - d * x0, y1 - d * x1, y2 - d * x2
    n = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    y0, y1, y2 = y0 / n, y1 / n, y2 / n
    z0 = x1 * y2 - x2 * y1
    z1 = x2 * y0 - x0 * y2
    z2 = x0 * y1 - x1 * y0
    return (x0, y0, z0, x1, y1, z1, x2, y2, z2)


def rotvec_to_rotation(rotvec: ArrayLike) -> FloatArray:
    """The rotation matrix of a UR rotation vector.

    Parameters
    ----------
    rotvec : array_like, shape (3,)
        [rx, ry, rz]: the rotation axis times the angle, rad.

    Returns
    -------
    ndarray, shape (3, 3)
        The proper rotation matrix.
    """
    w = np.asarray(rotvec, dtype=float)
    if w.shape != (3,) or not np.all(np.isfinite(w)):
        raise ValueError(f"rotvec: expected 3 finite numbers, got {rotvec!r}")
    return np.array(_exp9(float(w[0]), float(w[1]), float(w[2]))).reshape(3, 3)


def rotation_to_rotvec(rotation: ArrayLike) -> FloatArray:
    """The UR rotation vector of a rotation matrix (angle in [0, π]; at exactly π either
    sign of the axis describes the same rotation).

    Parameters
    ----------
    rotation : array_like, shape (3, 3)
        A proper rotation matrix.

    Returns
    -------
    ndarray, shape (3,)
        [rx, ry, rz], rad.
    """
    r = _as_rotation(rotation, "rotation")
    return np.array(_log9(*r))


def _as_rotation(rotation: ArrayLike, name: str) -> Mat9:
    """Validate a rotation matrix and return it row-major as 9 floats (re-orthonormalised)."""
    return _orthonormalise9(proper_rotation_floats(rotation, name))  # type: ignore[arg-type]


def _as_position(position: ArrayLike, name: str) -> tuple[float, float, float]:
    p = np.asarray(position, dtype=float)
    if p.shape != (3,):
        raise ValueError(f"{name}: expected 3 coordinates in m, got shape {p.shape}")
    x, y, z = p.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{name}: expected finite coordinates in m, got {position!r}")
    return x, y, z


# --- the arm -------------------------------------------------------------------------------


class SimArm:
    """The simulated UR5 flange, servoing toward the newest streamed target.

    Parameters
    ----------
    params : ArmParams
        Reach, speed and acceleration caps, servo rate and look-ahead.
    initial_position_base : array_like, shape (3,)
        Flange position in the base frame, m; must be reachable.
    initial_rotation_base : array_like, shape (3, 3)
        Flange orientation (tool axes as columns) in the base frame.

    Attributes
    ----------
    servo_rate_hz : float
        The controller's servo rate.
    """

    __slots__ = (
        "_a",
        "_acc",
        "_alpha",
        "_alpha_tick",
        "_amax_tick",
        "_ang_acc",
        "_fault_reason",
        "_inside",
        "_k",
        "_max_reach",
        "_min_reach",
        "_mode",
        "_period",
        "_pos",
        "_rot",
        "_since_renorm",
        "_stop_final",
        "_target_pos",
        "_target_rot",
        "_until_tick",
        "_vel",
        "_vmax",
        "_w",
        "_wmax",
        "servo_rate_hz",
    )

    def __init__(
        self,
        params: ArmParams,
        initial_position_base: ArrayLike,
        initial_rotation_base: ArrayLike,
    ) -> None:
        for name in (
            "reach_m",
            "max_speed_m_s",
            "max_accel_m_s2",
            "max_angular_speed_rad_s",
            "max_angular_accel_rad_s2",
            "servo_rate_hz",
            "servo_lookahead_s",
        ):
            value = getattr(params, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"arm.{name}: expected a positive number, got {value!r}")
        if not 0.0 <= params.min_reach_m < params.reach_m:
            raise ValueError(
                f"arm.min_reach_m: expected 0 <= min_reach_m < reach_m, got {params.min_reach_m!r}"
            )
        self.servo_rate_hz = float(params.servo_rate_hz)
        self._period = 1.0 / self.servo_rate_hz
        self._k = 1.0 / params.servo_lookahead_s
        self._vmax = params.max_speed_m_s
        self._a = params.max_accel_m_s2
        self._wmax = params.max_angular_speed_rad_s
        self._alpha = params.max_angular_accel_rad_s2
        self._amax_tick = self._a * self._period
        self._alpha_tick = self._alpha * self._period
        self._min_reach = params.min_reach_m
        self._max_reach = params.reach_m

        self._pos = _as_position(initial_position_base, "initial_position_base")
        self._rot = _as_rotation(initial_rotation_base, "initial_rotation_base")
        d = math.sqrt(sum(c * c for c in self._pos))
        if not self._min_reach <= d <= self._max_reach:
            raise ValueError(
                f"initial_position_base: {d:.3f} m from the base origin, outside the reachable "
                f"shell [{self._min_reach}, {self._max_reach}] m"
            )
        self._vel = (0.0, 0.0, 0.0)
        self._w = (0.0, 0.0, 0.0)
        self._acc = (0.0, 0.0, 0.0)  # constant over the current tick interval
        self._ang_acc = (0.0, 0.0, 0.0)
        self._target_pos: tuple[float, float, float] | None = None
        self._target_rot: Mat9 | None = None
        self._mode = _IDLE
        self._fault_reason: str | None = None
        self._until_tick = 0.0  # the first tick happens at the start of the first step
        self._since_renorm = 0
        self._inside = True
        self._stop_final = False

    # --- state -------------------------------------------------------------------------------

    @property
    def position_base(self) -> FloatArray:
        """Actual flange position in the base frame, shape (3,), m."""
        return np.array(self._pos)

    @property
    def rotation_base(self) -> FloatArray:
        """Actual flange orientation in the base frame, shape (3, 3)."""
        return np.array(self._rot).reshape(3, 3)

    @property
    def velocity_base(self) -> FloatArray:
        """Actual flange velocity in the base frame, shape (3,), m/s."""
        return np.array(self._vel)

    @property
    def angular_velocity_base(self) -> FloatArray:
        """Actual flange angular velocity in the base frame, shape (3,), rad/s."""
        return np.array(self._w)

    @property
    def protective_stop(self) -> bool:
        """Whether the arm is in a protective stop (see :attr:`fault_reason`)."""
        return self._fault_reason is not None

    @property
    def fault_reason(self) -> str | None:
        """Why the protective stop happened, or None."""
        return self._fault_reason

    @property
    def steady(self) -> bool:
        """Whether the arm is at rest (like ur_rtde ``isSteady``)."""
        return self._mode in (_IDLE, _SETTLED)

    @property
    def target_position_base(self) -> FloatArray | None:
        """The servo target position, shape (3,), m, or None when there is none."""
        return None if self._target_pos is None else np.array(self._target_pos)

    def check(self) -> None:
        """Raise :class:`ArmFault` with the reason if the arm is in a protective stop."""
        if self._fault_reason is not None:
            raise ArmFault(self._fault_reason)

    def reachable(self, position_base: ArrayLike) -> bool:
        """Whether a flange position (base frame, m) lies in the reachable shell."""
        x, y, z = _as_position(position_base, "position_base")
        d = math.sqrt(x * x + y * y + z * z)
        return self._min_reach <= d <= self._max_reach

    # --- commands ------------------------------------------------------------------------------

    def servo_l(self, position_base: ArrayLike, rotation_base: ArrayLike) -> None:
        """Stream a new target pose (base frame); the newest target wins.

        Ignored during a protective stop. An unreachable target triggers one.
        """
        pos = _as_position(position_base, "position_base")
        rot = _as_rotation(rotation_base, "rotation_base")
        if self._fault_reason is not None:
            return
        x, y, z = pos
        d = math.sqrt(x * x + y * y + z * z)
        if not self._min_reach <= d <= self._max_reach:
            self._protective_stop(
                f"protective stop: target {d:.3f} m from the base origin is outside the "
                f"reachable shell [{self._min_reach}, {self._max_reach}] m"
            )
            return
        if self._mode == _SETTLED and pos == self._target_pos and rot == self._target_rot:
            return
        self._target_pos = pos
        self._target_rot = rot
        self._mode = _TRACK
        self._stop_final = False

    def stop(self) -> None:
        """Decelerate to rest at the maximum deceleration and drop the target (like stopL)."""
        self._target_pos = None
        self._target_rot = None
        self._mode = _STOPPING if self._mode in (_TRACK, _STOPPING) else _IDLE

    def unlock_protective_stop(self) -> None:
        """Clear a protective stop; the arm waits for a new target where it is."""
        self._fault_reason = None

    def _protective_stop(self, reason: str) -> None:
        self._fault_reason = reason
        self.stop()

    # --- simulation -----------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance the arm by ``dt_s`` seconds, running the servo ticks that fall inside."""
        if not dt_s >= 0.0:
            raise ValueError(f"dt_s: expected a non-negative time step, got {dt_s!r}")
        mode = self._mode
        if mode in (_IDLE, _SETTLED):
            # At rest: only keep the servo phase.
            self._keep_phase(dt_s)
            return
        remaining = dt_s
        while True:
            if self._until_tick <= _TICK_EPS_S:
                self._tick()
                self._until_tick += self._period
                if self._mode in (_IDLE, _SETTLED):
                    # Rested at this tick: nothing moves for the rest of the step (the
                    # ticks skipped meanwhile would have had nothing to do).
                    self._keep_phase(remaining)
                    return
            h = remaining if remaining < self._until_tick else self._until_tick
            self._integrate(h)
            remaining -= h
            self._until_tick -= h
            if self._until_tick <= _TICK_EPS_S and self._stop_final:
                # The last braking interval has ended: at rest, exactly; the rest of the
                # step only keeps the servo phase.
                self._rest()
                self._keep_phase(remaining)
                return
            if remaining <= _TICK_EPS_S:
                return

    def _keep_phase(self, dt_s: float) -> None:
        """Advance the servo phase by ``dt_s`` while nothing moves."""
        u = self._until_tick - dt_s
        if u < -_TICK_EPS_S:
            u += self._period * math.ceil((-_TICK_EPS_S - u) / self._period)
        self._until_tick = u

    def _integrate(self, h: float) -> None:
        """Move over ``h`` s at the current tick's constant accelerations."""
        vx, vy, vz = self._vel
        ax, ay, az = self._acc
        nvx, nvy, nvz = vx + ax * h, vy + ay * h, vz + az * h
        px, py, pz = self._pos
        hh = 0.5 * h
        self._pos = (px + (vx + nvx) * hh, py + (vy + nvy) * hh, pz + (vz + nvz) * hh)
        self._vel = (nvx, nvy, nvz)

        wx, wy, wz = self._w
        bx, by, bz = self._ang_acc
        nwx, nwy, nwz = wx + bx * h, wy + by * h, wz + bz * h
        self._w = (nwx, nwy, nwz)
        if wx or wy or wz or nwx or nwy or nwz:
            e = _exp9((wx + nwx) * hh, (wy + nwy) * hh, (wz + nwz) * hh)
            r = self._rot
            rot = (
                e[0] * r[0] + e[1] * r[3] + e[2] * r[6],
                e[0] * r[1] + e[1] * r[4] + e[2] * r[7],
                e[0] * r[2] + e[1] * r[5] + e[2] * r[8],
                e[3] * r[0] + e[4] * r[3] + e[5] * r[6],
                e[3] * r[1] + e[4] * r[4] + e[5] * r[7],
                e[3] * r[2] + e[4] * r[5] + e[5] * r[8],
                e[6] * r[0] + e[7] * r[3] + e[8] * r[6],
                e[6] * r[1] + e[7] * r[4] + e[8] * r[7],
                e[6] * r[2] + e[7] * r[5] + e[8] * r[8],
            )
            self._since_renorm += 1
            if self._since_renorm >= _RENORMALISE_EVERY:
                self._since_renorm = 0
                rot = _orthonormalise9(rot)
            self._rot = rot

    def _rest(self) -> None:
        self._vel = self._w = self._acc = self._ang_acc = (0.0, 0.0, 0.0)
        self._mode = _IDLE
        self._stop_final = False

    def _tick(self) -> None:
        """One servo tick: choose the velocities to reach by the next tick."""
        T = self._period
        vx, vy, vz = self._vel
        wx, wy, wz = self._w
        if self._mode == _STOPPING:
            cvx, cvy, cvz = _shrink(vx, vy, vz, self._amax_tick)
            cwx, cwy, cwz = _shrink(wx, wy, wz, self._alpha_tick)
            if not (cvx or cvy or cvz or cwx or cwy or cwz):
                if not (vx or vy or vz or wx or wy or wz):
                    self._rest()
                    return
                self._stop_final = True  # at rest when this interval ends
        else:
            tp = self._target_pos
            tr = self._target_rot
            assert tp is not None and tr is not None
            px, py, pz = self._pos
            d_actual = math.sqrt(px * px + py * py + pz * pz)
            inside = self._min_reach <= d_actual <= self._max_reach
            was_inside = self._inside
            self._inside = inside
            if was_inside and not inside:
                # Only leaving the shell faults, so that after an unlock the arm can be
                # servoed back in from where it came to rest.
                self._protective_stop(
                    f"protective stop: the flange reached {d_actual:.3f} m from the base origin, "
                    f"outside the reachable shell [{self._min_reach}, {self._max_reach}] m"
                )
                self._tick()
                return
            ex, ey, ez = tp[0] - px, tp[1] - py, tp[2] - pz
            e = math.sqrt(ex * ex + ey * ey + ez * ez)
            # Rotation error in the base frame: log(R_t R_aᵀ).
            r = self._rot
            rx, ry, rz = _log9(
                tr[0] * r[0] + tr[1] * r[1] + tr[2] * r[2],
                tr[0] * r[3] + tr[1] * r[4] + tr[2] * r[5],
                tr[0] * r[6] + tr[1] * r[7] + tr[2] * r[8],
                tr[3] * r[0] + tr[4] * r[1] + tr[5] * r[2],
                tr[3] * r[3] + tr[4] * r[4] + tr[5] * r[5],
                tr[3] * r[6] + tr[4] * r[7] + tr[5] * r[8],
                tr[6] * r[0] + tr[7] * r[1] + tr[8] * r[2],
                tr[6] * r[3] + tr[7] * r[4] + tr[8] * r[5],
                tr[6] * r[6] + tr[7] * r[7] + tr[8] * r[8],
            )
            th = math.sqrt(rx * rx + ry * ry + rz * rz)
            if (
                e < _SNAP_POSITION_M
                and th < _SNAP_ANGLE_RAD
                and vx * vx + vy * vy + vz * vz < _SNAP_SPEED_M_S**2
                and wx * wx + wy * wy + wz * wz < _SNAP_ANGULAR_SPEED_RAD_S**2
            ):
                self._pos = tp
                self._rot = tr
                self._vel = self._w = self._acc = self._ang_acc = (0.0, 0.0, 0.0)
                self._mode = _SETTLED
                return
            cvx, cvy, cvz = _servo(
                ex, ey, ez, e, vx, vy, vz, self._k, self._vmax, self._a, T, self._amax_tick
            )
            cwx, cwy, cwz = _servo(
                rx, ry, rz, th, wx, wy, wz, self._k, self._wmax, self._alpha, T, self._alpha_tick
            )
        inv_t = 1.0 / T
        self._acc = ((cvx - vx) * inv_t, (cvy - vy) * inv_t, (cvz - vz) * inv_t)
        self._ang_acc = ((cwx - wx) * inv_t, (cwy - wy) * inv_t, (cwz - wz) * inv_t)


def _shrink(x: float, y: float, z: float, by: float) -> tuple[float, float, float]:
    """The vector with its norm reduced by ``by`` (to zero at most)."""
    n = math.sqrt(x * x + y * y + z * z)
    if n <= by:
        return 0.0, 0.0, 0.0
    f = 1.0 - by / n
    return x * f, y * f, z * f


def _servo(
    ex: float,
    ey: float,
    ez: float,
    e: float,
    vx: float,
    vy: float,
    vz: float,
    k: float,
    vmax: float,
    a: float,
    T: float,
    dv_max: float,
) -> tuple[float, float, float]:
    """The next tick's velocity: toward the error ``e`` (norm ``e``) with look-ahead gain
    ``k``, capped by ``vmax`` and the braking speed, changed by at most ``dv_max``."""
    if e > 0.0:
        # Braking speed: the speed s reached by the next tick (ramping from the current speed
        # along e) must leave the stopping distance s²/2a. For straight ramps the distance
        # balance s²/2a + s·T/2 = e − v_along·T/2 is exact; the other half tick (s·T) is a
        # margin for approaches whose direction still turns.
        v_along = (vx * ex + vy * ey + vz * ez) / e
        room = e - 0.5 * v_along * T
        s_brake = math.sqrt(a * a * T * T + 2.0 * a * room) - a * T if room > 0.0 else 0.0
        s = k * e
        if s > vmax:
            s = vmax
        if s > s_brake:
            s = s_brake
        f = s / e
        dx, dy, dz = ex * f - vx, ey * f - vy, ez * f - vz
    else:
        dx, dy, dz = -vx, -vy, -vz
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n > dv_max:
        f = dv_max / n
        dx, dy, dz = dx * f, dy * f, dz * f
    return vx + dx, vy + dy, vz + dz
