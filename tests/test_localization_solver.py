"""The joint capsule + actuator fit, the global search and the sub-array, on data made by
magpylib (the exact ring and sphere), not by capnav's own field code.

Tolerances. The fit reports its covariance; with the test station's weights (white noise
only, as in the data) that is the noise-limited precision σ. The other error is the model's:
the fit treats the ring as a point dipole, whose field differs from the ring's by at most
ε = 0.5 % at the sensors (stack.md §6). A relative field error ε moves a 1/r³ source by
about ε r / 3 (0.17 mm at 10 cm) and turns its moment by about ε rad (0.3°). So a recovered
pose must lie within 5σ + ε r/3 in position and 5σ + ε in angle; 5σ leaves a false-failure
rate below 10⁻⁵ per component.
"""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest

from algorithms.localization import (
    PoseState,
    SearchGrid,
    SolveResult,
    TrackerConfig,
    initialise,
    select_subarray,
    solve_pose,
)
from algorithms.localization import model as mm
from algorithms.localization.chart import so3_log
from tests.test_localization_model import (
    ACTUATOR_MOMENT_AM2,
    RING_MISMATCH,
    RING_MOMENT_AM2,
    ActuatorError,
    angle_deg,
    reading,
    station,
)

ERROR = ActuatorError()


def _tolerances(result: SolveResult, height_m: float) -> tuple[float, float]:
    """Position (m) and angle (deg) tolerances of the module docstring."""
    sigma_p = result.position_sigma_m
    sigma_u = math.sqrt(float(np.trace(result.covariance[3:5, 3:5])))
    position = 5.0 * sigma_p + RING_MISMATCH * height_m / 3.0
    angle = math.degrees(5.0 * sigma_u + RING_MISMATCH)
    return position, angle


def _scene(height_m: float, moment_dir: np.ndarray, axis: np.ndarray, seed: int = 0) -> dict:
    """The capsule at ``height_m`` near the array's centre, the actuator 15 cm above it
    with its moment in the horizontal plane; the actuator reported with the station's error."""
    model = station()
    rng = np.random.default_rng(seed)
    capsule = np.array([0.021, -0.013, height_m])
    reported_center = capsule + np.array([0.01, 0.0, 0.15])
    reported_moment = ACTUATOR_MOMENT_AM2 * np.array([0.8, 0.6, 0.0])
    true_center, true_moment = ERROR.apply(reported_center, reported_moment)
    B = reading(model, capsule, axis, moment_dir, true_center, true_moment, rng)
    return {
        "model": model,
        "B": B,
        "capsule": capsule,
        "moment_dir": moment_dir / np.linalg.norm(moment_dir),
        "center": reported_center,
        "moment": reported_moment,
    }


