"""The calibration routines recover known backgrounds, registrations and moments.

The fields come from magpylib (an independent implementation: exact sphere and ring
magnets), the noise from a seeded Gaussian, so every tolerance follows from the noise: a
parameter must land within 4 of its reported standard errors (a 1-in-16,000 event per
parameter if the errors are right), and the errors themselves must be small enough to matter.
"""

from __future__ import annotations

import math
from typing import Any

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms import calibration as cal
from algorithms.constants import MU0
from algorithms.magnetics import dipole_field

SEED = 20260605
SIGMA_T = 0.5e-6
"""Per-axis sensor noise, T (the station's assumed σ, ref §2.1)."""
LSB_T = 0.15e-6
"""AK8963 resolution, T."""
ACTUATOR_MOMENT_AM2 = 67.7
ACTUATOR_DIAMETER_M = 0.05
RING = (4.5e-3, 6.4e-3, 15e-3, 0.0, 360.0)
"""The capsule's ring for magpylib's CylinderSegment: r_in, r_out, length (m), angles (deg)."""
CAPSULE_MOMENT_AM2 = 0.96
Z_SCORE = 4.0


def _grid() -> np.ndarray:
    """The 8 × 10 array at 60 mm pitch, x = −0.27…0.27, y = −0.21…0.21, z = 0."""
    x, y = np.meshgrid(np.linspace(-0.27, 0.27, 10), np.linspace(-0.21, 0.21, 8))
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(80)])


SENSORS = _grid()


