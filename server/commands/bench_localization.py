"""``capnav bench localization``: accuracy and speed of the localizer on the simulated station.

A grid of capsule poses: straight tubes at three heights (5, 10, 15 cm above the array) at
the array's centre and off-centre, each driven for a few seconds by the RRMA oracle with the
actuator 15, 20 or 25 cm from the capsule, rocking. Every frame of the run goes to two
trackers, one on the adaptive sub-array and one on all 80 sensors, with the actuator's
*reported* pose interpolated at each sensor's sample instant. Errors are against the true
pose interpolated at the frame's mean sample instant, after a settling time in which the
initialisation and the online calibration converge. Run under the simulator's default error
model and under a harsher one.
"""

from __future__ import annotations

import math
import statistics
from typing import Any

import numpy as np

from algorithms.localization import Tracker, TrackerConfig, initialise
from algorithms.localization import tracker as tracker_module
from algorithms.localization.report_history import ActuatorReportHistory
from drivers.clock import perf_seconds
from server.station_model import array_model_for
from simulators.environments import Scenario, Tube
from simulators.oracle import OracleController, OracleSettings
from simulators.parameters import SensorParams, apply_overrides, physics_for_material
from simulators.world import Actuation, World

HEIGHTS_M = (0.05, 0.10, 0.15)
DISTANCES_M = (0.15, 0.20, 0.25)
OFFSETS_M = ((0.0, 0.0), (0.12, 0.09))
SETTLE_S = 1.0
"""Frames before this are not scored: the first fit, the actuator correction and the online
sensor calibration converge in it."""

HARSH: dict[str, Any] = {
    "noise_uT": 1.0,
    "gain_error_pct": 1.0,
    "offset_uT": 1.0,
    "misalignment_deg": 1.0,
    "position_error_mm": 0.6,
    "actuator_moment_error_pct": 1.0,
    "arm_position_error_mm": 0.5,
    "arm_rotation_error_deg": 0.25,
    "sample_jitter_s": 3e-4,
}
"""[A] about twice the default error of every part: a poorly calibrated station."""


def _scenario(height_m: float, offset_m: tuple[float, float], sensors: SensorParams) -> Scenario:
    x0, y0 = offset_m
    tube = Tube(
        np.array([[x0 - 0.05, y0, height_m], [x0 + 0.12, y0, height_m]]), 0.011, name="bench"
    )
    return Scenario(
        name=f"bench-z{height_m * 100:.0f}",
        material="pvc",
        tube=tube,
        goals_s=(),
        physics=physics_for_material("pvc"),
        sensors=sensors,
        source="bench",
        description="capnav bench localization",
    )


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b)))))


class _SolveTimer:
    """Wraps the tracker's Levenberg–Marquardt call to time the solves alone (the tracker
    itself never reads a clock: algorithms take time as an argument)."""

    def __init__(self) -> None:
        self.elapsed_s = 0.0
        self._solve = tracker_module.solve_problem

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = perf_seconds()
        try:
            return self._solve(*args, **kwargs)
        finally:
            self.elapsed_s += perf_seconds() - start

    def __enter__(self) -> _SolveTimer:
        tracker_module.solve_problem = self
        return self

    def __exit__(self, *exc: object) -> None:
        tracker_module.solve_problem = self._solve

    def take(self) -> float:
        elapsed, self.elapsed_s = self.elapsed_s, 0.0
        return elapsed


def _run(
    scenario: Scenario, distance_m: float, seed: int, seconds: float
) -> dict[str, list[float]]:
    with _SolveTimer() as timer:
        return _run_timed(scenario, distance_m, seed, seconds, timer)


