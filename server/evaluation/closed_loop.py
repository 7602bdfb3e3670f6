"""One closed-loop insertion: simulated sensors → localization → the Navigator's automatic
propulsion → simulated arm and motor → physics, stepped in lock-step
(:class:`server.evaluation.lockstep.LockStepStation`).

The controller sees only what a real station would: the magnetometer frames, the arm's and
motor's *reported* poses, and the tube's start tangent (the operator knows which way the lumen
runs at the entry, so it signs the heading estimator and seeds the AP's forward axis). The true
capsule pose is read only to score the run (reached the end, path covered) and to end it the
way :func:`simulators.oracle.run_oracle` does (reached, stalled, or out of time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation_force import ActuationStrategy, ActuatorCommand
from algorithms.localization.types import Estimate
from algorithms.navigator import Navigator, NavigatorConfig
from server.evaluation.lockstep import LockStepStation
from simulators.environments import Scenario
from simulators.oracle import InsertionReferee, time_limit_for
from simulators.world import Actuation

FloatArray = NDArray[np.float64]

EVALUATION_RESCUE_TIME_LIMIT_S = 2.0
"""The MPC's rescue-solve cap in the lock-step evaluation, s: far above any solve (p99
3.5 ms, BENCHMARKS.md), so a result never depends on the host's load. Measured: with the
daemon's 50 ms cap, plain dragging in a dry tube reached its goal on an idle host and, with
195 failed solves, not on one running two other evaluations."""


def navigator_config_for(actuation: Actuation | str) -> NavigatorConfig:
    """The Navigator with every setting at its default but the actuation method (and the
    MPC's rescue uncapped, :data:`EVALUATION_RESCUE_TIME_LIMIT_S`)."""
    return NavigatorConfig(
        strategy=ActuationStrategy.named(Actuation(actuation).value),
        mpc_rescue_time_limit_s=EVALUATION_RESCUE_TIME_LIMIT_S,
    )


@dataclass(frozen=True)
class InsertionResult:
    """What one closed-loop insertion did (truth-based scores)."""

    scenario: str
    actuation: str
    seed: int
    reached_end: bool
    stalled: bool
    time_s: float
    """Simulated time at the end of the run, s."""
    distance_m: float
    """Path length covered along the tube, m."""
    length_m: float
    frames: int
    """Magnetometer frames given to the tracker."""
    lost_frames: int
    """Frames without a fresh estimate (no command was sent from them)."""
    position_rmse_m: float
    """RMS distance between the estimate and the true capsule centre over the frames with an
    estimate, m (the truth at the frame's mean sample instant)."""

    @property
    def speed_mm_s(self) -> float:
        """Average speed: path length covered over the time taken (the paper's definition)."""
        return 1e3 * self.distance_m / self.time_s if self.time_s > 0 else 0.0


def insert(
    station: LockStepStation,
    navigator: Navigator,
    time_limit_s: float | None = None,
) -> InsertionReferee:
    """Run the Navigator's insertion on a station until the end, a stall or the time limit.

    The referee (truth) plays the physician who sees the far end on the endoscope's video:
    when it says the end is reached, the insertion is finished. Returns the referee.
    """
    tube = station.scenario.tube
    limit = time_limit_s if time_limit_s is not None else time_limit_for(tube.length_m)
    world = station.world
    referee = InsertionReferee(tube.length_m, world.capsule.s_m, world.t_s)
    navigator.start_insertion(world.t_s)

    def control(
        t_s: float, estimate: Estimate | None, center: FloatArray
    ) -> ActuatorCommand | None:
        return navigator.step(t_s, estimate, center).command

    station.run(control, lambda: referee.over(world.capsule.s_m, world.t_s), world.t_s + limit)
    navigator.finish_insertion(world.t_s)
    return referee


def run_insertion(
    scenario: Scenario,
    actuation: Actuation | str,
    seed: int,
    time_limit_s: float | None = None,
) -> InsertionResult:
    """Run one closed-loop AP insertion until the end, a stall or the time limit.

    Parameters
    ----------
    scenario : Scenario
        Tube, material and station parameters.
    actuation : Actuation or {"dma", "crma", "rrma"}
        The method; the AP uses it as its strategy, with every other AP setting at its default.
    seed : int
        Fixes the station's errors, the tissue and all noise.
    time_limit_s : float, optional
        Simulated seconds; defaults to :func:`simulators.oracle.time_limit_for` the length.

    Returns
    -------
    InsertionResult
    """
    method = Actuation(actuation)
    if time_limit_s is not None and not time_limit_s > 0.0:
        raise ValueError(f"time_limit_s: expected a positive number, got {time_limit_s}")
    station = LockStepStation(scenario, method, seed)
    s_start = station.world.capsule.s_m
    navigator = Navigator(scenario.tube.sample(0.0).tangent, navigator_config_for(method))
    referee = insert(station, navigator, time_limit_s)
    return InsertionResult(
        scenario=scenario.name,
        actuation=method.value,
        seed=seed,
        reached_end=referee.reached,
        stalled=referee.stalled,
        time_s=station.t_s,
        distance_m=station.world.capsule.s_m - s_start,
        length_m=scenario.tube.length_m,
        frames=station.frames,
        lost_frames=station.lost_frames,
        position_rmse_m=station.position_rmse_m,
    )
