"""The per-frame tracker on magpylib data: tracking a rolling, moving capsule, dead and
saturated sensors, divergence (a teleported capsule, a garbage frame) with automatic
re-initialisation, loss on data with no capsule, and the input contract.

Tolerance: as in ``test_localization_solver`` — 5σ of the noise-limited precision (the fit's
own covariance at the scene's first frame) plus the ring's dipole mismatch ε r / 3.
"""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms.constants import MU0
from algorithms.localization import (
    ArrayModel,
    Estimate,
    PoseState,
    Status,
    Tracker,
    TrackerConfig,
    select_subarray,
    solve_pose,
)
from tests.test_localization_model import (
    ACTUATOR_DIAMETER_M,
    ACTUATOR_MOMENT_AM2,
    NOISE_T,
    RING_DIMENSION,
    RING_MISMATCH,
    RING_MOMENT_AM2,
    ActuatorError,
    angle_deg,
    ring_field,
    sphere_field,
    station,
)

RATE_HZ = 100.0
ERROR = ActuatorError()


class Scene:
    """A capsule moving along x at 10 mm/s, 9 cm up, rolling ±60° at 1 Hz about its axis
    (x), and the actuator 15 cm above it rocking its moment; fields from magpylib paths.

    Attributes
    ----------
    t, capsule, moment_dir : per-frame time, centre and moment direction (truth).
    reported_center, reported_moment : the actuator as reported; its true pose carries
        :data:`ERROR`.
    clean : (K, 80, 3) noise-free readings (background included).
    gain_matrix, placement_m : with ``station_errors``, each sensor's true reading matrix
        (diag(1 + g) R, g ~ 0.5 %, R a 0.5° misalignment) and its position error (0.3 mm per
        axis), unknown to the localizer (whose model then has the default calibration σ).
    """

    def __init__(
        self,
        frames: int,
        start: tuple[float, float, float] = (-0.04, 0.01, 0.09),
        speed_m_s: float = 0.01,
        actuator_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.15),
        station_errors: bool = False,
    ) -> None:
        self.model: ArrayModel = station()
        self.points = self.model.sensor_positions_m
        self.gain_matrix = np.broadcast_to(np.eye(3), (80, 3, 3))
        self.placement_m = np.zeros((80, 3))
        if station_errors:
            rng = np.random.default_rng(21)
            self.placement_m = rng.normal(0.0, 0.3e-3, (80, 3))
            misalignment = Rotation.from_rotvec(
                rng.normal(0.0, math.radians(0.5) / 3**0.5, (80, 3))
            )
            gain = 1.0 + rng.normal(0.0, 0.005, (80, 3))
            self.gain_matrix = gain[:, :, None] * misalignment.as_matrix()
            self.points = self.points + self.placement_m
            self.model = ArrayModel(
                self.model.sensor_positions_m,
                self.model.background_T,
                self.model.noise_T,
                self.model.capsule_moment_Am2,
            )
        self.t = np.arange(frames) / RATE_HZ
        self.capsule = np.array(start) + np.outer(self.t, [speed_m_s, 0.0, 0.0])
        roll = math.radians(60.0) * np.sin(2.0 * math.pi * self.t)
        self.moment_dir = np.column_stack([0.0 * roll, np.cos(roll), np.sin(roll)])
        self.axis = np.array([1.0, 0.0, 0.0])
        self.reported_center = self.capsule + np.array(actuator_offset_m)
        rock = math.radians(60.0) * np.sin(2.0 * math.pi * self.t + 0.3)
        self.reported_moment = ACTUATOR_MOMENT_AM2 * np.column_stack(
            [0.0 * rock, np.cos(rock), np.sin(rock)]
        )
        true_center, true_moment = ERROR.apply(self.reported_center, self.reported_moment)
        field = self._ring(self.capsule, self.moment_dir) + self._sphere(true_center, true_moment)
        self.clean = self.model.background_T + np.einsum("sij,ksj->ksi", self.gain_matrix, field)

    def _ring(self, centers: np.ndarray, moment_dirs: np.ndarray) -> np.ndarray:
        ri, ro, length = RING_DIMENSION[:3]
        volume = math.pi * (ro * ro - ri * ri) * length
        frames = np.stack(
            [
                moment_dirs,
                np.cross(self.axis, moment_dirs),
                np.broadcast_to(self.axis, moment_dirs.shape),
            ],
            axis=-1,
        )
        ring = magpy.magnet.CylinderSegment(
            polarization=(MU0 * RING_MOMENT_AM2 / volume, 0.0, 0.0),
            dimension=RING_DIMENSION,
            position=centers,
            orientation=Rotation.from_matrix(frames),
        )
        return np.asarray(ring.getB(self.points), dtype=float).reshape(-1, 80, 3)

    def _sphere(self, centers: np.ndarray, moments: np.ndarray) -> np.ndarray:
        volume = math.pi * ACTUATOR_DIAMETER_M**3 / 6.0
        # magpylib's Sphere has one polarization; the moment's turn is an orientation path.
        magnitude = float(np.linalg.norm(moments[0]))
        z = moments / np.linalg.norm(moments, axis=1, keepdims=True)
        rot = Rotation.align_vectors  # per frame: local z onto the moment
        orientation = Rotation.concatenate([rot(zi[None], [[0.0, 0.0, 1.0]])[0] for zi in z])
        sphere = magpy.magnet.Sphere(
            polarization=(0.0, 0.0, MU0 * magnitude / volume),
            diameter=ACTUATOR_DIAMETER_M,
            position=centers,
            orientation=orientation,
        )
        return np.asarray(sphere.getB(self.points), dtype=float).reshape(-1, 80, 3)

    def noisy(self, seed: int) -> np.ndarray:
        return self.clean + np.random.default_rng(seed).normal(0.0, NOISE_T, self.clean.shape)

    def tolerance_m(
        self, k: int = 0, position: np.ndarray | None = None, usable: np.ndarray | None = None
    ) -> float:
        """5σ + ε r / 3 at frame ``k`` (for the capsule at ``position`` if given), σ from the
        fit's covariance at the truth on the sub-array the tracker's rule picks there (no
        iterations: the covariance depends on the geometry and the weights, not on the
        readings)."""
        p = self.capsule[k] if position is None else np.asarray(position)
        mask = np.ones(80, dtype=bool) if usable is None else usable
        sensors = select_subarray(
            self.model,
            mask,
            p,
            self.moment_dir[k],
            self.reported_center[k],
            self.reported_moment[k],
        )
        r = solve_pose(
            self.model,
            self.clean[k],
            sensors,
            self.reported_center[k],
            self.reported_moment[k],
            PoseState.start(p, self.moment_dir[k]),
            max_iterations=0,
        )
        return 5.0 * r.position_sigma_m + RING_MISMATCH * p[2] / 3.0


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(60)