def _run_timed(
    scenario: Scenario, distance_m: float, seed: int, seconds: float, timer: _SolveTimer
) -> dict[str, list[float]]:
    world = World(scenario, Actuation.RRMA, seed=seed)
    model = array_model_for(world)
    trackers = {
        "subarray": Tracker(model),
        "full": Tracker(model, TrackerConfig(use_subarray=False)),
    }
    # The operator knows which way the lumen runs at the start: it signs the heading.
    for tracker in trackers.values():
        tracker.hint_direction(scenario.tube.sample(0.0).tangent)
    controller = OracleController(world, Actuation.RRMA, OracleSettings(distance_m=distance_m))
    reports = ActuatorReportHistory(capacity=512)
    truth = ActuatorReportHistory(capacity=512)  # reused for the true capsule pose

    def record() -> None:
        reported = world.reported_actuator_pose()
        reports.add(world.t_s, reported.center_m, reported.moment_Am2)
        state = world.capsule.state()
        truth.add(world.t_s, state.position, state.moment_dir)

    out: dict[str, list[float]] = {
        k: []
        for k in (
            "position_mm",
            "moment_deg",
            "full_position_mm",
            "full_moment_deg",
            "heading_deg",
            "subarray_ms",
            "full_ms",
            "subarray_solve_ms",
            "full_solve_ms",
            "init_ms",
            "lost",
            "t_s",
        )
    }
    record()
    t_control = 0.0
    frame_count = 0
    while world.t_s < seconds:
        if world.t_s >= t_control - 1e-9:
            controller.update()
            t_control += controller.period_s
        frames = world.advance_to(world.t_s + world.dt_s)
        record()
        for frame in frames:
            centers, moments = reports.at(frame.sample_t_s)
            estimates = {}
            for name, tracker in trackers.items():
                timer.take()
                start = perf_seconds()
                estimates[name] = tracker.update(
                    frame.t_s, frame.B_T, frame.usable, centers, moments
                )
                out[f"{name}_solve_ms"].append(timer.take() * 1e3)
                out[f"{name}_ms"].append((perf_seconds() - start) * 1e3)
            if frame_count % 100 == 10:
                start = perf_seconds()
                initialise(model, frame.B_T, frame.usable, centers, moments)
                out["init_ms"].append((perf_seconds() - start) * 1e3)
            frame_count += 1
            estimate = estimates["subarray"]
            out["lost"].append(0.0 if estimate.status.has_estimate else 1.0)
            out["t_s"].append(frame.t_s)
            if frame.t_s < SETTLE_S or not estimate.status.has_estimate:
                continue
            t_mid = np.array([frame.sample_t_s.mean()])
            position, moment = truth.at(t_mid)
            moment_dir = moment[0] / np.linalg.norm(moment[0])
            out["position_mm"].append(
                float(np.linalg.norm(estimate.position_m - position[0])) * 1e3
            )
            out["moment_deg"].append(_angle_deg(estimate.moment_dir, moment_dir))
            full = estimates["full"]
            if full.status.has_estimate:
                error = float(np.linalg.norm(full.position_m - position[0])) * 1e3
                out["full_position_mm"].append(error)
                out["full_moment_deg"].append(_angle_deg(full.moment_dir, moment_dir))
            if estimate.heading is not None:
                axis = world.capsule.state().axis
                out["heading_deg"].append(_angle_deg(estimate.heading, axis))
    return out


def _rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if values else math.nan


def _p(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def _longest_gap_s(t: list[float], lost: list[float]) -> float:
    longest, start = 0.0, None
    for time, missing in zip(t, lost, strict=True):
        if missing and start is None:
            start = time
        elif not missing and start is not None:
            longest = max(longest, time - start)
            start = None
    if start is not None:
        longest = max(longest, t[-1] - start)
    return longest


def bench_localization(seconds: float = 4.0, seed: int = 0) -> dict[str, Any]:
    """Run the grid under both error models; the figures with their units in the keys."""
    if not seconds > SETTLE_S:
        raise ValueError(f"--seconds: expected more than {SETTLE_S} s, got {seconds}")
    results: dict[str, Any] = {}
    models: tuple[tuple[str, dict[str, Any]], ...] = (("default", {}), ("harsh", HARSH))
    for model_name, overrides in models:
        sensors = apply_overrides(SensorParams(), overrides, f"{model_name} error model")
        merged: dict[str, list[float]] = {}
        gaps = []
        runs = 0
        for height in HEIGHTS_M:
            for distance in DISTANCES_M:
                for offset in OFFSETS_M:
                    run = _run(_scenario(height, offset, sensors), distance, seed + runs, seconds)
                    runs += 1
                    gaps.append(_longest_gap_s(run["t_s"], run["lost"]))
                    for key, values in run.items():
                        merged.setdefault(key, []).extend(values)
        results[model_name] = {
            "runs": runs,
            "frames": len(merged["lost"]),
            "position_rmse_mm": round(_rms(merged["position_mm"]), 3),
            "position_p95_mm": round(_p(merged["position_mm"], 95), 3),
            "full_array_position_rmse_mm": round(_rms(merged["full_position_mm"]), 3),
            "full_array_moment_rmse_deg": round(_rms(merged["full_moment_deg"]), 3),
            "moment_rmse_deg": round(_rms(merged["moment_deg"]), 3),
            "moment_p95_deg": round(_p(merged["moment_deg"], 95), 3),
            "heading_rmse_deg": round(_rms(merged["heading_deg"]), 3),
            "heading_p95_deg": round(_p(merged["heading_deg"], 95), 3),
            "lost_fraction": round(statistics.fmean(merged["lost"]), 5),
            "longest_gap_s": round(max(gaps), 3),
            "subarray_update_ms_median": round(statistics.median(merged["subarray_ms"]), 3),
            "subarray_update_ms_p99": round(_p(merged["subarray_ms"], 99), 3),
            "full_update_ms_median": round(statistics.median(merged["full_ms"]), 3),
            "full_update_ms_p99": round(_p(merged["full_ms"], 99), 3),
            "subarray_solve_ms_median": round(statistics.median(merged["subarray_solve_ms"]), 3),
            "subarray_solve_ms_p99": round(_p(merged["subarray_solve_ms"], 99), 3),
            "full_solve_ms_median": round(statistics.median(merged["full_solve_ms"]), 3),
            "full_solve_ms_p99": round(_p(merged["full_solve_ms"], 99), 3),
            "init_ms_median": round(statistics.median(merged["init_ms"]), 2),
            "init_ms_max": round(max(merged["init_ms"]), 2),
        }
    return {
        "schema": "capnav.bench.localization/1",
        "grid": {
            "heights_m": HEIGHTS_M,
            "actuator_distances_m": DISTANCES_M,
            "offsets_m": OFFSETS_M,
            "seconds_per_run": seconds,
            "settle_s": SETTLE_S,
        },
        "error_models": results,
    }
