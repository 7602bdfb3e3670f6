"""Automatic propulsion against a tiny kinematic capsule that moves at the commanded lead."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest

from algorithms.actuation import field_rotation_axis
from algorithms.actuation_force import ActuationStrategy
from algorithms.propulsion import AutomaticPropulsion, PropulsionSettings, PropulsionStep

X = np.array([1.0, 0.0, 0.0])
RATE_HZ = 25.0
GAIN_PER_S = 0.04
"""The fake capsule's speed along its line per metre of horizontal actuator lead: 3 mm/s at
15 cm and 30°, inside the governor's dead band (1–10 mm/s) so β is held there."""


class Tick(NamedTuple):
    t: float
    p: np.ndarray
    lead: float
    step: PropulsionStep


def _run(
    ap: AutomaticPropulsion,
    duration_s: float,
    blocked: tuple[float, float] = (1.0, -1.0),
    start: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
) -> list[Tick]:
    """Step AP against a capsule on the x line; it does not move inside ``blocked`` (x, m;
    empty by default).

    The heading is given with a random sign (the localizer's axis has none) and withheld for
    the first 0.2 s; the velocity is the model's (the "estimate")."""
    rng = rng or np.random.default_rng(0)
    p = np.array([0.0, 0.0, 0.08]) if start is None else start.copy()
    v = np.zeros(3)
    log: list[Tick] = []
    for k in range(int(duration_s * RATE_HZ)):
        t = k / RATE_HZ
        heading = None if t < 0.2 else X * rng.choice([-1.0, 1.0])
        step = ap.step(t, p, np.array([0.0, 0.0, 1.0]), heading, v if t > 0 else None)
        lead = float((step.command.center_m - p) @ X)
        speed = 0.0 if blocked[0] <= p[0] <= blocked[1] else GAIN_PER_S * lead
        v = speed * X
        log.append(Tick(t, p.copy(), lead, step))
        p = p + v / RATE_HZ
    return log


def test_free_capsule_is_led_forward_at_the_set_lead() -> None:
    ap = AutomaticPropulsion(X)
    log = _run(ap, 15.0)
    # Parked straight above at the start, then ahead on every step.
    assert log[0].lead == pytest.approx(0.0, abs=1e-12)
    assert all(entry.lead > 0.0 for entry in log[1:])
    cfg = ap.settings
    # The lean is reached at the arm speed cap, then held (the governor trimmed it up a little
    # while the capsule was slow at the start): the lead is d·sin β, ~3 mm/s of travel.
    beta = ap.lead_angle_rad
    assert math.radians(cfg.lead_angle_deg) <= beta < math.radians(cfg.max_lead_angle_deg)
    assert log[-1].lead == pytest.approx(cfg.distance_m * math.sin(beta), abs=1e-3)
    assert log[-1].p[0] > 0.025
    last = log[-1].step
    assert last.state == "propel"
    # The field at the capsule rolls it about its own axis.
    cmd = last.command
    r = log[-1].p - cmd.center_m
    r_hat = r / np.linalg.norm(r)
    axis = field_rotation_axis(r_hat, cmd.spin_axis)
    assert abs(axis @ X) == pytest.approx(1.0, abs=1e-9)
    assert np.linalg.norm(r) == pytest.approx(cfg.distance_m)


def test_stall_raises_the_lead_then_sweeps_the_heading_until_motion_resumes() -> None:
    cfg = PropulsionSettings()
    ap = AutomaticPropulsion(X, settings=cfg)
    # Blocked from the start for 14 s worth of stepping, then free (the block ends at x = 0).
    log = _run(ap, 16.0, blocked=(-1.0, 0.0))
    beta = np.degrees([e.step.lead_angle_rad for e in log])
    t = np.array([e.t for e in log])
    # At the first stall (2 s) β jumps by the 10° step on top of the governor's slow trim.
    before, after = beta[t < cfg.stall_time_s].max(), beta[t >= cfg.stall_time_s + 0.05][0]
    assert after - before >= cfg.stall_lead_step_deg - 1e-9
    assert beta.max() == pytest.approx(cfg.max_lead_angle_deg)
    states = [e.step.state for e in log]
    assert "stalled" in states
    offsets = np.degrees([e.step.sweep_offset_rad for e in log])
    assert set(np.round(offsets[offsets != 0.0])) == {15.0, -15.0}
    # The swept heading really turns the lead direction.
    swept = [e for e in log if e.step.sweep_offset_rad != 0.0]
    h = swept[0].step.heading
    assert math.degrees(math.atan2(abs(h[1]), h[0])) == pytest.approx(15.0, abs=1e-6)
    # The block never releases (the capsule stays at x = 0 inside it): still sweeping at the end.
    assert states[-1] == "sweep"