def _run(tracker: Tracker, scene: Scene, B: np.ndarray, usable: np.ndarray | None = None) -> list:
    out = []
    for k in range(len(scene.t)):
        mask = np.ones(80, dtype=bool) if usable is None else usable
        out.append(
            tracker.update(
                scene.t[k], B[k], mask, scene.reported_center[k], scene.reported_moment[k]
            )
        )
    return out


def _frame(tracker: Tracker, scene: Scene, k: int, B_k: np.ndarray) -> Estimate:
    """The tracker's estimate from frame ``k`` of ``scene`` read as ``B_k`` (80, 3), T, with
    every sensor usable and the scene's actuator reports."""
    return tracker.update(
        scene.t[k], B_k, np.ones(80, dtype=bool), scene.reported_center[k], scene.reported_moment[k]
    )


def test_a_rolling_moving_capsule_is_tracked_on_the_subarray(scene: Scene) -> None:
    tracker = Tracker(scene.model)
    estimates = _run(tracker, scene, scene.noisy(0))
    assert estimates[0].status is Status.INITIALISED
    assert all(e.status is Status.TRACKING for e in estimates[1:])
    assert all(e.sensors_used == 25 for e in estimates[1:])
    tol = scene.tolerance_m()
    errors = [
        np.linalg.norm(e.position_m - p) for e, p in zip(estimates, scene.capsule, strict=True)
    ]
    assert max(errors) < tol
    angles = [angle_deg(e.moment_dir, m) for e, m in zip(estimates, scene.moment_dir, strict=True)]
    assert max(angles) < 2.0  # 5σ ≈ 1.5° at 9 cm on 25 sensors, + ε = 0.3°
    last = estimates[-1]
    assert 0.5 < last.quality <= 1.0
    assert last.residual_T < 2.0 * NOISE_T
    # The capsule moved 6 mm at 10 mm/s; the velocity filter sees it.
    assert last.velocity_m_s[0] == pytest.approx(0.01, abs=0.004)
    # The roll sweeps the moment through ±60° about the axis: the heading is the axis.
    assert last.heading is not None
    assert min(angle_deg(last.heading, scene.axis), angle_deg(-last.heading, scene.axis)) < 3.0
    # The corrected actuator is nearer the truth than the report.
    true_center, _ = ERROR.apply(scene.reported_center[-1], scene.reported_moment[-1])
    assert np.linalg.norm(last.actuator_position_m - true_center) < 0.5 * np.linalg.norm(
        ERROR.offset_m
    )


