"""The values the localizer takes and gives: the station model, its settings, its estimates.

Everything is SI and in the array frame (DESIGN.md). The arrays held by these frozen
dataclasses are copied and made read-only on construction, so an estimate handed to another
loop cannot be changed under it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]


def _frozen_array(value: ArrayLike, shape: tuple[int | None, ...], name: str) -> FloatArray:
    """``value`` as a read-only float array of ``shape`` (None: any length), finite."""
    arr = np.array(value, dtype=float)
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        want_text = "(" + ", ".join("S" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want_text}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values")
    arr.setflags(write=False)
    return arr


def _positive(value: float, name: str, allow_zero: bool = False) -> None:
    ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        kind = "a number >= 0" if allow_zero else "a positive number"
        raise ValueError(f"{name}: expected {kind}, got {value!r}")


@dataclass(frozen=True, eq=False)
class ArrayModel:
    """The calibrated station as the localizer knows it.

    Attributes
    ----------
    sensor_positions_m : ndarray, shape (S, 3)
        Calibrated (or nominal) sensor positions, m.
    background_T : ndarray, shape (S, 3)
        The static reading of each sensor with no magnets present (geomagnetic field, nearby
        steel, offsets), from a background capture, T.
    noise_T : float
        Per-axis standard deviation of one reading's white noise, T (e.g. 0.5e-6).
    capsule_moment_Am2 : float
        |m_c| of the capsule magnet from calibration, A·m².
    actuator_position_sigma_m : float
        Prior σ per axis of the reported actuator centre, m.
    actuator_rotation_sigma_rad : float
        Prior σ per axis of a small rotation of the reported actuator moment, rad.
    actuator_moment_sigma_rel : float
        Prior σ of the actuator moment magnitude, relative.
    full_scale_T : float
        The sensor's overflow threshold on |Bx| + |By| + |Bz| (AK8963 HOFL), T.
    sensor_scale_sigma_rel : float
        Relative error, per axis, with which a sensor reads a field after calibration: its
        gain residual and axis misalignment together ([A] 0.5 % gain and 0.5° misalignment,
        the simulated station's spreads, give about 0.7 %). It scales with the field, so it
        dominates the white noise wherever the field is a few hundred µT; the weighting uses
        it (:func:`algorithms.localization.model.sensor_sigmas`).
    sensor_position_sigma_m : float
        σ per axis of a sensor's true position about ``sensor_positions_m`` ([A] 0.3 mm, the
        simulated station's placement spread): an error of the field by |∇B|·σ, largest on
        the sensors nearest a magnet.
    """

    sensor_positions_m: FloatArray
    background_T: FloatArray
    noise_T: float
    capsule_moment_Am2: float
    actuator_position_sigma_m: float = 0.2e-3
    actuator_rotation_sigma_rad: float = 0.1 * math.pi / 180.0
    actuator_moment_sigma_rel: float = 0.005
    full_scale_T: float = 4912e-6
    sensor_scale_sigma_rel: float = 0.007
    sensor_position_sigma_m: float = 0.3e-3

    def __post_init__(self) -> None:
        positions = _frozen_array(self.sensor_positions_m, (None, 3), "sensor_positions_m")
        if positions.shape[0] == 0:
            raise ValueError("sensor_positions_m: expected at least one sensor")
        background = _frozen_array(self.background_T, positions.shape, "background_T")
        object.__setattr__(self, "sensor_positions_m", positions)
        object.__setattr__(self, "background_T", background)
        _positive(self.noise_T, "noise_T")
        _positive(self.capsule_moment_Am2, "capsule_moment_Am2")
        _positive(self.actuator_position_sigma_m, "actuator_position_sigma_m")
        _positive(self.actuator_rotation_sigma_rad, "actuator_rotation_sigma_rad")
        _positive(self.actuator_moment_sigma_rel, "actuator_moment_sigma_rel")
        _positive(self.full_scale_T, "full_scale_T")
        _positive(self.sensor_scale_sigma_rel, "sensor_scale_sigma_rel", allow_zero=True)
        _positive(self.sensor_position_sigma_m, "sensor_position_sigma_m", allow_zero=True)

    @property
    def n_sensors(self) -> int:
        """S, the number of sensors."""
        return int(self.sensor_positions_m.shape[0])


class Status(StrEnum):
    """What one frame's estimate is worth (see :class:`algorithms.localization.tracker.Tracker`)."""

    TRACKING = "tracking"
    """Warm-started fit from the previous frame; every check passed."""
    INITIALISED = "initialised"
    """First estimate, from the global search (there was no prior)."""
    REINITIALISED = "reinitialised"
    """The warm fit failed a check (residual, jump, unphysical) or the track had been lost;
    a new search found a pose that passes them."""
    DEGRADED = "degraded"
    """A usable estimate with reduced confidence: few sensors, or a residual above the
    warning level but below the divergence threshold."""
    LOST = "lost"
    """No pose explains the data; the last good estimate is repeated with quality 0."""
    NO_DATA = "no_data"
    """Too few usable sensors to estimate anything; the last estimate is repeated with
    quality 0."""

    @property
    def has_estimate(self) -> bool:
        """Whether this frame produced a fresh pose."""
        return self not in (Status.LOST, Status.NO_DATA)


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of the per-frame pipeline. [A] unless stated; reasons are in the docstrings.

    Attributes
    ----------
    refine_capsule_moment : bool
        Also estimate |m_c| (a 13th unknown) with a Gaussian prior around the calibration.
    capsule_moment_sigma_rel : float
        Prior σ of |m_c| when refined (the N38 grade's Br spread, 1.22–1.25 T, is ±1.2 %;
        temperature and ageing add a few per cent).
    use_subarray : bool
        Fit on the adaptive sub-array (:mod:`algorithms.localization.subarray`) when tracking;
        False: on every usable sensor.
    subarray_size : int
        Sensors in the window under the capsule (5 × 5 on the 60 mm grid).
    subarray_min : int
        Floor on the sub-array: filled up with the nearest usable sensors when the filters
        leave fewer.
    saturation_fraction : float
        A sensor whose predicted |Bx|+|By|+|Bz| exceeds this fraction of full scale is left out.
    dominance_ratio : float
        A sensor where the predicted actuator field exceeds the capsule's by more than this is
        left out of the sub-array.
    min_sensors : int
        Fewer usable sensors than this: NO_DATA. Twelve unknowns need at least 4 sensors (12
        rows); 6 leave a margin for the residual test.
    degraded_sensors : int
        A fit on fewer sensors than this is DEGRADED.
    chi_warn, chi_fail : float
        Thresholds on χ, the RMS of the whitened data residual (1 at the noise model).
        Above ``chi_warn``: DEGRADED; above ``chi_fail``: diverged. See the tracker's module
        docstring for the derivation.
    max_speed_m_s : float
        The fastest the capsule can move; a faster apparent move between frames is a jump.
    jump_margin_m : float
        Added to ``max_speed·Δt`` before a move counts as a jump (estimate noise).
    workspace_min_m, workspace_max_m : tuple of 3 floats
        Box outside which a pose is unphysical (the patient lies on the array: nothing below
        ``z = workspace_min_m[2]``).
    keep_out_radius_m : float
        A capsule centre closer than this to the actuator centre is unphysical (25 mm sphere
        radius + 8 mm capsule radius).
    max_actuator_sigmas : float
        An actuator correction beyond this many prior σ in any component is unphysical: the
        fit is explaining the capsule's field with the actuator.
    actuator_drift_time_s : float
        The actuator correction is carried from frame to frame as a random walk whose variance
        grows back to the station's prior in this long without data: the arm's registration
        error barely changes, but its world-frame rotation part turns with the tool.
    self_calibration : bool
        Learn each sensor's calibration residual online from the actuator's field
        (:class:`algorithms.localization.tracker.SensorCalibration`).
    calibration_time_s : float
        Forgetting time of that calibration's statistics.
    calibration_solve_every : int
        Frames between re-solving it.
    calibration_reset_after_lost_s : float
        Lost this long, the tracker forgets the learnt calibration, in case it is to blame.
    detection_chi2 : float
        The fitted capsule must lower χ² by at least this much against the same fit with no
        capsule (a 10σ detection), or there is no capsule in the data.
    grid_spacing_m : float
        Spacing of the global search's candidate grid.
    grid_min_m, grid_max_m : tuple of 3 floats
        The box the global search covers.
    init_candidates : int
        Grid minima refined with LM by the global search.
    max_iterations_warm, max_iterations_cold : int
        LM iteration caps for warm-started fits and for refinements of grid candidates.
    reinit_interval_s : float
        While lost, the global search runs at most this often (it costs tens of ms); the
        frames between get only a warm attempt from the last good pose.
    heading_window_s, heading_min_sweep_deg, velocity_window_s : float
        Passed to the heading estimator and the velocity filter.
    quality_sigma_ref_m : float
        Position standard deviation at which the geometry factor of the quality is 1/2
        (:func:`algorithms.localization.tracker.quality_of`).
    degraded_sigma_m : float
        A fit whose position standard deviation exceeds this is DEGRADED.
    """

    refine_capsule_moment: bool = False
    capsule_moment_sigma_rel: float = 0.05
    use_subarray: bool = True
    subarray_size: int = 25
    subarray_min: int = 12
    saturation_fraction: float = 0.8
    dominance_ratio: float = 30.0
    min_sensors: int = 6
    degraded_sensors: int = 12
    chi_warn: float = 3.0
    chi_fail: float = 6.0
    max_speed_m_s: float = 0.2
    jump_margin_m: float = 0.005
    workspace_min_m: tuple[float, float, float] = (-0.40, -0.34, 0.01)
    workspace_max_m: tuple[float, float, float] = (0.40, 0.34, 0.30)
    keep_out_radius_m: float = 0.033
    max_actuator_sigmas: float = 8.0
    actuator_drift_time_s: float = 10.0
    detection_chi2: float = 100.0
    self_calibration: bool = True
    calibration_time_s: float = 30.0
    calibration_solve_every: int = 10
    calibration_reset_after_lost_s: float = 1.0
    grid_spacing_m: float = 0.02
    grid_min_m: tuple[float, float, float] = (-0.30, -0.24, 0.03)
    grid_max_m: tuple[float, float, float] = (0.30, 0.24, 0.20)
    init_candidates: int = 4
    max_iterations_warm: int = 15
    max_iterations_cold: int = 40
    reinit_interval_s: float = 0.05
    heading_window_s: float = 1.0
    heading_min_sweep_deg: float = 30.0
    velocity_window_s: float = 0.4
    quality_sigma_ref_m: float = 5.0e-3
    degraded_sigma_m: float = 5.0e-3

    def __post_init__(self) -> None:
        for name in (
            "capsule_moment_sigma_rel",
            "saturation_fraction",
            "dominance_ratio",
            "chi_warn",
            "chi_fail",
            "max_speed_m_s",
            "keep_out_radius_m",
            "max_actuator_sigmas",
            "actuator_drift_time_s",
            "detection_chi2",
            "calibration_time_s",
            "calibration_reset_after_lost_s",
            "grid_spacing_m",
            "heading_window_s",
            "velocity_window_s",
            "quality_sigma_ref_m",
            "degraded_sigma_m",
        ):
            _positive(float(getattr(self, name)), name)
        for name in ("jump_margin_m", "reinit_interval_s", "heading_min_sweep_deg"):
            _positive(float(getattr(self, name)), name, allow_zero=True)
        for name in (
            "subarray_size",
            "subarray_min",
            "min_sensors",
            "degraded_sensors",
            "init_candidates",
            "max_iterations_warm",
            "max_iterations_cold",
            "calibration_solve_every",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if self.min_sensors < 4:
            raise ValueError(f"min_sensors: expected >= 4 (12 unknowns), got {self.min_sensors}")
        if self.chi_warn > self.chi_fail:
            raise ValueError(
                f"chi_warn: expected <= chi_fail ({self.chi_fail}), got {self.chi_warn}"
            )
        if self.saturation_fraction > 1.0:
            raise ValueError(
                f"saturation_fraction: expected <= 1, got {self.saturation_fraction!r}"
            )
        for lo_name, hi_name in (
            ("workspace_min_m", "workspace_max_m"),
            ("grid_min_m", "grid_max_m"),
        ):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"{lo_name}, {hi_name}: expected 3 bounds each with min < max")


@dataclass(frozen=True, eq=False)
class PoseState:
    """The unknowns of the joint fit, at one point of the search.

    Attributes
    ----------
    position_m : ndarray, shape (3,)
        Capsule centre, m.
    moment_dir : ndarray, shape (3,)
        Unit direction of the capsule moment.
    capsule_scale : float
        |m_c| = ``capsule_moment_Am2 · capsule_scale`` (1 unless refined).
    actuator_offset_m : ndarray, shape (3,)
        Correction added to every reported actuator centre, m.
    actuator_rotation : ndarray, shape (3, 3)
        Rotation applied to every reported actuator moment (about the magnet's centre).
    actuator_scale : float
        Factor on every reported actuator moment's magnitude (1 + relative error).
    """

    position_m: FloatArray
    moment_dir: FloatArray
    capsule_scale: float = 1.0
    actuator_offset_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    actuator_rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    actuator_scale: float = 1.0

    @staticmethod
    def start(position_m: ArrayLike, moment_dir: ArrayLike) -> PoseState:
        """A state with the given capsule pose and no actuator correction.

        Raises
        ------
        ValueError
            If the position is not a finite (3,) vector or the direction is zero.
        """
        p = _frozen_array(position_m, (3,), "position_m")
        d = np.array(moment_dir, dtype=float)
        if d.shape != (3,) or not np.isfinite(d).all() or not np.linalg.norm(d) > 0:
            raise ValueError(f"moment_dir: expected a non-zero finite (3,) vector, got {d!r}")
        return PoseState(position_m=p, moment_dir=d / np.linalg.norm(d))


ACTUATOR_PRIOR_SIZE = 7
"""Entries of the actuator correction: offset (3, m), rotation vector (3, rad), scale − 1 (1)."""


@dataclass(frozen=True, eq=False)
class ActuatorPrior:
    """A Gaussian prior on the actuator correction.

    The correction is a calibration error (the arm's registration, the magnet's moment), so
    it persists from frame to frame: the tracker starts from the station's prior
    (:meth:`from_model`) and then carries each frame's posterior forward, widened by a random
    walk, as the next frame's prior.

    Attributes
    ----------
    mean : ndarray, shape (7,)
        Offset of the centre (m, 3), rotation vector of the moment (rad, 3), scale − 1 (1).
    covariance : ndarray, shape (7, 7)
        Symmetric positive definite.
    whitener : ndarray, shape (7, 7)
        L⁻¹ with covariance = L Lᵀ (derived): the prior residual is L⁻¹ (x − mean).
    """

    mean: FloatArray
    covariance: FloatArray
    whitener: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        n = ACTUATOR_PRIOR_SIZE
        mean = _frozen_array(self.mean, (n,), "mean")
        cov = _frozen_array(self.covariance, (n, n), "covariance")
        cov = 0.5 * (cov + cov.T)
        try:
            L = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError as exc:
            raise ValueError("covariance: expected a positive definite matrix") from exc
        whitener = np.linalg.inv(L)
        for arr in (cov, whitener):
            arr.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "covariance", cov)
        object.__setattr__(self, "whitener", whitener)

    @classmethod
    def _trusted(cls, mean: FloatArray, covariance: FloatArray) -> ActuatorPrior:
        """The same prior as ``ActuatorPrior(mean, covariance)``, built without the shape
        checks and copies, for the tracker's per-frame hot path (internal).

        The caller guarantees float arrays of shapes (7,) and (7, 7); the values are still
        checked like the public constructor's (ValueError on non-finite entries or a
        covariance that is not positive definite), and the arithmetic is the same.
        """
        if not (np.isfinite(mean).all() and np.isfinite(covariance).all()):
            raise ValueError("mean, covariance: expected finite values")
        mean = np.array(mean, dtype=float)
        cov = 0.5 * (covariance + covariance.T)
        try:
            L = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError as exc:
            raise ValueError("covariance: expected a positive definite matrix") from exc
        whitener = np.linalg.inv(L)
        for arr in (mean, cov, whitener):
            arr.setflags(write=False)
        prior = object.__new__(cls)
        object.__setattr__(prior, "mean", mean)
        object.__setattr__(prior, "covariance", cov)
        object.__setattr__(prior, "whitener", whitener)
        return prior

    @staticmethod
    def from_model(model: ArrayModel) -> ActuatorPrior:
        """The station's prior: zero correction, σ from :class:`ArrayModel`."""
        sigma = np.array(
            [model.actuator_position_sigma_m] * 3
            + [model.actuator_rotation_sigma_rad] * 3
            + [model.actuator_moment_sigma_rel]
        )
        return ActuatorPrior(np.zeros(ACTUATOR_PRIOR_SIZE), np.diag(sigma**2))

    @property
    def sigma(self) -> FloatArray:
        """Standard deviations, shape (7,)."""
        out: FloatArray = np.sqrt(np.diag(self.covariance))
        return out


@dataclass(frozen=True, eq=False)
class SolveResult:
    """The outcome of one Levenberg–Marquardt solve (:func:`solve_pose`).

    Attributes
    ----------
    state : PoseState
        The final unknowns.
    chi2 : float
        Σ of the squared whitened data residuals (prior rows excluded).
    prior_chi2 : float
        Σ of the squared prior residuals.
    dof : int
        Data rows minus unknowns (at least 1).
    rms_residual_T : float
        ``noise_T · sqrt(chi2 / rows)``: the RMS whitened residual expressed back in tesla
        (equal to ``noise_T`` when the data sit at the noise model).
    iterations : int
        Model evaluations after the first.
    converged : bool
        The last step changed χ² by less than the tolerance (not merely hit the cap).
    covariance : ndarray, shape (P, P)
        (JᵀJ)⁻¹ at the solution, in the solver's tangent coordinates (position m, chart rad,
        actuator offset m, rotation rad, actuator scale, [capsule scale]).
    sensors : ndarray of int
        Indices of the sensors used.
    """

    state: PoseState
    chi2: float
    prior_chi2: float
    dof: int
    rms_residual_T: float
    iterations: int
    converged: bool
    covariance: FloatArray
    sensors: IntArray

    @property
    def chi(self) -> float:
        """RMS whitened residual per data row, sqrt(χ² / rows); ≈ 1 for a correct model."""
        rows = 3 * int(self.sensors.size)
        return math.sqrt(self.chi2 / rows) if rows else math.inf

    @property
    def position_sigma_m(self) -> float:
        """sqrt(trace) of the position block of the covariance, m."""
        return math.sqrt(max(float(np.trace(self.covariance[:3, :3])), 0.0))


@dataclass(frozen=True, eq=False)
class Estimate:
    """One frame's localization result (DESIGN.md: Estimate(t, p_c, m_c, heading, velocity,
    residual, quality)).

    When ``status`` is LOST or NO_DATA the pose fields repeat the last good estimate (NaN if
    there never was one): never a made-up pose.

    Attributes
    ----------
    t_s : float
        Frame time, s.
    position_m : ndarray, shape (3,)
        Capsule centre, m.
    moment_dir : ndarray, shape (3,)
        Unit capsule moment direction.
    heading : ndarray, shape (3,), or None
        Unit capsule axis, or None until the heading estimator knows it.
    velocity_m_s : ndarray, shape (3,)
        Capsule velocity, m/s.
    residual_T : float
        RMS of the whitened residual over the used sensors, expressed back in tesla
        (``SolveResult.rms_residual_T``); NaN when no fit was made.
    quality : float
        In [0, 1]; see :func:`algorithms.localization.tracker.quality_of`.
    status : Status
    sensors_used : int
    solve_time_s : float
        Filled by the caller, who owns the clock (algorithms never read one); 0.0 here.
    actuator_position_m : ndarray, shape (3,)
        Corrected actuator centre (mean over the sweep), m.
    actuator_moment_Am2 : ndarray, shape (3,)
        Corrected actuator moment (mean over the sweep), A·m².
    iterations : int
        LM iterations spent on this frame (all attempts).
    failure : str or None
        Why this frame's fit from the track was refused (a REINITIALISED estimate carries the
        reason its search was needed), or why there is no estimate (``Tracker.last_failure``:
        e.g. "actuator correction beyond its prior", a residual or a jump too large); None
        when the track's fit passed.
    """

    t_s: float
    position_m: FloatArray
    moment_dir: FloatArray
    heading: FloatArray | None
    velocity_m_s: FloatArray
    residual_T: float
    quality: float
    status: Status
    sensors_used: int
    solve_time_s: float
    actuator_position_m: FloatArray
    actuator_moment_Am2: FloatArray
    iterations: int
    failure: str | None = None
