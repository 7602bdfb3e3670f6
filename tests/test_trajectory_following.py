"""Trajectory following's integral action: the MPC's friction estimate, alone and closed loop."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from algorithms.actuation_force import ActuationStrategy
from algorithms.constants import GRAVITY_M_S2
from algorithms.mpc import RobustMPC
from algorithms.path import path_from_points
from algorithms.trajectory_following import (
    FollowerSettings,
    FollowerStep,
    TrajectoryFollower,
    mpc_config_for,
)
from server.evaluation.navigation import run_tracking
from simulators.environments import parse_scenario

M_A, M_C = 67.7, 0.96
DMA = ActuationStrategy("DMA")


def _follower(**settings: object) -> TrajectoryFollower:
    path = path_from_points([[-0.06, 0.0, 0.085], [0.0, 0.0, 0.085], [0.06, 0.0, 0.085]])
    # The ipopt rescue (2 of 20 solves while the capsule is held) has a 50 ms wall-time cap
    # for the real-time loop; on a loaded test machine it ran out and the fallback force made
    # the outcome depend on the load. These tests are about the estimate, not the deadline.
    mpc = RobustMPC(dataclasses.replace(mpc_config_for(DMA), rescue_time_limit_s=5.0))
    return TrajectoryFollower(
        path,
        1.0,
        DMA,
        mpc,
        M_A,
        M_C,
        FollowerSettings(**settings),  # type: ignore[arg-type]
    )


def _run(
    follower: TrajectoryFollower, t0: float, seconds: float, x0: float, speed: float
) -> tuple[float, list[float]]:
    """Step at 50 Hz with the capsule at ``x0`` moving at ``speed`` along +x; the along-x
    force of every MPC solve."""
    forces = []
    t = t0
    for k in range(round(seconds * 50)):
        t = t0 + 0.02 * k
        p = np.array([x0 + speed * (t - t0), 0.0, 0.085])
        step = follower.step(t, p, np.array([speed, 0.0, 0.0]), np.array([1.0, 0, 0]), None)
        if step.solved:
            forces.append(float(step.force_N[0]))
    return t, forces


TF_ACCURACY_M = 0.002
"""The TF accuracy target (issue 4, BENCHMARKS.md): within 2 mm of the goal. A capsule whose
estimate is that far from the goal has not arrived: counting it as there would spend the whole
target before the estimate's own error."""

STEP_S = 1.0 / 64.0
"""A step period that is exact in binary, so that times built from it are exact and a dwell
of 1 s is exactly 64 steps."""


def _hold(
    follower: TrajectoryFollower, t0: float, seconds: float, x: float
) -> list[tuple[float, FollowerStep]]:
    """Step every ``STEP_S`` with the capsule held still at ``x`` on the path (the goal is at
    x = 60 mm, so 0.06 − x is the distance to it along the path)."""
    p = np.array([x, 0.0, 0.085])
    steps = []
    for k in range(round(seconds / STEP_S)):
        t = t0 + k * STEP_S
        steps.append((t, follower.step(t, p, np.zeros(3), np.array([1.0, 0, 0]), None)))
    return steps


def _settling_follower() -> tuple[TrajectoryFollower, float]:
    """A follower whose reference has reached the goal while the capsule was held 2 mm short
    (outside the band), and the time of its next step."""
    follower = _follower()
    steps = _hold(follower, 0.0, 2.0, 0.058)  # the reference brakes in within 1.4 s
    assert follower.s_reference == 1.0
    assert not any(step.done for _, step in steps)
    return follower, steps[-1][0] + STEP_S


def test_arrival_needs_the_capsule_inside_the_band_for_the_whole_settle_time() -> None:
    follower, t = _settling_follower()
    cfg = follower.settings
    inside = 0.06 - 0.5 * cfg.settle_tolerance_m
    # Into the band: not done for the settle time, done (settled) once it has passed.
    dwell = _hold(follower, t, cfg.settle_time_s + STEP_S, inside)
    for t_k, step in dwell[:-1]:
        assert not step.done, (t_k - t, step.reason)
    t_end, last = dwell[-1]
    assert t_end - t == cfg.settle_time_s
    assert last.done and last.reason == "settled"