def test_the_full_array_option_uses_every_usable_sensor(scene: Scene) -> None:
    tracker = Tracker(scene.model, TrackerConfig(use_subarray=False))
    usable = np.ones(80, dtype=bool)
    usable[[0, 79]] = False
    estimates = _run(tracker, scene, scene.noisy(1), usable)
    assert all(e.sensors_used == 78 for e in estimates)
    assert all(e.status in (Status.INITIALISED, Status.TRACKING) for e in estimates)
    errors = [
        np.linalg.norm(e.position_m - p) for e, p in zip(estimates, scene.capsule, strict=True)
    ]
    assert max(errors) < scene.tolerance_m()  # the sub-array's tolerance: all 78 do better


def test_dead_sensors_under_the_capsule_are_left_out(scene: Scene) -> None:
    B = scene.noisy(2)
    dead = np.argsort(np.hypot(*(scene.model.sensor_positions_m[:, :2] - scene.capsule[0, :2]).T))
    dead = dead[[0, 1, 2, 5, 8]]  # the nearest and some neighbours
    B[:, dead] = np.nan  # a dead sensor's value is meaningless
    usable = np.ones(80, dtype=bool)
    usable[dead] = False
    estimates = _run(Tracker(scene.model), scene, B, usable)
    assert all(e.status.has_estimate for e in estimates)
    assert all(e.sensors_used <= 25 for e in estimates[1:])
    # Losing the five best sensors costs precision: the tolerance is that of the sensors left.
    errors = [
        np.linalg.norm(e.position_m - p) for e, p in zip(estimates, scene.capsule, strict=True)
    ]
    assert max(errors) < scene.tolerance_m(usable=usable)


@pytest.mark.parametrize("flagged", [True, False])
def test_saturated_sensors_are_not_used(flagged: bool) -> None:
    """The actuator held low beside the capsule (7 cm above the array, 10 cm away) saturates
    the sensors under it (39 mT on its axis); their readings are clipped per axis at full
    scale. Flagged unusable, or not flagged at all (the tracker's own |B|₁ test catches
    them), they must not be used: their clipped values would wreck the fit."""
    scene = Scene(20, speed_m_s=0.0, actuator_offset_m=(0.10, 0.0, -0.02))
    full_scale = scene.model.full_scale_T
    B = scene.noisy(3)
    saturated = np.abs(B[0]).sum(axis=1) > full_scale
    assert saturated.sum() >= 4
    B = np.clip(B, -full_scale, full_scale)
    usable = ~saturated if flagged else np.ones(80, dtype=bool)
    estimates = _run(Tracker(scene.model), scene, B, usable)
    assert all(e.status.has_estimate for e in estimates)
    errors = [
        np.linalg.norm(e.position_m - p) for e, p in zip(estimates, scene.capsule, strict=True)
    ]
    assert max(errors) < scene.tolerance_m()