@pytest.mark.parametrize("height_m", [0.08, 0.10, 0.12])
def test_the_pose_is_recovered_and_the_actuator_report_corrected(height_m: float) -> None:
    moment_dir = np.array([0.6, -0.3, 0.74])
    moment_dir /= np.linalg.norm(moment_dir)
    axis = np.cross(moment_dir, [0.0, 1.0, 0.0])
    s = _scene(height_m, moment_dir, axis)
    start = PoseState.start(
        s["capsule"] + np.array([0.005, -0.004, 0.006]), moment_dir + np.array([0.15, 0.1, 0.0])
    )
    r = solve_pose(s["model"], s["B"], np.arange(80), s["center"], s["moment"], start)
    assert r.converged
    tol_p, tol_a = _tolerances(r, height_m)
    # The tolerance is not vacuous: at ≤ 12 cm the noise-limited σ is below a millimetre
    # (3-D, with the actuator's 7 unknowns fitted alongside).
    assert r.position_sigma_m < 1e-3
    assert np.linalg.norm(r.state.position_m - s["capsule"]) < tol_p
    assert angle_deg(r.state.moment_dir, s["moment_dir"]) < tol_a
    assert np.all(np.sqrt(np.diag(r.covariance[3:5, 3:5])) < math.radians(1.0))
    # The residual sits at the noise: χ ≈ 1 (plus the ring's octupole, ~0.5 µT at 8 cm).
    assert 0.8 < r.chi < 1.5
    # The actuator correction moves from the report toward the truth, in every part.
    offset_error = np.linalg.norm(r.state.actuator_offset_m - ERROR.offset_m)
    assert offset_error < 0.5 * np.linalg.norm(ERROR.offset_m)
    # The rotation's part across the moment changes the field by |B|·θ ≈ 0.7 µT per sensor
    # at these distances (about the noise) and is partly taken up by the capsule, so one
    # frame narrows it only a little (the tracker carries it over frames); its part along
    # the moment is invisible (a dipole is symmetric about it). It must stay consistent.
    rotation_error = so3_log(r.state.actuator_rotation) - ERROR.rotvec
    sigma_rot = np.sqrt(np.diag(r.covariance[mm.SLICE_ACT_ROTATION, mm.SLICE_ACT_ROTATION]))
    assert np.all(np.abs(rotation_error) < 5.0 * sigma_rot)
    assert np.all(sigma_rot <= s["model"].actuator_rotation_sigma_rad * (1 + 1e-9))
    assert abs(r.state.actuator_scale - 1.0 - ERROR.scale) < 0.5 * ERROR.scale


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("start_off_deg", [0.0, 20.0])
def test_moments_along_the_sensor_normal_are_no_singularity(
    sign: float, start_off_deg: float
) -> None:
    """The poles θ = 0, π of the (θ, φ) chart: the moment along ±z (the sensor normal),
    started exactly there or 20° away; and a truth 20° off the pole started on it."""
    truth = np.array([0.0, 0.0, sign])
    s = _scene(0.10, truth, np.array([1.0, 0.0, 0.0]), seed=1)
    tilt = math.radians(start_off_deg)
    start_dir = np.array([math.sin(tilt), 0.0, sign * math.cos(tilt)])
    start = PoseState.start(s["capsule"] + [0.003, 0.003, -0.003], start_dir)
    r = solve_pose(s["model"], s["B"], np.arange(80), s["center"], s["moment"], start)
    tol_p, tol_a = _tolerances(r, 0.10)
    assert r.converged
    assert np.linalg.norm(r.state.position_m - s["capsule"]) < tol_p
    assert angle_deg(r.state.moment_dir, truth) < tol_a

    tilted = np.array([math.sin(0.35), 0.0, sign * math.cos(0.35)])
    s = _scene(0.10, tilted, np.array([0.0, 1.0, 0.0]), seed=2)
    start = PoseState.start(s["capsule"], np.array([0.0, 0.0, sign]))
    r = solve_pose(s["model"], s["B"], np.arange(80), s["center"], s["moment"], start)
    assert r.converged
    assert angle_deg(r.state.moment_dir, tilted) < _tolerances(r, 0.10)[1]


def test_the_reported_covariance_is_honest() -> None:
    """Over 40 noise draws on dipole data (no model mismatch), the RMS position error
    matches the fit's σ: the RMS of 40 draws of a 3-D error scatters by 1/sqrt(2·120) ≈ 6 %,
    so [0.7, 1.4] is beyond 5 of those."""
    model = station()
    rng = np.random.default_rng(7)
    truth = np.array([0.03, 0.02, 0.11])
    moment_dir = np.array([0.0, 0.8, 0.6])
    center, moment = truth + np.array([0.0, 0.0, 0.15]), np.array([0.0, ACTUATOR_MOMENT_AM2, 0.0])
    clean = model.background_T + magpy.getB(
        [
            magpy.misc.Dipole(moment=RING_MOMENT_AM2 * moment_dir, position=truth),
            magpy.misc.Dipole(moment=moment, position=center),
        ],
        model.sensor_positions_m,
        sumup=True,
    )
    start = PoseState.start(truth, moment_dir)
    errors, sigmas = [], []
    for _ in range(40):
        B = clean + rng.normal(0.0, model.noise_T, clean.shape)
        r = solve_pose(model, B, np.arange(80), center, moment, start)
        errors.append(np.linalg.norm(r.state.position_m - truth))
        sigmas.append(r.position_sigma_m)
    ratio = math.sqrt(np.mean(np.square(errors))) / float(np.mean(sigmas))
    assert 0.7 < ratio < 1.4