def test_sweep_ends_when_the_capsule_moves_again() -> None:
    ap = AutomaticPropulsion(X)
    p = np.array([0.0, 0.0, 0.08])
    t = 0.0
    while ap.state != "sweep":
        ap.step(t, p, None, X, np.zeros(3))
        t += 1.0 / RATE_HZ
        assert t < 30.0
    moving = ap.step(t, p, None, X, 2e-3 * X)
    assert moving.state == "propel"
    assert moving.sweep_offset_rad == 0.0
    assert moving.lead_angle_rad == pytest.approx(math.radians(45.0))


def test_backward_leads_the_other_way() -> None:
    ap = AutomaticPropulsion(X, direction=-1)
    log = _run(ap, 15.0)
    assert all(entry.lead < 0.0 for entry in log[1:])
    assert log[-1].p[0] < -0.02
    ap.set_direction(1)
    # The actuator crosses over at the arm speed cap: ahead again within 20 s.
    for k in range(int(20 * RATE_HZ)):
        forward = ap.step(15.0 + (k + 1) / RATE_HZ, log[-1].p, None, -X, np.zeros(3))
    assert float((forward.command.center_m - log[-1].p) @ X) > 0.0


def test_heading_follows_the_motion_when_the_capsule_moves() -> None:
    cfg = PropulsionSettings()
    ap = AutomaticPropulsion(X, settings=cfg)
    p = np.array([0.0, 0.0, 0.08])
    bend = np.array([math.cos(0.4), math.sin(0.4), 0.0])
    # Fast enough along the heading (v_h ≥ v_ref): the actuator heading is the motion's.
    fast = ap.step(0.0, p, None, X, (1e-3 * cfg.v_ref_mm_s / math.cos(0.4)) * bend)
    np.testing.assert_allclose(fast.heading, bend, atol=1e-12)
    # Half that: halfway blend of the axis and the motion direction.
    half = ap.step(0.04, p, None, X, (0.5e-3 * cfg.v_ref_mm_s / math.cos(0.4)) * bend)
    expected = 0.5 * X + 0.5 * bend
    np.testing.assert_allclose(half.heading, expected / np.linalg.norm(expected), atol=1e-12)
    # Stopped: the axis alone.
    still = ap.step(0.08, p, None, X, np.zeros(3))
    np.testing.assert_allclose(still.heading, X, atol=1e-12)


def test_bad_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="direction"):
        AutomaticPropulsion(X, direction=0)
    with pytest.raises(ValueError, match="initial_direction"):
        AutomaticPropulsion(np.zeros(3))
    ap = AutomaticPropulsion(X)
    ap.step(1.0, np.zeros(3), None, None, None)
    with pytest.raises(ValueError, match="t_s"):
        ap.step(0.5, np.zeros(3), None, None, None)


def test_the_actuator_never_moves_faster_than_the_arm_speed_cap() -> None:
    """Ref §6: cap the arm speed. A lean asked for all at once is approached at the cap."""
    ap = AutomaticPropulsion(X)
    log = _run(ap, 4.0)
    centers = np.array([e.step.command.center_m for e in log])
    speeds = np.linalg.norm(np.diff(centers, axis=0), axis=1) * RATE_HZ
    assert speeds.max() <= 1e-3 * ap.settings.max_actuator_speed_mm_s * (1 + 1e-9)
    # It did have to hold back: the full lean is 75 mm ahead, more than 4 s at the cap.
    assert speeds.max() == pytest.approx(1e-3 * ap.settings.max_actuator_speed_mm_s, rel=1e-6)


