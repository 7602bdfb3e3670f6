"""``capnav evaluate``: a closed-loop insertion driven from the localizer's estimates, and the
``capnav.evaluate/1`` JSON contract (DESIGN.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import server.evaluation.closed_loop as closed_loop
from algorithms.localization import Tracker
from algorithms.propulsion import AutomaticPropulsion
from server.cli import main
from server.commands.evaluate import Job, evaluate
from server.evaluation.navigation import VisitScore, WithdrawalScore
from simulators.environments import load_scenario
from simulators.world import Actuation

TIME_LIMIT_S = 15.0


def test_a_closed_loop_insertion_is_driven_from_the_estimates(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Every AP step must receive exactly the tracker's latest estimate, never the true pose.
    estimates: list[np.ndarray] = []
    steps: list[np.ndarray] = []
    real_update = Tracker.update
    real_step = AutomaticPropulsion.step

    def update(self: Any, *args: Any, **kwargs: Any) -> Any:
        estimate = real_update(self, *args, **kwargs)
        estimates.append(estimate.position_m.copy())
        return estimate

    def step(self: Any, t_s: float, position: Any, *args: Any, **kwargs: Any) -> Any:
        steps.append(np.array(position, dtype=float))
        return real_step(self, t_s, position, *args, **kwargs)

    monkeypatch.setattr(Tracker, "update", update)
    monkeypatch.setattr(AutomaticPropulsion, "step", step)
    scenario = load_scenario("pvc-straight")
    result = closed_loop.run_insertion(scenario, Actuation.RRMA, seed=0, time_limit_s=TIME_LIMIT_S)

    known = [tuple(p) for p in estimates]
    assert steps and all(tuple(p) in known for p in steps)
    # One frame per sensor period of simulated time (100 Hz), all of them localized.
    assert result.frames >= 0.95 * result.time_s * scenario.sensors.rate_hz
    assert result.time_s <= TIME_LIMIT_S + 0.01
    # Progress along the tube: a third of it at the least (the end, in this straight tube).
    assert result.distance_m > scenario.tube.length_m / 3
    assert result.reached_end == (result.distance_m >= scenario.tube.length_m - 0.002)
    assert result.speed_mm_s == pytest.approx(1e3 * result.distance_m / result.time_s)


def test_bad_time_limit_is_refused() -> None:
    with pytest.raises(ValueError, match="time_limit_s"):
        closed_loop.run_insertion(load_scenario("pvc-straight"), "rrma", 0, time_limit_s=0.0)


def test_the_json_follows_the_evaluate_contract(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval.json"
    argv = ["evaluate", "--scenario", "pvc-straight", "--actuation", "crma", "--trials", "1"]
    argv += ["--time-limit", "0.5", "--json", str(out), "--quiet"]
    assert main(argv) == 0
    document = json.loads(out.read_text(encoding="utf-8"))
    assert document["schema"] == "capnav.evaluate/1"
    [row] = document["summary"]
    assert set(row) == {"environment", "length_mm", "actuation", "insertion"}
    assert row["environment"] == "pvc-straight"
    assert row["actuation"] == "crma"
    assert row["length_mm"] == pytest.approx(180.0)
    insertion = row["insertion"]
    assert set(insertion) == {"trials", "success_rate", "speed_mm_s"}
    assert insertion["trials"] == 1
    [run] = document["runs"]
    assert insertion["success_rate"] == (1.0 if run["reached_end"] else 0.0)
    # Speed is of the successful runs only; none means no figure.
    assert insertion["speed_mm_s"] == (run["speed_mm_s"] if run["reached_end"] else None)
    printed = capsys.readouterr().out
    assert "pvc-straight" in printed and "crma" in printed


def test_table_and_scenario_are_exclusive(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["evaluate", "--table", "ap", "--scenario", "pvc-straight"])
    assert "not allowed" in capsys.readouterr().err


@pytest.mark.parametrize("option", [["--withdrawal", "tf"], ["--actuation", "dma"]])
def test_a_table_fixes_its_methods_and_refuses_to_be_told_others(option: list[str]) -> None:
    # The jobs are built, not run: were the refusal lost, this would not run Table III.
    from server.cli import build_parser
    from server.commands.evaluate import build_jobs

    args = build_parser().parse_args(["evaluate", "--table", "navigation", *option])
    with pytest.raises(ValueError, match=f"^{option[0]}: goes with --scenario"):
        build_jobs(args)


def _short_tube(tmp_path: Path) -> Path:
    path = tmp_path / "short.json"
    path.write_text(
        json.dumps(
            {
                "name": "short",
                "material": "pvc",
                "centerline_mm": [[-60, 0, 90], [60, 0, 90]],
                "radius_mm": 10.0,
                "goals_s": [0.35, 0.7],
            }
        ),
        encoding="utf-8",
    )
    return path


def test_examinations_write_the_withdrawal_part_of_the_contract_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval.json"
    plots = tmp_path / "plots"
    argv = ["evaluate", "--scenario", str(_short_tube(tmp_path)), "--withdrawal", "tf"]
    argv += ["--trials", "1", "--seed", "3", "--json", str(out), "--plots", str(plots), "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "Table III" in printed and "tf" in printed
    document = json.loads(out.read_text(encoding="utf-8"))
    assert document["schema"] == "capnav.evaluate/1"
    [row] = document["summary"]
    assert set(row) == {"environment", "length_mm", "actuation", "insertion", "withdrawal"}
    assert set(row["insertion"]) == {"trials", "success_rate", "speed_mm_s"}
    [run] = document["runs"]
    assert run["inserted"] and row["insertion"]["success_rate"] == 1.0
    tf = row["withdrawal"]["tf"]
    assert {"success_rate", "accuracy_mm_mean", "accuracy_mm_std", "speed_mm_s"} <= set(tf)
    visits = run["withdrawal"]["tf"]["visits"]
    # Two goals: deepest first, then the other, then the first revisited.
    assert [v["goal_s"] for v in visits] == [0.7, 0.35, 0.7]
    reached = [v for v in visits if v["reached"]]
    assert tf["success_rate"] == pytest.approx(len(reached) / len(visits), abs=1e-3)
    if reached:
        mean = sum(v["accuracy_mm"] for v in reached) / len(reached)
        assert tf["accuracy_mm_mean"] == pytest.approx(mean, abs=0.01)
    # Repeatability: the two final positions at the revisited goal, if both reached it.
    first, _, again = visits
    gap = float(np.linalg.norm(np.subtract(first["final_position_m"], again["final_position_m"])))
    if first["reached"] and again["reached"]:
        assert tf["repeatability_mm"] == pytest.approx(gap * 1e3, abs=0.01)
    else:
        assert tf.get("repeatability_mm") is None
    assert [p.suffix for p in plots.iterdir()] == [".png"]


def _visit(goal_index: int, reached: bool, final_x_m: float) -> VisitScore:
    return VisitScore(
        visit=0,
        goal_index=goal_index,
        goal_s=0.5,
        reached=reached,
        reason="settled" if reached else "timeout",
        duration_s=10.0,
        distance_m=0.05,
        accuracy_m=0.001,
        estimated_error_m=0.001,
        final_position_m=(final_x_m, 0.0, 0.09),
    )


def test_repeatability_is_between_visits_that_reached_the_goal() -> None:
    reached_twice = (_visit(0, True, 0.010), _visit(1, True, 0.030), _visit(0, True, 0.013))
    assert WithdrawalScore("tf", True, reached_twice).repeatability_m == pytest.approx(0.003)
    # The revisit gave up 40 mm away: where it stopped is no repetition of the first visit.
    gave_up = (_visit(0, True, 0.010), _visit(1, True, 0.030), _visit(0, False, 0.050))
    assert WithdrawalScore("tf", False, gave_up).repeatability_m is None


def test_the_runs_and_the_summary_name_each_method_alike() -> None:
    # DESIGN.md spells backward AP "backward_ap" in the summary; the runs of the same document
    # spelt it "backward-ap" (the method's name on the command line).
    from server.commands.evaluate import summarise
    from server.evaluation.navigation import ExaminationResult, examination_record

    visits = (_visit(0, True, 0.010), _visit(1, True, 0.030), _visit(0, True, 0.013))
    result = ExaminationResult(
        scenario="short",
        seed=0,
        length_m=0.12,
        inserted=True,
        insertion_time_s=20.0,
        insertion_distance_m=0.1,
        path_length_m=0.1,
        goals_s=(0.35, 0.7),
        withdrawals={m: WithdrawalScore(m, True, visits) for m in ("teleop", "backward-ap", "tf")},
    )
    record = {**examination_record(result), "actuation": "rrma"}  # as _one_run adds it
    assert set(record["withdrawal"]) == {"teleop", "backward_ap", "tf"}
    [row] = summarise([record])
    assert set(row["withdrawal"]) == set(record["withdrawal"])


@pytest.mark.parametrize(
    ("methods", "message"),
    [("tf,walk", "expected comma-separated methods"), ("tf,teleop,tf", "tf named more than once")],
)
def test_a_bad_withdrawal_method_is_refused_before_anything_runs(
    methods: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", "--scenario", "pvc-straight", "--withdrawal", methods]
    assert main(argv) == 2
    assert f"--withdrawal: {message}" in capsys.readouterr().err


def test_tracking_runs_summarise_into_the_tracking_keys(tmp_path: Path) -> None:
    from server.commands.evaluate import summarise
    from server.evaluation.navigation import run_tracking, tracking_record

    scenario = load_scenario(_short_tube(tmp_path))
    record = tracking_record(run_tracking(scenario, "rrma", 1))
    [row] = summarise([record])
    assert set(row) == {"environment", "length_mm", "actuation", "tracking"}
    tracking = row["tracking"]
    assert set(tracking) == {"trials", "success_rate", "error_mm_mean", "error_mm_std"}
    assert tracking["success_rate"] == (1.0 if record["reached"] else 0.0)
    if record["reached"]:
        assert tracking["error_mm_mean"] == pytest.approx(record["tracking_error_mm"], abs=0.01)


def test_parallel_runs_come_back_in_the_jobs_order_with_the_serial_results() -> None:
    # Handed out longest tube first (tube No.4 before the straight tube), collected as they
    # finish; the document lists them as asked, each the same as run alone (seeded).
    jobs: list[Job] = [
        ("insertion", "pvc-straight", "rrma", 3, 1.0, (), False),
        ("insertion", "tube-no4", "rrma", 4, 1.0, (), False),
        ("insertion", "pvc-straight", "dma", 5, 1.0, (), False),
    ]
    serial = evaluate(jobs, workers=1)
    parallel = evaluate(jobs, workers=2)
    assert [(r["environment"], r["seed"]) for r in parallel["runs"]] == [
        ("pvc-straight", 3),
        ("tube-no4", 4),
        ("pvc-straight", 5),
    ]
    assert parallel == serial


def test_the_lock_step_station_brings_a_spinning_magnet_to_rest_on_a_hold() -> None:
    # As the daemon does: a hold leaves an angle where it is, but a CRMA speed used to spin
    # on through it, rolling the capsule on with no estimate to steer by.
    from algorithms.navigator import Navigator
    from server.evaluation.lockstep import LockStepStation

    scenario = load_scenario("pvc-straight")
    station = LockStepStation(scenario, "crma", seed=0)
    navigator = Navigator(
        scenario.tube.sample(0.0).tangent, closed_loop.navigator_config_for("crma")
    )
    world = station.world
    navigator.start_insertion(world.t_s)
    spinning_until = world.t_s + 1.5
    speeds: list[float] = []

    def control(t_s: float, estimate: Any, center: np.ndarray) -> Any:
        speeds.append(world.motor.speed_rad_s)
        if t_s < spinning_until:
            return navigator.step(t_s, estimate, center).command
        return None  # a hold

    station.run(control, lambda: False, spinning_until + 0.5)
    at_hold = len(speeds) - 10  # the last 0.5 s: 10 control steps
    assert max(abs(v) for v in speeds[:at_hold]) > 5.0  # it was spinning (1 Hz: 6.3 rad/s)
    assert abs(world.motor.speed_rad_s) < 0.01
    s = world.capsule.s_m
    station.run(control, lambda: False, world.t_s + 0.5)
    assert abs(world.capsule.s_m - s) < 0.3e-3