def _yaw(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def _nominal() -> cal.ActuatorRegistration:
    """The installer's values: the arm beside the bed, facing it; magnet 90 mm out."""
    return cal.ActuatorRegistration(
        base_rotation=_yaw(-90.0),
        base_translation_m=np.array([0.0, 0.48, 0.12]),
        magnet_offset_m=np.array([0.0, 0.0, 0.09]),
        shaft_tilt_rad=np.zeros(2),
        motor_zero_rad=0.0,
        moment_Am2=ACTUATOR_MOMENT_AM2,
    )


def _truth(tilt: bool = True) -> cal.ActuatorRegistration:
    """A true geometry a tape measure's error away from the nominal: cm and degrees."""
    return cal.ActuatorRegistration(
        base_rotation=Rotation.from_rotvec(np.radians([1.0, -1.5, 2.5])).as_matrix() @ _yaw(-90.0),
        base_translation_m=np.array([0.015, 0.465, 0.135]),
        magnet_offset_m=np.array([0.002, -0.003, 0.100]),
        shaft_tilt_rad=np.radians([0.4, -0.3]) if tilt else np.zeros(2),
        motor_zero_rad=math.radians(3.0),
        moment_Am2=ACTUATOR_MOMENT_AM2 * 1.02,
    )


def _sphere_fields(centers: np.ndarray, moments: np.ndarray) -> np.ndarray:
    """magpylib's field of the Ø50 mm sphere at each pose, (N, S, 3), T."""
    volume = math.pi * ACTUATOR_DIAMETER_M**3 / 6.0
    return np.array(
        [
            magpy.magnet.Sphere(
                position=c, diameter=ACTUATOR_DIAMETER_M, polarization=MU0 * m / volume
            ).getB(SENSORS)
            for c, m in zip(centers, moments, strict=True)
        ]
    )


def _noisy(fields: np.ndarray, frames: int, rng: np.random.Generator) -> np.ndarray:
    """``frames`` noisy readings of static fields (..., S, 3) -> (..., frames, S, 3)."""
    shape = (*fields.shape[:-2], frames, *fields.shape[-2:])
    return fields[..., None, :, :] + SIGMA_T * rng.standard_normal(shape)


def _assert_within(got: np.ndarray, want: np.ndarray, se: np.ndarray, what: str) -> None:
    err = np.abs(np.asarray(got) - np.asarray(want))
    assert (err <= Z_SCORE * np.asarray(se)).all(), f"{what}: error {err} vs SE {se}"


# --------------------------------------------------------------------------- background
def test_background_capture_recovers_the_background_and_finds_bad_sensors() -> None:
    rng = np.random.default_rng(SEED)
    frames, dead, stuck, noisy = 40, 23, 7, 50
    background = rng.uniform(-50e-6, 50e-6, (80, 3))
    sigma = np.full((80, 1), SIGMA_T)
    sigma[noisy] = 10 * SIGMA_T  # next to a switching supply
    readings = background + sigma * rng.standard_normal((frames, 80, 3))
    readings = np.round(readings / LSB_T) * LSB_T  # the chip's quantisation
    readings[:, stuck] = readings[0, stuck]  # repeats its first reading, flagged valid
    usable = np.ones((frames, 80), dtype=bool)
    usable[:, dead] = False
    readings[:, dead] = 0.0

    result = cal.capture_background(readings, usable)

    assert np.flatnonzero(result.dead).tolist() == [dead]
    assert np.flatnonzero(result.stuck).tolist() == [stuck]
    assert np.flatnonzero(result.noisy).tolist() == [noisy]
    assert result.healthy.sum() == 77
    healthy = result.healthy
    # The mean of F frames is within 5 σ/√F (234 components: a 1e-4 chance of one beyond).
    sigma_q = math.sqrt(SIGMA_T**2 + LSB_T**2 / 12.0)  # noise plus quantisation
    err = np.abs(result.background_T - background)[healthy]
    assert err.max() < 5.0 * sigma_q / math.sqrt(frames)
    # The pooled scatter estimates σ to 1/√(2·dof) (dof = 77·39·3): within 4 of those.
    dof = 77 * (frames - 1) * 3
    assert result.residual_T == pytest.approx(sigma_q, rel=4.0 / math.sqrt(2 * dof))
    assert result.background_se_T[healthy] == pytest.approx(
        result.noise_std_T[healthy] / math.sqrt(frames)
    )
    assert "dead: 23; stuck: 7; noisy: 50" in result.summary()


def test_background_capture_subtracts_the_parked_magnets_modelled_field() -> None:
    """The arm-held magnet cannot leave the array's neighbourhood: parked 0.85 m away its
    field (magpylib's sphere) is tens of µT. Subtracting our dipole model of it at the
    reported pose (0.5 % off in |m|, as the moment prior allows) leaves the background to
    within that fraction of the field; not subtracting it leaves the whole field."""
    rng = np.random.default_rng(SEED + 5)
    frames = 30
    background = rng.uniform(-50e-6, 50e-6, (80, 3))
    centre, moment = np.array([0.0, 0.48, 0.70]), np.array([0.0, 67.7, 0.0])
    sphere = _sphere_fields(centre[None], moment[None])[0]
    assert 10e-6 < np.abs(sphere).max() < 100e-6
    readings = background + sphere + SIGMA_T * rng.standard_normal((frames, 80, 3))
    usable = np.ones((frames, 80), dtype=bool)
    modelled = dipole_field(SENSORS - centre, 1.005 * moment)
    known = np.broadcast_to(modelled, readings.shape)
    result = cal.capture_background(readings, usable, known_T=known)
    err = np.abs(result.background_T - background)
    assert err.max() < 0.006 * np.abs(sphere).max() + 5.0 * SIGMA_T / math.sqrt(frames)
    plain = cal.capture_background(readings, usable)
    assert np.abs(plain.background_T - background).max() > 0.9 * np.abs(sphere).max()
    with pytest.raises(ValueError, match="known_T: expected shape"):
        cal.capture_background(readings, usable, known_T=modelled)


def test_background_capture_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="at least 2 frames"):
        cal.capture_background(np.zeros((1, 80, 3)), np.ones((1, 80), dtype=bool))
    with pytest.raises(ValueError, match="usable"):
        cal.capture_background(np.zeros((5, 80, 3)), np.ones((5, 79), dtype=bool))
    with pytest.raises(ValueError, match="frames_T"):
        cal.capture_background(np.zeros((5, 80)), np.ones((5, 80), dtype=bool))


# --------------------------------------------------------------------------- registration
def _registration_data(
    truth: cal.ActuatorRegistration, frames: int, seed: int
) -> tuple[cal.CalibrationPoses, np.ndarray]:
    poses = cal.propose_calibration_poses(_nominal())
    centers, moments = truth.magnet_pose(
        poses.flange_positions_base, poses.flange_rotations_base, poses.motor_angles_rad
    )
    return poses, _noisy(_sphere_fields(centers, moments), frames, np.random.default_rng(seed))


def _register(
    poses: cal.CalibrationPoses, readings: np.ndarray, usable: np.ndarray, **kw: object
) -> cal.RegistrationResult:
    return cal.register_actuator(
        poses.flange_positions_base,
        poses.flange_rotations_base,
        poses.motor_angles_rad,
        readings,
        usable,
        SENSORS,
        SIGMA_T,
        _nominal(),
        **kw,  # type: ignore[arg-type]
    )