def test_a_teleported_capsule_is_found_again(scene: Scene) -> None:
    """From frame 20 the capsule is 10 cm further along (the actuator where it was): the warm
    fit diverges (the jump test, or the residual), the global search finds the capsule, and
    tracking resumes there."""
    moved = scene.capsule + np.array([0.10, 0.0, 0.0])
    B = scene.noisy(4)
    B[20:] += scene._ring(moved[20:], scene.moment_dir[20:])
    B[20:] -= scene._ring(scene.capsule[20:], scene.moment_dir[20:])
    estimates = _run(Tracker(scene.model), scene, B)
    statuses = [e.status for e in estimates]
    assert statuses[0] is Status.INITIALISED
    assert all(s is Status.TRACKING for s in statuses[1:20])
    assert statuses[20] is Status.REINITIALISED
    assert all(s is Status.TRACKING for s in statuses[21:])
    errors = [
        np.linalg.norm(e.position_m - p) for e, p in zip(estimates[20:], moved[20:], strict=True)
    ]
    assert max(errors) < max(scene.tolerance_m(k, moved[k]) for k in range(20, 60, 10))


def test_a_garbage_frame_is_lost_then_recovered(scene: Scene) -> None:
    """Frame 30 is garbage (random readings of a few hundred µT): no pose explains it, so it
    is LOST and repeats the last good pose with quality 0; the next frame re-initialises."""
    B = scene.noisy(6)
    B[30] = np.random.default_rng(7).normal(0.0, 300e-6, (80, 3))
    estimates = _run(Tracker(scene.model), scene, B)
    assert estimates[30].status is Status.LOST
    assert estimates[30].quality == 0.0
    # Each frame says why it has no fresh estimate, and a tracked one says nothing.
    assert estimates[29].failure is None
    assert estimates[30].failure is not None and estimates[30].failure.startswith("search: ")
    np.testing.assert_array_equal(estimates[30].position_m, estimates[29].position_m)
    assert estimates[30].t_s == scene.t[30]
    assert estimates[31].status is Status.REINITIALISED
    assert all(e.status is Status.TRACKING for e in estimates[32:])
    assert np.linalg.norm(estimates[-1].position_m - scene.capsule[-1]) < scene.tolerance_m()


def test_an_actuator_off_its_reported_pose_is_named_as_the_reason(scene: Scene) -> None:
    """A stale registration: from frame 10 the arm reports the magnet 4 mm from where it is
    (20 of the prior's σ). The fits that explain the data need a correction beyond the prior,
    and the estimate says so."""
    B = scene.noisy(11)
    reported = scene.reported_center.copy()
    reported[10:] += np.array([0.004, 0.0, 0.0])
    tracker = Tracker(scene.model)
    estimates = [
        tracker.update(
            scene.t[k], B[k], np.ones(80, dtype=bool), reported[k], scene.reported_moment[k]
        )
        for k in range(20)
    ]
    assert all(e.failure is None for e in estimates[1:10])
    refused = [e.failure for e in estimates[10:] if e.failure is not None]
    assert refused and all("actuator correction beyond its prior" in f for f in refused), refused


