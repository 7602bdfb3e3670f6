"""The reference the MPC tracks: positions and velocities along the path over the horizon.

The path is truncated between the capsule (``s_now``) and the goal (``s_goal``): the
reference starts at the capsule's place on the path and moves toward the goal with a speed
profile that cruises and then decelerates to stop exactly there [A]::

    speed(d) = min(v_cruise, √(2 a d)),    d = arc length still to go

so the deceleration is a constant ``a`` over the braking distance v_cruise²/2a (4.5 mm at the
defaults). Because the speed depends only on the distance to go, the reference computed at
the next step from wherever the capsule then is lies on the same profile. If the goal lies
behind the capsule (``s_goal < s_now``) the reference runs backward along the path, and its
velocity points along the negative tangent.

The path is any object with ``point(s) -> (3,)``, ``tangent(s) -> (3,)`` and ``length_m``
(``s`` in [0, 1] the normalised arc length, so that metres along the path are Δs·length_m;
the tangent need not be unit length), or a plain callable ``c(s) -> (3,)``, whose tangent
is then taken by central differences and its length from a 256-segment polyline.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from algorithms.settings_checks import finite_vector3

FloatArray = NDArray[np.float64]

DEFAULT_CRUISE_SPEED_M_S = 0.003
"""[A] 3 mm/s: ref §8 suggests 2–3 mm/s; RRMA propulsion averaged 2.48 mm/s in pig colon."""
DEFAULT_DECEL_M_S2 = 0.001
"""[A] 1 mm/s²: stops from cruise in 3 s over 4.5 mm, so the last few millimetres are
approached slowly (the final accuracy is the figure of merit, ref §8)."""


@runtime_checkable
class PathLike(Protocol):
    """What the reference needs of a path (``algorithms.path`` provides it)."""

    @property
    def length_m(self) -> float: ...

    def point(self, s: float) -> FloatArray: ...

    def tangent(self, s: float) -> FloatArray: ...


@runtime_checkable
class _VectorPath(Protocol):
    """A path whose ``point`` and ``tangent`` also take an array of s (such as
    :class:`algorithms.path.Path`), returning one row per value."""

    vectorised_queries: bool

    def point(self, s: Any) -> Any: ...

    def tangent(self, s: Any) -> Any: ...


class _CallablePath:
    """A :class:`PathLike` view of a plain ``c(s) -> (3,)``."""

    _SEGMENTS = 256
    _STEP = 1e-4

    def __init__(self, curve: Callable[[float], Any]) -> None:
        self._curve = curve
        points = np.array([self.point(float(s)) for s in np.linspace(0.0, 1.0, self._SEGMENTS + 1)])
        self._length = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))

    @property
    def length_m(self) -> float:
        return self._length

    def point(self, s: float) -> FloatArray:
        return finite_vector3(self._curve(s), "path(s)")

    def tangent(self, s: float) -> FloatArray:
        lo, hi = max(s - self._STEP, 0.0), min(s + self._STEP, 1.0)
        return (self.point(hi) - self.point(lo)) / (hi - lo)


def horizon_reference(
    path: PathLike | Callable[[float], Any],
    s_now: float,
    s_goal: float,
    horizon: int,
    dt_s: float,
    cruise_speed_m_s: float = DEFAULT_CRUISE_SPEED_M_S,
    decel_m_s2: float = DEFAULT_DECEL_M_S2,
) -> tuple[FloatArray, FloatArray]:
    """Reference positions and velocities at t, t+Δt, ..., t+NΔt along the path.

    Parameters
    ----------
    path : PathLike or callable
        See the module docstring.
    s_now : float
        The capsule's place on the path (normalised arc length, [0, 1]): usually the
        projection of its position.
    s_goal : float
        The goal (normalised arc length, [0, 1]); ahead of or behind ``s_now``.
    horizon : int
        N, the number of steps; N+1 rows are returned.
    dt_s : float
        Step Δt, s.
    cruise_speed_m_s : float
        Speed away from the goal, m/s.
    decel_m_s2 : float
        Constant deceleration into the goal, m/s².

    Returns
    -------
    positions_m : ndarray, shape (N+1, 3)
        Points on the path, row 0 at ``s_now``; they never pass the goal.
    velocities_m_s : ndarray, shape (N+1, 3)
        Speed times the unit tangent (negated when running backward); zero at the goal.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
    for name, value in (
        ("dt_s", dt_s),
        ("cruise_speed_m_s", cruise_speed_m_s),
        ("decel_m_s2", decel_m_s2),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive number, got {value!r}")
    for name, value in (("s_now", s_now), ("s_goal", s_goal)):
        if not (math.isfinite(value) and -1e-9 <= value <= 1.0 + 1e-9):
            raise ValueError(f"{name}: expected a normalised arc length in [0, 1], got {value!r}")
    s_now = min(max(float(s_now), 0.0), 1.0)
    s_goal = min(max(float(s_goal), 0.0), 1.0)
    curve: PathLike = path if isinstance(path, PathLike) else _CallablePath(path)
    length = float(curve.length_m)
    if not (math.isfinite(length) and length > 0):
        raise ValueError(f"path.length_m: expected a positive length, got {length!r}")

    sign = 1.0 if s_goal >= s_now else -1.0
    to_go = abs(s_goal - s_now) * length
    times: FloatArray = dt_s * np.arange(horizon + 1, dtype=np.float64)
    travelled, speed = speed_profile(times, to_go, cruise_speed_m_s, decel_m_s2)
    s = s_now + sign * travelled / length
    # Clamp the last rounding error so the reference never passes the goal.
    s = np.clip(s, min(s_now, s_goal), max(s_now, s_goal))
    if isinstance(curve, _VectorPath):
        # One vectorised evaluation instead of N+1 (the MPC asks for this every step).
        vector_path: _VectorPath = curve
        pts: FloatArray = np.asarray(vector_path.point(s), dtype=np.float64)
        tangents: FloatArray = np.asarray(vector_path.tangent(s), dtype=np.float64)
        if pts.shape == (horizon + 1, 3) and tangents.shape == (horizon + 1, 3):
            norms = np.linalg.norm(tangents, axis=1)
            if not (np.all(np.isfinite(pts)) and np.all(norms > 0.0)):
                raise ValueError("path.point/tangent: not finite, or a zero tangent")
            vels: FloatArray = (sign * speed / norms)[:, None] * tangents
            return pts, vels
    positions = np.empty((horizon + 1, 3))
    velocities = np.empty((horizon + 1, 3))
    for k, s_k in enumerate(s):
        positions[k] = finite_vector3(curve.point(float(s_k)), "path.point(s)")
        tangent = finite_vector3(curve.tangent(float(s_k)), "path.tangent(s)")
        norm = float(np.linalg.norm(tangent))
        if norm == 0.0:
            raise ValueError(f"path.tangent({s_k:.6g}) is zero: the path has no direction there")
        velocities[k] = (sign * speed[k] / norm) * tangent
    return positions, velocities


def speed_profile(
    times: FloatArray, distance: float, cruise: float, decel: float
) -> tuple[FloatArray, FloatArray]:
    """Distance travelled and speed at ``times`` on the cruise-then-brake profile.

    Starting at the speed min(cruise, √(2 a D)) with D still to go, the speed is
    min(cruise, √(2 a d)) of the distance d left: a cruise phase, then constant deceleration
    to rest at D.
    """
    braking = cruise * cruise / (2.0 * decel)
    if distance > braking:
        t_cruise = (distance - braking) / cruise
        v_start = cruise
    else:
        t_cruise = 0.0
        v_start = math.sqrt(2.0 * decel * distance)
    t_brake = v_start / decel
    in_cruise = times <= t_cruise
    tau = np.clip(times - t_cruise, 0.0, t_brake)
    travelled = np.where(
        in_cruise,
        v_start * times,
        v_start * t_cruise + v_start * tau - 0.5 * decel * tau * tau,
    )
    speed = np.where(in_cruise, v_start, v_start - decel * tau)
    return np.minimum(travelled, distance), np.maximum(speed, 0.0)