def _assert_recovers(result: cal.RegistrationResult, truth: cal.ActuatorRegistration) -> None:
    got = result.registration
    rotation_error = Rotation.from_matrix(got.base_rotation @ truth.base_rotation.T).as_rotvec()
    _assert_within(rotation_error, np.zeros(3), result.base_rotation_se_rad, "base rotation")
    _assert_within(
        got.base_translation_m,
        truth.base_translation_m,
        result.base_translation_se_m,
        "base translation",
    )
    _assert_within(
        got.magnet_offset_m, truth.magnet_offset_m, result.magnet_offset_se_m, "magnet offset"
    )
    if "tilt_a" in result.parameter_names:
        _assert_within(
            got.shaft_tilt_rad, truth.shaft_tilt_rad, result.shaft_tilt_se_rad, "shaft tilt"
        )
    _assert_within(
        np.array([got.motor_zero_rad]),
        np.array([truth.motor_zero_rad]),
        np.array([result.motor_zero_se_rad]),
        "motor zero",
    )
    _assert_within(
        np.array([got.moment_Am2]),
        np.array([truth.moment_Am2]),
        np.array([result.moment_se_Am2]),
        "moment",
    )
    # The standard errors must be small enough to matter. At 25 cm the actuator's field moves
    # by ~3B/r ≈ 5–10 µT per mm (ref §1.3) and by B·θ ≈ 1 µT per 0.1° of moment direction;
    # keeping each under ~1 µT (two single-frame noise σ) needs 0.1 mm and 0.1°, and the base
    # rotation 0.01° (it swings the magnet through the arm's ~0.5 m: 0.09 mm).
    assert result.base_translation_se_m.max() < 1e-4
    assert result.magnet_offset_se_m.max() < 1e-4
    assert math.degrees(result.base_rotation_se_rad.max()) < 0.01
    assert math.degrees(result.motor_zero_se_rad) < 0.1
    assert math.degrees(result.shaft_tilt_se_rad.max()) < 0.1
    assert result.moment_se_Am2 < 1e-3 * truth.moment_Am2
    assert result.converged
    assert result.condition_number < 1e3


def test_registration_recovers_a_known_geometry_from_magpylib_fields() -> None:
    truth = _truth()
    frames = 5
    poses, readings = _registration_data(truth, frames, SEED + 1)
    usable = np.ones(readings.shape[:3], dtype=bool)

    result = _register(poses, readings, usable)

    _assert_recovers(result, truth)
    assert result.parameter_names == cal.PARAMETER_NAMES
    # Only noise is left: the residual is σ/√F, reduced by the p fitted parameters, to within
    # the 1/√(2n) spread of an RMS over n components (4 of those).
    n = result.n_measurements
    expected = SIGMA_T / math.sqrt(frames) * math.sqrt(1 - 13 / n)
    assert result.residual_T == pytest.approx(expected, rel=4 / math.sqrt(2 * n))
    assert result.whitened_rms == pytest.approx(math.sqrt(1 - 13 / n), rel=4 / math.sqrt(2 * n))
    assert result.n_poses == len(poses) == 27
    # The truth leaves at least the fitted residual (the fit minimises it).
    rms, whitened = cal.registration_residual(
        truth,
        poses.flange_positions_base,
        poses.flange_rotations_base,
        poses.motor_angles_rad,
        readings,
        usable,
        SENSORS,
        SIGMA_T,
    )
    assert whitened >= result.whitened_rms
    assert rms == pytest.approx(SIGMA_T / math.sqrt(frames), rel=4 / math.sqrt(2 * n))
    assert "27 poses" in result.summary()


def test_registration_with_the_eleven_parameter_model() -> None:
    truth = _truth(tilt=False)
    poses, readings = _registration_data(truth, 5, SEED + 2)

    result = _register(poses, readings, np.ones(readings.shape[:3], dtype=bool), fit_tilt=False)

    assert "tilt_a" not in result.parameter_names
    assert len(result.parameter_names) == 11
    assert result.standard_error("tilt_a") == 0.0
    _assert_recovers(result, truth)


