"""The localizer's measurement model: analytic Jacobians against finite differences, the
predicted field against magpylib, the singularity-free charts, the weights and the grid score.

The helpers at the top make data from magpylib's exact fields (the capsule's ring as a
``CylinderSegment``, the actuator as a ``Sphere``), an independent model: none of capnav's
own field code is used to make test data. The solver and tracker tests import them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms.constants import MU0
from algorithms.localization import model as mm
from algorithms.localization.chart import (
    retract_direction,
    so3_exp,
    so3_left_jacobian_inverse,
    so3_log,
    tangent_basis,
)
from algorithms.localization.initialization import SearchGrid, grid_costs
from algorithms.localization.solver import retract
from algorithms.localization.types import ActuatorPrior, ArrayModel, PoseState, TrackerConfig

# --------------------------------------------------------------------------- test data
RING_DIMENSION = (4.5e-3, 6.4e-3, 15e-3, 0.0, 360.0)
"""Inner radius, outer radius, length (m), angular extent: the capsule's N38SH ring."""
RING_MOMENT_AM2 = 0.96
ACTUATOR_DIAMETER_M = 0.05
ACTUATOR_MOMENT_AM2 = 67.7
NOISE_T = 0.5e-6
"""White noise per axis that the tests add (the station's default, ref §2.1)."""
RING_MISMATCH = 0.005
"""|B_ring − B_dipole| / |B_ring| at the sensors, at most (stack.md §6: 0.55 % at 6 cm,
0.33 % at 8 cm, 0.22 % at 10 cm; falling as 1/d²)."""


def grid_positions() -> np.ndarray:
    """The 8 × 10 array at 60 mm pitch, x = −0.27…0.27, y = −0.21…0.21, z = 0; (80, 3)."""
    col, row = np.meshgrid(np.arange(10), np.arange(8))
    return np.column_stack([(col.ravel() - 4.5) * 0.06, (row.ravel() - 3.5) * 0.06, np.zeros(80)])


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def ring_field(
    points: np.ndarray,
    center: np.ndarray,
    axis: np.ndarray,
    moment_dir: np.ndarray,
    moment_Am2: float = RING_MOMENT_AM2,
) -> np.ndarray:
    """magpylib's exact field of the diametric ring, T.

    ``center``, ``axis``, ``moment_dir`` may be (3,) or (K, 3) (a path); the result is
    (n, 3) or (K, n, 3). The moment must be perpendicular to the axis.
    """
    ri, ro, length = RING_DIMENSION[:3]
    volume = math.pi * (ro * ro - ri * ri) * length
    a = _unit(axis)
    m = _unit(moment_dir)
    assert np.all(np.abs(np.sum(a * m, axis=-1)) < 1e-9)  # test-data precondition
    frames = np.stack([m, np.cross(a, m), a], axis=-1)  # columns: local x, y, z
    ring = magpy.magnet.CylinderSegment(
        polarization=(MU0 * moment_Am2 / volume, 0.0, 0.0),
        dimension=RING_DIMENSION,
        position=np.asarray(center, dtype=float),
        orientation=Rotation.from_matrix(frames),
    )
    return np.asarray(ring.getB(points), dtype=float)


def sphere_field(points: np.ndarray, center: np.ndarray, moment_Am2: np.ndarray) -> np.ndarray:
    """magpylib's exact field of the uniformly magnetised 50 mm sphere, T; (n, 3)."""
    volume = math.pi * ACTUATOR_DIAMETER_M**3 / 6.0
    sphere = magpy.magnet.Sphere(
        polarization=MU0 * np.asarray(moment_Am2, dtype=float) / volume,
        diameter=ACTUATOR_DIAMETER_M,
        position=np.asarray(center, dtype=float),
    )
    return np.asarray(sphere.getB(points), dtype=float)


