"""The Navigator: its workflow rules, snapshots, and a whole short examination in closed loop."""

from __future__ import annotations

import dataclasses
import json
import math
from itertools import pairwise
from typing import Any

import numpy as np
import pytest

from algorithms.actuation import actuator_spin_axis
from algorithms.actuation_force import (
    ActuationStrategy,
    mean_force_over_rotation,
    place_actuator_for_force,
)
from algorithms.localization.types import Estimate, Status
from algorithms.navigator import (
    NavigationError,
    Navigator,
    NavigatorPhase,
    WithdrawalMethod,
)
from algorithms.teleop import JogCommand
from server.evaluation.navigation import run_examination, visit_order
from simulators.environments import Scenario, parse_scenario

M_A, M_C = 67.7, 0.96
UP = np.array([0.0, 0.0, 1.0])


def _estimate(t: float, p: np.ndarray, v: np.ndarray | None = None) -> Estimate:
    return Estimate(
        t_s=t,
        position_m=np.asarray(p, dtype=float),
        moment_dir=np.array([0.0, 0.0, 1.0]),
        heading=np.array([1.0, 0.0, 0.0]),
        velocity_m_s=np.zeros(3) if v is None else np.asarray(v, dtype=float),
        residual_T=1e-7,
        quality=1.0,
        status=Status.TRACKING,
        sensors_used=25,
        solve_time_s=0.0,
        actuator_position_m=np.array([0.0, 0.0, 0.25]),
        actuator_moment_Am2=np.array([M_A, 0.0, 0.0]),
        iterations=3,
    )


def _inserted_navigator() -> Navigator:
    """A Navigator whose insertion recorded a straight 100 mm run along x at 5 mm/s."""
    nav = Navigator([1.0, 0.0, 0.0])
    nav.start_insertion(0.0)
    for k in range(400):
        t = 0.05 * k
        nav.step(t, _estimate(t, np.array([-0.05 + 0.005 * t, 0.0, 0.09]), np.array([0.005, 0, 0])))
    nav.finish_insertion(20.0)
    return nav


def test_the_workflow_refuses_steps_out_of_order_and_names_why() -> None:
    nav = Navigator([1.0, 0.0, 0.0])
    for call in (
        lambda: nav.finish_insertion(0.0),
        lambda: nav.generate_path(),
        lambda: nav.set_goals([0.5]),
        lambda: nav.start_withdrawal(0.0, "tf"),
        lambda: nav.pause(0.0),
    ):
        with pytest.raises(NavigationError, match="not allowed in phase idle"):
            call()
    with pytest.raises(NavigationError, match="no path"):
        nav.snap([0.0, 0.0, 0.0])
    nav.start_insertion(0.0)
    with pytest.raises(NavigationError, match="not allowed in phase insertion"):
        nav.start_insertion(0.0)
    nav.pause(1.0)
    # Paused: the step holds (no command) even with a fresh estimate.
    step = nav.step(1.0, _estimate(1.0, np.array([0.0, 0.0, 0.09])))
    assert step.mode == "hold" and step.command is None
    with pytest.raises(NavigationError, match="already paused"):
        nav.pause(1.0)
    nav.resume(1.0)
    assert nav.step(1.05, _estimate(1.05, np.array([0.0, 0.0, 0.09]))).mode == "ap"


def test_no_fresh_estimate_means_hold() -> None:
    nav = Navigator([1.0, 0.0, 0.0])
    nav.start_insertion(0.0)
    assert nav.step(0.0, None).command is None
    lost = _estimate(0.1, np.array([0.0, 0.0, 0.09]))
    lost = Estimate(**{**lost.__dict__, "status": Status.LOST})
    assert nav.step(0.1, lost).command is None
    assert nav.insertion_samples()[0].size == 0  # nothing recorded from a lost frame