def test_leaving_the_band_restarts_the_settle_dwell() -> None:
    follower, t = _settling_follower()
    cfg = follower.settings
    inside = 0.06 - 0.5 * cfg.settle_tolerance_m
    # 0.75 of the dwell inside, one step out, then back: the dwell counts from the return.
    first = _hold(follower, t, 0.75 * cfg.settle_time_s, inside)
    out = _hold(follower, first[-1][0] + STEP_S, STEP_S, 0.058)
    back = _hold(follower, out[-1][0] + STEP_S, cfg.settle_time_s + STEP_S, inside)
    assert not any(step.done for _, step in first + out + back[:-1])
    assert back[-1][0] - back[0][0] == cfg.settle_time_s
    assert back[-1][1].done and back[-1][1].reason == "settled"


@pytest.mark.parametrize(
    "short_m",
    [pytest.param(None, id="just outside the band"), pytest.param(TF_ACCURACY_M, id="2 mm")],
)
def test_a_capsule_held_outside_the_settle_tolerance_has_not_arrived(short_m: float | None) -> None:
    follower, t = _settling_follower()
    cfg = follower.settings
    # Just outside the configured band (the boundary works), and at the accuracy target
    # (the band itself is narrow enough: it must be narrower than the target).
    distance = 1.1 * cfg.settle_tolerance_m if short_m is None else short_m
    held = _hold(follower, t, 3.0 * cfg.settle_time_s, 0.06 - distance)
    assert held[-1][0] - t < cfg.settle_timeout_s  # all of it before the timeout
    assert not any(step.done for _, step in held)


def test_the_reference_waits_for_a_held_capsule_at_the_lead_limit() -> None:
    # Held still mid-path for 2 s: the reference's profile would run 16 mm ahead, but it
    # never leads the capsule's projection by more than max_lead_m (floating point: path
    # coordinates of O(1) times a 0.12 m path).
    follower = _follower()
    limit = follower.settings.max_lead_m
    length = follower.path.length_m
    leads = [
        (step.s_reference - step.s_capsule) * length for _, step in _hold(follower, 0.0, 2.0, -0.05)
    ]
    assert max(leads) <= limit + 1e-12
    assert leads[-1] == pytest.approx(limit, abs=1e-12)  # it did wait there
    # The capsule moving again (3 mm on): the reference leads it by the same limit.
    moved = _hold(follower, 2.0, 0.5, -0.047)
    assert all((step.s_reference - step.s_capsule) * length <= limit + 1e-12 for _, step in moved)


def test_the_friction_estimate_grows_while_the_capsule_is_held_and_gives_back_after() -> None:
    follower = _follower()
    assert follower.friction_scale == 1.0
    # Held still under a reference scheduled at the cruise speed: ln κ̂ grows by
    # 87 /m × 8 mm/s = 0.70 per second, κ̂ doubles each second, and the force follows.
    t, held = _run(follower, 0.0, 1.0, -0.05, 0.0)
    assert follower.friction_scale == pytest.approx(2.0, rel=0.1)
    t, still_held = _run(follower, t + 0.02, 1.0, -0.05, 0.0)
    assert follower.friction_scale == pytest.approx(4.0, rel=0.1)
    assert still_held[-1] > 1.5 * held[0] > 0.0
    # Bounded: it never asks the model for more than four times its friction.
    t, _ = _run(follower, t + 0.02, 1.0, -0.05, 0.0)
    assert follower.friction_scale == 4.0
    # Running ahead of the schedule (16 mm/s against 8) gives it back.
    _run(follower, t + 0.02, 1.0, -0.05, 0.016)
    assert follower.friction_scale == pytest.approx(2.0, rel=0.15)


def test_a_capsule_that_keeps_up_leaves_the_estimate_alone() -> None:
    follower = _follower()
    _run(follower, 0.0, 2.0, -0.05, 0.008)  # at the cruise speed, from the first step
    assert follower.friction_scale == pytest.approx(1.0, abs=0.05)