@dataclass(frozen=True)
class ActuatorError:
    """The true actuator = the reported one moved by ``offset_m``, its moment turned by
    ``rotvec`` and scaled by 1 + ``scale`` (the station's 0.2 mm / 0.1° / 0.5 %)."""

    offset_m: tuple[float, float, float] = (0.2e-3, -0.15e-3, 0.1e-3)
    rotvec: tuple[float, float, float] = (1.0e-3, -0.8e-3, 0.6e-3)
    scale: float = 0.005

    def apply(self, center: np.ndarray, moment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = Rotation.from_rotvec(self.rotvec).as_matrix()
        true_moment = (1.0 + self.scale) * np.asarray(moment, dtype=float) @ R.T
        return np.asarray(center, dtype=float) + np.asarray(self.offset_m), true_moment


def station(noise_T: float = NOISE_T, **kwargs: float) -> ArrayModel:
    """The test station: the grid, a known background, and no calibration residuals (the
    test data have none), so the fit's covariance describes the data's real errors."""
    rng = np.random.default_rng(42)
    background = np.array([18e-6, 2e-6, -44e-6]) + rng.normal(0.0, 3e-6, (80, 3))
    settings = {"sensor_scale_sigma_rel": 0.0, "sensor_position_sigma_m": 0.0, **kwargs}
    return ArrayModel(grid_positions(), background, noise_T, RING_MOMENT_AM2, **settings)


def reading(
    model: ArrayModel,
    capsule_center: np.ndarray | None,
    capsule_axis: np.ndarray | None,
    capsule_moment_dir: np.ndarray | None,
    actuator_center: np.ndarray | None,
    actuator_moment: np.ndarray | None,
    rng: np.random.Generator,
    noise_T: float = NOISE_T,
) -> np.ndarray:
    """One frame: background + magpylib fields of the magnets given + Gaussian noise, (S, 3)."""
    B = model.background_T.copy()
    points = model.sensor_positions_m
    if capsule_center is not None:
        assert capsule_axis is not None and capsule_moment_dir is not None
        B += ring_field(points, capsule_center, capsule_axis, capsule_moment_dir)
    if actuator_center is not None:
        assert actuator_moment is not None
        B += sphere_field(points, actuator_center, actuator_moment)
    return B + rng.normal(0.0, noise_T, B.shape)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two directions, deg."""
    ua, ub = _unit(a), _unit(b)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(ua, ub))), float(ua @ ub)))


# --------------------------------------------------------------------------- Jacobians
def _problem(refine: bool, moment_dir: np.ndarray) -> tuple[mm.Problem, PoseState]:
    """A frame with per-sensor actuator moments (the magnet turning during the sweep) and a
    state with non-zero corrections everywhere, so every Jacobian column is exercised."""
    model = station(sensor_scale_sigma_rel=0.007, sensor_position_sigma_m=0.3e-3)
    rng = np.random.default_rng(1)
    turn = np.linspace(0.0, 0.08, 80)
    moments = ACTUATOR_MOMENT_AM2 * np.column_stack([np.cos(turn), np.sin(turn), 0.1 + 0 * turn])
    B = model.background_T + rng.normal(0.0, 100e-6, (80, 3))
    prior = ActuatorPrior(np.array([1e-4, 0, 0, 0, 1e-3, 0, 0.001]), np.diag(np.full(7, 1e-6)))
    problem = mm.Problem(
        model, B, np.arange(80), np.array([0.03, 0.0, 0.24]), moments, refine, 0.05, prior
    )
    state = PoseState(
        position_m=np.array([0.02, -0.01, 0.09]),
        moment_dir=_unit(moment_dir),
        capsule_scale=1.02,
        actuator_offset_m=np.array([1e-4, -2e-4, 1.5e-4]),
        actuator_rotation=so3_exp(np.array([2e-3, 1e-3, -1e-3])),
        actuator_scale=1.003,
    )
    problem.set_weights(state)
    return problem, state


@pytest.mark.parametrize("refine", [False, True])
@pytest.mark.parametrize(
    "moment_dir", [(0.3, 0.5, -0.8), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (1.0, 0.0, 0.0)]
)
def test_the_analytic_jacobian_matches_central_differences(
    refine: bool, moment_dir: tuple[float, float, float]
) -> None:
    """Including the poles of the old (θ, φ) chart, ±z, where that chart is singular."""
    problem, state = _problem(refine, np.array(moment_dir))
    e, J = mm.evaluate(problem, state)
    assert J.shape == (240, mm.n_params(refine))
    np.testing.assert_allclose(e, mm.residual(problem, state), rtol=0, atol=1e-12)
    numeric = np.empty_like(J)
    for k in range(J.shape[1]):
        step = np.zeros(J.shape[1])
        step[k] = 1e-7
        plus = mm.residual(problem, retract(state, step, refine))
        minus = mm.residual(problem, retract(state, -step, refine))
        numeric[:, k] = (plus - minus) / 2e-7
    # Central differences are exact to O(h²) ~ 1e-14 relative here; rounding in the
    # residual (values up to ~1e4, rounding ~1e-12) over 2h gives ~1e-5 absolute.
    scale = np.abs(numeric).max(axis=0)
    assert np.all(np.abs(J - numeric).max(axis=0) <= 1e-6 * scale)


@pytest.mark.parametrize("refine", [False, True])
def test_the_prior_jacobian_matches_central_differences(refine: bool) -> None:
    problem, state = _problem(refine, np.array([0.3, 0.5, -0.8]))
    e, J = mm.prior(problem, state)
    assert e.shape == (7 + refine,)
    numeric = np.empty_like(J)
    for k in range(J.shape[1]):
        step = np.zeros(J.shape[1])
        step[k] = 1e-7
        plus = mm.prior(problem, retract(state, step, refine))[0]
        minus = mm.prior(problem, retract(state, -step, refine))[0]
        numeric[:, k] = (plus - minus) / 2e-7
    np.testing.assert_allclose(J, numeric, rtol=0, atol=1e-5 * np.abs(J).max())


# --------------------------------------------------------------------------- the field
def test_the_predicted_field_is_magpylibs_dipole_and_sphere() -> None:
    """The model's forward field against magpylib: a Dipole for the capsule (the model is a
    dipole by design) and the Sphere (exactly dipolar outside itself) for the actuator,
    with the correction applied to the reported pose."""
    model = station()
    center, moment = np.array([0.05, 0.02, 0.23]), np.array([40.0, -30.0, 40.0])
    state = PoseState(
        position_m=np.array([-0.04, 0.03, 0.1]),
        moment_dir=_unit(np.array([0.2, -0.9, 0.3])),
        capsule_scale=1.0,
        actuator_offset_m=np.array([1e-3, -2e-3, 0.5e-3]),
        actuator_rotation=so3_exp(np.array([0.02, -0.01, 0.03])),
        actuator_scale=1.01,
    )
    problem = mm.Problem(model, model.background_T, np.arange(80), center, moment)
    true_center, true_moment = mm.corrected_actuator(state, center, moment)
    capsule = magpy.misc.Dipole(
        moment=RING_MOMENT_AM2 * state.moment_dir, position=state.position_m
    ).getB(model.sensor_positions_m)
    expected = capsule + sphere_field(model.sensor_positions_m, true_center, true_moment)
    # rtol: magpylib's µ0 is the CODATA 2018 value, 5e-10 from capnav's 4π·10⁻⁷.
    np.testing.assert_allclose(problem.predicted(state).T, expected, rtol=1e-8, atol=1e-15)
    # And the ring is that dipole within its documented mismatch at these distances.
    axis = _unit(np.cross(state.moment_dir, [0.0, 0.0, 1.0]))
    ring = ring_field(model.sensor_positions_m, state.position_m, axis, state.moment_dir)
    mismatch = np.linalg.norm(ring - capsule, axis=1) / np.linalg.norm(ring, axis=1)
    assert mismatch.max() < RING_MISMATCH


def test_per_sensor_actuator_poses_are_used_sensor_by_sensor() -> None:
    model = station()
    rng = np.random.default_rng(3)
    centers = np.array([0.0, 0.0, 0.25]) + rng.normal(0.0, 0.01, (80, 3))
    moments = rng.normal(0.0, 40.0, (80, 3))
    state = PoseState.start(np.array([0.0, 0.0, 0.1]), np.array([1.0, 0.0, 0.0]))
    problem = mm.Problem(model, model.background_T, np.arange(80), centers, moments)
    expected = magpy.misc.Dipole(
        moment=RING_MOMENT_AM2 * state.moment_dir, position=state.position_m
    )
    field = expected.getB(model.sensor_positions_m)
    for i in (0, 17, 79):
        field[i] += sphere_field(model.sensor_positions_m[i : i + 1], centers[i], moments[i])
        np.testing.assert_allclose(problem.predicted(state)[:, i], field[i], rtol=1e-8)


# --------------------------------------------------------------------------- charts
DIRECTIONS = [
    (0.0, 0.0, 1.0),
    (0.0, 0.0, -1.0),
    (1.0, 0.0, 0.0),
    (0.0, -1.0, 0.0),
    (1.0, 1.0, 1.0),
    (1e-9, 0.0, 1.0),
    (0.3, -0.2, 0.9),
]


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_the_tangent_basis_is_orthonormal_everywhere(direction: tuple[float, float, float]) -> None:
    m0 = _unit(np.array(direction))
    e1, e2 = tangent_basis(m0)
    frame = np.column_stack([e1, e2, m0])
    np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-14)
    assert np.linalg.det(frame) == pytest.approx(1.0)


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_the_direction_chart_is_the_exponential_map(direction: tuple[float, float, float]) -> None:
    """|u| is the angle moved, the direction is e1·u1 + e2·u2, at the poles as anywhere."""
    m0 = _unit(np.array(direction))
    e1, e2 = tangent_basis(m0)
    np.testing.assert_allclose(retract_direction(m0, np.zeros(2)), m0, atol=1e-15)
    for u in (np.array([0.3, 0.0]), np.array([-0.2, 0.5]), np.array([1e-8, 2e-8])):
        m = retract_direction(m0, u)
        assert np.linalg.norm(m) == pytest.approx(1.0)
        assert math.radians(angle_deg(m, m0)) == pytest.approx(np.linalg.norm(u), rel=1e-6)
        tangent = m - (m @ m0) * m0
        expected = _unit(u[0] * e1 + u[1] * e2)
        np.testing.assert_allclose(_unit(tangent), expected, atol=1e-6)


def test_the_rotation_helpers_round_trip_and_match_their_derivative() -> None:
    rng = np.random.default_rng(5)
    for w in [np.zeros(3), np.array([1e-9, 0, 0]), *rng.normal(0.0, 0.5, (5, 3))]:
        R = so3_exp(w)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
        np.testing.assert_allclose(so3_log(R), w, atol=1e-12)
        numeric = np.empty((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = 1e-7
            numeric[:, k] = (so3_log(so3_exp(d) @ R) - so3_log(so3_exp(-d) @ R)) / 2e-7
        np.testing.assert_allclose(so3_left_jacobian_inverse(w), numeric, atol=1e-7)


# --------------------------------------------------------------------------- weights, inputs
def test_the_weights_fall_back_to_the_noise_and_grow_with_the_field() -> None:
    model = station(sensor_scale_sigma_rel=0.007, sensor_position_sigma_m=0.3e-3)
    zero = np.zeros((3, 2))
    far = np.full(2, 1.0)
    np.testing.assert_allclose(mm.sensor_sigmas(model, zero, zero, far, far), NOISE_T)
    field = np.array([[1000e-6, 0.0], [0.0, 0.0], [0.0, 10e-6]])
    sigma = mm.sensor_sigmas(model, zero, field, far, far)
    assert sigma[0] > 10 * NOISE_T > sigma[1] > NOISE_T  # 0.7 % of 1000 µT = 7 µT


def test_the_weights_are_the_documented_error_model_at_the_station_distances() -> None:
    """σ_i² = σ_n² + c_s²|B_c + B_a|² + σ_s²·9(|B_c|²/r_c² + |B_a|²/r_a²) (the model module's
    docstring), with the fields from magpylib and the distances from the geometry. Both
    magnets sit about 15 cm from the sensors, where 9σ_s²/r² (0.3 mm) is comparable to c_s²
    (0.7 %): the position term is not negligible there, so a wrong factor on it shows."""
    model = station(sensor_scale_sigma_rel=0.007, sensor_position_sigma_m=0.3e-3)
    sensors = model.sensor_positions_m[[34, 35, 44, 45]]  # (±0.03, ±0.03, 0)
    capsule_at = np.array([-0.03, 0.0, 0.14])
    actuator_at = np.array([0.03, 0.0, 0.14])  # beside it: as far from the sensors
    capsule = magpy.misc.Dipole(
        moment=RING_MOMENT_AM2 * _unit(np.array([0.3, -0.5, 0.8])), position=capsule_at
    ).getB(sensors)
    actuator = sphere_field(sensors, actuator_at, np.array([20.0, -40.0, 50.0]))
    r_c = np.linalg.norm(sensors - capsule_at, axis=1)
    r_a = np.linalg.norm(sensors - actuator_at, axis=1)
    assert np.all((np.abs(r_c - 0.15) < 0.01) & (np.abs(r_a - 0.15) < 0.01))
    b2 = np.sum((capsule + actuator) ** 2, axis=1)
    scale_term = 0.007**2 * b2
    position_term = (
        (0.3e-3) ** 2
        * 9.0
        * (np.sum(capsule**2, axis=1) / r_c**2 + np.sum(actuator**2, axis=1) / r_a**2)
    )
    assert np.all(position_term > 0.3 * scale_term)  # the premise: comparable terms
    expected = np.sqrt(NOISE_T**2 + scale_term + position_term)
    sigma = mm.sensor_sigmas(model, capsule.T, actuator.T, 1.0 / r_c, 1.0 / r_a)
    np.testing.assert_allclose(sigma, expected, rtol=1e-12)  # the same sums, rounding apart


def test_bad_station_and_problem_inputs_are_refused_with_their_name() -> None:
    positions = grid_positions()
    with pytest.raises(ValueError, match="background_T"):
        ArrayModel(positions, np.zeros((79, 3)), NOISE_T, RING_MOMENT_AM2)
    with pytest.raises(ValueError, match="noise_T"):
        ArrayModel(positions, np.zeros((80, 3)), -1.0, RING_MOMENT_AM2)
    with pytest.raises(ValueError, match="sensor_positions_m"):
        ArrayModel(positions[:, :2], np.zeros((80, 3)), NOISE_T, RING_MOMENT_AM2)
    model = station()
    with pytest.raises(ValueError, match="actuator_moment_Am2"):
        mm.Problem(model, model.background_T, np.arange(80), np.zeros(3), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="sensors"):
        mm.Problem(model, model.background_T, np.array([80]), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="covariance"):
        ActuatorPrior(np.zeros(7), -np.eye(7))


# --------------------------------------------------------------------------- the grid score
def test_the_grid_score_is_lowest_at_the_capsule_with_the_right_moment() -> None:
    """Noise-free dipole data: at the true position the linear fit recovers the moment
    exactly and the calibrated-magnitude χ² is zero; no other grid point scores lower."""
    model = station()
    grid = SearchGrid.from_config(TrackerConfig())
    truth = grid.points[1234]
    m = RING_MOMENT_AM2 * _unit(np.array([0.3, -0.5, 0.81]))
    b = magpy.misc.Dipole(moment=m, position=truth).getB(model.sensor_positions_m)
    cost, direction = grid_costs(model, b, np.full(80, NOISE_T**-2), np.arange(80), grid.points)
    assert int(np.argmin(cost)) == 1234
    assert cost[1234] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(direction[1234], _unit(m), atol=1e-9)
    minima = grid.local_minima(cost)
    assert minima[0] == 1234
