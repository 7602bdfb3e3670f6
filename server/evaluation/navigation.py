"""The paper's Tables II and III in closed loop: trajectory following, and whole examinations.

**Table II (tracking).** The desired trajectory is "manually specified" in the paper; here it is
the tube's centreline lowered by the lumen's clearance (where a capsule resting on the wall has
its centre: the radius of the lumen less the capsule's), written down by someone who knows
the phantom. The desired *trajectory* is that path in time: from the start, the cruise-then-
brake profile of :mod:`algorithms.reference` at trajectory following's cruise speed and
deceleration, to ``TRACKING_GOAL_S`` of it. The capsule starts at the entry; trajectory
following (with the method's actuation) takes it there. Scores (truth): the tracking error,
the mean distance of the true capsule centre to where the desired trajectory is at that time
(the distance to the path alone would be ≈ 0 in a lumen that holds the capsule on it, and in
a collapsed colon exactly 0), sampled until the follower stops; success, that the run ends
with the goal inside the capsule's body (within half its length along the lumen: the capsule
was taken to the goal), before the time limit.

**Table III (navigation).** One examination per trial: the Navigator's insertion (AP under
RRMA) until the far end, the path from the estimates, the scenario's goals, then withdrawal
by each method from a copy of the same station (so the methods start from the same
insertion): the goals in the order a withdrawal meets them (deepest first), and the first
revisited when there are two. Scores (truth): accuracy, the distance from the true final
position to the goal point; repeatability, the distance between the two true final positions
at the same goal; speed, the path length covered (the true positions projected on the path)
over the time taken. A simulated operator (:mod:`algorithms.operator_model`) drives
tele-operation, watching the true capsule through its perception model.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation_force import ActuatorCommand
from algorithms.localization.types import Estimate
from algorithms.mpc import RobustMPC
from algorithms.navigator import Navigator, NavigatorPhase, WithdrawalMethod
from algorithms.operator_model import SimulatedOperator
from algorithms.path import Path, path_from_points
from algorithms.reference import speed_profile
from algorithms.trajectory_following import TrajectoryFollower, mpc_config_for
from server.evaluation.closed_loop import insert, navigator_config_for
from server.evaluation.lockstep import LockStepStation
from simulators.environments import Scenario
from simulators.oracle import time_limit_for
from simulators.world import Actuation

FloatArray = NDArray[np.float64]

TRACKING_GOAL_S = 0.9
"""Where Table II's following ends, as a fraction of the desired trajectory (short of the far
end, whose closed tube the capsule cannot reach)."""
DEFAULT_GOALS_S = (0.5,)
"""Goals of a scenario that names none."""
_TRACK_EVERY = 2
"""Control steps between two samples of the truth's distance to the trajectory."""


# ------------------------------------------------------------------------------ Table II


@dataclass(frozen=True)
class TrackingResult:
    """One trajectory-following run (truth-based scores)."""

    scenario: str
    actuation: str
    seed: int
    length_m: float
    """The tube's length, m."""
    reached: bool
    reason: str
    time_s: float
    tracking_error_m: float
    """Mean distance of the true capsule centre to the desired trajectory, m."""
    tracking_error_max_m: float
    final_error_m: float
    """|true final position − goal point|, m."""
    distance_m: float
    mpc_failures: int


def desired_trajectory(scenario: Scenario, samples: int = 64) -> Path:
    """Table II's desired trajectory: the centreline lowered by the lumen's clearance."""
    tube = scenario.tube
    capsule_radius = scenario.physics.capsule_radius_mm * 1e-3
    points = []
    for s in np.linspace(0.0, tube.length_m, samples):
        sample = tube.sample(float(s))
        clearance = max(0.0, float(sample.radius_m) - capsule_radius)
        points.append(np.asarray(sample.point, dtype=float) - clearance * np.array([0, 0, 1.0]))
    return path_from_points(np.vstack(points))


@dataclass
class _TrackingState:
    done: bool = False
    reason: str = "time limit"
    steps: int = 0
    failures: int = 0