def test_data_with_no_capsule_is_lost_with_no_made_up_pose(scene: Scene) -> None:
    """Only the background, the actuator and noise: every frame is LOST with a NaN pose and
    quality 0, and the frames that searched say that there is no capsule (the fit then
    wanders anywhere, out of the workspace too, but that is not the reason). When the
    capsule appears, it is INITIALISED."""
    rng = np.random.default_rng(8)
    tracker = Tracker(scene.model)
    no_capsule = scene.clean - scene._ring(scene.capsule, scene.moment_dir)
    searched = 0
    for k in range(10):
        B = no_capsule[k] + rng.normal(0.0, NOISE_T, (80, 3))
        e = _frame(tracker, scene, k, B)
        assert e.status is Status.LOST
        assert e.quality == 0.0
        assert np.all(np.isnan(e.position_m)) and e.heading is None
        # The global search runs every reinit_interval_s; the frames between only wait.
        assert e.failure in ("search: no capsule in the data", "lost; next global search due later")
        searched += e.failure == "search: no capsule in the data"
    assert searched >= 2  # frame 0 and at least one retry 50 ms later
    k = 10
    e = tracker.update(
        scene.t[k],
        scene.noisy(9)[k],
        np.ones(80, dtype=bool),
        scene.reported_center[k],
        scene.reported_moment[k],
    )
    assert e.status is Status.INITIALISED
    assert np.linalg.norm(e.position_m - scene.capsule[k]) < scene.tolerance_m(k)


def test_a_fit_outside_the_workspace_is_refused_naming_it(scene: Scene) -> None:
    """The capsule 9 cm up, a workspace that ends at 8 cm: the search finds the capsule where
    it is, and the tracker refuses the pose as unphysical (LOST, no made-up pose)."""
    config = TrackerConfig(workspace_max_m=(0.40, 0.34, 0.08))
    estimates = _run(Tracker(scene.model, config), scene, scene.noisy(14))
    assert all(e.status is Status.LOST and np.isnan(e.position_m).all() for e in estimates)
    assert estimates[0].failure == "search: outside the workspace"


def test_a_fit_inside_the_actuator_is_refused_naming_it(scene: Scene) -> None:
    """The actuator 15 cm above the capsule, a keep-out radius of 16 cm around its centre:
    the pose that explains the data is within it, so it is refused (LOST)."""
    config = TrackerConfig(keep_out_radius_m=0.16)
    estimates = _run(Tracker(scene.model, config), scene, scene.noisy(15))
    assert all(e.status is Status.LOST and np.isnan(e.position_m).all() for e in estimates)
    assert estimates[0].failure == "search: inside the actuator"


def test_a_jump_faster_than_the_capsule_can_move_is_refused_even_if_it_fits(
    scene: Scene,
) -> None:
    """From frame 20 the capsule is 12 mm further along. The warm fit follows it and explains
    the data, but 12 mm in 10 ms is 1.2 m/s, six times the fastest the capsule moves: the fit
    is refused as a jump (allowed: 0.2 m/s × 10 ms + the 5 mm margin + 3σ ≈ 8 mm) and the
    search starts a new track there. The same move over 70 ms without data (allowed ≈ 20 mm)
    is within reach and is tracked."""
    moved = scene.capsule + np.array([0.012, 0.0, 0.0])
    B = scene.noisy(16)
    B[20:] += scene._ring(moved[20:], scene.moment_dir[20:])
    B[20:] -= scene._ring(scene.capsule[20:], scene.moment_dir[20:])
    estimates = _run(Tracker(scene.model), scene, B)
    assert all(e.status is Status.TRACKING for e in estimates[1:20])
    assert estimates[20].status is Status.REINITIALISED
    assert estimates[20].failure is not None and estimates[20].failure.startswith("jump of ")
    assert all(e.status is Status.TRACKING for e in estimates[21:])
    assert np.linalg.norm(estimates[20].position_m - moved[20]) < scene.tolerance_m(20, moved[20])

    tracker = Tracker(scene.model)
    frames = [*range(20), *range(26, 40)]  # frames 20–25 never arrive
    for k in frames:
        e = _frame(tracker, scene, k, B[k])
        assert e.status is (Status.INITIALISED if k == 0 else Status.TRACKING), (k, e.failure)