def test_settling_at_the_goal_uses_the_nominal_friction() -> None:
    follower = _follower()
    t, _ = _run(follower, 0.0, 1.0, -0.05, 0.0)  # held: the estimate has grown
    assert follower.friction_scale > 1.5
    # Next to the goal the reference arrives within a second; the estimate, learnt for
    # keeping up with a schedule that is now over, is dropped.
    _run(follower, t + 0.02, 1.5, 0.0598, 0.0)
    assert follower.s_reference == 1.0
    assert follower.friction_scale == 1.0


def test_settling_pushes_harder_while_the_contact_holds_the_capsule_short() -> None:
    follower = _follower()
    # Held 2 mm short of the goal (at x = 60 mm): the reference brakes into the goal in
    # √(2·2 mm / 2 mm/s²) = 1.4 s; from then on the estimate grows from the nominal.
    t, _ = _run(follower, 0.0, 2.0, 0.058, 0.0)
    assert follower.s_reference == 1.0
    grown = follower.friction_scale
    assert grown > 1.1
    # Still held: ln κ̂ grows by 700 /(m·s) × (2 − 0.5) mm × 0.5 s, and the push with it.
    t, held = _run(follower, t + 0.02, 0.5, 0.058, 0.0)
    assert follower.friction_scale == pytest.approx(grown * np.exp(700 * 0.0015 * 0.5), rel=0.1)
    assert held[-1] > held[0] > 0.0
    # Moving in at 1 mm/s (faster than the 0.5 mm/s creep): no more push.
    before = follower.friction_scale
    t, _ = _run(follower, t + 0.02, 0.5, 0.058, 0.001)
    assert follower.friction_scale == pytest.approx(before)
    # Inside the dead band the nominal friction is back.
    _run(follower, t + 0.02, 0.2, 0.0597, 0.0)
    assert follower.friction_scale == 1.0


def test_the_estimate_bounds_are_checked() -> None:
    with pytest.raises(ValueError, match="friction_scale_bounds"):
        FollowerSettings(friction_scale_bounds=(1.5, 4.0))
    with pytest.raises(ValueError, match="friction_adaptation_per_m"):
        FollowerSettings(friction_adaptation_per_m=0.0)


def test_plain_dragging_follows_a_trajectory_in_a_dry_tube() -> None:
    # DMA in dry PVC (µ = 0.3 in the simulator, 0.2 in the MPC's model): without the
    # integral action the MPC asked 5.8 mN where the contact held 7 and the capsule stopped
    # 28 mm into the 180 mm tube; with it, the capsule reaches the goal.
    scenario = parse_scenario(
        {
            "name": "dry-straight",
            "material": "pvc",
            "centerline_mm": [[-50, 0, 90], [50, 0, 90]],
            "radius_mm": 10.0,
        },
        "test",
    )
    result = run_tracking(scenario, "dma", seed=2, time_limit_s=40.0)
    assert result.reached, result
    # Not tightened to the settle band plus the wall play: this run ends by the settle
    # timeout, not settled (the dry contact holds the capsule ~2 mm short in the estimate with
    # the friction estimate at its bound), so the settle band bounds nothing here.
    assert result.final_error_m < 0.005


def test_a_pull_stronger_than_the_weight_loads_the_roof(monkeypatch: pytest.MonkeyPatch) -> None:
    # A light capsule (2 g: 19.6 mN) under the actuator's pull at 15 cm (tens of mN) is
    # pressed on the lumen's roof with the difference, which the MPC's friction must see.
    follower = _follower(capsule_mass_kg=0.002)
    calls: list[tuple[float, float]] = []  # (the load given, the friction estimate then)
    solve = follower.mpc.solve

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append((kwargs["normal_load_N"], follower.friction_scale))
        return solve(*args, **kwargs)

    monkeypatch.setattr(follower.mpc, "solve", spy)
    lifts = []
    for k in range(20):
        step = follower.step(
            0.02 * k, np.array([-0.05, 0.0, 0.085]), np.zeros(3), np.array([1.0, 0, 0]), None
        )
        if step.solved:
            lifts.append(float(step.achieved_force_N[2]))
    weight = 0.002 * GRAVITY_M_S2
    assert len(calls) == len(lifts) >= 3
    # Each solve's load comes from the placement before it (the first has none yet).
    for lift, (load, scale) in zip(lifts[:-1], calls[1:], strict=True):
        assert lift > weight + 0.01, lift
        assert load / scale == pytest.approx(lift - weight, rel=1e-9)