def run_tracking(
    scenario: Scenario, actuation: Actuation | str, seed: int, time_limit_s: float | None = None
) -> TrackingResult:
    """Trajectory following along :func:`desired_trajectory` from the entry to its
    :data:`TRACKING_GOAL_S`, closed loop, with the method's actuation."""
    method = Actuation(actuation)
    station = LockStepStation(scenario, method, seed)
    path = desired_trajectory(scenario)
    strategy = navigator_config_for(method).strategy
    nav_cfg = navigator_config_for(method)
    mpc = RobustMPC(mpc_config_for(strategy, rescue_time_limit_s=nav_cfg.mpc_rescue_time_limit_s))
    follower = TrajectoryFollower(
        path,
        TRACKING_GOAL_S,
        strategy,
        mpc,
        nav_cfg.actuator_moment_Am2,
        nav_cfg.capsule_moment_Am2,
        nav_cfg.follower,
    )
    limit = time_limit_s or time_limit_for(TRACKING_GOAL_S * path.length_m)
    distances: list[float] = []
    state = _TrackingState()
    s_start = path.closest(station.true_position())[0]
    t_start = station.t_s
    to_go = (TRACKING_GOAL_S - s_start) * path.length_m
    settings = nav_cfg.follower

    def desired_point(t_s: float) -> FloatArray:
        travelled, _ = speed_profile(
            np.array([t_s - t_start]), to_go, settings.cruise_speed_m_s, settings.decel_m_s2
        )
        return np.asarray(path.point(s_start + float(travelled[0]) / path.length_m))

    def control(t_s: float, est: Estimate | None, center: FloatArray) -> ActuatorCommand | None:
        if est is None or not est.status.has_estimate:
            return None
        step = follower.step(
            t_s, est.position_m, est.velocity_m_s, est.heading, est.moment_dir, center
        )
        state.steps += 1
        if step.solved and not step.mpc_success:
            state.failures += 1
        if state.steps % _TRACK_EVERY == 0:
            error = station.true_position() - desired_point(t_s)
            distances.append(float(np.linalg.norm(error)))
        if step.done:
            state.done, state.reason = True, step.reason
        return step.command

    station.run(control, lambda: state.done, station.t_s + limit)
    final = station.true_position()
    s_end = path.closest(final)[0]
    half_length = 0.5 * scenario.physics.capsule_length_mm * 1e-3
    at_goal = abs(s_end - TRACKING_GOAL_S) * path.length_m <= half_length
    return TrackingResult(
        scenario=scenario.name,
        actuation=method.value,
        seed=seed,
        length_m=scenario.tube.length_m,
        reached=at_goal and state.reason != "time limit",
        reason=state.reason,
        time_s=station.t_s,
        tracking_error_m=float(np.mean(distances)) if distances else math.nan,
        tracking_error_max_m=float(np.max(distances)) if distances else math.nan,
        final_error_m=float(np.linalg.norm(final - follower.goal_point_m)),
        distance_m=abs(s_end - s_start) * path.length_m,
        mpc_failures=state.failures,
    )


# ----------------------------------------------------------------------------- Table III


@dataclass(frozen=True)
class VisitScore:
    """One goal visit, scored against the truth."""

    visit: int
    goal_index: int
    goal_s: float
    reached: bool
    reason: str
    duration_s: float
    distance_m: float
    accuracy_m: float
    """|true final position − goal point|, m."""
    estimated_error_m: float
    """The Navigator's own (estimated) error, m."""
    final_position_m: tuple[float, float, float]

    @property
    def speed_m_s(self) -> float:
        return self.distance_m / self.duration_s if self.duration_s > 0 else 0.0


@dataclass(frozen=True)
class WithdrawalScore:
    method: str
    complete: bool
    visits: tuple[VisitScore, ...]
    trace_m: tuple[tuple[float, float, float], ...] = ()
    """True capsule centre every half second, when traces were asked for (plots)."""

    @property
    def repeatability_m(self) -> float | None:
        """Mean distance between the two true final positions at a goal reached twice (a visit
        that did not reach its goal ended wherever it gave up: not a repetition)."""
        by_goal: dict[int, list[FloatArray]] = {}
        for v in self.visits:
            if v.reached:
                by_goal.setdefault(v.goal_index, []).append(np.asarray(v.final_position_m))
        gaps = [float(np.linalg.norm(f[1] - f[0])) for f in by_goal.values() if len(f) >= 2]
        return float(np.mean(gaps)) if gaps else None