def test_registration_leaves_out_sensors_near_full_scale() -> None:
    """A low pose saturates the sensors under the magnet. Between 80 % and 100 % of full scale
    the chip still reports valid readings, but compressed (here smoothly, by up to 2 % at full
    scale), which would bias the fit."""
    truth = _truth()
    rng = np.random.default_rng(SEED + 3)
    nominal = _nominal()
    poses = cal.propose_calibration_poses(nominal)
    # Two low poses added to the grid, 12 cm up, shaft straight down (as the first pose).
    down = poses.flange_rotations_base[0]
    low = np.array([[0.0, 0.03, 0.12], [0.03, 0.0, 0.12]])
    low_flange = (low - nominal.base_translation_m) @ nominal.base_rotation - (
        down @ nominal.magnet_offset_m
    )
    positions = np.concatenate([poses.flange_positions_base, low_flange])
    rotations = np.concatenate([poses.flange_rotations_base, [down, down]])
    angles = np.concatenate([poses.motor_angles_rad, [0.3, 1.9]])
    centers, moments = truth.magnet_pose(positions, rotations, angles)
    readings = _noisy(_sphere_fields(centers, moments), 5, rng)
    level = np.abs(readings).sum(axis=-1)
    full_scale = cal.FULL_SCALE_T
    knee = cal.SATURATION_FRACTION * full_scale
    near = (level > knee) & (level <= full_scale)
    readings *= (1.0 - 0.02 * np.clip((level - knee) / (full_scale - knee), 0.0, 1.0))[..., None]
    usable = level <= full_scale  # the overflow flag
    assert near.any() and (~usable).any()

    result = cal.register_actuator(
        positions, rotations, angles, readings, usable, SENSORS, SIGMA_T, nominal
    )
    # The rule, on what the chip reported: any usable reading above 80 % of full scale.
    reported = np.abs(readings).sum(axis=-1)
    flagged = (reported > cal.SATURATION_FRACTION * full_scale) & usable
    assert (result.excluded_saturated == flagged.any(axis=1)).all()
    _assert_recovers(result, truth)

    # With the rule switched off the compressed readings enter and spoil the fit.
    careless = cal.register_actuator(
        positions, rotations, angles, readings, usable, SENSORS, SIGMA_T, nominal,
        saturation_fraction=1.0,
    )  # fmt: skip
    assert careless.whitened_rms > 2 * result.whitened_rms


def test_registration_jacobian_matches_finite_differences() -> None:
    poses = cal.propose_calibration_poses(_nominal())
    model = cal._ActuatorModel(
        _nominal(),
        poses.flange_positions_base,
        poses.flange_rotations_base,
        poses.motor_angles_rad,
        SENSORS,
        fit_tilt=True,
    )
    rng = np.random.default_rng(SEED + 4)
    scale = np.array([0.03] * 3 + [0.01] * 3 + [0.005] * 3 + [0.01, 0.01, 0.05, 1.0])
    x = model.x0() + scale * rng.normal(size=13)
    jac = model.fields_and_jacobian(x)[1]
    for k in range(13):
        h = 1e-6 * max(1.0, abs(x[k]))
        up, down = x.copy(), x.copy()
        up[k] += h
        down[k] -= h
        numeric = (model.fields(up) - model.fields(down)) / (2 * h)
        # Central differences: truncation ~h² and round-off ~1e-16/h, both far below 1e-6.
        assert np.abs(jac[..., k] - numeric).max() < 1e-6 * np.abs(jac[..., k]).max()


def test_proposed_poses_are_reachable_and_varied() -> None:
    nominal = _nominal()
    poses = cal.propose_calibration_poses(nominal, reach_m=0.85, min_reach_m=0.15)
    distance = np.linalg.norm(poses.flange_positions_base, axis=1)
    assert ((distance >= 0.20) & (distance <= 0.80)).all()
    centers, _ = nominal.magnet_pose(
        poses.flange_positions_base, poses.flange_rotations_base, poses.motor_angles_rad
    )
    np.testing.assert_allclose(centers, poses.magnet_centers_m, atol=1e-12)
    assert ((centers[:, 2] > 0.18 - 1e-9) & (centers[:, 2] < 0.30 + 1e-9)).all()
    assert (np.abs(centers[:, 0]) <= 0.27).all() and (np.abs(centers[:, 1]) <= 0.21).all()
    shafts = np.einsum("ij,nj->ni", nominal.base_rotation, poses.flange_rotations_base[:, :, 2])
    np.testing.assert_allclose(shafts, poses.shaft_directions, atol=1e-12)
    assert len(np.unique(poses.shaft_directions.round(6), axis=0)) == 5
    angles = np.sort(np.mod(poses.motor_angles_rad, 2 * math.pi))
    gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * math.pi]]))
    assert gaps.min() > math.radians(5) and gaps.max() < math.radians(30)
    for r in poses.flange_rotations_base:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    far = cal.ActuatorRegistration(
        nominal.base_rotation, np.array([0.0, 2.0, 0.1]), nominal.magnet_offset_m,
        nominal.shaft_tilt_rad, 0.0, ACTUATOR_MOMENT_AM2,
    )  # fmt: skip
    with pytest.raises(ValueError, match="within the arm's reach"):
        cal.propose_calibration_poses(far)