def test_the_capsule_moment_can_be_refined() -> None:
    """A magnet 4 % stronger than calibrated: with the refinement on, the scale comes out
    within 5σ + ε of 1.04 (ε: the ring's mismatch, which a scale can absorb)."""
    model = station()
    rng = np.random.default_rng(4)
    capsule = np.array([-0.05, 0.04, 0.09])
    axis, moment_dir = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    B = model.background_T + rng.normal(0.0, model.noise_T, (80, 3))
    from tests.test_localization_model import ring_field

    B += ring_field(model.sensor_positions_m, capsule, axis, moment_dir, 1.04 * RING_MOMENT_AM2)
    start = PoseState.start(capsule + 0.002, moment_dir)
    no_actuator = np.zeros(3), np.zeros(3)
    r = solve_pose(model, B, np.arange(80), *no_actuator, start, refine_capsule_moment=True)
    sigma_k = math.sqrt(r.covariance[mm.INDEX_CAPSULE_SCALE, mm.INDEX_CAPSULE_SCALE])
    assert abs(r.state.capsule_scale - 1.04) < 5.0 * sigma_k + RING_MISMATCH
    assert np.linalg.norm(r.state.position_m - capsule) < _tolerances(r, 0.09)[0]
    # Without it, the fit must explain a 4 % stronger field with the wrong magnitude.
    fixed = solve_pose(model, B, np.arange(80), *no_actuator, start)
    assert fixed.chi > r.chi