def test_path_goals_and_visits_follow_the_paper_protocol() -> None:
    nav = _inserted_navigator()
    path = nav.generate_path()
    assert nav.phase is NavigatorPhase.GOALS
    # The recorded run was 100 mm long and straight: so is the path (to the thinning's blur).
    assert path.length_m == pytest.approx(0.1, abs=0.003)
    assert nav.snap(path.point(0.3) + np.array([0.0, 0.004, 0.0])) == pytest.approx(0.3, abs=1e-3)
    with pytest.raises(NavigationError, match=r"goals_s\[1\]"):
        nav.set_goals([0.2, 1.5])
    assert nav.goals == ()  # a refused call changes nothing
    nav.set_goals([0.7, 0.3], ["polyp", "ulcer"])
    with pytest.raises(NavigationError, match="method"):
        nav.start_withdrawal(0.0, "walk")
    with pytest.raises(NavigationError, match="no goal with index 2"):
        nav.start_withdrawal(0.0, "tf", [0, 2])
    nav.start_withdrawal(20.0, WithdrawalMethod.TF)
    # Default order: the goals as listed, then the first revisited.
    assert nav.visits == (0, 1, 0)
    assert visit_order((0.35, 0.75)) == [1, 0, 1]
    with pytest.raises(NavigationError, match="tele-operated"):
        nav.submit_jog(JogCommand("forward", 0.002, 0.5, 20.0))


def test_snapshot_restores_path_and_goals_for_a_resume() -> None:
    nav = _inserted_navigator()
    path = nav.generate_path()
    nav.set_goals([0.25, 0.6], ["a", "b"])
    snap = nav.snapshot()
    again = Navigator.restore(snap, [1.0, 0.0, 0.0])
    assert again.phase is NavigatorPhase.GOALS
    assert again.path is not None
    for s in (0.0, 0.4, 1.0):
        assert np.allclose(again.path.point(s), path.point(s), atol=1e-9)
    assert [g.name for g in again.goals] == ["a", "b"]
    assert [g.s for g in again.goals] == [0.25, 0.6]
    with pytest.raises(NavigationError, match="snapshot"):
        Navigator.restore({"schema": "other"}, [1.0, 0.0, 0.0])
    # The snapshot (stored after every command) stays small: the insertion is stored apart.
    assert "insertion" not in snap
    # The recorded insertion, stored beside the snapshot, comes back with it too (the UI
    # draws it; it was lost on a resume).
    with_insertion = Navigator.restore({**snap, "insertion": _as_stored(nav)}, [1.0, 0.0, 0.0])
    t, p = with_insertion.insertion_samples()
    t0, p0 = nav.insertion_samples()
    assert np.array_equal(t, t0) and np.allclose(p, p0, atol=0.0)


def _as_stored(nav: Navigator) -> dict[str, Any]:
    """The recorded insertion as the daemon stores it (JSON lists)."""
    t, p, v = nav.recorded_insertion()
    return json.loads(
        json.dumps({"t_s": t.tolist(), "position_m": p.tolist(), "velocity_m_s": v.tolist()})
    )


def test_an_insertion_without_a_path_is_restored_to_have_its_path_made() -> None:
    nav = _inserted_navigator()
    expected = {**nav.snapshot(), "insertion": _as_stored(nav)}
    assert expected["phase"] == "path" and expected["path"] is None
    # Stored as JSON, as the daemon stores it.
    again = Navigator.restore(json.loads(json.dumps(expected)), [1.0, 0.0, 0.0])
    assert again.phase is NavigatorPhase.PATH  # before: "the snapshot has no path"
    path = again.generate_path()
    assert path.length_m == pytest.approx(nav.generate_path().length_m, rel=1e-9)
    # Too little recorded for a path: nothing to resume.
    short = {
        **expected,
        "insertion": {"t_s": [0.0], "position_m": [[0, 0, 0.09]], "velocity_m_s": [[0, 0, 0]]},
    }
    with pytest.raises(NavigationError, match="too short an insertion"):
        Navigator.restore(short, [1.0, 0.0, 0.0])
    bad = {
        **expected,
        "insertion": {"t_s": [0.0, 1.0], "position_m": [[0, 0, 0.09]], "velocity_m_s": [[0, 0, 0]]},
    }
    with pytest.raises(NavigationError, match="bad insertion"):
        Navigator.restore(bad, [1.0, 0.0, 0.0])


def test_teleop_visit_ends_when_the_operator_confirms() -> None:
    nav = _inserted_navigator()
    nav.generate_path()
    nav.set_goals([0.5])
    nav.start_withdrawal(20.0, "teleop")
    p = np.array([0.05, 0.0, 0.09])
    nav.step(20.0, _estimate(20.0, p))  # the visit begins
    assert nav.submit_jog(JogCommand("backward", 0.002, 0.5, 20.0))
    step = nav.step(20.1, _estimate(20.1, p), actuator_center_m=p + np.array([0.0, 0.0, 0.15]))
    assert step.mode == "teleop" and step.command is not None
    nav.confirm_goal(30.0)
    [result] = nav.results
    assert result.reached and result.reason == "operator-done"
    assert nav.phase is NavigatorPhase.COMPLETE


