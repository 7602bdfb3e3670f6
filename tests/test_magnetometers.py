"""The simulated AK8963 array: its error model, quantisation, saturation and timing.

Exact fields come from magpylib (Sphere for the actuator, CylinderSegment for the ring), an
implementation independent of ours. Statistical tolerances are 5 standard errors of the
estimate from the sample size (a two-sided false alarm of ~6e-7 per check); the seeds are
fixed, so the tests are deterministic.
"""

from __future__ import annotations

import dataclasses
import math

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms.constants import MU0
from drivers.types import MagFrame, SensorFlag
from simulators.magnetometers import SensorLayout, SimMagnetometerArray, grid_layout
from simulators.parameters import PhysicsParams, SensorParams
from simulators.ring import RingMagnet

RNG_SEED = 20261214
N_SIGMA = 5.0
ACTUATOR_DIAMETER_M = 0.05
ACTUATOR_MOMENT_AM2 = PhysicsParams().actuator_moment_Am2
RING_RELATIVE_ACCURACY = 3.95e-5
"""RingMagnet's documented worst relative error at >= 50 mm (3.9e-5, checked in test_ring.py);
every sensor here is further than that from the capsule."""
NOISELESS = SensorParams(
    noise_uT=0.0,
    gain_error_pct=0.0,
    offset_uT=0.0,
    misalignment_deg=0.0,
    position_error_mm=0.0,
    background_spread_uT=0.0,
)


@pytest.fixture(scope="module")
def ring() -> RingMagnet:
    return RingMagnet.from_params(PhysicsParams())


def _array(ring: RingMagnet, params: SensorParams, seed: int = RNG_SEED) -> SimMagnetometerArray:
    return SimMagnetometerArray(params, ring, np.random.default_rng(seed))


