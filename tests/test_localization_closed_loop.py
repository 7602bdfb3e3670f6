"""End to end: the tracker on the simulated station, frame by frame, while the oracle drives
the capsule through the straight PVC tube with RRMA.

This is the honest check: the simulator's errors are not the localizer's model — sensor
gains, misalignments and placement errors the localizer does not know, the arm's registration
and moment errors, the 8 ms sweep during which the magnet rocks and the capsule rolls, the
ring's exact field against the fit's dipole, quantisation to 0.15 µT.
"""

from __future__ import annotations

import numpy as np

from algorithms.localization import Status, Tracker
from server.station_model import array_model_for
from simulators.environments import load_scenario
from simulators.oracle import OracleController
from simulators.world import Actuation, World

SECONDS = 3.0
RMS_LIMIT_M = 1.5e-3
"""The issue's RMSE target itself (a benchmark figure, measured on longer runs). Seeds 0–4
of this 3 s run give 0.62–0.83 mm with the online sensor calibration and ~1 mm without it,
so the limit holds the target without being fitted to the run."""


def _interpolate(t: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, times, values[:, k]) for k in range(3)], axis=-1)


def test_the_tracker_follows_the_simulated_capsule() -> None:
    world = World(load_scenario("pvc-straight"), Actuation.RRMA, seed=0)
    # What calibration gives the localizer: nominal positions, a background capture.
    tracker = Tracker(array_model_for(world))
    controller = OracleController(world, Actuation.RRMA)

    # What the arm and motor report, and where the capsule truly is, at every physics step.
    times, centers, moments, truth = [], [], [], []

    def record() -> None:
        reported = world.reported_actuator_pose()
        times.append(world.t_s)
        centers.append(reported.center_m)
        moments.append(reported.moment_Am2)
        truth.append(world.capsule.state().position)

    record()
    errors, statuses = [], []
    t_control = 0.0
    while world.t_s < SECONDS:
        if world.t_s >= t_control - 1e-9:
            controller.update()
            t_control += controller.period_s
        frames = world.advance_to(world.t_s + world.dt_s)
        record()
        for frame in frames:
            # The report at each sensor's own sample instant (the magnet rocks in the sweep).
            T = np.asarray(times)
            c = _interpolate(frame.sample_t_s, T, np.asarray(centers))
            m = _interpolate(frame.sample_t_s, T, np.asarray(moments))
            m *= np.linalg.norm(moments[0]) / np.linalg.norm(m, axis=1, keepdims=True)
            estimate = tracker.update(frame.t_s, frame.B_T, frame.usable, c, m)
            statuses.append(estimate.status)
            p = _interpolate(np.array([frame.sample_t_s.mean()]), T, np.asarray(truth))[0]
            errors.append(float(np.linalg.norm(estimate.position_m - p)))

    assert len(errors) >= 0.95 * SECONDS * world.scenario.sensors.rate_hz
    assert statuses[0] is Status.INITIALISED
    assert all(s.has_estimate for s in statuses)
    rms = float(np.sqrt(np.mean(np.square(errors))))
    print(f"closed-loop RMS position error {rms * 1e3:.2f} mm over {len(errors)} frames")
    assert rms < RMS_LIMIT_M