def test_placement_for_a_wall_supported_force_matches_the_horizontal_force() -> None:
    # Independent check: the mean force at the returned placement, recomputed directly.
    strategy = ActuationStrategy()
    p_c = np.array([0.0, 0.0, 0.09])
    axis = np.array([1.0, 0.0, 0.0])
    previous = None
    for fx, fy in ((0.0, 0.0), (3e-3, 0.0), (8e-3, 2e-3), (-5e-3, 0.0), (20e-3, -4e-3)):
        sol = place_actuator_for_force(
            p_c, axis, np.array([fx, fy, 0.0]), strategy, M_A, M_C,
            vertical_free=True, initial=previous,
        )  # fmt: skip
        previous = sol
        center = sol.command.center_m
        r_hat = (p_c - center) / np.linalg.norm(p_c - center)
        force = mean_force_over_rotation(
            p_c, axis, center, actuator_spin_axis(r_hat, axis), M_A, M_C,
            "reciprocal", strategy.rrma_amplitude_rad, 0.0, 36,
        ).force_N  # fmt: skip
        assert force[:2] == pytest.approx([fx, fy], abs=2e-5)
        # Forces this small come from leaning at the preferred distance (the prior).
        assert sol.distance_m == pytest.approx(0.15, abs=2e-3)
        # The actuator leans toward the wanted force.
        if math.hypot(fx, fy) > 0:
            lean = center[:2] - p_c[:2]
            assert lean @ np.array([fx, fy]) > 0
    # Beyond what the lean limit gives at 15 cm (33 mN at 60°), it comes closer.
    strong = place_actuator_for_force(
        p_c, axis, np.array([0.04, 0.0, 0.0]), strategy, M_A, M_C, vertical_free=True
    )
    assert strong.distance_m < 0.149
    assert strong.lead_angle_rad == pytest.approx(math.radians(60.0), abs=1e-3)


def _short_tube() -> Scenario:
    data = {
        "name": "short-straight",
        "material": "pvc",
        "centerline_mm": [[-60, 0, 90], [60, 0, 90]],
        "radius_mm": 10.0,
        "goals_s": [0.35, 0.7],
    }
    return parse_scenario(data, "test")


def test_a_whole_short_examination_runs_closed_loop_in_seconds() -> None:
    # Insertion by AP, the path from the estimates, two goals, withdrawal by TF and by
    # backward AP, each from a copy of the same station; scored against the truth.
    result = run_examination(_short_tube(), seed=3, methods=("tf", "backward-ap"))
    assert result.inserted
    assert result.path_length_m == pytest.approx(0.12, abs=0.01)
    tf = result.withdrawals["tf"]
    assert tf.complete and [v.goal_index for v in tf.visits] == [1, 0, 1]
    for v in tf.visits:
        assert v.reached
        # Bound: localization (~1 mm RMS here), the settle band along the path (1.5 mm) and
        # the wall's lateral play (lumen 10 mm less capsule 8 mm): 4.5 mm.
        assert v.accuracy_m < 0.0045
        assert v.speed_m_s > 0.001
    assert tf.repeatability_m is not None and tf.repeatability_m < 0.003
    bap = result.withdrawals["backward-ap"]
    assert bap.complete and len(bap.visits) == 3


def _heading_estimate(t: float, x: float, heading: np.ndarray) -> Estimate:
    est = _estimate(t, np.array([x, 0.0, 0.09]), np.array([-0.005, 0.0, 0.0]))
    return Estimate(**{**est.__dict__, "heading": heading})