def test_a_carried_actuator_correction_is_forgotten_over_the_drift_time(scene: Scene) -> None:
    """Frames 0–29 with the arm's error :data:`ERROR`; then a pause of the drift time
    (10 s) in which the arm is re-registered: frames 30–59 carry another error, of the same
    size. The carried correction (by then known to ~0.02 mm) has regrown to the station's
    prior, so the fit learns the new one instead of loading the difference onto the capsule:
    the capsule stays within tolerance and the corrected actuator ends nearer the new truth
    than the old correction is."""
    new_error = ActuatorError(
        offset_m=(-0.2e-3, 0.15e-3, -0.1e-3), rotvec=(-1.0e-3, 0.8e-3, -0.6e-3), scale=-0.005
    )
    old_center, old_moment = ERROR.apply(scene.reported_center, scene.reported_moment)
    new_center, new_moment = new_error.apply(scene.reported_center, scene.reported_moment)
    B = scene.noisy(17)
    B[30:] += scene._sphere(new_center[30:], new_moment[30:])
    B[30:] -= scene._sphere(old_center[30:], old_moment[30:])
    tracker = Tracker(scene.model)
    pause = tracker.config.actuator_drift_time_s
    estimates = [
        tracker.update(
            scene.t[k] + (pause if k >= 30 else 0.0),
            B[k],
            np.ones(80, dtype=bool),
            scene.reported_center[k],
            scene.reported_moment[k],
        )
        for k in range(60)
    ]
    assert all(e.status is Status.TRACKING for e in estimates[1:])
    tol = scene.tolerance_m()
    assert all(
        np.linalg.norm(e.position_m - p) < tol
        for e, p in zip(estimates[30:], scene.capsule[30:], strict=True)
    )
    change = np.linalg.norm(new_center[-1] - old_center[-1])
    assert np.linalg.norm(estimates[-1].actuator_position_m - new_center[-1]) < 0.5 * change


def test_after_a_gap_the_subarray_is_where_the_capsule_has_moved_to() -> None:
    """A capsule moving at 5 cm/s, tracked for 0.2 s; then no data for 1.5 s, in which it
    moves 75 mm (more than a pitch) and some sensors under where it was go faulty (+300 µT,
    still flagged usable). The sub-array is picked around last position + velocity × Δt,
    so those sensors, outside the window there, are not used: the track goes on."""
    scene = Scene(180, start=(-0.10, 0.01, 0.09), speed_m_s=0.05)
    resume = 169
    xy = scene.model.sensor_positions_m[:, :2]

    def past_the_window_edge(p: np.ndarray) -> np.ndarray:
        """Horizontal distance of each sensor beyond the edge of the 25-sensor window at p."""
        d = np.hypot(*(xy - p[:2]).T)
        edge = np.sort(d)[24:26].mean()
        return d - edge

    # In the window before the gap and out of it after, both by 10 mm: far more than the
    # prediction's error (the velocity's few mm/s over 1.5 s).
    faulty = np.flatnonzero(
        (past_the_window_edge(scene.capsule[19]) < -0.01)
        & (past_the_window_edge(scene.capsule[resume]) > 0.01)
    )
    assert faulty.size >= 3
    B = scene.noisy(18)
    B[resume:, faulty] += 300e-6
    tracker = Tracker(scene.model)
    for k in [*range(20), *range(resume, 180)]:
        e = _frame(tracker, scene, k, B[k])
        assert e.status in (Status.INITIALISED, Status.TRACKING), (k, e.failure)
        assert np.linalg.norm(e.position_m - scene.capsule[k]) < scene.tolerance_m(k)


def test_too_few_usable_sensors_is_no_data(scene: Scene) -> None:
    tracker = Tracker(scene.model)
    B = scene.noisy(10)
    first = tracker.update(
        scene.t[0],
        B[0],
        np.ones(80, dtype=bool),
        scene.reported_center[0],
        scene.reported_moment[0],
    )
    usable = np.zeros(80, dtype=bool)
    usable[:5] = True
    e = tracker.update(scene.t[1], B[1], usable, scene.reported_center[1], scene.reported_moment[1])
    assert e.status is Status.NO_DATA and e.quality == 0.0 and e.sensors_used == 5
    assert e.failure == "5 usable sensors"
    np.testing.assert_array_equal(e.position_m, first.position_m)
    e = tracker.update(
        scene.t[2],
        B[2],
        np.ones(80, dtype=bool),
        scene.reported_center[2],
        scene.reported_moment[2],
    )
    assert e.status is Status.TRACKING