def test_time_out_of_control_is_not_integrated() -> None:
    # Held still mid-cruise for 0.5 s of steps, then not stepped for 60 s (a pause, or a hold
    # while localization was lost), then stepped again: the friction estimate does not take
    # the minute as a shortfall, and the reference does not run on.
    follower = _follower()
    t, _ = _run(follower, 0.0, 0.5, -0.05, 0.0)
    scale, s_ref = follower.friction_scale, follower.s_reference
    assert scale is not None and s_ref is not None
    gap = follower.settings.max_step_gap_s
    _run(follower, t + 60.0, 0.1, -0.05, 0.0)
    # At most the allowed gap and the steps after it count: ln κ̂ grows by 87 /m × 8 mm/s
    # per second of them, not of the minute (that would be the bound, 4).
    assert follower.friction_scale <= scale * np.exp(87 * 0.008 * (gap + 0.2)) < 4.0
    assert follower.s_reference is not None
    assert (follower.s_reference - s_ref) * follower.path.length_m <= 0.008 * (gap + 0.2)


def test_a_hold_while_settling_does_not_time_the_settling_out() -> None:
    follower = _follower()
    # 2 mm short of the goal, outside the band: the reference arrives within 1.4 s and the
    # follower is settling, not settled.
    t, _ = _run(follower, 0.0, 2.0, 0.058, 0.0)
    assert follower.s_reference == 1.0
    timeout = follower.settings.settle_timeout_s
    p = np.array([0.058, 0.0, 0.085])
    step = follower.step(t + 2 * timeout, p, np.zeros(3), np.array([1.0, 0, 0]), None)
    assert not step.done, step.reason
    # The settle timeout still runs in control: it ends the visit a timeout after arrival.
    t_end, _ = _run(follower, t + 2 * timeout + 0.02, timeout, 0.058, 0.0)
    assert follower.step(t_end + 0.02, p, np.zeros(3), np.array([1.0, 0, 0]), None).done


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("t_s", float("nan")),
        ("t_s", float("inf")),
        ("moment_dir", np.array([np.nan, 0.0, 1.0])),
        ("heading", np.array([1.0, np.inf, 0.0])),
        ("actuator_center_m", np.array([0.0, 0.0])),
        ("velocity_m_s", np.array([0.0, np.nan, 0.0])),
    ],
)
def test_a_refused_step_changes_nothing(field: str, value: Any) -> None:
    # A NaN time once advanced the reference to NaN, and every later step failed on it.
    follower = _follower()
    t, _ = _run(follower, 0.0, 0.3, -0.05, 0.004)
    before = (follower.s_reference, follower.friction_scale)
    good: dict[str, Any] = {
        "t_s": t + 0.02,
        "position_m": np.array([-0.0488, 0.0, 0.085]),
        "velocity_m_s": np.array([0.004, 0.0, 0.0]),
        "heading": np.array([1.0, 0.0, 0.0]),
        "moment_dir": None,
    }
    with pytest.raises(ValueError, match=field):
        follower.step(**{**good, field: value})
    assert (follower.s_reference, follower.friction_scale) == before
    step = follower.step(**good)
    assert np.all(np.isfinite(step.command.center_m)) and step.s_reference is not None


def test_a_goal_that_is_not_a_path_coordinate_is_refused() -> None:
    path = path_from_points([[-0.06, 0.0, 0.085], [0.0, 0.0, 0.085], [0.06, 0.0, 0.085]])
    mpc = RobustMPC(mpc_config_for(DMA))
    for goal in (True, float("nan"), 1.5, "0.5"):
        with pytest.raises(ValueError, match="s_goal"):
            TrajectoryFollower(path, goal, DMA, mpc, M_A, M_C)  # type: ignore[arg-type]