def test_backward_ap_stops_only_near_the_goal_once_it_is_passed() -> None:
    nav = _inserted_navigator()
    nav.generate_path()
    nav.set_goals([0.5])  # at x = 0 on the straight recorded path
    goal_x = float(nav.goals[0].point_m[0])
    nav.start_withdrawal(20.0, "backward-ap")
    # Far from the goal with the capsule's axis across the lumen (as in a U-turn): the goal is
    # "behind" the travel direction, but 40 mm away; backward AP must keep going.
    across = np.array([0.0, 1.0, 0.0])
    t = 20.0
    for x in (0.045, 0.04):
        step = nav.step(t, _heading_estimate(t, goal_x + x, across))
        t += 0.05
        assert step.mode == "backward-ap" and not nav.results
    # Along the lumen again, it comes to 3 mm of the goal, then goes 4.5 mm past: passed.
    along = np.array([1.0, 0.0, 0.0])
    for x in (0.02, 0.006, 0.003, -0.0045):
        nav.step(t, _heading_estimate(t, goal_x + x, along))
        t += 0.05
    [result] = nav.results
    assert result.reason == "passed-goal"
    assert result.error_m == pytest.approx(0.0045, abs=1e-3)


def _goal_50_mm_back() -> tuple[Navigator, float]:
    """The recorded line's Navigator with one goal at s = 0.5 (x = 0), 50 mm back along the
    path from x = 50 mm, where the tests put the capsule; and its progress timeout, s."""
    nav = _inserted_navigator()
    nav.generate_path()
    nav.set_goals([0.5])
    timeout = nav.config.progress_timeout_s
    assert timeout is not None
    return nav, timeout


def _withdraw_with_capsule_at(nav: Navigator, method: str, xs: list[float], dt: float) -> float:
    """Steps a withdrawal with the capsule estimated at ``xs[k]`` (on the recorded line) at
    t = 20 + k·dt; returns the time after the last step."""
    nav.start_withdrawal(20.0, method)
    t = 20.0
    for x in xs:
        nav.step(t, _estimate(t, np.array([x, 0.0, 0.09])), np.array([x, 0.0, 0.24]))
        if nav.results:
            break
        t += dt
    return t


@pytest.mark.parametrize("method", ["backward-ap", "tf"])
def test_an_autonomous_visit_with_no_progress_ends_as_failed(method: str) -> None:
    nav, timeout = _goal_50_mm_back()
    # Stuck 50 mm from the goal: the visit ends after the progress timeout, not before.
    t_end = _withdraw_with_capsule_at(nav, method, [0.05] * int(2 * timeout / 0.5), 0.5)
    [result] = nav.results
    assert not result.reached and result.reason == "no-progress"
    assert timeout <= t_end - 20.0 <= timeout + 2 * nav.config.progress_check_s


@pytest.mark.parametrize("method", ["backward-ap", "tf"])
def test_slow_progress_toward_the_goal_is_not_a_stall(method: str) -> None:
    nav, timeout = _goal_50_mm_back()
    # Toward the goal at 6 mm per progress timeout (the step is 5 mm) for three timeouts.
    speed = 1.2 * nav.config.progress_step_m / timeout
    xs = [0.05 - speed * 0.5 * k for k in range(int(3 * timeout / 0.5))]
    _withdraw_with_capsule_at(nav, method, xs, 0.5)
    assert not nav.results
    assert nav.current_visit == 0


def test_a_teleoperated_visit_is_never_ended_for_want_of_progress() -> None:
    nav, timeout = _goal_50_mm_back()
    _withdraw_with_capsule_at(nav, "teleop", [0.05] * int(3 * timeout / 0.5), 0.5)
    assert not nav.results


def _u_turn_navigator() -> Navigator:
    """A Navigator whose insertion went 100 mm along +x, round a U-turn of 20 mm radius,
    then 70 mm back along −x, 40 mm beside the way in (ending at x = 30 mm), at 5 mm/s."""
    nav = Navigator([1.0, 0.0, 0.0])
    nav.start_insertion(0.0)
    radius, straight, back, speed = 0.02, 0.1, 0.07, 0.005
    length = straight + math.pi * radius + back
    t = 0.0
    while speed * t <= length:
        d = speed * t
        if d < straight:
            p, v = np.array([d, 0.0, 0.09]), np.array([speed, 0.0, 0.0])
        elif d < straight + math.pi * radius:
            a = (d - straight) / radius
            p = np.array([straight + radius * math.sin(a), radius * (1 - math.cos(a)), 0.09])
            v = speed * np.array([math.cos(a), math.sin(a), 0.0])
        else:
            p = np.array([straight - (d - straight - math.pi * radius), 2 * radius, 0.09])
            v = np.array([-speed, 0.0, 0.0])
        nav.step(t, _estimate(t, p, v))
        t += 0.05
    nav.finish_insertion(t)
    return nav