def _capsule_pose(heading_deg: float, roll_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit axis (horizontal, at ``heading_deg`` from x) and moment direction rolled about it."""
    psi = math.radians(heading_deg)
    axis = np.array([math.cos(psi), math.sin(psi), 0.0])
    side = np.array([-math.sin(psi), math.cos(psi), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    roll = math.radians(roll_deg)
    return axis, math.cos(roll) * side + math.sin(roll) * up


def _exact_uT(
    points: np.ndarray,
    ring: RingMagnet,
    capsule_centers: np.ndarray | None = None,
    capsule_axes: np.ndarray | None = None,
    capsule_moment_dirs: np.ndarray | None = None,
    actuator_centers: np.ndarray | None = None,
    actuator_moments: np.ndarray | None = None,
) -> np.ndarray:
    """magpylib's field at each point from the magnets in that point's own pose, µT (S, 3)."""
    n = points.shape[0]
    total = np.zeros((n, 3))
    if capsule_centers is not None:
        assert capsule_axes is not None and capsule_moment_dirs is not None
        axes = np.broadcast_to(capsule_axes, (n, 3))
        dirs = np.broadcast_to(capsule_moment_dirs, (n, 3))
        frames = np.stack([dirs, np.cross(axes, dirs), axes], axis=2)
        J = MU0 * ring.moment_Am2 / ring.volume_m3
        magnet = magpy.magnet.CylinderSegment(
            polarization=(J, 0.0, 0.0),
            dimension=(ring.inner_radius_m, ring.outer_radius_m, ring.length_m, 0.0, 360.0),
            position=np.broadcast_to(capsule_centers, (n, 3)),
            orientation=Rotation.from_matrix(frames),
        )
        total += np.einsum("iij->ij", magnet.getB(points))  # pose i seen by point i
    if actuator_centers is not None:
        assert actuator_moments is not None
        volume = math.pi * ACTUATOR_DIAMETER_M**3 / 6.0
        moments = np.broadcast_to(actuator_moments, (n, 3))
        centers = np.broadcast_to(actuator_centers, (n, 3))
        # A Sphere's polarisation is fixed in its own frame; give each pose its own sphere.
        total += np.array(
            [
                magpy.magnet.Sphere(
                    polarization=MU0 * moments[i] / volume,
                    diameter=ACTUATOR_DIAMETER_M,
                    position=centers[i],
                ).getB(points[i])
                for i in range(n)
            ]
        )
    out: np.ndarray = total * 1e6
    return out


def _assert_rounds_to(counts: np.ndarray, exact_counts: np.ndarray, slack: np.ndarray) -> None:
    """counts is ``rint(exact_counts)`` wherever the exact value is further than ``slack``
    (in LSB) from a rounding boundary, and within half an LSB plus slack everywhere."""
    assert (np.abs(counts - exact_counts) <= 0.5 + slack).all()
    frac = exact_counts - np.floor(exact_counts)
    decided = np.abs(frac - 0.5) > slack
    assert decided.mean() > 0.9  # the comparison must not be vacuous
    np.testing.assert_array_equal(counts[decided], np.rint(exact_counts[decided]))


def _counts(frame: MagFrame, params: SensorParams) -> np.ndarray:
    lsbs = frame.B_T / (params.lsb_uT * 1e-6)
    out: np.ndarray = np.rint(lsbs)
    np.testing.assert_allclose(lsbs, out, rtol=0, atol=1e-6)
    return out


# --- layout and timing -----------------------------------------------------------------------


def test_grid_layout_orders_sensors_row_by_row_with_one_bus_per_column() -> None:
    layout = grid_layout(SensorParams())
    assert layout.n_sensors == 80 and layout.slots_per_bus == 8
    np.testing.assert_allclose(layout.positions_m[0], [-0.27, -0.21, 0.0], atol=1e-15)
    np.testing.assert_allclose(layout.positions_m[9], [0.27, -0.21, 0.0], atol=1e-15)
    np.testing.assert_allclose(layout.positions_m[10], [-0.27, -0.15, 0.0], atol=1e-15)
    np.testing.assert_allclose(layout.positions_m[79], [0.27, 0.21, 0.0], atol=1e-15)
    np.testing.assert_allclose(np.diff(layout.positions_m[:10, 0]), 0.06, rtol=1e-12)
    np.testing.assert_array_equal(layout.bus, np.tile(np.arange(10), 8))
    np.testing.assert_array_equal(layout.slot, np.repeat(np.arange(8), 10))
    for bus in range(10):
        assert sorted(layout.slot[layout.bus == bus].tolist()) == list(range(8))


def test_a_layout_with_two_sensors_in_one_slot_is_refused() -> None:
    with pytest.raises(ValueError, match="same read slot"):
        SensorLayout(positions_m=np.zeros((2, 3)), bus=np.array([0, 0]), slot=np.array([1, 1]))


def test_sample_times_spread_over_the_sweep_in_slot_order(ring: RingMagnet) -> None:
    params = SensorParams()
    array = _array(ring, params)
    layout = array.layout
    spacing = params.sweep_s / layout.slots_per_bus
    t0 = 12.345
    delays = []
    for k in range(200):
        frame_t = t0 + k * 0.01
        times = array.sample_times(frame_t)
        delay = times - frame_t - layout.slot * spacing
        assert (delay >= 0).all() and (delay <= spacing / 2).all()
        assert (times >= frame_t).all() and (times < frame_t + params.sweep_s).all()
        for bus in range(10):
            on_bus = layout.bus == bus
            in_order = times[on_bus][np.argsort(layout.slot[on_bus])]
            assert (np.diff(in_order) > 0).all()
        delays.append(delay)
    # The first and last slots span the sweep (buses are read in parallel).
    assert times[layout.slot == 7].min() - times[layout.slot == 0].max() > 6 * spacing
    # The jitter is a half-normal delay of scale sample_jitter_s: mean σ√(2/π), sd σ√(1−2/π).
    d = np.concatenate(delays)
    sigma = params.sample_jitter_s
    se = sigma * math.sqrt(1 - 2 / math.pi) / math.sqrt(d.size)
    assert abs(d.mean() - sigma * math.sqrt(2 / math.pi)) < N_SIGMA * se


# --- noise and quantisation ------------------------------------------------------------------


def _static_scene_frames(array: SimMagnetometerArray, n_frames: int) -> np.ndarray:
    axis, moment_dir = _capsule_pose(30.0, 10.0)
    out = []
    for k in range(n_frames):
        t = 0.01 * k
        frame = array.measure(
            t,
            array.sample_times(t),
            np.array([0.02, -0.01, 0.09]),
            axis,
            moment_dir,
            np.array([0.0, 0.05, 0.30]),
            np.array([0.0, 0.0, ACTUATOR_MOMENT_AM2]),
        )
        out.append(frame.B_T)
    return np.array(out) * 1e6


@pytest.mark.parametrize("noise_uT", [0.5, 0.15])
def test_noise_variance_is_white_noise_plus_quantisation(ring: RingMagnet, noise_uT: float) -> None:
    # The calibration errors are static, so they drop out of the deviations from each
    # sensor's mean. Rounding to the LSB adds lsb²/12 (Sheppard); its periodic remainder is
    # ~exp(−2π²σ²/lsb²) < 1e-8 for σ >= 1 LSB, far below the standard error here.
    params = dataclasses.replace(SensorParams(), noise_uT=noise_uT)
    array = _array(ring, params)
    n_frames = 300
    readings = _static_scene_frames(array, n_frames)  # (F, S, 3), µT
    dev = readings - readings.mean(axis=0)
    n_sensors = readings.shape[1]
    dof = n_sensors * (n_frames - 1)
    var = (dev**2).sum(axis=(0, 1)) / dof  # per axis
    m4 = (dev**4).sum(axis=(0, 1)) / (n_sensors * n_frames)
    se = np.sqrt((m4 - var**2) / dof)  # standard error of a variance estimate
    expected = noise_uT**2 + params.lsb_uT**2 / 12.0
    assert (np.abs(var - expected) < N_SIGMA * se).all(), (var, expected, se)
    if noise_uT <= params.lsb_uT:
        # Near one LSB the quantisation term is resolvable: noise alone is rejected.
        assert (np.abs(var - noise_uT**2) > N_SIGMA * se).all()


def test_every_reading_is_a_whole_number_of_lsb(ring: RingMagnet) -> None:
    params = SensorParams()
    array = _array(ring, params)
    readings = _static_scene_frames(array, 5)
    lsbs = readings / params.lsb_uT
    np.testing.assert_allclose(lsbs, np.rint(lsbs), rtol=0, atol=1e-6)
    counts = array.last_counts
    assert counts is not None and counts.dtype == np.int16
    np.testing.assert_array_equal(counts, np.rint(lsbs[-1]))


def test_a_noiseless_array_reads_the_exact_field_rounded_to_the_lsb(ring: RingMagnet) -> None:
    params = NOISELESS
    array = _array(ring, params)
    axis, moment_dir = _capsule_pose(-40.0, 70.0)
    capsule = np.array([-0.04, 0.03, 0.085])
    actuator = np.array([0.05, -0.03, 0.28])
    m_a = ACTUATOR_MOMENT_AM2 * np.array([0.6, 0.0, 0.8])
    frame = array.measure(0.0, array.sample_times(0.0), capsule, axis, moment_dir, actuator, m_a)
    ring_uT = _exact_uT(array.true_positions_m, ring, capsule, axis, moment_dir)
    exact = ring_uT + _exact_uT(
        array.true_positions_m, ring, actuator_centers=actuator, actuator_moments=m_a
    )
    exact += np.asarray(params.background_uT)
    slack = (RING_RELATIVE_ACCURACY * np.linalg.norm(ring_uT, axis=1, keepdims=True) + 1e-6) / (
        params.lsb_uT
    )
    _assert_rounds_to(_counts(frame, params), exact / params.lsb_uT, slack * np.ones((1, 3)))
    assert (frame.flags == SensorFlag.VALID).all()


# --- saturation ------------------------------------------------------------------------------


def test_overflow_follows_the_hofl_sum_rule_and_counts_clip(ring: RingMagnet) -> None:
    params = NOISELESS
    array = _array(ring, params)
    actuator = np.array([-0.01, -0.02, 0.11])  # 11 cm above the array, between sensors
    m_a = ACTUATOR_MOMENT_AM2 * np.array([0.625, 0.469, 0.625])
    frame = array.measure(0.0, array.sample_times(0.0), None, None, None, actuator, m_a)
    exact = _exact_uT(
        array.true_positions_m, ring, actuator_centers=actuator, actuator_moments=m_a
    ) + np.asarray(params.background_uT)
    total = np.abs(exact).sum(axis=1)
    # The geometry keeps every sensor clear of the threshold, so the expected set is sharp.
    assert np.abs(total - params.full_scale_uT).min() > 1.0
    expected_overflow = total > params.full_scale_uT
    clipped = (np.abs(exact) / params.lsb_uT > params.max_counts).any(axis=1)
    # Both cases occur: an axis past the output range, and a sum past 4912 µT with no axis
    # clipped (the HOFL rule is not a per-axis clip).
    assert clipped.any() and (expected_overflow & ~clipped).any() and (~expected_overflow).any()
    assert not (clipped & ~expected_overflow).any()
    overflow = (frame.flags & SensorFlag.OVERFLOW) != 0
    np.testing.assert_array_equal(overflow, expected_overflow)
    assert ((frame.flags & SensorFlag.VALID) != 0).all()
    np.testing.assert_array_equal(frame.usable, ~expected_overflow)
    counts = _counts(frame, params)
    limit = params.max_counts
    assert np.abs(counts).max() == limit
    expected_counts = np.clip(np.rint(exact / params.lsb_uT), -limit, limit)
    np.testing.assert_array_equal(counts, expected_counts)


# --- dead and stuck sensors ------------------------------------------------------------------


def test_dead_sensors_read_nothing_and_stuck_ones_repeat_their_first_reading(
    ring: RingMagnet,
) -> None:
    dead, stuck = (3, 41), (10, 57)
    params = dataclasses.replace(SensorParams(), dead=dead, stuck=stuck)
    array = _array(ring, params)
    twin = _array(ring, SensorParams())  # the same station with healthy sensors
    axis, moment_dir = _capsule_pose(0.0, 0.0)
    frames, twin_frames = [], []
    for k, actuator_x in enumerate((-0.1, 0.0, 0.1)):
        t = 0.01 * k
        args = (
            np.array([0.0, 0.0, 0.09]),
            axis,
            moment_dir,
            np.array([actuator_x, 0.0, 0.3]),
            np.array([0.0, 0.0, ACTUATOR_MOMENT_AM2]),
        )
        frames.append(array.measure(t, array.sample_times(t), *args))
        twin_frames.append(twin.measure(t, twin.sample_times(t), *args))
    first = frames[0]
    # Stuck: the first reading is a genuine one, then it never changes, still flagged VALID.
    np.testing.assert_array_equal(first.B_T[list(stuck)], twin_frames[0].B_T[list(stuck)])
    healthy = np.setdiff1d(np.arange(array.n_sensors), dead + stuck)
    for frame, twin_frame in zip(frames[1:], twin_frames[1:], strict=True):
        np.testing.assert_array_equal(frame.B_T[list(stuck)], first.B_T[list(stuck)])
        assert (frame.flags[list(stuck)] == SensorFlag.VALID).all()
        assert frame.usable[list(stuck)].all()
        np.testing.assert_array_equal(frame.B_T[healthy], twin_frame.B_T[healthy])
        assert (np.abs(frame.B_T[healthy] - first.B_T[healthy]).max(axis=1) > 0).all()
    # Dead: flagged DEAD only, zero field, never usable.
    for frame in frames:
        assert (frame.flags[list(dead)] == SensorFlag.DEAD).all()
        assert (frame.B_T[list(dead)] == 0).all()
        assert not frame.usable[list(dead)].any()
        assert (frame.flags[healthy] == SensorFlag.VALID).all()


# --- per-sensor poses ------------------------------------------------------------------------


def test_each_sensor_sees_the_magnets_at_its_own_sample_instant(ring: RingMagnet) -> None:
    params = NOISELESS
    array = _array(ring, params)
    t0 = 0.5
    times = array.sample_times(t0)
    dt = (times - t0)[:, None]
    # The actuator sweeps at the arm's speed cap and the capsule rolls at 2 rev/s and creeps.
    actuator = np.array([-0.05, 0.02, 0.27]) + dt * np.array([0.25, 0.0, 0.0])
    m_a = np.array([0.0, ACTUATOR_MOMENT_AM2, 0.0])
    roll_deg = 720.0 * (times - t0)
    poses = [_capsule_pose(20.0, r) for r in roll_deg]
    axes = np.array([p[0] for p in poses])
    dirs = np.array([p[1] for p in poses])
    capsule = np.array([0.03, -0.02, 0.09]) + dt * np.array([0.005, 0.0, 0.0])
    frame = array.measure(t0, times, capsule, axes, dirs, actuator, m_a)
    np.testing.assert_array_equal(frame.sample_t_s, times)
    ring_uT = _exact_uT(array.true_positions_m, ring, capsule, axes, dirs)
    exact = (
        ring_uT
        + _exact_uT(array.true_positions_m, ring, actuator_centers=actuator, actuator_moments=m_a)
        + np.asarray(params.background_uT)
    )
    slack = (RING_RELATIVE_ACCURACY * np.linalg.norm(ring_uT, axis=1, keepdims=True) + 1e-6) / (
        params.lsb_uT
    )
    counts = _counts(frame, params)
    _assert_rounds_to(counts, exact / params.lsb_uT, slack * np.ones((1, 3)))
    # The motion within one sweep is visible: the frame-start pose would read differently.
    frozen = array.measure(t0, times, capsule[0], axes[0], dirs[0], actuator[0], m_a)
    assert np.abs(_counts(frozen, params) - counts).max() > 10


# --- the station's calibration errors --------------------------------------------------------


def _check_spread(samples: np.ndarray, sigma: float) -> None:
    """Zero-mean normal samples of standard deviation ``sigma`` (5 standard errors)."""
    x = samples.ravel()
    n = x.size
    assert abs(x.mean()) < N_SIGMA * sigma / math.sqrt(n)
    rms = math.sqrt(float(np.mean(x**2)))
    assert abs(rms / sigma - 1.0) < N_SIGMA / math.sqrt(2 * n), (rms, sigma)


def test_calibration_errors_have_the_configured_spreads(ring: RingMagnet) -> None:
    params = SensorParams()
    stations = [_array(ring, params, seed) for seed in range(RNG_SEED, RNG_SEED + 25)]
    nominal = stations[0].layout.positions_m
    _check_spread(
        np.array([s.true_positions_m - nominal for s in stations]),
        params.position_error_mm * 1e-3,
    )
    _check_spread(np.array([s.gain - 1.0 for s in stations]), params.gain_error_pct * 1e-2)
    _check_spread(np.array([s.offset_T for s in stations]), params.offset_uT * 1e-6)
    R = np.concatenate([s.misalignment for s in stations])
    np.testing.assert_allclose(
        R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, rtol=1e-12)
    # The rotation angle is |θ| with θ ~ N(0, σ): its RMS is σ (the mean test is skipped, the
    # angle being a magnitude).
    angles = Rotation.from_matrix(R).magnitude()
    sigma = math.radians(params.misalignment_deg)
    rms = math.sqrt(float(np.mean(angles**2)))
    assert abs(rms / sigma - 1.0) < N_SIGMA / math.sqrt(2 * angles.size)
    # The background in each sensor's axes, rotated back to the array frame: the geomagnetic
    # field plus the per-sensor spread.
    world = np.einsum("sji,sj->si", R, np.concatenate([s.background_T for s in stations]))
    _check_spread(world * 1e6 - np.asarray(params.background_uT), params.background_spread_uT)


def test_readings_apply_the_stations_errors_as_documented(ring: RingMagnet) -> None:
    params = dataclasses.replace(SensorParams(), noise_uT=0.0)
    array = _array(ring, params)
    axis, moment_dir = _capsule_pose(60.0, -30.0)
    capsule = np.array([0.06, 0.01, 0.095])
    actuator = np.array([-0.02, 0.04, 0.26])
    m_a = ACTUATOR_MOMENT_AM2 * np.array([0.0, 0.6, -0.8])
    frame = array.measure(0.0, array.sample_times(0.0), capsule, axis, moment_dir, actuator, m_a)
    p = array.true_positions_m
    ring_uT = _exact_uT(p, ring, capsule, axis, moment_dir)
    world = ring_uT + _exact_uT(p, ring, actuator_centers=actuator, actuator_moments=m_a)
    expected = (
        array.gain * (np.einsum("sij,sj->si", array.misalignment, world) + array.background_T * 1e6)
        + array.offset_T * 1e6
    )
    # The ring's error passes through the gains (a rotation keeps its size).
    ring_error_uT = RING_RELATIVE_ACCURACY * np.linalg.norm(ring_uT, axis=1, keepdims=True)
    slack = (array.gain.max() * ring_error_uT + 1e-6) / params.lsb_uT
    _assert_rounds_to(_counts(frame, params), expected / params.lsb_uT, slack * np.ones((1, 3)))
    # With no magnet the array reads its static background (what a background capture finds).
    empty = array.measure(0.01, array.sample_times(0.01), None, None, None, None, None)
    _assert_rounds_to(
        _counts(empty, params),
        array.static_reading_T / (params.lsb_uT * 1e-6),
        np.full((1, 3), 1e-6),
    )
    # The errors matter at this size: the ideal array would read differently.
    ideal = _array(ring, NOISELESS).measure(
        0.0, frame.sample_t_s, capsule, axis, moment_dir, actuator, m_a
    )
    assert np.abs(_counts(ideal, params) - _counts(frame, params)).max() > 10


def test_the_same_seed_gives_the_same_station(ring: RingMagnet) -> None:
    params = SensorParams()
    a, b, c = (_array(ring, params, seed) for seed in (7, 7, 8))
    for name in ("true_positions_m", "gain", "offset_T", "misalignment", "background_T"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert not np.array_equal(getattr(a, name), getattr(c, name))
    axis, moment_dir = _capsule_pose(0.0, 45.0)
    args = (np.array([0.0, 0.0, 0.09]), axis, moment_dir, None, None)
    fa = a.measure(0.0, a.sample_times(0.0), *args)
    fb = b.measure(0.0, b.sample_times(0.0), *args)
    np.testing.assert_array_equal(fa.sample_t_s, fb.sample_t_s)
    np.testing.assert_array_equal(fa.B_T, fb.B_T)
    np.testing.assert_array_equal(fa.flags, fb.flags)


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"dead": (80,)}, "dead"),
        ({"stuck": (-1,)}, "stuck"),
        ({"dead": (4,), "stuck": (4,)}, "both"),
        ({"lsb_uT": 0.0}, "lsb_uT"),
        ({"noise_uT": -0.1}, "noise_uT"),
        ({"background_uT": (1.0, 2.0)}, "background_uT"),
    ],
)
def test_bad_parameters_are_refused(
    ring: RingMagnet, overrides: dict[str, object], message: str
) -> None:
    params = dataclasses.replace(SensorParams(), **overrides)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=message):
        _array(ring, params)


def test_bad_measure_arguments_are_refused(ring: RingMagnet) -> None:
    array = _array(ring, SensorParams())
    times = array.sample_times(0.0)
    with pytest.raises(ValueError, match="sample_t_s"):
        array.measure(0.0, times[:10], None, None, None, None, None)
    with pytest.raises(ValueError, match="capsule_axis"):
        array.measure(0.0, times, np.zeros(3), None, None, None, None)
    with pytest.raises(ValueError, match="actuator_moment"):
        array.measure(0.0, times, None, None, None, np.zeros(3), None)
    with pytest.raises(ValueError, match="actuator_center"):
        array.measure(0.0, times, None, None, None, np.zeros((5, 3)), np.ones(3))
    with pytest.raises(ValueError, match="coincides"):
        array.measure(0.0, times, None, None, None, array.true_positions_m[5], np.ones(3))