def test_registration_rejects_inconsistent_input() -> None:
    poses = cal.propose_calibration_poses(_nominal())
    n = len(poses)
    with pytest.raises(ValueError, match="frames_T"):
        _register(poses, np.zeros((n - 1, 2, 80, 3)), np.ones((n - 1, 2, 80), dtype=bool))
    with pytest.raises(ValueError, match="usable"):
        _register(poses, np.zeros((n, 2, 80, 3)), np.ones((n, 2, 80)))
    with pytest.raises(ValueError, match="base_rotation"):
        cal.ActuatorRegistration(np.eye(3) * 2, np.zeros(3), np.zeros(3), np.zeros(2), 0.0, 1.0)


# --------------------------------------------------------------------------- moments
def _capsule_frames(source: Any, frames: int, seed: int) -> np.ndarray:
    return _noisy(source.getB(SENSORS), frames, np.random.default_rng(seed))


POSITION = np.array([0.03, -0.02, 0.09])


def test_capsule_moment_of_an_exact_dipole_with_unknown_position() -> None:
    direction = Rotation.random(random_state=SEED).apply([1.0, 0.0, 0.0])
    diameter = 0.0128
    volume = math.pi * diameter**3 / 6.0
    sphere = magpy.magnet.Sphere(
        position=POSITION,
        diameter=diameter,
        polarization=MU0 * CAPSULE_MOMENT_AM2 * direction / volume,
    )
    readings = _capsule_frames(sphere, 50, SEED + 5)

    result = cal.fit_capsule_moment(readings, np.ones((50, 80), dtype=bool), SENSORS, SIGMA_T)

    assert result.position_fitted and result.converged
    _assert_within(
        np.array([result.magnitude_Am2]),
        np.array([CAPSULE_MOMENT_AM2]),
        np.array([result.magnitude_se_Am2]),
        "|m|",
    )
    _assert_within(result.position_m, POSITION, result.position_se_m, "position")
    _assert_within(result.moment_Am2, CAPSULE_MOMENT_AM2 * direction, result.moment_se_Am2, "m")
    # Worth having: |m| to 0.5 % (the N38 grades' Br spread is ±1.2 %, ref §1.2), and the
    # residual is the averaged noise (240 components: within 4/√(2n)).
    assert result.magnitude_se_Am2 < 5e-3 * CAPSULE_MOMENT_AM2
    expected = SIGMA_T / math.sqrt(50) * math.sqrt(1 - 6 / 240)
    assert result.residual_T == pytest.approx(expected, rel=4 / math.sqrt(2 * 240))


@pytest.mark.parametrize("known_position", [False, True])
def test_capsule_moment_of_the_ring(known_position: bool) -> None:
    """The real capsule magnet (magpylib's exact ring) is a dipole only to within 3.3e-3 of
    its field at 80 mm and nearer 2.2e-3 at 100 mm (simulators/ring.py, measured against the
    same magpylib ring); a fitted |m| cannot be further off than that plus the noise."""
    orientation = Rotation.random(random_state=SEED + 1)
    volume = math.pi * (RING[1] ** 2 - RING[0] ** 2) * RING[2]
    ring = magpy.magnet.CylinderSegment(
        dimension=RING,
        polarization=(MU0 * CAPSULE_MOMENT_AM2 / volume, 0.0, 0.0),  # diametric
        position=POSITION,
        orientation=orientation,
    )
    readings = _capsule_frames(ring, 50, SEED + 6)

    result = cal.fit_capsule_moment(
        readings,
        np.ones((50, 80), dtype=bool),
        SENSORS,
        SIGMA_T,
        position_m=POSITION if known_position else None,
    )

    assert result.position_fitted is not known_position
    error = abs(result.magnitude_Am2 - CAPSULE_MOMENT_AM2)
    assert error <= Z_SCORE * result.magnitude_se_Am2 + 3.3e-3 * CAPSULE_MOMENT_AM2
    if known_position:
        np.testing.assert_array_equal(result.position_m, POSITION)
        assert (result.position_se_m == 0).all()
    else:
        assert np.linalg.norm(result.position_m - POSITION) < 1e-3
    assert "|m| =" in result.summary()


def test_capsule_moment_uses_only_healthy_unsaturated_sensors() -> None:
    readings = np.zeros((3, 80, 3))
    usable = np.zeros((3, 80), dtype=bool)
    usable[:, :2] = True
    with pytest.raises(ValueError, match="only 2 usable sensors"):
        cal.fit_capsule_moment(readings, usable, SENSORS, SIGMA_T)
    with pytest.raises(ValueError, match="noise_std_T"):
        cal.fit_capsule_moment(readings, np.ones((3, 80), dtype=bool), SENSORS, np.zeros(7))