def test_a_pause_is_left_out_of_the_speed_cap_the_governor_and_the_stall_timer() -> None:
    ap = AutomaticPropulsion(X)
    cfg = ap.settings
    p = np.array([0.0, 0.0, 0.08])
    t = 0.0
    for _ in range(int(RATE_HZ)):  # 1 s held still, short of a stall (2 s)
        last = ap.step(t, p, None, X, np.zeros(3))
        t += 1.0 / RATE_HZ
    t += 30.0 - 1.0 / RATE_HZ  # not stepped for 30 s (a pause, or a hold while lost)
    after = ap.step(t, p, None, X, np.zeros(3))
    # Before: the whole lean (75 mm ahead) at once, and a stall step (+10°) for the pause.
    moved = float(np.linalg.norm(after.command.center_m - last.command.center_m))
    assert moved <= 1e-3 * cfg.max_actuator_speed_mm_s * cfg.max_step_gap_s + 1e-12, moved
    raised = math.degrees(after.lead_angle_rad - last.lead_angle_rad)
    assert raised <= cfg.governor_rate_deg_s * cfg.max_step_gap_s + 1e-9, raised
    assert after.state == "propel"


@pytest.mark.parametrize(
    ("t", "velocity", "moment", "name"),
    [
        (math.nan, np.zeros(3), None, "t_s"),
        (0.04, np.array([math.nan, 0.0, 0.0]), None, "velocity"),
        (0.04, np.zeros(3), np.array([0.0, math.inf, 1.0]), "moment_dir"),
    ],
)
def test_a_refused_step_changes_nothing(
    t: float, velocity: np.ndarray, moment: np.ndarray | None, name: str
) -> None:
    p = np.array([0.0, 0.0, 0.08])
    refused, clean = AutomaticPropulsion(X), AutomaticPropulsion(X)
    for ap in (refused, clean):
        ap.step(0.0, p, None, X, np.zeros(3))
    with pytest.raises(ValueError, match=name):
        refused.step(t, p, moment, -X, velocity)
    # The same next step as an AP that never saw the bad one (before, a NaN time left its
    # clock NaN and every later step failed; a bad velocity had already turned it round).
    a = refused.step(0.08, p, None, X, np.zeros(3))
    b = clean.step(0.08, p, None, X, np.zeros(3))
    np.testing.assert_array_equal(a.command.center_m, b.command.center_m)
    np.testing.assert_array_equal(a.travel_dir, b.travel_dir)
    assert a.lead_angle_rad == b.lead_angle_rad


def test_the_governor_lowers_the_lean_above_the_speed_cap_down_to_its_floor() -> None:
    """The speed cap next to the patient: a capsule running faster than v_max has its lean
    taken back at the governor's rate each step, down to β_min and never below it (a floor
    above zero here, so that stopping at zero would not pass for stopping at the floor)."""
    cfg = PropulsionSettings(min_lead_angle_deg=10.0)
    ap = AutomaticPropulsion(X, settings=cfg)
    p = np.array([0.0, 0.0, 0.08])
    fast = 1.5e-3 * cfg.v_max_mm_s * X  # 15 mm/s along the travel
    dt = 1.0 / RATE_HZ
    per_step = cfg.governor_rate_deg_s * dt
    # (30° − 10°) / 2°/s = 10 s to the floor; 15 s of steps (the capsule moving at that speed).
    betas = [
        math.degrees(ap.step(k * dt, p + k * dt * fast, None, X, fast).lead_angle_rad)
        for k in range(int(15 * RATE_HZ))
    ]
    assert betas[0] == pytest.approx(cfg.lead_angle_deg)  # the first step has no time yet
    expected = np.maximum(
        cfg.lead_angle_deg - per_step * np.arange(len(betas)), cfg.min_lead_angle_deg
    )
    # Floating point: a sum of 375 steps in radians.
    np.testing.assert_allclose(betas, expected, rtol=0.0, atol=1e-9)
    assert betas[-1] == pytest.approx(cfg.min_lead_angle_deg, abs=1e-12)
    assert ap.state == "propel"


