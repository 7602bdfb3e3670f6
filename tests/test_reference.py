"""The MPC's reference over the horizon: on the path, cruising, braking into the goal."""

from __future__ import annotations

import math

import numpy as np
import pytest

from algorithms.reference import horizon_reference

CRUISE = 0.003
DECEL = 0.001
DT = 0.1
N = 15


class Line:
    """A straight path, with a tangent of arbitrary (non-unit) length."""

    def __init__(self, start: list[float], direction: list[float], length_m: float) -> None:
        self.start = np.array(start, dtype=float)
        self.unit = np.array(direction, dtype=float) / np.linalg.norm(direction)
        self._length = length_m

    @property
    def length_m(self) -> float:
        return self._length

    def point(self, s: float) -> np.ndarray:
        return self.start + s * self._length * self.unit

    def tangent(self, s: float) -> np.ndarray:
        return 7.0 * self.unit  # d point/ds would be length × unit; any length must do


class Circle:
    """A horizontal arc of radius r from angle 0 to ``angle``."""

    def __init__(self, radius_m: float, angle_rad: float) -> None:
        self.r, self.a = radius_m, angle_rad

    @property
    def length_m(self) -> float:
        return self.r * self.a

    def point(self, s: float) -> np.ndarray:
        return self.r * np.array([math.cos(s * self.a), math.sin(s * self.a), 0.0])

    def tangent(self, s: float) -> np.ndarray:
        return np.array([-math.sin(s * self.a), math.cos(s * self.a), 0.0])


def _along(line: Line, points: np.ndarray) -> np.ndarray:
    return (points - line.start) @ line.unit


def test_cruise_far_from_the_goal() -> None:
    line = Line([0.01, 0.02, 0.1], [1.0, 2.0, 0.5], 0.1)
    pos, vel = horizon_reference(line, 0.2, 0.9, N, DT, CRUISE, DECEL)
    assert pos.shape == vel.shape == (N + 1, 3)
    np.testing.assert_allclose(pos[0], line.point(0.2), atol=1e-15)
    # On the path, spaced by cruise × Δt, moving at the cruise speed along the unit tangent.
    off_path = pos - line.start - np.outer(_along(line, pos), line.unit)
    np.testing.assert_allclose(off_path, 0.0, atol=1e-15)
    np.testing.assert_allclose(np.diff(_along(line, pos)), CRUISE * DT, rtol=1e-12)
    np.testing.assert_allclose(vel, np.broadcast_to(CRUISE * line.unit, vel.shape), rtol=1e-12)


def test_braking_into_the_goal_at_constant_deceleration() -> None:
    """2 mm to go, under the 4.5 mm braking distance: the speed is √(2 a d) of the distance
    d left, the velocity differences are −a Δt, and the reference stops at the goal."""
    line = Line([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.1)
    goal = 0.52
    pos, vel = horizon_reference(line, 0.5, goal, 40, DT, CRUISE, DECEL)
    to_go = goal * 0.1 - pos[:, 0]
    speed = vel[:, 0]
    np.testing.assert_allclose(speed, np.sqrt(2.0 * DECEL * to_go), atol=1e-12)
    moving = speed > 0
    np.testing.assert_allclose(np.diff(speed)[moving[1:]], -DECEL * DT, rtol=1e-9)
    assert np.all(np.diff(pos[:, 0]) >= 0)
    assert pos[:, 0].max() <= goal * 0.1 + 1e-15
    np.testing.assert_allclose(pos[-1], line.point(goal), atol=1e-15)
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-15)


def test_next_step_reference_continues_this_one() -> None:
    """The speed depends only on the distance to go, so the reference made one step later
    from the point reached lies on the same profile (cruise, the switch to braking, rest)."""
    line = Line([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 0.2)
    s_now, goal = 0.5, 0.5 + 0.006 / 0.2  # 6 mm to go: cruise, then brake, then rest
    pos, vel = horizon_reference(line, s_now, goal, 40, DT, CRUISE, DECEL)
    s_next = float(_along(line, pos[1:2])[0]) / 0.2
    pos2, vel2 = horizon_reference(line, s_next, goal, 39, DT, CRUISE, DECEL)
    np.testing.assert_allclose(pos2, pos[1:], atol=1e-12)
    np.testing.assert_allclose(vel2, vel[1:], atol=1e-12)


def test_goal_behind_runs_backward() -> None:
    line = Line([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.1)
    pos, vel = horizon_reference(line, 0.6, 0.1, N, DT, CRUISE, DECEL)
    assert np.all(np.diff(pos[:, 0]) < 0)
    np.testing.assert_allclose(vel, np.broadcast_to([-CRUISE, 0.0, 0.0], vel.shape), rtol=1e-12)


def test_at_the_goal_it_holds_still() -> None:
    line = Line([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.1)
    pos, vel = horizon_reference(line, 0.4, 0.4, N, DT, CRUISE, DECEL)
    np.testing.assert_allclose(pos, np.broadcast_to(line.point(0.4), pos.shape))
    np.testing.assert_allclose(vel, 0.0)


def test_on_a_curve_it_follows_the_arc() -> None:
    circle = Circle(0.04, 1.25)
    pos, vel = horizon_reference(circle, 0.1, 0.9, N, DT, CRUISE, DECEL)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=1), 0.04, rtol=1e-12)
    angles = np.unwrap(np.arctan2(pos[:, 1], pos[:, 0]))
    np.testing.assert_allclose(np.diff(angles) * 0.04, CRUISE * DT, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(vel, axis=1), CRUISE, rtol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", vel, pos), 0.0, atol=1e-15)


def test_a_plain_callable_is_a_path_too() -> None:
    """Length from a 256-segment polyline: exact for a line; tangent by differences."""
    line = Line([0.0, 0.01, 0.0], [1.0, 1.0, 0.0], 0.08)
    expected = horizon_reference(line, 0.3, 0.8, N, DT, CRUISE, DECEL)
    got = horizon_reference(line.point, 0.3, 0.8, N, DT, CRUISE, DECEL)
    np.testing.assert_allclose(got[0], expected[0], atol=1e-12)
    np.testing.assert_allclose(got[1], expected[1], atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"s_now": 1.2}, "s_now"),
        ({"s_goal": -0.1}, "s_goal"),
        ({"horizon": 0}, "horizon"),
        ({"dt_s": 0.0}, "dt_s"),
        ({"cruise_speed_m_s": -1.0}, "cruise_speed_m_s"),
        ({"decel_m_s2": math.nan}, "decel_m_s2"),
    ],
)
def test_bad_arguments_are_named(kwargs: dict[str, float], match: str) -> None:
    args = {"s_now": 0.2, "s_goal": 0.8, "horizon": N, "dt_s": DT} | kwargs
    with pytest.raises(ValueError, match=match):
        horizon_reference(Line([0, 0, 0], [1, 0, 0], 0.1), **args)  # type: ignore[arg-type]


def test_a_path_without_direction_is_rejected() -> None:
    class Stuck(Line):
        def tangent(self, s: float) -> np.ndarray:
            return np.zeros(3)

    with pytest.raises(ValueError, match="tangent"):
        horizon_reference(Stuck([0, 0, 0], [1, 0, 0], 0.1), 0.2, 0.8, N, DT)