def test_sensors_may_be_a_mask_or_indices_and_bad_inputs_are_named() -> None:
    s = _scene(0.1, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    mask = np.ones(80, dtype=bool)
    mask[[3, 40]] = False
    start = PoseState.start(s["capsule"], s["moment_dir"])
    a = solve_pose(s["model"], s["B"], mask, s["center"], s["moment"], start)
    b = solve_pose(s["model"], s["B"], np.flatnonzero(mask), s["center"], s["moment"], start)
    np.testing.assert_array_equal(a.sensors, b.sensors)
    np.testing.assert_allclose(a.state.position_m, b.state.position_m, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="B_T"):
        solve_pose(s["model"], s["B"][:79], mask, s["center"], s["moment"], start)
    with pytest.raises(ValueError, match="sensors"):
        solve_pose(s["model"], s["B"], mask[:79], s["center"], s["moment"], start)
    with pytest.raises(ValueError, match="actuator_center_m"):
        solve_pose(s["model"], s["B"], mask, np.zeros(2), s["moment"], start)
    bad = s["B"].copy()
    bad[5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        solve_pose(s["model"], bad, np.arange(80), s["center"], s["moment"], start)


# --------------------------------------------------------------------------- global search
@pytest.mark.parametrize(
    "capsule",
    [(0.0, 0.0, 0.09), (-0.2, 0.15, 0.12), (0.25, -0.18, 0.06), (0.1, 0.05, 0.17)],
)
def test_the_global_search_finds_the_capsule_with_no_prior(capsule: tuple) -> None:
    """From nothing: anywhere over the array, up to 17 cm, with the actuator above."""
    p = np.array(capsule)
    moment_dir = np.array([0.36, 0.48, -0.8])
    axis = np.cross(moment_dir, [1.0, 0.0, 0.0])
    model = station()
    rng = np.random.default_rng(11)
    center, moment = (
        p + np.array([0.0, 0.02, 0.15]),
        ACTUATOR_MOMENT_AM2 * np.array([0.0, 0.6, 0.8]),
    )
    B = reading(model, p, axis, moment_dir, *ERROR.apply(center, moment), rng)
    cfg = TrackerConfig()
    found = initialise(
        model, B, np.ones(80, dtype=bool), center, moment, cfg, SearchGrid.from_config(cfg)
    )
    start = PoseState.start(found.position_m, found.moment_dir)
    polish = solve_pose(model, B, np.arange(80), center, moment, start)
    tol_p, tol_a = _tolerances(polish, p[2])
    assert np.linalg.norm(found.position_m - p) < tol_p
    assert angle_deg(found.moment_dir, moment_dir) < tol_a
    assert found.cost < 1.5


def test_the_global_search_refuses_too_few_sensors() -> None:
    model = station()
    usable = np.zeros(80, dtype=bool)
    usable[:3] = True
    with pytest.raises(ValueError, match="usable"):
        initialise(model, model.background_T, usable, np.zeros(3), np.zeros(3))


# --------------------------------------------------------------------------- sub-array
def _window_scene() -> tuple:
    model = station()
    capsule = np.array([0.03, 0.03, 0.09])  # above sensor 50, at (0.03, 0.03)
    moment_dir = np.array([1.0, 0.0, 0.0])
    return model, capsule, moment_dir


def test_the_subarray_is_the_5x5_window_under_the_capsule() -> None:
    model, capsule, moment_dir = _window_scene()
    actuator = capsule + np.array([0.0, 0.0, 0.15]), np.array([ACTUATOR_MOMENT_AM2, 0.0, 0.0])
    chosen = select_subarray(model, np.ones(80, dtype=bool), capsule, moment_dir, *actuator)
    pos = model.sensor_positions_m[chosen]
    assert chosen.size == 25
    # Columns x = −0.09…0.15 and rows y = −0.09…0.15 (5 × 5 around (0.03, 0.03)).
    assert np.unique(np.round(pos[:, 0], 3)).size == 5
    assert np.unique(np.round(pos[:, 1], 3)).size == 5
    assert np.all(np.abs(pos[:, :2] - 0.03) < 0.12 + 1e-9)


def test_dead_sensors_leave_the_window_and_the_floor_refills_it() -> None:
    model, capsule, moment_dir = _window_scene()
    actuator = capsule + np.array([0.0, 0.0, 0.15]), np.array([ACTUATOR_MOMENT_AM2, 0.0, 0.0])
    usable = np.ones(80, dtype=bool)
    full = select_subarray(model, usable, capsule, moment_dir, *actuator)
    usable[full[:20]] = False  # 20 of the 25 die
    chosen = select_subarray(model, usable, capsule, moment_dir, *actuator, min_count=12)
    assert chosen.size == 12
    assert not np.any(np.isin(chosen, full[:20]))
    assert np.all(np.isin(full[20:], chosen))  # the survivors stay


def test_saturated_sensors_leave_the_window() -> None:
    """The actuator 7 cm above a sensor of the window saturates it and its neighbours
    (13.5 mT on the axis, against 4.9 mT full scale)."""
    model, capsule, moment_dir = _window_scene()
    sensor = 35  # at (−0.03, −0.03)
    above = model.sensor_positions_m[sensor] + [0.0, 0.0, 0.07]
    moment = np.array([0.0, 0.0, ACTUATOR_MOMENT_AM2])
    chosen = select_subarray(model, np.ones(80, dtype=bool), capsule, moment_dir, above, moment)
    field = magpy.misc.Dipole(moment=moment, position=above).getB(model.sensor_positions_m)
    total = np.abs(field + model.background_T).sum(axis=1)
    assert total[sensor] > model.full_scale_T
    assert sensor not in chosen and chosen.size >= 12
    assert np.all(total[chosen] <= 0.8 * model.full_scale_T)
    # A measured reading near full scale is left out even if the prediction is fine.
    far = np.array([0.0, 0.0, 1.0])  # the actuator out of the way
    measured = model.background_T.copy()
    measured[sensor] = [4.0e-3, 0.0, 0.0]
    chosen = select_subarray(
        model, np.ones(80, dtype=bool), capsule, moment_dir, far, moment, measured_T=measured
    )
    assert sensor not in chosen and chosen.size == 24


def test_actuator_dominated_sensors_leave_the_window() -> None:
    """The actuator low over one corner of the window: there it outshines the capsule by
    more than 30 times, and those sensors go while the floor is not reached."""
    model, capsule, moment_dir = _window_scene()
    actuator = np.array([0.15, 0.15, 0.10]), np.array([0.0, 0.0, ACTUATOR_MOMENT_AM2])
    window = select_subarray(
        model, np.ones(80, dtype=bool), capsule, moment_dir, *actuator, dominance_ratio=1e9
    )
    chosen = select_subarray(model, np.ones(80, dtype=bool), capsule, moment_dir, *actuator)
    points = model.sensor_positions_m
    act = magpy.misc.Dipole(moment=actuator[1], position=actuator[0]).getB(points)
    cap = magpy.misc.Dipole(moment=RING_MOMENT_AM2 * moment_dir, position=capsule).getB(points)
    ratio = np.linalg.norm(act, axis=1) / np.linalg.norm(cap, axis=1)
    dominated = window[ratio[window] > 30.0]
    assert dominated.size > 0 and chosen.size >= 12
    np.testing.assert_array_equal(chosen, np.setdiff1d(window, dominated))
