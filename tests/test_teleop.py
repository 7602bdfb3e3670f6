"""Jog commands: validation, direction mapping, the dead-man timeout and replacement."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from algorithms.actuation import field_rotation_axis
from algorithms.teleop import (
    MAX_JOG_DURATION_S,
    MAX_JOG_SPEED_M_S,
    JogCommand,
    JogMapper,
    TeleopSettings,
    TeleopTarget,
)

D = 0.15
CAPSULE = np.array([0.02, -0.01, 0.10])
HEADING = np.array([math.cos(0.5), math.sin(0.5), 0.0])
ABOVE = CAPSULE + np.array([0.0, 0.0, D])


def _run(mapper: JogMapper, t_end: float, dt: float = 0.01, t0: float = 0.0) -> TeleopTarget:
    """Updates with a capsule that stays put and an arm that tracks the target exactly."""
    actuator = ABOVE.copy()
    target = None
    for t in np.arange(t0, t_end + 1e-9, dt):
        target = mapper.update(float(t), CAPSULE, HEADING, actuator)
        assert target is not None
        actuator = target.actuator_center
    assert target is not None
    return target


def _lead_offset(target: TeleopTarget) -> np.ndarray:
    return target.lead_point - CAPSULE


@pytest.mark.parametrize(
    ("field", "kwargs", "match"),
    [
        ("speed", {"speed_m_s": 0.0}, "speed_m_s"),
        ("speed", {"speed_m_s": MAX_JOG_SPEED_M_S * 1.01}, "speed_m_s"),
        ("duration", {"duration_s": -0.1}, "duration_s"),
        ("duration", {"duration_s": MAX_JOG_DURATION_S + 0.01}, "duration_s"),
        ("direction", {"direction": "sideways"}, "direction"),
        ("direction", {"direction": np.array([1.0, 1.0, 0.0])}, "unit"),
        ("direction", {"direction": np.array([1.0, 0.0])}, "direction"),
    ],
)
def test_command_validation_names_the_field(field: str, kwargs: dict[str, Any], match: str) -> None:
    args: dict[str, Any] = {
        "direction": "forward",
        "speed_m_s": 0.002,
        "duration_s": 0.3,
        "issued_t_s": 0.0,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        JogCommand(**args)


def test_limits_are_inclusive_and_a_stricter_mapper_rejects_more() -> None:
    JogCommand("up", MAX_JOG_SPEED_M_S, MAX_JOG_DURATION_S, 0.0)  # the limits themselves pass
    mapper = JogMapper(TeleopSettings(max_speed_m_s=0.001))
    with pytest.raises(ValueError, match="speed_m_s"):
        mapper.submit(JogCommand("forward", 0.002, 0.3, 0.0))


def test_no_command_no_target() -> None:
    assert JogMapper().update(0.0, CAPSULE, HEADING, ABOVE) is None


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("forward", HEADING),
        ("backward", -HEADING),
        ("left", np.array([-HEADING[1], HEADING[0], 0.0])),  # ẑ × ĥ
        ("right", np.array([HEADING[1], -HEADING[0], 0.0])),
    ],
)
def test_horizontal_jogs_move_the_lead_point_at_the_jog_speed(
    name: str, expected: np.ndarray
) -> None:
    speed, duration = 0.004, 0.5
    mapper = JogMapper()
    mapper.submit(JogCommand(name, speed, duration, 0.0))
    target = _run(mapper, 0.3)
    # 0.3 s into the jog the lead point has moved 0.3 s × speed along the expected direction.
    np.testing.assert_allclose(_lead_offset(target), 0.3 * speed * expected, atol=1e-12)
    # The actuator leans that way by β = atan(offset / d), at distance d (ref §3.2).
    r = target.actuator_center - CAPSULE
    assert np.linalg.norm(r) == pytest.approx(D)
    beta = math.atan2(0.3 * speed, D)
    np.testing.assert_allclose(
        r, D * (math.sin(beta) * expected + math.cos(beta) * np.array([0, 0, 1])), atol=1e-12
    )
    # The spin axis rolls the capsule about its heading.
    r_hat = -r / np.linalg.norm(r)
    assert field_rotation_axis(r_hat, target.spin_axis) @ HEADING == pytest.approx(1.0)
    assert target.moving and target.rotate and not target.deadman_expired


def test_up_and_down_change_the_distance_within_limits() -> None:
    settings = TeleopSettings()
    mapper = JogMapper(settings)
    mapper.submit(JogCommand("up", 0.005, 0.4, 0.0))
    target = _run(mapper, 0.2)
    assert target.distance_m == pytest.approx(D + 0.2 * 0.005)
    np.testing.assert_allclose(
        target.actuator_center, CAPSULE + np.array([0.0, 0.0, target.distance_m]), atol=1e-12
    )
    # Held down far longer than the range allows: the distance stops at the lower limit.
    t = 0.2
    actuator = target.actuator_center
    held: TeleopTarget | None = target
    for _ in range(30):
        mapper.submit(JogCommand("down", 0.005, 0.5, t))
        for _ in range(10):
            t += 0.05
            held = mapper.update(t, CAPSULE, HEADING, actuator)
            assert held is not None
            actuator = held.actuator_center
    assert held is not None
    assert held.distance_m == pytest.approx(settings.min_distance_m)


def test_vector_direction_splits_into_lead_and_height() -> None:
    v = np.array([0.6, 0.0, 0.8])
    mapper = JogMapper()
    mapper.submit(JogCommand(v, 0.005, 0.5, 0.0))
    target = _run(mapper, 0.4)
    np.testing.assert_allclose(_lead_offset(target), [0.4 * 0.005 * 0.6, 0.0, 0.0], atol=1e-12)
    assert target.distance_m == pytest.approx(D + 0.4 * 0.005 * 0.8)


def test_deadman_stops_an_unrenewed_command_within_its_duration() -> None:
    speed, duration = 0.005, 0.5
    mapper = JogMapper()
    mapper.submit(JogCommand("forward", speed, duration, 0.0))
    at_expiry = _run(mapper, 0.7, dt=0.03)
    # Motion is integrated exactly up to the command's end: speed × duration, no more.
    assert np.linalg.norm(_lead_offset(at_expiry)) == pytest.approx(speed * duration)
    assert at_expiry.deadman_expired and not at_expiry.moving and not at_expiry.rotate
    assert mapper.deadman_expired
    # Later updates hold the target even though the capsule moves on.
    later = mapper.update(5.0, CAPSULE + 0.01 * HEADING, HEADING, at_expiry.actuator_center)
    assert later is not None
    np.testing.assert_array_equal(later.actuator_center, at_expiry.actuator_center)
    assert later.deadman_expired


def test_rotation_may_continue_while_holding() -> None:
    mapper = JogMapper(TeleopSettings(rotate_while_holding=True))
    mapper.submit(JogCommand("forward", 0.002, 0.1, 0.0))
    target = _run(mapper, 0.3)
    assert target.deadman_expired and target.rotate


def test_renewal_keeps_it_moving_and_a_newer_command_replaces_the_old() -> None:
    speed = 0.002
    mapper = JogMapper()
    actuator = ABOVE.copy()
    # A hold-to-move client resends every 0.1 s for 2 s: the motion lasts 2 s, not 0.5 s,
    # and does not pile up (each resend replaces the previous command).
    target = None
    for k in range(201):
        t = 0.01 * k
        if k % 10 == 0 and t < 2.0 - 1e-9:
            assert mapper.submit(JogCommand("forward", speed, 0.5, t))
        target = mapper.update(t, CAPSULE, HEADING, actuator)
        assert target is not None and target.moving
        actuator = target.actuator_center
    assert target is not None
    np.testing.assert_allclose(_lead_offset(target), 2.0 * speed * HEADING, atol=1e-12)
    # A different command replaces it at once: backward from t = 2.0.
    mapper.submit(JogCommand("backward", speed, 0.2, 2.0))
    target = _run(mapper, 2.5, t0=2.01)
    np.testing.assert_allclose(_lead_offset(target), (2.0 - 0.2) * speed * HEADING, atol=1e-12)
    assert target.deadman_expired
    # A command older than the one in force is stale and ignored.
    assert not mapper.submit(JogCommand("left", speed, 0.5, 1.0))


def test_a_stuck_capsule_caps_the_lean() -> None:
    settings = TeleopSettings(max_lead_angle_deg=30.0)
    mapper = JogMapper(settings)
    actuator = ABOVE.copy()
    target = None
    # 50 s at 5 mm/s would be 25 cm; the capsule never moves. A jog every 0.5 s, updates at
    # the control rate (20 Hz: a late update does not catch a jog up, max_catch_up_s).
    for k in range(1000):
        t = 0.05 * k
        if k % 10 == 0:
            mapper.submit(JogCommand("forward", 0.005, 0.5, t))
        target = mapper.update(t + 0.05, CAPSULE, HEADING, actuator)
        assert target is not None
        actuator = target.actuator_center
    assert target is not None
    r = target.actuator_center - CAPSULE
    assert math.degrees(math.acos(r[2] / np.linalg.norm(r))) == pytest.approx(30.0)


def test_time_must_not_go_backward() -> None:
    mapper = JogMapper()
    mapper.update(1.0, CAPSULE, HEADING, ABOVE)
    with pytest.raises(ValueError, match="backward"):
        mapper.update(0.5, CAPSULE, HEADING, ABOVE)


def test_a_jog_from_rest_starts_where_the_actuator_is() -> None:
    # An actuator leaning 10° back (e.g. left there by another controller): no jump.
    beta = np.radians(-10.0)
    actuator = CAPSULE + D * (np.sin(beta) * HEADING + np.cos(beta) * np.array([0.0, 0.0, 1.0]))
    mapper = JogMapper()
    mapper.submit(JogCommand("forward", 0.005, 0.5, 0.0))
    first = mapper.update(0.0, CAPSULE, HEADING, actuator)
    assert first is not None
    np.testing.assert_allclose(first.actuator_center, actuator, atol=1e-12)
    step = mapper.update(0.01, CAPSULE, HEADING, first.actuator_center)
    assert step is not None
    assert np.linalg.norm(step.actuator_center - actuator) < 0.005 * 0.01 * 1.01


def test_a_late_update_does_not_catch_a_jog_up_past_the_deadman() -> None:
    # The controller stopped updating (the capsule was not localized) while a jog ran; the
    # first update after its end must not carry out the rest of it.
    mapper = JogMapper()
    speed = 0.002
    mapper.submit(JogCommand("forward", speed, 0.5, 0.0))
    before = mapper.update(0.05, CAPSULE, HEADING, ABOVE)
    assert before is not None
    after = mapper.update(2.0, CAPSULE, HEADING, before.actuator_center)
    assert after is not None and after.deadman_expired
    np.testing.assert_allclose(after.actuator_center, before.actuator_center, atol=1e-12)
    # Within the catch-up window the motion is carried out as before.
    mapper = JogMapper()
    mapper.submit(JogCommand("forward", speed, 0.5, 0.0))
    start = mapper.update(0.0, CAPSULE, HEADING, ABOVE)
    moved = mapper.update(0.08, CAPSULE, HEADING, ABOVE)
    assert start is not None and moved is not None
    np.testing.assert_allclose(
        _lead_offset(moved) - _lead_offset(start), 0.08 * speed * HEADING, atol=1e-12
    )


def test_a_stricter_dead_man_window_refuses_a_longer_jog() -> None:
    # A deployment's shorter window must apply to every command it accepts, not just the
    # module's 0.5 s: a jog of 0.5 s would keep moving 0.3 s past a 0.2 s dead-man.
    mapper = JogMapper(TeleopSettings(max_duration_s=0.2))
    with pytest.raises(ValueError, match="duration_s"):
        mapper.submit(JogCommand("forward", 0.002, 0.5, 0.0))
    assert mapper.active_command is None  # refused, not queued
    assert mapper.submit(JogCommand("forward", 0.002, 0.2, 0.0))  # the limit itself passes


@pytest.mark.parametrize(
    ("field", "value"),
    [("max_speed_m_s", MAX_JOG_SPEED_M_S * 1.01), ("max_duration_s", MAX_JOG_DURATION_S + 0.01)],
)
def test_settings_may_not_loosen_the_module_limits(field: str, value: float) -> None:
    # A deployment may be stricter than the module's limits, never looser.
    with pytest.raises(ValueError, match=field):
        TeleopSettings(**{field: value})  # type: ignore[arg-type]


def test_up_stops_at_the_upper_distance_limit() -> None:
    # Held up far longer than the range allows (15 s at 5 mm/s would be 7.5 cm, 2.5 cm past
    # 20 cm): the distance stops at the limit, where the field can still hold the capsule.
    settings = TeleopSettings()
    mapper = JogMapper(settings)
    t, actuator = 0.0, ABOVE.copy()
    held: TeleopTarget | None = None
    for _ in range(30):
        mapper.submit(JogCommand("up", 0.005, 0.5, t))
        for _ in range(10):
            t += 0.05
            held = mapper.update(t, CAPSULE, HEADING, actuator)
            assert held is not None
            actuator = held.actuator_center
            assert held.distance_m <= settings.max_distance_m
    assert held is not None
    assert held.distance_m == pytest.approx(settings.max_distance_m)
    np.testing.assert_allclose(
        held.actuator_center, CAPSULE + np.array([0.0, 0.0, settings.max_distance_m]), atol=1e-12
    )


@pytest.mark.parametrize(
    ("where", "distance", "lean_deg"),
    [
        ("too far", 0.25, 0.0),  # parked above the 20 cm range
        ("too close", 0.08, 0.0),  # below 12 cm: the attraction presses the capsule up
        ("leaning past the limit", D, 60.0),
        ("beside the capsule", D, 90.0),
        ("below the capsule", D, 120.0),
    ],
)
def test_a_jog_from_outside_the_limits_targets_inside_them_from_its_first_update(
    where: str, distance: float, lean_deg: float
) -> None:
    # An actuator left outside the tele-operation envelope (by another controller, or by the
    # station): the jog's very first target, before any motion is integrated, is already
    # within the distance range and the lean limit; the jog never holds it outside.
    settings = TeleopSettings()
    beta = math.radians(lean_deg)
    actuator = CAPSULE + distance * (
        math.sin(beta) * HEADING + math.cos(beta) * np.array([0.0, 0.0, 1.0])
    )
    mapper = JogMapper(settings)
    mapper.submit(JogCommand("forward", 0.005, 0.5, 0.0))
    for t in (0.0, 0.01):  # at the issue time (nothing moved yet), then one step on
        target = mapper.update(t, CAPSULE, HEADING, actuator)
        assert target is not None and target.moving
        r = target.actuator_center - CAPSULE
        d = float(np.linalg.norm(r))
        assert settings.min_distance_m - 1e-12 <= d <= settings.max_distance_m + 1e-12, where
        assert target.distance_m == pytest.approx(d)
        lean = math.degrees(math.acos(r[2] / d))
        assert lean <= settings.max_lead_angle_deg + 1e-9, where
        # It leans the way the actuator was (forward), not some other way.
        if lean_deg > 0.0:
            assert r @ HEADING > 0.0
        actuator = target.actuator_center


def test_the_deadman_flag_rises_exactly_at_the_end_of_the_command() -> None:
    # The UI and the daemon read the flag to know the target holds: it must not lag the end.
    mapper = JogMapper()
    cmd = JogCommand("forward", 0.002, 0.3, 1.0)
    mapper.submit(cmd)
    before = mapper.update(cmd.end_t_s - 1e-3, CAPSULE, HEADING, ABOVE)
    assert before is not None and before.moving and not before.deadman_expired
    assert not mapper.deadman_expired
    at_end = mapper.update(cmd.end_t_s, CAPSULE, HEADING, before.actuator_center)
    assert at_end is not None and not at_end.moving
    assert at_end.deadman_expired and mapper.deadman_expired