def test_backward_ap_goes_back_along_the_lumen_to_a_goal_behind_a_u_turn() -> None:
    nav = _u_turn_navigator()
    path = nav.generate_path()
    # The goal on the way in, 10 mm from the entry: in a straight line it lies *ahead* of the
    # capsule at the far end (along the last travel direction, −x), but along the lumen it
    # is behind it, round the U-turn.
    s_goal = path.s_at_distance(0.0, 0.01)
    nav.set_goals([s_goal])
    end = np.asarray(path.point(1.0), dtype=float)
    goal = nav.goals[0].point_m
    assert float((goal - end) @ np.array([-1.0, 0.0, 0.0])) > 0.0
    nav.start_withdrawal(100.0, "backward-ap")
    # A second of steps with the capsule still: the AP leans the actuator out to get it going.
    for k in range(20):
        t = 100.0 + 0.05 * k
        step = nav.step(t, _estimate(t, end), end + np.array([0.0, 0.0, 0.15]))
    assert step.mode == "backward-ap" and step.command is not None
    # The actuator leads the capsule back toward the U-turn (+x), not on toward the entry.
    lead = step.command.center_m - end
    assert lead[0] > 0.005 and abs(lead[1]) < 0.5 * lead[0], lead


def test_a_pause_is_not_a_stall() -> None:
    nav, timeout = _goal_50_mm_back()
    p = np.array([0.05, 0.0, 0.09])
    nav.start_withdrawal(20.0, "tf")
    t = 20.0
    for _ in range(10):
        nav.step(t, _estimate(t, p), p + np.array([0.0, 0.0, 0.15]))
        t += 0.5
    nav.pause(t)
    t += 2 * timeout  # held by the physician for twice the progress timeout
    nav.resume(t)
    for _ in range(10):
        nav.step(t, _estimate(t, p), p + np.array([0.0, 0.0, 0.15]))
        t += 0.5
    assert not nav.results


def test_a_pause_does_not_count_toward_the_visit_timeout_nor_its_speed() -> None:
    nav, _ = _goal_50_mm_back()
    limit = nav.config.visit_timeout_s
    nav.start_withdrawal(20.0, "teleop")  # the operator's to end: no progress timeout
    t = 20.0
    x = 0.05
    for _ in range(10):
        p = np.array([x, 0.0, 0.09])
        nav.step(t, _estimate(t, p), p + np.array([0.0, 0.0, 0.15]))
        t += 0.5
        x -= 0.001
    nav.pause(t)
    t += 1.5 * limit  # the physician holds for longer than the visit timeout
    nav.resume(t)
    for _ in range(10):
        p = np.array([x, 0.0, 0.09])
        nav.step(t, _estimate(t, p), p + np.array([0.0, 0.0, 0.15]))
        t += 0.5
        x -= 0.001
    assert not nav.results, nav.results  # not a timeout: the visit ran 10 s
    nav.pause(t)
    t += 7.0
    nav.confirm_goal(t)  # done while paused: that pause is left out too
    [result] = nav.results
    assert result.reached and result.reason == "operator-done"
    assert result.paused_s == pytest.approx(1.5 * limit + 7.0)
    ran_s = result.ended_t_s - result.started_t_s - result.paused_s
    assert ran_s == pytest.approx(10.0)
    assert result.speed_m_s == pytest.approx(result.distance_m / ran_s)
    assert result.to_dict()["paused_s"] == pytest.approx(result.paused_s)
    assert result.to_dict()["duration_s"] == pytest.approx(ran_s)
    assert nav.phase is NavigatorPhase.COMPLETE and not nav.paused  # nothing left to hold
    # And a visit that is not paused still ends at the timeout.
    nav2, _ = _goal_50_mm_back()
    nav2.start_withdrawal(20.0, "teleop")
    t, p = 20.0, np.array([0.05, 0.0, 0.09])
    while not nav2.results and t < 20.0 + 2 * limit:
        nav2.step(t, _estimate(t, p), p + np.array([0.0, 0.0, 0.15]))
        t += 5.0
    [timed_out] = nav2.results
    assert timed_out.reason == "timeout"
    assert limit <= timed_out.ended_t_s - 20.0 < limit + 5.0


