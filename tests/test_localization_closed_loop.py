"""End to end: the tracker on the simulated station, frame by frame, while the oracle drives
the capsule through the straight PVC tube with RRMA.

This is the honest check: the simulator's errors are not the localizer's model — sensor
gains, misalignments and placement errors the localizer does not know, the arm's registration
and moment errors, the 8 ms sweep during which the magnet rocks and the capsule rolls, the
ring's exact field against the fit's dipole, quantisation to 0.15 µT.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from algorithms.localization import Status, Tracker, TrackerConfig
from server.station_model import array_model_for
from simulators.environments import load_scenario
from simulators.oracle import OracleController
from simulators.world import Actuation, World

SECONDS = 3.0
RMS_LIMIT_M = 1.5e-3
"""The issue's RMSE target itself (a benchmark figure, measured on longer runs). Seeds 0–4
of this 3 s run give 0.62–0.96 mm with the online sensor calibration and ~1 mm without it,
so the limit holds the target without being fitted to the run. It is a requirement, not a
measurement: it cannot tell a weaker error model from the right one, which is what
:func:`test_the_error_model_and_the_online_calibration_each_pay_off_in_the_closed_loop`
does."""


def _interpolate(t: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, times, values[:, k]) for k in range(3)], axis=-1)


@functools.cache
def _closed_loop(weighted: bool, self_calibration: bool) -> tuple[float, int, tuple[Status, ...]]:
    """RMS position error, frames and statuses of the tracker over the run.

    ``weighted``: the station's calibration σ in the model (per-sensor weights,
    :func:`algorithms.localization.model.sensor_sigmas`); without them every sensor is
    weighted by its white noise alone (and the online calibration, which needs the prior σ,
    is off as well)."""
    world = World(load_scenario("pvc-straight"), Actuation.RRMA, seed=0)
    # What calibration gives the localizer: nominal positions, a background capture.
    model = array_model_for(world)
    if not weighted:
        model = dataclasses.replace(model, sensor_scale_sigma_rel=0.0, sensor_position_sigma_m=0.0)
    tracker = Tracker(model, TrackerConfig(self_calibration=self_calibration))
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
    rms = float(np.sqrt(np.mean(np.square(errors))))
    return rms, int(world.scenario.sensors.rate_hz), tuple(statuses)


def test_the_tracker_follows_the_simulated_capsule() -> None:
    rms, rate_hz, statuses = _closed_loop(weighted=True, self_calibration=True)
    assert len(statuses) >= 0.95 * SECONDS * rate_hz
    assert statuses[0] is Status.INITIALISED
    assert all(s.has_estimate for s in statuses)
    print(f"closed-loop RMS position error {rms * 1e3:.2f} mm over {len(statuses)} frames")
    assert rms < RMS_LIMIT_M


def test_the_error_model_and_the_online_calibration_each_pay_off_in_the_closed_loop() -> None:
    """The simulated sensors carry gain, misalignment and placement errors the localizer does
    not know. Weighting each sensor by what its reading can be modelled to beats weighting
    by the white noise alone, and learning the calibration online beats both. (Seeds 0–4:
    0.82–1.28 mm unweighted, 0.77–0.99 mm weighted, 0.62–0.96 mm with the calibration too;
    the order holds on every seed, by 2–40 %, so the order, not a margin, is asserted.)"""
    unweighted = _closed_loop(weighted=False, self_calibration=False)[0]
    weighted = _closed_loop(weighted=True, self_calibration=False)[0]
    calibrated = _closed_loop(weighted=True, self_calibration=True)[0]
    assert calibrated < weighted < unweighted