def test_the_sensor_calibration_is_learnt_from_the_actuator() -> None:
    """Sensors with the default error model's gain (0.5 %), misalignment (0.5°) and placement
    (0.3 mm) residuals, unknown to the localizer: over 4 s of a rocking actuator the online
    calibration learns them (closer to the truth than the prior's zero) and the capsule
    estimate of the last 2 s is better than without it."""
    scene = Scene(400, station_errors=True)
    B = scene.noisy(13)
    runs = {}
    for learn in (True, False):
        tracker = Tracker(scene.model, TrackerConfig(self_calibration=learn))
        estimates = _run(tracker, scene, B)
        assert all(e.status.has_estimate for e in estimates)
        late = np.array([e.position_m for e in estimates[200:]]) - scene.capsule[200:]
        runs[learn] = (tracker, float(np.sqrt(np.mean(np.sum(late**2, axis=1)))))
    tracker = runs[True][0]
    truth = scene.gain_matrix - np.eye(3)
    learnt = tracker.calibration.matrix
    assert np.sqrt(np.mean((learnt - truth) ** 2)) < 0.7 * np.sqrt(np.mean(truth**2))
    assert runs[True][1] < runs[False][1]
    # The tests' station without calibration σ learns nothing (the other tests rely on it).
    assert not Tracker(station()).calibration.enabled


def test_per_sensor_actuator_poses_follow_a_magnet_turning_during_the_sweep() -> None:
    """Each sensor samples at its own instant while the actuator turns at 10 rad/s over an
    8 ms sweep (4.6°): with the per-sensor report the fit sits at the noise; with one pose
    for all, the 50–100 µT of unmodelled actuator field wreck it."""
    model = station()
    capsule, moment_dir, axis = (
        np.array([0.0, 0.02, 0.1]),
        np.array([0.0, 0.0, 1.0]),
        np.array([1.0, 0.0, 0.0]),
    )
    center = capsule + np.array([0.0, 0.0, 0.15])
    angle = 10.0 * 0.008 * (np.arange(80) % 8) / 8.0  # slot of each sensor on its bus
    moments = ACTUATOR_MOMENT_AM2 * np.column_stack([np.cos(angle), np.sin(angle), 0.0 * angle])

    B = model.background_T + ring_field(model.sensor_positions_m, capsule, axis, moment_dir)
    for i in range(80):
        B[i] += sphere_field(model.sensor_positions_m[i : i + 1], center, moments[i]).reshape(3)
    B += np.random.default_rng(12).normal(0.0, NOISE_T, B.shape)
    good = Tracker(model).update(0.0, B, np.ones(80, dtype=bool), center, moments)
    assert good.status is Status.INITIALISED
    assert good.residual_T < 1.5 * NOISE_T
    assert np.linalg.norm(good.position_m - capsule) < 1e-3
    bad = Tracker(model).update(0.0, B, np.ones(80, dtype=bool), center, moments.mean(axis=0))
    assert not bad.status.has_estimate or bad.residual_T > 10 * NOISE_T


def test_inputs_are_checked(scene: Scene) -> None:
    tracker = Tracker(scene.model)
    B = scene.noisy(11)
    args = (np.ones(80, dtype=bool), scene.reported_center[0], scene.reported_moment[0])
    tracker.update(0.5, B[0], *args)
    with pytest.raises(ValueError, match="t_s"):
        tracker.update(0.5, B[0], *args)
    with pytest.raises(ValueError, match="B_T"):
        tracker.update(0.6, B[0, :40], *args)
    with pytest.raises(ValueError, match="usable"):
        tracker.update(0.6, B[0], np.ones(80), *args[1:])
    with pytest.raises(ValueError, match="actuator_moment_Am2"):
        tracker.update(0.6, B[0], args[0], args[1], np.full(3, np.nan))
    tracker.reset()
    assert tracker.update(0.1, B[0], *args).status is Status.INITIALISED