@dataclass(frozen=True)
class ExaminationResult:
    """One trial of Table III: the insertion, and each method's withdrawal from it."""

    scenario: str
    seed: int
    length_m: float
    inserted: bool
    insertion_time_s: float
    insertion_distance_m: float
    path_length_m: float | None
    goals_s: tuple[float, ...]
    withdrawals: dict[str, WithdrawalScore] = field(default_factory=dict)
    path_points_m: list[list[float]] | None = None
    insertion_truth_m: list[list[float]] | None = None

    @property
    def insertion_speed_mm_s(self) -> float:
        t = self.insertion_time_s
        return 1e3 * self.insertion_distance_m / t if t > 0 else 0.0


def visit_order(goals_s: tuple[float, ...]) -> list[int]:
    """Goals in the order a withdrawal meets them (deepest first), the first revisited."""
    order = sorted(range(len(goals_s)), key=lambda i: -goals_s[i])
    return [*order, order[0]] if len(order) >= 2 else order


def run_examination(
    scenario: Scenario,
    seed: int,
    methods: tuple[str, ...] = ("teleop", "backward-ap", "tf"),
    actuation: Actuation | str = Actuation.RRMA,
    keep_traces: bool = False,
) -> ExaminationResult:
    """One examination: insertion, path, goals, then withdrawal by each method (Table III)."""
    chosen = [WithdrawalMethod(m) for m in methods]
    station = LockStepStation(scenario, actuation, seed)
    s0 = station.world.capsule.s_m
    navigator = Navigator(scenario.tube.sample(0.0).tangent, navigator_config_for(actuation))
    truth_trace: list[list[float]] = []
    referee = insert(station, navigator)
    goals = tuple(scenario.goals_s) if scenario.goals_s else DEFAULT_GOALS_S
    base = {
        "scenario": scenario.name,
        "seed": seed,
        "length_m": scenario.tube.length_m,
        "insertion_time_s": station.t_s,
        "insertion_distance_m": station.world.capsule.s_m - s0,
        "goals_s": goals,
    }
    if not referee.reached:
        return ExaminationResult(inserted=False, path_length_m=None, **base)  # type: ignore[arg-type]
    try:
        path = navigator.generate_path()
    except ValueError:
        return ExaminationResult(inserted=False, path_length_m=None, **base)  # type: ignore[arg-type]
    navigator.set_goals(goals)
    withdrawals = {}
    for method in chosen:
        withdrawals[method.value] = _withdraw(
            copy.deepcopy(station), copy.deepcopy(navigator), path, method, seed, keep_traces
        )
    if keep_traces:
        _, p = navigator.insertion_samples()
        truth_trace = [list(map(float, q)) for q in p]
    return ExaminationResult(
        inserted=True,
        path_length_m=path.length_m,
        withdrawals=withdrawals,
        path_points_m=[list(map(float, q)) for q in path.sample(200)] if keep_traces else None,
        insertion_truth_m=truth_trace or None,
        **base,  # type: ignore[arg-type]
    )


def _withdraw(
    station: LockStepStation,
    navigator: Navigator,
    path: Path,
    method: WithdrawalMethod,
    seed: int,
    keep_trace: bool = False,
) -> WithdrawalScore:
    order = visit_order(tuple(g.s for g in navigator.goals))
    navigator.start_withdrawal(station.t_s, method, order)
    scores: list[VisitScore] = []
    visit_start = {"t": station.t_s, "s": path.closest(station.true_position())[0]}
    operator: dict[str, SimulatedOperator | None] = {"op": None}
    trace: list[tuple[float, float, float]] = []
    next_trace = [station.t_s]

    def observe(t_s: float) -> None:
        """The tele-operator looks at the screen (between the Navigator's steps)."""
        if keep_trace and t_s >= next_trace[0]:
            next_trace[0] = t_s + 0.5
            q = station.true_position()
            trace.append((float(q[0]), float(q[1]), float(q[2])))
        if method is not WithdrawalMethod.TELEOP:
            return
        visit = navigator.current_visit
        if visit is None:
            return
        if operator["op"] is None:
            operator["op"] = SimulatedOperator(seed=1000 * seed + len(scores))
        op = operator["op"]
        assert op is not None
        goal = navigator.goals[navigator.visits[visit]]
        click = op.step(
            t_s,
            station.true_position(),
            lambda q: path.closest(q)[0],
            goal.s,
            path.length_m,
        )
        if click is not None:
            navigator.submit_jog(click)
        if op.done:
            navigator.confirm_goal(t_s)

    def control(t_s: float, est: Estimate | None, center: FloatArray) -> ActuatorCommand | None:
        before = len(navigator.results)
        step = navigator.step(t_s, est, center)
        if len(navigator.results) > before:
            _score(navigator, station, path, visit_start, scores)
            operator["op"] = None
        return step.command

    def finished() -> bool:
        # A confirmation made while observing ends a visit outside the Navigator's step.
        if len(navigator.results) > len(scores):
            _score(navigator, station, path, visit_start, scores)
            operator["op"] = None
        return navigator.phase is not NavigatorPhase.WITHDRAWAL

    limit = station.t_s + navigator.config.visit_timeout_s * (len(order) + 1)
    station.run(control, finished, limit, on_control=observe)
    return WithdrawalScore(
        method=method.value,
        complete=navigator.phase is NavigatorPhase.COMPLETE,
        visits=tuple(scores),
        trace_m=tuple(trace),
    )


