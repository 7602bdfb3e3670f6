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