def test_backward_ap_in_a_second_withdrawal_sets_off_from_where_the_capsule_is() -> None:
    nav = _inserted_navigator()
    path = nav.generate_path()
    nav.set_goals([0.3, 0.7])
    first = path.point(0.3)
    nav.start_withdrawal(20.0, "backward-ap", [0])
    nav.step(20.0, _estimate(20.0, first), first + 0.15 * UP)  # at the goal: reached
    assert nav.phase is NavigatorPhase.COMPLETE and nav.results[0].reached
    # Again, to the deeper goal, from the capsule at s = 0.3. Before, "where the capsule is"
    # was the end of the insertion (the results list starts empty), so the goal looked
    # shallower, and the actuator leant away from it.
    nav.start_withdrawal(21.0, "backward-ap", [1])
    t = 21.0
    for _ in range(40):  # 2 s at 20 Hz
        step = nav.step(t, _estimate(t, first), first + 0.15 * UP)
        t += 0.05
    assert step.command is not None
    toward_goal = path.point(0.7) - first
    lean = step.command.center_m - first
    assert float(lean @ toward_goal) > 0.0, lean


def _tracked_at(t: float, p: np.ndarray, **broken: Any) -> Estimate:
    return Estimate(**{**_estimate(t, p).__dict__, **broken})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("position_m", np.array([0.0, math.nan, 0.09])),
        ("velocity_m_s", np.array([math.inf, 0.0, 0.0])),
        ("moment_dir", np.array([math.nan, 0.0, 1.0])),
        ("heading", np.array([1.0, math.nan, 0.0])),
    ],
)
def test_a_tracked_estimate_that_is_not_finite_is_refused_and_changes_nothing(
    field: str, value: np.ndarray
) -> None:
    nav = _inserted_navigator()
    nav.generate_path()
    nav.set_goals([0.5])
    nav.start_withdrawal(20.0, "tf")
    p = np.array([0.04, 0.0, 0.09])
    nav.step(20.0, _estimate(20.0, p), p + 0.15 * UP)
    before = nav.snapshot()
    with pytest.raises(NavigationError, match=f"estimate.{field}"):
        nav.step(20.05, _tracked_at(20.05, p, **{field: value}), p + 0.15 * UP)
    assert nav.snapshot() == before
    # Before, the NaN position was kept as the visit's last one and abort itself failed on it.
    nav.abort(20.1)
    (result,) = nav.results
    assert result.reason == "aborted"
    assert np.array_equal(result.final_position_m, p)  # the last good estimate


def test_a_bad_insertion_step_is_refused_before_it_is_recorded() -> None:
    nav = Navigator([1.0, 0.0, 0.0])
    nav.start_insertion(0.0)
    p = np.array([0.0, 0.0, 0.09])
    nav.step(0.0, _estimate(0.0, p))
    for t, estimate, center, named in (
        (0.05, _tracked_at(0.05, p, velocity_m_s=np.array([math.nan, 0.0, 0.0])), None, "velocity"),
        (math.nan, _estimate(0.05, p), None, "t_s"),
        (0.05, _estimate(0.05, p), np.array([0.0, 0.0]), "actuator_center_m"),
    ):
        with pytest.raises(NavigationError, match=named):
            nav.step(t, estimate, center)
    # Nothing was recorded from the refused steps: one sample, the path still to be made.
    assert nav.insertion_samples()[0].size == 1
    assert nav.step(0.1, _estimate(0.1, p)).mode == "ap"


def test_goal_and_visit_inputs_are_checked_by_kind() -> None:
    nav = _inserted_navigator()
    nav.generate_path()
    nav.set_goals(np.array([0.25, 0.75]))  # type: ignore[arg-type]  # numpy's are numbers
    nav.set_goals([np.float32(0.5), 1])  # type: ignore[list-item]
    with pytest.raises(NavigationError, match=r"goals_s\[0\]"):
        nav.set_goals([True])
    with pytest.raises(NavigationError, match="visits: expected goal indices"):
        nav.start_withdrawal(20.0, "tf", [0.9, 1.6])  # type: ignore[list-item]  # was [0, 1]
    with pytest.raises(NavigationError, match="visits: expected goal indices"):
        nav.start_withdrawal(20.0, "tf", ["x"])  # type: ignore[list-item]
    nav.start_withdrawal(20.0, "tf", [np.int64(1), 0])  # type: ignore[list-item]
    assert nav.visits == (1, 0)