def _score(
    navigator: Navigator,
    station: LockStepStation,
    path: Path,
    visit_start: dict[str, float],
    scores: list[VisitScore],
) -> None:
    result = navigator.results[len(scores)]
    goal = navigator.goals[result.goal_index]
    final = station.true_position()
    s_end = path.closest(final)[0]
    scores.append(
        VisitScore(
            visit=result.visit,
            goal_index=result.goal_index,
            goal_s=goal.s,
            reached=result.reached,
            reason=result.reason,
            duration_s=station.t_s - visit_start["t"],
            distance_m=abs(s_end - visit_start["s"]) * path.length_m,
            accuracy_m=float(np.linalg.norm(final - goal.point_m)),
            estimated_error_m=result.error_m,
            final_position_m=(float(final[0]), float(final[1]), float(final[2])),
        )
    )
    visit_start["t"] = station.t_s
    visit_start["s"] = s_end


WITHDRAWAL_KEY = {"teleop": "teleop", "backward-ap": "backward_ap", "tf": "tf"}
"""Withdrawal method → its key in the evaluation JSON, the runs' and the summary's alike
(DESIGN.md: ``backward_ap``)."""


def examination_record(result: ExaminationResult) -> dict[str, Any]:
    """One trial's JSON-able record, units in the key names."""
    record: dict[str, Any] = {
        "environment": result.scenario,
        "seed": result.seed,
        "length_mm": round(result.length_m * 1e3, 1),
        "inserted": result.inserted,
        "insertion_time_s": round(result.insertion_time_s, 3),
        "insertion_speed_mm_s": round(result.insertion_speed_mm_s, 3),
        "path_length_mm": None
        if result.path_length_m is None
        else round(result.path_length_m * 1e3, 1),
        "goals_s": list(result.goals_s),
        "withdrawal": {},
    }
    for name, w in result.withdrawals.items():
        rep = w.repeatability_m
        record["withdrawal"][WITHDRAWAL_KEY[name]] = {
            "complete": w.complete,
            "repeatability_mm": None if rep is None else round(rep * 1e3, 3),
            **({"trace_m": [list(q) for q in w.trace_m]} if w.trace_m else {}),
            "visits": [
                {
                    "visit": v.visit,
                    "goal_index": v.goal_index,
                    "goal_s": v.goal_s,
                    "reached": v.reached,
                    "reason": v.reason,
                    "duration_s": round(v.duration_s, 3),
                    "distance_mm": round(v.distance_m * 1e3, 2),
                    "speed_mm_s": round(v.speed_m_s * 1e3, 3),
                    "accuracy_mm": round(v.accuracy_m * 1e3, 3),
                    "estimated_error_mm": round(v.estimated_error_m * 1e3, 3),
                    "final_position_m": list(v.final_position_m),
                }
                for v in w.visits
            ],
        }
    if result.path_points_m is not None:
        record["path_points_m"] = result.path_points_m
    return record


def tracking_record(result: TrackingResult) -> dict[str, Any]:
    return {
        "environment": result.scenario,
        "actuation": result.actuation,
        "seed": result.seed,
        "length_mm": round(result.length_m * 1e3, 1),
        "reached": result.reached,
        "reason": result.reason,
        "time_s": round(result.time_s, 3),
        "tracking_error_mm": round(result.tracking_error_m * 1e3, 3),
        "tracking_error_max_mm": round(result.tracking_error_max_m * 1e3, 3),
        "final_error_mm": round(result.final_error_m * 1e3, 3),
        "distance_mm": round(result.distance_m * 1e3, 1),
        "mpc_failures": result.mpc_failures,
    }