@pytest.mark.parametrize("kind", ["CRMA", "RRMA"])
def test_under_crma_the_speed_cap_also_takes_the_spin_down_and_gives_it_back(kind: str) -> None:
    """The screw drives a CRMA capsule whatever the lean: above v_max the governor takes the
    spin down at its rate (to none at all), and at or below v_max gives it back at the same
    rate. RRMA's rocking (an angle) is the strategy's, untouched."""
    strategy = ActuationStrategy(kind=kind)  # type: ignore[arg-type]
    cfg = PropulsionSettings(strategy=strategy)
    ap = AutomaticPropulsion(X, settings=cfg)
    dt = 1.0 / RATE_HZ
    per_step = cfg.spin_governor_rate_per_s * dt
    p = np.array([0.0, 0.0, 0.08])
    fast, cruising = 1.5e-3 * cfg.v_max_mm_s * X, 0.5e-3 * cfg.v_max_mm_s * X
    # 12 s fast (the spin is gone after 10 s), then 12 s at half the cap.
    speeds = [fast] * int(12 * RATE_HZ) + [cruising] * int(12 * RATE_HZ)
    fractions, targets, expected_targets = [], [], []
    for k, v in enumerate(speeds):
        t = k * dt
        step = ap.step(t, p, np.array([0.0, 0.0, 1.0]), X, v)
        fractions.append(step.spin_fraction)
        targets.append(step.command.motor_target)
        # What the strategy alone commands for the same placement.
        alone = strategy.command(t, p, X, np.array([0.0, 0.0, 1.0]), step.command.center_m)
        expected_targets.append(alone.motor_target)
        p = p + v * dt
    if kind == "RRMA":
        assert fractions == [1.0] * len(speeds)
        np.testing.assert_allclose(targets, expected_targets, rtol=0.0, atol=1e-12)
        return
    slow_down = int(12 * RATE_HZ)
    expected = np.concatenate(
        [
            np.maximum(1.0 - per_step * np.arange(slow_down), 0.0),
            np.minimum(per_step * np.arange(1, len(speeds) - slow_down + 1), 1.0),
        ]
    )
    # Floating point: sums of a few hundred steps.
    np.testing.assert_allclose(fractions, expected, rtol=0.0, atol=1e-9)
    assert fractions[slow_down - 1] == 0.0 and fractions[-1] == 1.0
    full_spin = 2.0 * math.pi * strategy.crma_frequency_hz
    np.testing.assert_allclose(targets, full_spin * np.asarray(fractions), rtol=1e-12)


def test_a_near_vertical_velocity_leans_along_the_travel_not_sideways() -> None:
    """On a slope (the axis 45° up) a capsule that moves straight up, with a hair of sideways
    drift in the estimate, is moving along its travel fast enough for the heading to follow
    the velocity fully: that direction says nothing about where to lean (its horizontal part
    is the drift, across the lumen), so the actuator leans along the travel."""
    cfg = PropulsionSettings()
    axis = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    ap = AutomaticPropulsion(axis, settings=cfg)
    p = np.array([0.0, 0.0, 0.08])
    # 5 mm/s up: 3.5 mm/s along the travel, above v_ref (full follow), below v_max.
    velocity = np.array([0.0, 5e-5, 5e-3])
    for exact in (np.array([0.0, 0.0, 5e-3]), velocity):
        step = AutomaticPropulsion(axis, settings=cfg).step(0.0, p, None, axis, exact)
        np.testing.assert_allclose(step.heading, axis, atol=1e-12)
    for k in range(int(2 * RATE_HZ)):
        step = ap.step(k / RATE_HZ, p, None, axis, velocity)
        np.testing.assert_allclose(step.heading, axis, atol=1e-12)
    # The actuator has moved from straight above toward +x, not across.
    lean = step.command.center_m - p
    assert lean[0] > 0.01 and abs(lean[1]) < 1e-12