def test_after_a_hold_the_shaft_turns_no_more_than_one_steps_worth() -> None:
    nav = Navigator([1.0, 0.0, 0.0])
    nav.start_insertion(0.0)
    p = np.array([0.0, 0.0, 0.09])
    t = 0.0
    for _ in range(20):
        step = nav.step(t, _estimate(t, p))
        t += 0.05
    assert step.command is not None
    before = step.command.spin_axis
    for _ in range(600):  # 30 s without an estimate: the Navigator holds
        assert nav.step(t, None).command is None
        t += 0.05
    turned = Estimate(**{**_estimate(t, p).__dict__, "heading": np.array([0.0, 1.0, 0.0])})
    after = nav.step(t, turned).command
    assert after is not None
    angle = math.acos(min(1.0, abs(float(before @ after.spin_axis))))
    cfg = nav.config
    assert angle <= cfg.max_shaft_rate_rad_s * cfg.max_step_gap_s + 1e-9, math.degrees(angle)


def test_teleop_keeps_the_moment_sign_when_the_estimate_is_near_a_right_angle() -> None:
    # Under RRMA the capsule's moment lags the rocking field; near the swing's ends the
    # estimate sits about 90° from the field. Without the last sign as a hint, each step
    # chose afresh and flipped the swing centre (the magnet) by π, step after step.
    nav = _inserted_navigator()
    nav.generate_path()
    nav.set_goals([0.5])
    nav.start_withdrawal(20.0, "teleop")
    p = np.array([0.05, 0.0, 0.09])
    axis = np.array([1.0, 0.0, 0.0])
    center = p + np.array([0.0, 0.0, 0.15])
    moment = np.array([0.0, 0.0, 1.0])

    def field_at_capsule(command: Any) -> np.ndarray:
        """The dipole field direction the command makes at the capsule, ⟂ the axis."""
        r = (p - command.center_m) / np.linalg.norm(p - command.center_m)
        m_a = command.moment_dir
        b = 3.0 * (m_a @ r) * r - m_a
        b_perp = b - (b @ axis) * axis
        return b_perp / np.linalg.norm(b_perp)

    def step(t: float, moment: np.ndarray) -> Any:
        if round(t * 100) % 25 == 0:  # the jog renewed every 0.25 s, as the API asks
            assert nav.submit_jog(JogCommand("up", 0.001, 0.5, t))
        result = nav.step(t, dataclasses.replace(_estimate(t, p), moment_dir=moment), center)
        assert result.mode == "teleop" and result.command is not None
        return result.command

    nav.step(20.0, _estimate(20.0, p))  # the visit begins
    # First the shaft turns (rate-limited) to the one that rolls the capsule, with an
    # estimate that follows the field.
    t = 20.0
    for _ in range(400):
        command = step(t, moment)
        center, moment = command.center_m, field_at_capsule(command)
        t = round(t + 0.02, 2)
    # Then the estimate is 100° from the field: a little more than a right angle.
    fields = []
    for _ in range(25):
        command = step(t, moment)
        center = command.center_m
        b_perp = field_at_capsule(command)
        fields.append(b_perp)
        turn = math.radians(100.0)
        moment = math.cos(turn) * b_perp + math.sin(turn) * np.cross(axis, b_perp)
        t = round(t + 0.01, 2)
    # The rocking turns the field a few degrees per 10 ms step; a flip turns it by π.
    turns = [math.degrees(math.acos(np.clip(a @ b, -1, 1))) for a, b in pairwise(fields)]
    assert max(turns) < 30.0


def test_an_insertion_stopped_short_keeps_the_direction_it_travelled() -> None:
    # The AP follows the estimated axis; a stop (abort) before the end must leave the
    # navigator's forward where the capsule went, as finishing does, not the entry's guess.
    heading = np.array([0.6, 0.8, 0.0])
    snapshots = []
    for end in ("finish_insertion", "abort"):
        nav = Navigator([1.0, 0.0, 0.0])
        nav.start_insertion(0.0)
        for k in range(200):
            t = 0.05 * k
            p = np.array([-0.05, 0.0, 0.09]) + 0.005 * t * heading
            est = dataclasses.replace(_estimate(t, p, 0.005 * heading), heading=heading)
            nav.step(t, est)
        getattr(nav, end)(10.0)
        assert nav.phase is NavigatorPhase.PATH
        snapshots.append(nav.snapshot()["forward_axis"])
    assert snapshots[1] == pytest.approx(snapshots[0], abs=1e-12)
    assert snapshots[1] == pytest.approx(list(heading), abs=1e-9)
