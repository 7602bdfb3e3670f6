"""Station calibration: background capture, actuator registration, magnet moment magnitudes.

Three procedures, each a pure function of measured frames that returns a frozen result with
its ``residual_T`` and a ``summary()``; they run against the simulated world now
(``capnav calibrate``) and against the real station later, unchanged.

1. :func:`capture_background` — frames with no magnet near the array give each sensor's
   static reading (geomagnetic field, offsets, steel in the bed), its noise, and the sensors
   that are dead, stuck or abnormally noisy.
2. :func:`register_actuator` — with the capsule absent, the arm visits a set of poses
   (:func:`propose_calibration_poses`) and the array measures the actuator alone. A nonlinear
   least-squares fit of the dipole model to those fields gives the robot base → array
   transform, the magnet centre in the flange frame, the shaft tilt of the magnet, the motor
   zero and the actuator's moment magnitude.
3. :func:`fit_capsule_moment` — the capsule at rest, the actuator away: a free 6-DOF dipole
   (position and moment vector) fitted to the frames; |m| is the capsule's moment magnitude.

Conventions
-----------
SI throughout (m, rad, T, A·m²); the array frame is the world frame (DESIGN.md). Readings are
taken to be in the array axes (each sensor's own small misalignment and gain error are a
separate, per-sensor calibration; here they show as residual). Flange poses are in the robot
BASE frame, as the arm reports them: ``x_array = R_b @ x_base + t_b``.

Actuator model (the one :func:`register_actuator` fits; :class:`ActuatorRegistration`)::

    c_i = R_b (p_i + R_i o) + t_b                       magnet centre
    m_i = |m| R_b R_i T [cos(ψ_i + ψ0), sin(ψ_i + ψ0), 0] moment

with ``p_i, R_i`` the flange pose, ψ_i the motor encoder angle (the shaft is the flange z
axis), ``o`` the magnet centre in the flange frame, ``T = exp([a, b, 0]^)`` the tilt of the
magnet's spin plane off the flange xy plane (a magnet glued a little askew on its shaft), ψ0
the motor's zero offset and |m| the moment magnitude. The brief's model is the special case
``T = I``; the tilt is fitted by default because 0.1° of it is worth ~2 µT next to the
actuator, ten times the averaged noise, and it is identifiable from varied orientations.

Statistics
----------
Residuals are whitened by the sensor noise (σ per sensor and axis from the background capture,
divided by √(frames averaged)). The covariance of the fitted parameters is
``(JᵀJ)⁻¹ · s²`` with J the whitened Jacobian at the solution and ``s² = χ²/(n − p)`` the a
posteriori variance factor: 1 when the noise model is right, larger when model mismatch
(sensor gain and alignment errors, a ring that is not quite a dipole) dominates, which then
inflates the standard errors accordingly. The condition number is that of J with its columns
scaled to unit norm (so independent of the parameters' units); above ~1e4 some combination
of parameters is barely determined by the poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from algorithms.magnetics import dipole_field, dipole_field_gradient, dipole_field_matrix

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

FULL_SCALE_T = 4912e-6
"""AK8963 measurement range: the overflow flag trips when |Bx|+|By|+|Bz| exceeds it [S, ref
§2.1]."""
SATURATION_FRACTION = 0.8
"""A sensor whose reading, in any frame it contributes, exceeds this fraction of
:data:`FULL_SCALE_T` (the same |·|₁ sum the chip uses) is left out of a fit at that pose: near
full scale the AK8963's response is no longer trusted [A, the 80 % of ref §2.3]."""

_UT = 1e-6


# --------------------------------------------------------------------------- rotations
def _skew(v: FloatArray) -> FloatArray:
    """Cross-product matrices ``[v]×``, shape (..., 3, 3), of vectors (..., 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def rotation_from_rotvec(rotvec: ArrayLike) -> FloatArray:
    """Rodrigues' formula: the rotation matrix (3, 3) of a rotation vector (3,), axis·angle, rad."""
    w = np.asarray(rotvec, dtype=float)
    theta2 = float(w @ w)
    if theta2 < 1e-16:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    k = _skew(w)
    return np.eye(3) + a * k + b * (k @ k)


def rotvec_from_rotation(rotation: ArrayLike) -> FloatArray:
    """The rotation vector (3,), angle in [0, π], of a rotation matrix (3, 3)."""
    r = np.asarray(rotation, dtype=float)
    c = float(np.clip(0.5 * (np.trace(r) - 1.0), -1.0, 1.0))
    v = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = float(np.linalg.norm(v))
    theta = math.atan2(s, c)
    if s < 1e-12 and c > 0:
        return v
    if c < -0.99:
        # Near π the skew part loses the axis: take it from the symmetric part.
        sym = 0.5 * (r + r.T) - c * np.eye(3)
        axis = sym[int(np.argmax(np.diag(sym)))]
        axis = axis / np.linalg.norm(axis)
        if axis @ v < 0:
            axis = -axis
        return theta * axis
    return v * (theta / s)


def _left_jacobian(w: FloatArray) -> FloatArray:
    """SO(3) left Jacobian: ``exp((w + ε)^) ≈ exp((J ε)^) exp(w^)``, shape (3, 3)."""
    theta2 = float(w @ w)
    k = _skew(w)
    if theta2 < 1e-12:
        return np.eye(3) + 0.5 * k + (k @ k) / 6.0
    theta = math.sqrt(theta2)
    a = (1.0 - math.cos(theta)) / theta2
    b = (theta - math.sin(theta)) / (theta2 * theta)
    return np.eye(3) + a * k + b * (k @ k)


def rotation_angle_between(a: ArrayLike, b: ArrayLike) -> float:
    """The angle of ``a @ bᵀ``: how far apart two rotations are, rad."""
    return float(np.linalg.norm(rotvec_from_rotation(np.asarray(a) @ np.asarray(b).T)))


# --------------------------------------------------------------------------- input checks
def _array(value: ArrayLike, shape: tuple[int | None, ...], name: str) -> FloatArray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        pretty = ", ".join("n" if s is None else str(s) for s in shape)
        raise ValueError(f"{name}: expected shape ({pretty}), got {arr.shape}")
    return arr


def _mask(value: ArrayLike, shape: tuple[int, ...], name: str) -> BoolArray:
    arr = np.asarray(value)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if arr.dtype != np.bool_:
        raise ValueError(f"{name}: expected booleans, got dtype {arr.dtype}")
    return arr


def _noise(value: ArrayLike | float, n_sensors: int, name: str = "noise_std_T") -> FloatArray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full((n_sensors, 3), float(arr))
    if arr.shape != (n_sensors, 3):
        raise ValueError(f"{name}: expected a number or shape ({n_sensors}, 3), got {arr.shape}")
    return arr


def _average_frames(
    frames_T: FloatArray,
    usable: BoolArray,
    background_T: FloatArray | None,
    sensor_ok: BoolArray | None,
    full_scale_T: float,
    saturation_fraction: float,
) -> tuple[FloatArray, NDArray[np.int64], BoolArray]:
    """Average a static measurement over its frames, sensor by sensor.

    Parameters
    ----------
    frames_T : ndarray, shape (..., F, S, 3)
        Raw readings, T.
    usable : ndarray of bool, shape (..., F, S)
        Frame-by-frame usability (valid, not overflowed, not dead).
    background_T : ndarray, shape (S, 3), or None
        Subtracted from the readings after the saturation check (None: already subtracted).
    sensor_ok : ndarray of bool, shape (S,), or None
        Sensors to use at all (None: all).

    Returns
    -------
    mean_T : ndarray, shape (..., S, 3)
        Background-subtracted mean over the usable frames (0 where none), T.
    count : ndarray of int, shape (..., S)
        Frames averaged (0: the sensor is not used there).
    saturated : ndarray of bool, shape (..., S)
        Sensors left out because a usable reading came near full scale (overflowed readings
        are unusable already).
    """
    if not (math.isfinite(full_scale_T) and full_scale_T > 0):
        raise ValueError(f"full_scale_T: expected a positive field, got {full_scale_T!r}")
    if not 0.0 < saturation_fraction <= 1.0:
        raise ValueError(
            f"saturation_fraction: expected a fraction in (0, 1], got {saturation_fraction!r}"
        )
    finite = np.isfinite(frames_T).all(axis=-1)
    use = usable & finite
    near_full = np.abs(frames_T).sum(axis=-1) > saturation_fraction * full_scale_T
    saturated = (near_full & use).any(axis=-2)
    use = use & ~saturated[..., None, :]
    if sensor_ok is not None:
        use = use & sensor_ok
    count = use.sum(axis=-2)
    values = np.where(use[..., None], frames_T, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = values.sum(axis=-3) / count[..., None]
    mean = np.where(count[..., None] > 0, mean, 0.0)
    if background_T is not None:
        mean = np.where(count[..., None] > 0, mean - background_T, 0.0)
    return mean, count.astype(np.int64), saturated


def _covariance(J: FloatArray, chi2: float, n: int) -> tuple[FloatArray, float, float]:
    """Covariance ``(JᵀJ)⁻¹ s²`` of a whitened least-squares fit, and the scaled condition.

    Returns
    -------
    covariance : ndarray, shape (P, P)
    variance_factor : float
        s² = χ²/(n − p).
    condition : float
        Condition number of J with unit-norm columns (inf if a column is zero).
    """
    p = J.shape[1]
    if n <= p:
        raise ValueError(f"only {n} measurements for {p} unknowns: the fit is not determined")
    s2 = chi2 / (n - p)
    norms = np.linalg.norm(J, axis=0)
    if not (norms > 0).all():
        return np.full((p, p), np.inf), s2, math.inf
    _, sv, vt = np.linalg.svd(J / norms, full_matrices=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    with np.errstate(divide="ignore"):
        inv = (vt.T / sv**2) @ vt
    covariance = inv / np.outer(norms, norms) * s2
    return covariance, s2, condition


# --------------------------------------------------------------------------- 1. background
@dataclass(frozen=True)
class BackgroundResult:
    """A background capture.

    Attributes
    ----------
    background_T : ndarray, shape (S, 3)
        Mean static reading of each sensor, T (0 for a sensor with no usable frame).
    noise_std_T : ndarray, shape (S, 3)
        Sample standard deviation of each sensor's readings per axis, T.
    frames_used : ndarray of int, shape (S,)
        Usable frames per sensor.
    dead, stuck, noisy : ndarray of bool, shape (S,)
        The sensors :func:`capture_background` flags (see its rule).
    residual_T : float
        RMS scatter of the healthy sensors' readings about their means (the pooled noise
        σ), T.
    median_noise_T : float
        Median per-axis σ over the candidate sensors (the reference of the "noisy" rule), T.
    """

    background_T: FloatArray
    noise_std_T: FloatArray
    frames_used: NDArray[np.int64]
    dead: BoolArray
    stuck: BoolArray
    noisy: BoolArray
    residual_T: float
    median_noise_T: float

    @property
    def healthy(self) -> BoolArray:
        """Sensors fit for use: neither dead, stuck nor noisy, shape (S,)."""
        return np.asarray(~(self.dead | self.stuck | self.noisy))

    @property
    def background_se_T(self) -> FloatArray:
        """Standard error of each background component, σ/√frames, shape (S, 3), T."""
        with np.errstate(divide="ignore", invalid="ignore"):
            out = self.noise_std_T / np.sqrt(self.frames_used)[:, None]
        return np.asarray(out)

    def summary(self) -> str:
        """A short human-readable report."""
        frames = int(self.frames_used.max()) if self.frames_used.size else 0

        def listed(mask: BoolArray) -> str:
            idx = np.flatnonzero(mask).tolist()
            return ", ".join(map(str, idx)) if idx else "none"

        return (
            f"background: {self.healthy.sum()}/{self.healthy.size} sensors healthy over "
            f"{frames} frames; residual (noise) {self.residual_T / _UT:.3f} µT RMS, "
            f"background known to {self.residual_T / _UT / math.sqrt(max(frames, 1)):.3f} µT\n"
            f"  dead: {listed(self.dead)}; stuck: {listed(self.stuck)}; "
            f"noisy: {listed(self.noisy)}"
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-able figures (units in the key names)."""
        return {
            "background_uT": (self.background_T / _UT).round(4).tolist(),
            "noise_std_uT": (self.noise_std_T / _UT).round(4).tolist(),
            "frames_used": self.frames_used.tolist(),
            "dead": np.flatnonzero(self.dead).tolist(),
            "stuck": np.flatnonzero(self.stuck).tolist(),
            "noisy": np.flatnonzero(self.noisy).tolist(),
            "residual_uT": self.residual_T / _UT,
            "median_noise_uT": self.median_noise_T / _UT,
        }


def capture_background(
    frames_T: ArrayLike,
    usable: ArrayLike,
    *,
    known_T: ArrayLike | None = None,
    min_frames_stuck: int = 10,
    noisy_ratio: float = 5.0,
    min_usable_fraction: float = 0.5,
) -> BackgroundResult:
    """Each sensor's static background and noise from frames with no magnets present.

    Flagging rule
    -------------
    - **dead**: usable in fewer than ``min_usable_fraction`` of the frames (or in fewer than
      2): the driver flagged it dead, overflowed, or it did not answer.
    - **stuck**: at least ``min_frames_stuck`` usable frames, and every one of them identical
      on all three axes (zero variance). An honest AK8963 with σ ≈ 3 LSB repeats a count on
      one axis with probability ≈ 0.13, so ten identical frames on three axes happen by chance
      with probability ~1e-26. A stuck chip is still flagged valid by the driver, which is
      why only the capture can find it. With fewer frames stuck sensors are not judged.
    - **noisy**: σ on some axis above ``noisy_ratio`` × the median σ of that axis over the
      sensors that are neither dead nor stuck. With F frames a σ estimate scatters by
      1/√(2(F−1)) (16 % at 20 frames), so 5× the median is far outside chance; it catches a
      sensor next to a switching current (ref §2.1: ±2 µT ripple) or a loose contact.

    Parameters
    ----------
    frames_T : array_like, shape (F, S, 3)
        Raw readings, T, with no magnets near the array (or only ``known_T``'s).
    usable : array_like of bool, shape (F, S)
        Per-frame usability (``MagFrame.usable``).
    known_T : array_like, shape (F, S, 3), optional
        A modelled field in the frames, subtracted before the statistics: the arm-held
        magnet at its reported pose, parked as far as the arm reaches (its field there is
        tens of µT, and its model's error a fraction of a percent of that). The stuck test
        looks at the raw readings.
    min_frames_stuck : int
        Frames needed before a zero-variance sensor is called stuck.
    noisy_ratio : float
        The "noisy" threshold, as a multiple of the median σ.
    min_usable_fraction : float
        The "dead" threshold, as a fraction of the frames.

    Returns
    -------
    BackgroundResult

    Raises
    ------
    ValueError
        On wrong shapes, fewer than 2 frames, bad thresholds, or no healthy sensor at all.
    """
    frames = np.asarray(frames_T, dtype=float)
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"frames_T: expected shape (F, S, 3), got {frames.shape}")
    n_frames, n_sensors, _ = frames.shape
    if n_frames < 2:
        raise ValueError(f"frames_T: expected at least 2 frames, got {n_frames}")
    use = _mask(usable, (n_frames, n_sensors), "usable")
    raw = frames
    if known_T is not None:
        known = np.asarray(known_T, dtype=float)
        if known.shape != frames.shape:
            raise ValueError(f"known_T: expected shape {frames.shape}, got {known.shape}")
        if not np.isfinite(known).all():
            raise ValueError("known_T: expected finite values")
        frames = frames - known
    if min_frames_stuck < 2:
        raise ValueError(f"min_frames_stuck: expected at least 2, got {min_frames_stuck!r}")
    if not (math.isfinite(noisy_ratio) and noisy_ratio > 1.0):
        raise ValueError(f"noisy_ratio: expected a number > 1, got {noisy_ratio!r}")
    if not 0.0 < min_usable_fraction <= 1.0:
        raise ValueError(
            f"min_usable_fraction: expected a fraction in (0, 1], got {min_usable_fraction!r}"
        )
    use = use & np.isfinite(frames).all(axis=2)
    count = use.sum(axis=0)
    values = np.where(use[..., None], frames, 0.0)
    safe = np.maximum(count, 1)[:, None]
    mean = values.sum(axis=0) / safe
    dev = np.where(use[..., None], frames - mean, 0.0)
    var = (dev * dev).sum(axis=0) / np.maximum(count - 1, 1)[:, None]
    std = np.sqrt(var)
    hi = np.where(use[..., None], raw, -np.inf).max(axis=0)
    lo = np.where(use[..., None], raw, np.inf).min(axis=0)

    dead = count < max(2, math.ceil(min_usable_fraction * n_frames))
    stuck = ~dead & (count >= min_frames_stuck) & (hi == lo).all(axis=1)
    candidates = ~dead & ~stuck
    if not candidates.any():
        raise ValueError("capture_background: no sensor gave varying readings; nothing to use")
    median_axis = np.median(std[candidates], axis=0)
    noisy = candidates & (std > noisy_ratio * median_axis).any(axis=1)
    if not (median_axis > 0).all():
        # Noise-free input (synthetic data): no scale to judge "noisy" against.
        noisy = np.zeros(n_sensors, dtype=bool)
    healthy = candidates & ~noisy
    dof = float(((count[healthy] - 1) * 3).sum())
    residual = math.sqrt(float((dev[:, healthy] ** 2).sum()) / dof) if dof > 0 else math.nan
    mean = np.where(dead[:, None], 0.0, mean)
    std = np.where(dead[:, None], 0.0, std)
    return BackgroundResult(
        background_T=mean,
        noise_std_T=std,
        frames_used=count.astype(np.int64),
        dead=dead,
        stuck=stuck,
        noisy=noisy,
        residual_T=residual,
        median_noise_T=float(np.median(median_axis)),
    )


# --------------------------------------------------------------------------- 2. registration
@dataclass(frozen=True)
class ActuatorRegistration:
    """The calibrated geometry of the arm-held actuator (the model in the module docstring).

    Attributes
    ----------
    base_rotation : ndarray, shape (3, 3)
        Robot base → array rotation R_b.
    base_translation_m : ndarray, shape (3,)
        Robot base origin in the array frame t_b, m.
    magnet_offset_m : ndarray, shape (3,)
        Magnet centre in the flange frame o, m (nominally (0, 0, offset)).
    shaft_tilt_rad : ndarray, shape (2,)
        Rotation vector (a, b, 0) that tilts the magnet's spin plane off the flange xy
        plane, rad.
    motor_zero_rad : float
        ψ0: the moment points along the (tilted) flange x axis when the encoder reads −ψ0.
    moment_Am2 : float
        |m|, A·m².
    """

    base_rotation: FloatArray
    base_translation_m: FloatArray
    magnet_offset_m: FloatArray
    shaft_tilt_rad: FloatArray
    motor_zero_rad: float
    moment_Am2: float

    def __post_init__(self) -> None:
        r = _array(self.base_rotation, (3, 3), "base_rotation")
        if not (np.abs(r @ r.T - np.eye(3)).max() < 1e-6 and np.linalg.det(r) > 0):
            raise ValueError("base_rotation: expected a proper rotation matrix")
        for name, shape in (
            ("base_translation_m", (3,)),
            ("magnet_offset_m", (3,)),
            ("shaft_tilt_rad", (2,)),
        ):
            value = _array(getattr(self, name), shape, name)
            if not np.isfinite(value).all():
                raise ValueError(f"{name}: expected finite values")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "base_rotation", r)
        if not math.isfinite(self.motor_zero_rad):
            raise ValueError(f"motor_zero_rad: expected a finite angle, got {self.motor_zero_rad}")
        if not (math.isfinite(self.moment_Am2) and self.moment_Am2 > 0):
            raise ValueError(f"moment_Am2: expected a positive moment, got {self.moment_Am2!r}")

    @property
    def tilt_rotation(self) -> FloatArray:
        """T = exp([a, b, 0]^), shape (3, 3)."""
        a, b = self.shaft_tilt_rad
        return rotation_from_rotvec(np.array([a, b, 0.0]))

    def magnet_pose(
        self,
        flange_positions_base: ArrayLike,
        flange_rotations_base: ArrayLike,
        motor_angles_rad: ArrayLike,
    ) -> tuple[FloatArray, FloatArray]:
        """The actuator dipole for N reported flange poses and encoder angles.

        Parameters
        ----------
        flange_positions_base : array_like, shape (N, 3)
            Flange positions, base frame, m.
        flange_rotations_base : array_like, shape (N, 3, 3)
            Flange rotations, base frame.
        motor_angles_rad : array_like, shape (N,)
            Motor encoder angles ψ, rad.

        Returns
        -------
        centers_m : ndarray, shape (N, 3)
            Magnet centres, array frame, m.
        moments_Am2 : ndarray, shape (N, 3)
            Moments, array frame, A·m².
        """
        p = _array(flange_positions_base, (None, 3), "flange_positions_base")
        n = p.shape[0]
        rot = _array(flange_rotations_base, (n, 3, 3), "flange_rotations_base")
        psi = _array(motor_angles_rad, (n,), "motor_angles_rad")
        rb = self.base_rotation
        centers = (p + rot @ self.magnet_offset_m) @ rb.T + self.base_translation_m
        ang = psi + self.motor_zero_rad
        u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n)])
        moments = self.moment_Am2 * np.einsum("ij,njk,nk->ni", rb, rot, u @ self.tilt_rotation.T)
        return centers, moments

    def as_dict(self) -> dict[str, Any]:
        """JSON-able values (units in the key names)."""
        return {
            "base_rotation": self.base_rotation.tolist(),
            "base_rotvec_rad": rotvec_from_rotation(self.base_rotation).tolist(),
            "base_translation_m": self.base_translation_m.tolist(),
            "magnet_offset_m": self.magnet_offset_m.tolist(),
            "shaft_tilt_rad": self.shaft_tilt_rad.tolist(),
            "motor_zero_rad": self.motor_zero_rad,
            "moment_Am2": self.moment_Am2,
        }

    @classmethod
    def nominal(
        cls,
        base_yaw_rad: float,
        base_translation_m: ArrayLike,
        magnet_offset_m: float,
        moment_Am2: float,
    ) -> ActuatorRegistration:
        """The nominal case of the model: the base turned about z only, the magnet on the
        flange z axis, no tilt, the encoder's zero on flange x."""
        c, s = math.cos(base_yaw_rad), math.sin(base_yaw_rad)
        return cls(
            base_rotation=np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
            base_translation_m=np.array(base_translation_m, dtype=float),
            magnet_offset_m=np.array([0.0, 0.0, magnet_offset_m]),
            shaft_tilt_rad=np.zeros(2),
            motor_zero_rad=0.0,
            moment_Am2=moment_Am2,
        )

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ActuatorRegistration:
        """The registration :meth:`as_dict` wrote (``base_rotvec_rad`` is derived: ignored)."""
        return cls(
            base_rotation=np.asarray(values["base_rotation"], float),
            base_translation_m=np.asarray(values["base_translation_m"], float),
            magnet_offset_m=np.asarray(values["magnet_offset_m"], float),
            shaft_tilt_rad=np.asarray(values["shaft_tilt_rad"], float),
            motor_zero_rad=float(values["motor_zero_rad"]),
            moment_Am2=float(values["moment_Am2"]),
        )


PARAMETER_NAMES: tuple[str, ...] = (
    "base_rot_x",
    "base_rot_y",
    "base_rot_z",
    "base_tx",
    "base_ty",
    "base_tz",
    "offset_x",
    "offset_y",
    "offset_z",
    "tilt_a",
    "tilt_b",
    "motor_zero",
    "moment",
)
"""The fitted parameters in order: a small rotation (rad, array axes) applied on the left of
the nominal base rotation, the base translation (m), the flange-frame magnet offset (m), the
shaft tilt (rad), the motor zero (rad) and |m| (A·m²)."""


class _ActuatorModel:
    """The dipole fields of the actuator over N poses and S sensors, with their Jacobian."""

    def __init__(
        self,
        nominal: ActuatorRegistration,
        positions: FloatArray,
        rotations: FloatArray,
        angles: FloatArray,
        sensors: FloatArray,
        fit_tilt: bool,
    ) -> None:
        self.rb0 = nominal.base_rotation
        self.nominal = nominal
        self.p = positions
        self.rot = rotations
        self.psi = angles
        self.sensors = sensors
        self.fit_tilt = fit_tilt
        self.index = [i for i in range(13) if fit_tilt or i not in (9, 10)]
        self._nominal_vector = np.concatenate(
            [
                np.zeros(3),
                nominal.base_translation_m,
                nominal.magnet_offset_m,
                nominal.shaft_tilt_rad,
                [nominal.motor_zero_rad, nominal.moment_Am2],
            ]
        )

    def x0(self) -> FloatArray:
        return self._nominal_vector[self.index].copy()

    def full(self, x: FloatArray) -> FloatArray:
        """All 13 parameters: the fitted ones from ``x``, the held ones at nominal."""
        out = self._nominal_vector.copy()
        out[self.index] = x
        return out

    def registration(self, x: FloatArray) -> ActuatorRegistration:
        f = self.full(x)
        rb = rotation_from_rotvec(f[0:3]) @ self.rb0
        # Re-orthonormalise against round-off before the dataclass checks it.
        u, _, vt = np.linalg.svd(rb)
        return ActuatorRegistration(
            base_rotation=u @ vt,
            base_translation_m=f[3:6],
            magnet_offset_m=f[6:9],
            shaft_tilt_rad=f[9:11],
            motor_zero_rad=float(f[11]),
            moment_Am2=float(f[12]),
        )

    def fields(self, x: FloatArray) -> FloatArray:
        """The actuator's field at every sensor for every pose, (N, S, 3), T."""
        return self._evaluate(x, jacobian=False)[0]

    def fields_and_jacobian(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The fields (N, S, 3), T, and their Jacobian ∂B/∂x (N, S, 3, P)."""
        field, jac = self._evaluate(x, jacobian=True)
        assert jac is not None
        return field, jac

    def _evaluate(self, x: FloatArray, jacobian: bool) -> tuple[FloatArray, FloatArray | None]:
        f = self.full(x)
        delta, t, o, tilt, psi0, mu = f[0:3], f[3:6], f[6:9], f[9:11], f[11], f[12]
        rb = rotation_from_rotvec(delta) @ self.rb0
        phi = np.array([tilt[0], tilt[1], 0.0])
        tr = rotation_from_rotvec(phi)
        n = self.p.shape[0]
        q = self.p + self.rot @ o  # (N, 3) base frame
        rq = q @ rb.T
        c = rq + t
        ang = self.psi + psi0
        zeros = np.zeros(n)
        tu = np.column_stack([np.cos(ang), np.sin(ang), zeros]) @ tr.T
        w = np.einsum("ij,njk->nik", rb, self.rot)  # array-from-flange (N, 3, 3)
        m = mu * np.einsum("nij,nj->ni", w, tu)
        r = self.sensors[None, :, :] - c[:, None, :]
        field = dipole_field(r, m[:, None, :])
        if not jacobian:
            return field, None
        jl = _left_jacobian(delta)
        dc = np.zeros((n, 3, 13))
        dm = np.zeros((n, 3, 13))
        dc[:, :, 0:3] = -_skew(rq) @ jl
        dc[:, :, 3:6] = np.eye(3)
        dc[:, :, 6:9] = w
        dm[:, :, 0:3] = -_skew(m) @ jl
        dtu = -_skew(tu) @ _left_jacobian(phi)[:, :2]  # (N, 3, 2)
        dm[:, :, 9:11] = mu * (w @ dtu)
        dtu_dpsi = np.column_stack([-np.sin(ang), np.cos(ang), zeros]) @ tr.T
        dm[:, :, 11] = mu * np.einsum("nij,nj->ni", w, dtu_dpsi)
        dm[:, :, 12] = m / mu
        dc, dm = dc[:, :, self.index], dm[:, :, self.index]
        grad = dipole_field_gradient(r, m[:, None, :])  # ∂B/∂(observer) = −∂B/∂c
        mat = dipole_field_matrix(r)
        jac = -np.einsum("nsij,njp->nsip", grad, dc) + np.einsum("nsij,njp->nsip", mat, dm)
        return field, jac


@dataclass(frozen=True)
class RegistrationResult:
    """The outcome of :func:`register_actuator`.

    Attributes
    ----------
    registration : ActuatorRegistration
        The fitted geometry.
    parameter_names : tuple of str
        Names of the fitted parameters (a subset of :data:`PARAMETER_NAMES`), in the order of
        ``standard_errors`` and ``covariance``.
    standard_errors : ndarray, shape (P,)
        One standard error per fitted parameter (rad, m or A·m², as its name says).
    covariance : ndarray, shape (P, P)
        ``(JᵀJ)⁻¹ · s²``.
    residual_T : float
        RMS of the field residuals over the measurements used, T.
    whitened_rms : float
        RMS of the noise-whitened residuals: ≈ 1 when only sensor noise remains.
    variance_factor : float
        s² = χ²/(n − p).
    condition_number : float
        Of the column-scaled whitened Jacobian.
    n_poses : int
        Poses with at least one sensor used.
    n_measurements : int
        Field components fitted.
    excluded_saturated : ndarray of bool, shape (N, S)
        Sensor-poses left out for a reading near full scale.
    converged : bool
        Whether the solver met its tolerance.
    iterations : int
        Function evaluations the solver used.
    """

    registration: ActuatorRegistration
    parameter_names: tuple[str, ...]
    standard_errors: FloatArray
    covariance: FloatArray
    residual_T: float
    whitened_rms: float
    variance_factor: float
    condition_number: float
    n_poses: int
    n_measurements: int
    excluded_saturated: BoolArray
    converged: bool
    iterations: int

    def standard_error(self, name: str) -> float:
        """The standard error of one parameter by name (0 if it was held fixed)."""
        if name not in PARAMETER_NAMES:
            raise ValueError(f"name: expected one of {', '.join(PARAMETER_NAMES)}, got {name!r}")
        if name not in self.parameter_names:
            return 0.0
        return float(self.standard_errors[self.parameter_names.index(name)])

    def _se(self, *names: str) -> FloatArray:
        return np.array([self.standard_error(n) for n in names])

    @property
    def base_rotation_se_rad(self) -> FloatArray:
        """Standard error of the base rotation about the array axes, shape (3,), rad."""
        return self._se("base_rot_x", "base_rot_y", "base_rot_z")

    @property
    def base_translation_se_m(self) -> FloatArray:
        """Shape (3,), m."""
        return self._se("base_tx", "base_ty", "base_tz")

    @property
    def magnet_offset_se_m(self) -> FloatArray:
        """Shape (3,), m."""
        return self._se("offset_x", "offset_y", "offset_z")

    @property
    def shaft_tilt_se_rad(self) -> FloatArray:
        """Shape (2,), rad (zeros when the tilt was held)."""
        return self._se("tilt_a", "tilt_b")

    @property
    def motor_zero_se_rad(self) -> float:
        return self.standard_error("motor_zero")

    @property
    def moment_se_Am2(self) -> float:
        return self.standard_error("moment")

    def summary(self) -> str:
        """A short human-readable report (mm, degrees, µT)."""
        reg = self.registration
        deg = math.degrees
        rv = rotvec_from_rotation(reg.base_rotation)
        return "\n".join(
            [
                f"registration: {self.n_poses} poses, {self.n_measurements} field components, "
                f"residual {self.residual_T / _UT:.3f} µT RMS (whitened {self.whitened_rms:.2f}),"
                f" condition {self.condition_number:.3g}"
                + ("" if self.converged else ", NOT CONVERGED"),
                "  base rotation vector "
                + _fmt(np.degrees(rv), np.degrees(self.base_rotation_se_rad), "deg", 3),
                "  base translation "
                + _fmt(reg.base_translation_m * 1e3, self.base_translation_se_m * 1e3, "mm", 3),
                "  magnet offset (flange) "
                + _fmt(reg.magnet_offset_m * 1e3, self.magnet_offset_se_m * 1e3, "mm", 3),
                "  shaft tilt "
                + _fmt(np.degrees(reg.shaft_tilt_rad), np.degrees(self.shaft_tilt_se_rad), "deg", 3)
                + f"; motor zero {deg(reg.motor_zero_rad):.3f} ± "
                f"{deg(self.motor_zero_se_rad):.3f} deg",
                f"  actuator moment {reg.moment_Am2:.3f} ± {self.moment_se_Am2:.3f} A·m²; "
                f"{int(self.excluded_saturated.sum())} saturated sensor-poses excluded",
            ]
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-able figures (units in the key names)."""
        return {
            "registration": self.registration.as_dict(),
            "standard_errors": dict(
                zip(self.parameter_names, self.standard_errors.tolist(), strict=True)
            ),
            "residual_uT": self.residual_T / _UT,
            "whitened_rms": self.whitened_rms,
            "variance_factor": self.variance_factor,
            "condition_number": self.condition_number,
            "n_poses": self.n_poses,
            "n_measurements": self.n_measurements,
            "excluded_saturated": int(self.excluded_saturated.sum()),
            "converged": self.converged,
            "iterations": self.iterations,
        }


def _fmt(values: FloatArray, errors: FloatArray, unit: str, digits: int) -> str:
    parts = [f"{v:.{digits}f}±{e:.{digits}f}" for v, e in zip(values, errors, strict=True)]
    return f"({', '.join(parts)}) {unit}"


@dataclass(frozen=True)
class _RegistrationData:
    """Validated registration inputs, averaged per pose and sensor."""

    positions: FloatArray  # (N, 3)
    rotations: FloatArray  # (N, 3, 3)
    angles: FloatArray  # (N,)
    sensors: FloatArray  # (S, 3)
    fields: FloatArray  # (N, S, 3) background-subtracted means
    weight: FloatArray  # (N, S, 3) √count/σ, 0 where unused
    used: BoolArray  # (N, S)
    saturated: BoolArray  # (N, S)

    @classmethod
    def prepare(
        cls,
        flange_positions_base: ArrayLike,
        flange_rotations_base: ArrayLike,
        motor_angles_rad: ArrayLike,
        frames_T: ArrayLike,
        usable: ArrayLike,
        sensor_positions_m: ArrayLike,
        noise_std_T: ArrayLike | float,
        background_T: ArrayLike | None,
        sensor_ok: ArrayLike | None,
        full_scale_T: float,
        saturation_fraction: float,
    ) -> _RegistrationData:
        p = _array(flange_positions_base, (None, 3), "flange_positions_base")
        n_poses = p.shape[0]
        rot = _array(flange_rotations_base, (n_poses, 3, 3), "flange_rotations_base")
        psi = _array(motor_angles_rad, (n_poses,), "motor_angles_rad")
        frames = np.asarray(frames_T, dtype=float)
        if frames.ndim != 4 or frames.shape[0] != n_poses or frames.shape[3] != 3:
            raise ValueError(f"frames_T: expected shape ({n_poses}, F, S, 3), got {frames.shape}")
        _, n_frames, n_sensors, _ = frames.shape
        sensors = _array(sensor_positions_m, (n_sensors, 3), "sensor_positions_m")
        use = _mask(usable, (n_poses, n_frames, n_sensors), "usable")
        sigma = _noise(noise_std_T, n_sensors)
        ok = None if sensor_ok is None else _mask(sensor_ok, (n_sensors,), "sensor_ok")
        bg = None if background_T is None else _array(background_T, (n_sensors, 3), "background_T")
        for name, arr in (
            ("flange_positions_base", p),
            ("flange_rotations_base", rot),
            ("motor_angles_rad", psi),
        ):
            if not np.isfinite(arr).all():
                raise ValueError(f"{name}: expected finite values")
        mean, count, saturated = _average_frames(
            frames, use, bg, ok, full_scale_T, saturation_fraction
        )
        used = count > 0
        bad_sigma = used & ~(sigma > 0).all(axis=1)
        if bad_sigma.any():
            idx = sorted(set(np.nonzero(bad_sigma)[1].tolist()))
            raise ValueError(f"noise_std_T: not positive for used sensors {idx}")
        with np.errstate(divide="ignore", invalid="ignore"):
            weight = np.where(used[..., None], np.sqrt(count)[..., None] / sigma, 0.0)
        return cls(p, rot, psi, sensors, mean, weight, used, saturated)


def register_actuator(
    flange_positions_base: ArrayLike,
    flange_rotations_base: ArrayLike,
    motor_angles_rad: ArrayLike,
    frames_T: ArrayLike,
    usable: ArrayLike,
    sensor_positions_m: ArrayLike,
    noise_std_T: ArrayLike | float,
    nominal: ActuatorRegistration,
    *,
    background_T: ArrayLike | None = None,
    sensor_ok: ArrayLike | None = None,
    fit_tilt: bool = True,
    full_scale_T: float = FULL_SCALE_T,
    saturation_fraction: float = SATURATION_FRACTION,
) -> RegistrationResult:
    """Fit the base → array transform, the magnet offset, tilt, motor zero and |m|.

    The arm holds each of N poses, the motor holds its angle, the capsule is absent; the
    array records F frames at each. The fit minimises the noise-whitened field residuals by
    Levenberg–Marquardt (MINPACK) with the analytic Jacobian, started from ``nominal`` (the
    installer's tape-measure values: it converges from a few cm and degrees away).

    Parameters
    ----------
    flange_positions_base : array_like, shape (N, 3)
        Flange positions the arm reported, base frame, m.
    flange_rotations_base : array_like, shape (N, 3, 3)
        Flange rotations the arm reported, base frame.
    motor_angles_rad : array_like, shape (N,)
        Motor encoder angles, rad.
    frames_T : array_like, shape (N, F, S, 3)
        Readings at each pose, T: raw if ``background_T`` is given, else background-subtracted.
    usable : array_like of bool, shape (N, F, S)
        Per-frame usability (``MagFrame.usable``).
    sensor_positions_m : array_like, shape (S, 3)
        Sensor positions, array frame, m.
    noise_std_T : float or array_like, shape (S, 3)
        Per-frame noise σ of each sensor axis (``BackgroundResult.noise_std_T``), T.
    nominal : ActuatorRegistration
        The starting point.
    background_T : array_like, shape (S, 3), optional
        Subtracted from the frames (after the saturation check, which is on raw readings).
    sensor_ok : array_like of bool, shape (S,), optional
        Sensors to use (``BackgroundResult.healthy``); all by default.
    fit_tilt : bool
        Fit the shaft tilt (default); False holds it at the nominal value (the brief's
        11-parameter model).
    full_scale_T, saturation_fraction : float
        A sensor-pose with a reading above ``saturation_fraction × full_scale_T`` (|·|₁) is
        excluded.

    Returns
    -------
    RegistrationResult

    Raises
    ------
    ValueError
        On inconsistent shapes, non-positive noise on a used sensor, too few measurements, or
        an ill-posed fit (a singular Jacobian).
    """
    data = _RegistrationData.prepare(
        flange_positions_base,
        flange_rotations_base,
        motor_angles_rad,
        frames_T,
        usable,
        sensor_positions_m,
        noise_std_T,
        background_T,
        sensor_ok,
        full_scale_T,
        saturation_fraction,
    )
    p, rot, psi, sensors = data.positions, data.rotations, data.angles, data.sensors
    mean, weight, used, saturated = data.fields, data.weight, data.used, data.saturated
    model = _ActuatorModel(nominal, p, rot, psi, sensors, fit_tilt)
    n_meas = int(used.sum()) * 3

    def residuals(x: FloatArray) -> FloatArray:
        return np.asarray((weight * (model.fields(x) - mean)).ravel())

    def jacobian(x: FloatArray) -> FloatArray:
        jac = model.fields_and_jacobian(x)[1]
        return np.asarray((weight[..., None] * jac).reshape(-1, jac.shape[-1]))

    if n_meas <= len(model.index):
        raise ValueError(
            f"only {n_meas} field components for {len(model.index)} unknowns: measure more "
            "poses or sensors"
        )
    x0 = model.x0()
    solution = least_squares(
        residuals, x0, jac=jacobian, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12
    )
    x = solution.x
    field, jac = model.fields_and_jacobian(x)
    J = (weight[..., None] * jac).reshape(-1, jac.shape[-1])
    e = (field - mean)[used]
    chi2 = float(np.sum(solution.fun**2))
    covariance, s2, condition = _covariance(J, chi2, n_meas)
    if not math.isfinite(condition):
        raise ValueError("register_actuator: the poses do not determine every parameter")
    return RegistrationResult(
        registration=model.registration(x),
        parameter_names=tuple(PARAMETER_NAMES[i] for i in model.index),
        standard_errors=np.sqrt(np.diag(covariance)),
        covariance=covariance,
        residual_T=float(np.sqrt(np.mean(e * e))),
        whitened_rms=math.sqrt(chi2 / n_meas),
        variance_factor=s2,
        condition_number=condition,
        n_poses=int(used.any(axis=1).sum()),
        n_measurements=n_meas,
        excluded_saturated=saturated,
        converged=bool(solution.success),
        iterations=int(solution.nfev),
    )


def registration_residual(
    registration: ActuatorRegistration,
    flange_positions_base: ArrayLike,
    flange_rotations_base: ArrayLike,
    motor_angles_rad: ArrayLike,
    frames_T: ArrayLike,
    usable: ArrayLike,
    sensor_positions_m: ArrayLike,
    noise_std_T: ArrayLike | float,
    *,
    background_T: ArrayLike | None = None,
    sensor_ok: ArrayLike | None = None,
    full_scale_T: float = FULL_SCALE_T,
    saturation_fraction: float = SATURATION_FRACTION,
) -> tuple[float, float]:
    """The residual a given registration leaves on registration data.

    Same inputs and the same averaging and exclusions as :func:`register_actuator`, so the
    figures compare directly with its ``residual_T`` and ``whitened_rms``: for judging a
    registration on data it was not fitted to, or, in simulation, the true geometry (the
    floor no fit of this model can beat on the same data).

    Returns
    -------
    residual_T : float
        RMS field residual, T.
    whitened_rms : float
        RMS of the noise-whitened residuals.
    """
    data = _RegistrationData.prepare(
        flange_positions_base,
        flange_rotations_base,
        motor_angles_rad,
        frames_T,
        usable,
        sensor_positions_m,
        noise_std_T,
        background_T,
        sensor_ok,
        full_scale_T,
        saturation_fraction,
    )
    if not data.used.any():
        raise ValueError("registration_residual: no usable sensor at any pose")
    centers, moments = registration.magnet_pose(data.positions, data.rotations, data.angles)
    predicted = dipole_field(data.sensors[None] - centers[:, None], moments[:, None])
    e = predicted - data.fields
    whitened = (data.weight * e)[data.used]
    e = e[data.used]
    return float(np.sqrt(np.mean(e * e))), float(np.sqrt(np.mean(whitened * whitened)))


@dataclass(frozen=True)
class CalibrationPoses:
    """Poses for :func:`register_actuator`, in the order to visit them.

    Attributes
    ----------
    flange_positions_base : ndarray, shape (N, 3)
        Flange targets, base frame (nominal geometry), m.
    flange_rotations_base : ndarray, shape (N, 3, 3)
        Flange orientation targets, base frame.
    motor_angles_rad : ndarray, shape (N,)
        Motor angle to hold at each pose, rad.
    magnet_centers_m : ndarray, shape (N, 3)
        Where the nominal geometry puts the magnet centre, array frame, m.
    shaft_directions : ndarray, shape (N, 3)
        Nominal shaft (flange z) direction, array frame.
    """

    flange_positions_base: FloatArray
    flange_rotations_base: FloatArray
    motor_angles_rad: FloatArray
    magnet_centers_m: FloatArray
    shaft_directions: FloatArray

    def __len__(self) -> int:
        return int(self.motor_angles_rad.shape[0])


_GOLDEN_ANGLE_RAD = math.pi * (3.0 - math.sqrt(5.0))


def propose_calibration_poses(
    nominal: ActuatorRegistration,
    *,
    x_m: Sequence[float] = (-0.12, 0.0, 0.12),
    y_m: Sequence[float] = (-0.09, 0.0, 0.09),
    heights_m: Sequence[float] = (0.18, 0.24, 0.30),
    tilt_rad: float = math.radians(30.0),
    reach_m: float = 0.85,
    min_reach_m: float = 0.15,
    reach_margin_m: float = 0.05,
) -> CalibrationPoses:
    """A grid of calibration poses above the array, with varied orientations and motor angles.

    Why these poses
    ---------------
    - **Heights 18–30 cm** (magnet centre above the sensor plane): nearer than ~14 cm the
      nearest sensors saturate (ref §1.3); at 18 cm the strongest reading is 2.3 mT, under
      half the full scale, so no sensor-pose is lost. Above 30 cm the field falls (as 1/r³)
      toward the noise and the fit's leverage on position goes with it (as 1/r⁴).
    - **A 3 × 3 grid over the middle of the array** (±12 cm in x, ±9 cm in y): each pose is
      seen from many directions by the 8 × 10 sensors, and moving the magnet across the
      array separates the base rotation (which swings far poses more) from its translation.
    - **Five shaft directions** (straight down, and tilted ``tilt_rad`` toward ±x and ±y),
      cycled over the grid: the flange-frame unknowns (offset, tilt, motor zero) only become
      distinguishable from the base-frame ones when the flange turns between poses.
    - **Motor angles on the golden angle** (137.5° apart): every pose points the moment a new
      way, evenly spread over the turn without aliasing against the five-direction cycle.
    - **Serpentine order** through each height layer keeps the arm's moves short.
    - Only poses whose flange lies inside the arm's reachable shell, with ``reach_margin_m`` to
      spare, are kept.

    The poses assume the patient (and the capsule) are away: 18 cm is inside where a patient
    lies.

    Parameters
    ----------
    nominal : ActuatorRegistration
        The geometry used to place the magnet (the installer's values suffice: poses need not
        be exact).
    x_m, y_m : sequence of float
        Grid of magnet centres over the array, array frame, m.
    heights_m : sequence of float
        Magnet-centre heights above the sensor plane, m.
    tilt_rad : float
        Tilt of the shaft from vertical in the tilted poses, rad.
    reach_m, min_reach_m : float
        The arm's reachable shell around the base origin (UR5: 0.85 m [S]; 0.15 m keep-out
        [A], as ``ArmParams``), m.
    reach_margin_m : float
        Distance to keep from either bound, m.

    Returns
    -------
    CalibrationPoses

    Raises
    ------
    ValueError
        On bad arguments, or if fewer than 8 poses are reachable (13 unknowns need several
        well-spread poses).
    """
    if not (math.isfinite(tilt_rad) and 0.0 <= tilt_rad < math.pi / 2):
        raise ValueError(f"tilt_rad: expected an angle in [0, π/2), got {tilt_rad!r}")
    if not 0.0 <= min_reach_m < reach_m:
        raise ValueError(
            f"reach: expected 0 <= min_reach_m < reach_m, got {min_reach_m}, {reach_m}"
        )
    heights = [float(h) for h in heights_m]
    if not heights or min(heights) <= 0.0:
        raise ValueError(f"heights_m: expected positive heights, got {list(heights_m)!r}")
    xs, ys = [float(v) for v in x_m], [float(v) for v in y_m]
    if not xs or not ys:
        raise ValueError("x_m, y_m: expected at least one coordinate each")

    s, c = math.sin(tilt_rad), math.cos(tilt_rad)
    directions = np.array([[0, 0, -1.0], [s, 0, -c], [0, s, -c], [-s, 0, -c], [0, -s, -c]])
    centers: list[list[float]] = []
    for height in heights:
        for j, y in enumerate(ys):
            row = xs if j % 2 == 0 else xs[::-1]
            centers.extend([x, y, height] for x in row)
    rb0 = nominal.base_rotation
    ref_x = rb0.T @ np.array([1.0, 0.0, 0.0])  # keep the flange x axis near array x
    positions: list[FloatArray] = []
    rotations: list[FloatArray] = []
    angles: list[float] = []
    kept_centers: list[FloatArray] = []
    kept_dirs: list[FloatArray] = []
    for k, center in enumerate(np.array(centers, dtype=float)):
        d = directions[k % len(directions)]
        z = rb0.T @ d
        x_axis = ref_x - (ref_x @ z) * z
        x_axis /= np.linalg.norm(x_axis)
        rot = np.column_stack([x_axis, np.cross(z, x_axis), z])
        flange = rb0.T @ (center - nominal.base_translation_m) - rot @ nominal.magnet_offset_m
        dist = float(np.linalg.norm(flange))
        if not min_reach_m + reach_margin_m <= dist <= reach_m - reach_margin_m:
            continue
        positions.append(flange)
        rotations.append(rot)
        angles.append(math.remainder(len(angles) * _GOLDEN_ANGLE_RAD, 2.0 * math.pi))
        kept_centers.append(center)
        kept_dirs.append(d)
    if len(positions) < 8:
        raise ValueError(
            f"propose_calibration_poses: only {len(positions)} poses are within the arm's reach; "
            "move the grid closer to the base"
        )
    return CalibrationPoses(
        flange_positions_base=np.array(positions),
        flange_rotations_base=np.array(rotations),
        motor_angles_rad=np.array(angles),
        magnet_centers_m=np.array(kept_centers),
        shaft_directions=np.array(kept_dirs),
    )


# --------------------------------------------------------------------------- 3. moments
@dataclass(frozen=True)
class DipoleFitResult:
    """A static magnet fitted as a free dipole (:func:`fit_capsule_moment`).

    Attributes
    ----------
    position_m : ndarray, shape (3,)
        Dipole position, array frame, m (the given one if it was known).
    moment_Am2 : ndarray, shape (3,)
        Moment vector, A·m².
    magnitude_Am2 : float
        |m|, A·m².
    magnitude_se_Am2 : float
        Its standard error, A·m².
    position_se_m : ndarray, shape (3,)
        Standard errors of the position (zeros if it was known), m.
    moment_se_Am2 : ndarray, shape (3,)
        Standard errors of the moment components, A·m².
    residual_T : float
        RMS field residual over the components used, T.
    whitened_rms : float
        RMS of the noise-whitened residuals.
    condition_number : float
        Of the column-scaled whitened Jacobian.
    n_measurements : int
        Field components fitted.
    position_fitted : bool
        False when the position was given.
    converged : bool
    """

    position_m: FloatArray
    moment_Am2: FloatArray
    magnitude_Am2: float
    magnitude_se_Am2: float
    position_se_m: FloatArray
    moment_se_Am2: FloatArray
    residual_T: float
    whitened_rms: float
    condition_number: float
    n_measurements: int
    position_fitted: bool
    converged: bool

    def summary(self) -> str:
        """A short human-readable report (mm, A·m², µT)."""
        where = (
            "position "
            + _fmt(self.position_m * 1e3, self.position_se_m * 1e3, "mm", 3)
            + ("" if self.position_fitted else " (given)")
        )
        return (
            f"moment: |m| = {self.magnitude_Am2:.4f} ± {self.magnitude_se_Am2:.4f} A·m² from "
            f"{self.n_measurements} field components, residual {self.residual_T / _UT:.3f} µT "
            f"RMS (whitened {self.whitened_rms:.2f}), condition {self.condition_number:.3g}"
            + ("" if self.converged else ", NOT CONVERGED")
            + f"\n  {where}\n  moment "
            + _fmt(self.moment_Am2, self.moment_se_Am2, "A·m²", 4)
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-able figures (units in the key names)."""
        return {
            "position_m": self.position_m.tolist(),
            "position_se_m": self.position_se_m.tolist(),
            "moment_Am2": self.moment_Am2.tolist(),
            "moment_se_Am2": self.moment_se_Am2.tolist(),
            "magnitude_Am2": self.magnitude_Am2,
            "magnitude_se_Am2": self.magnitude_se_Am2,
            "residual_uT": self.residual_T / _UT,
            "whitened_rms": self.whitened_rms,
            "condition_number": self.condition_number,
            "n_measurements": self.n_measurements,
            "position_fitted": self.position_fitted,
            "converged": self.converged,
        }


def _best_linear_moment(
    candidates: FloatArray, sensors: FloatArray, fields: FloatArray, weight: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """For each candidate position (K, 3), the weighted least-squares moment and its χ²."""
    mat = dipole_field_matrix(sensors[None] - candidates[:, None])  # (K, S, 3, 3)
    a = (weight[None, :, :, None] * mat).reshape(len(candidates), -1, 3)
    b = (weight * fields).ravel()
    ata = np.einsum("kni,knj->kij", a, a)
    atb = np.einsum("kni,n->ki", a, b)
    moments = np.linalg.solve(ata, atb[..., None])[..., 0]
    chi2 = float(b @ b) - np.einsum("ki,ki->k", atb, moments)
    return moments, chi2


def fit_capsule_moment(
    frames_T: ArrayLike,
    usable: ArrayLike,
    sensor_positions_m: ArrayLike,
    noise_std_T: ArrayLike | float,
    *,
    background_T: ArrayLike | None = None,
    position_m: ArrayLike | None = None,
    initial_position_m: ArrayLike | None = None,
    sensor_ok: ArrayLike | None = None,
    full_scale_T: float = FULL_SCALE_T,
    saturation_fraction: float = SATURATION_FRACTION,
) -> DipoleFitResult:
    """A magnet's moment magnitude from frames taken with it at rest and nothing else near.

    A free dipole (position 3 + moment vector 3) is fitted by Levenberg–Marquardt with the
    analytic Jacobian to the frames averaged per sensor, whitened by the noise. With the
    position given only the moment is fitted (a linear problem). With neither a position nor
    a start, the start is the best of a coarse grid of positions above the array (±9 cm around
    the field-weighted centroid of the sensors, 2–30 cm up; the moment at each is the linear
    least-squares one), since the magnet lies on the patient's side (z > 0).

    Parameters
    ----------
    frames_T : array_like, shape (F, S, 3)
        Readings, T: raw if ``background_T`` is given, else background-subtracted (and with
        any other magnet's field removed).
    usable : array_like of bool, shape (F, S)
    sensor_positions_m : array_like, shape (S, 3)
    noise_std_T : float or array_like, shape (S, 3)
        Per-frame noise σ, T.
    background_T : array_like, shape (S, 3), optional
    position_m : array_like, shape (3,), optional
        The magnet's known position, m.
    initial_position_m : array_like, shape (3,), optional
        A start for the position fit, m.
    sensor_ok : array_like of bool, shape (S,), optional
    full_scale_T, saturation_fraction : float
        As for :func:`register_actuator`.

    Returns
    -------
    DipoleFitResult

    Raises
    ------
    ValueError
        On inconsistent shapes, too few usable sensors, or non-positive noise.
    """
    frames = np.asarray(frames_T, dtype=float)
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"frames_T: expected shape (F, S, 3), got {frames.shape}")
    n_frames, n_sensors, _ = frames.shape
    use = _mask(usable, (n_frames, n_sensors), "usable")
    sensors = _array(sensor_positions_m, (n_sensors, 3), "sensor_positions_m")
    sigma = _noise(noise_std_T, n_sensors)
    ok = None if sensor_ok is None else _mask(sensor_ok, (n_sensors,), "sensor_ok")
    bg = None if background_T is None else _array(background_T, (n_sensors, 3), "background_T")
    mean, count, _ = _average_frames(frames, use, bg, ok, full_scale_T, saturation_fraction)
    used = count > 0
    n_used = int(used.sum())
    if n_used < 3:
        raise ValueError(f"fit_capsule_moment: only {n_used} usable sensors (need at least 3)")
    if not (sigma[used] > 0).all():
        raise ValueError("noise_std_T: not positive for every used sensor")
    sensors_u, fields = sensors[used], mean[used]
    weight = np.sqrt(count[used])[:, None] / sigma[used]
    n_meas = 3 * n_used

    if position_m is not None:
        known = _array(position_m, (3,), "position_m")
        moments, chi2s = _best_linear_moment(known[None], sensors_u, fields, weight)
        x = np.concatenate([known, moments[0]])
        mat = dipole_field_matrix(sensors_u - known)
        J = (weight[:, :, None] * mat).reshape(-1, 3)
        covariance, _, condition = _covariance(J, float(chi2s[0]), n_meas)
        cov_m = covariance
        position_se = np.zeros(3)
        converged = True
        chi2 = float(chi2s[0])
    else:
        if initial_position_m is not None:
            start = _array(initial_position_m, (3,), "initial_position_m")
        else:
            strength = np.sum(fields**2, axis=1)
            centroid = (strength @ sensors_u) / strength.sum()
            offsets = np.arange(-0.09, 0.0901, 0.03)
            heights = np.arange(0.02, 0.301, 0.02)
            gx, gy, gz = np.meshgrid(
                centroid[0] + offsets, centroid[1] + offsets, heights, indexing="ij"
            )
            grid = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
            _, chi2s = _best_linear_moment(grid, sensors_u, fields, weight)
            start = grid[int(np.argmin(chi2s))]
        m_start, _ = _best_linear_moment(start[None], sensors_u, fields, weight)

        def residuals(v: FloatArray) -> FloatArray:
            b = dipole_field(sensors_u - v[:3], v[3:])
            return np.asarray((weight * (b - fields)).ravel())

        def jacobian(v: FloatArray) -> FloatArray:
            r = sensors_u - v[:3]
            jp = -dipole_field_gradient(r, v[3:])
            jm = dipole_field_matrix(r)
            jac = np.concatenate([jp, jm], axis=2) * weight[:, :, None]
            return np.asarray(jac.reshape(-1, 6))

        solution = least_squares(
            residuals,
            np.concatenate([start, m_start[0]]),
            jac=jacobian,
            method="lm",
            x_scale="jac",
            xtol=1e-12,
            ftol=1e-12,
        )
        x = solution.x
        chi2 = float(np.sum(solution.fun**2))
        covariance, _, condition = _covariance(jacobian(x), chi2, n_meas)
        cov_m = covariance[3:, 3:]
        position_se = np.sqrt(np.diag(covariance[:3, :3]))
        converged = bool(solution.success)
    moment = x[3:]
    magnitude = float(np.linalg.norm(moment))
    direction = moment / magnitude
    e = dipole_field(sensors_u - x[:3], moment) - fields
    return DipoleFitResult(
        position_m=x[:3].copy(),
        moment_Am2=moment.copy(),
        magnitude_Am2=magnitude,
        magnitude_se_Am2=math.sqrt(float(direction @ cov_m @ direction)),
        position_se_m=position_se,
        moment_se_Am2=np.sqrt(np.diag(cov_m)),
        residual_T=float(np.sqrt(np.mean(e * e))),
        whitened_rms=math.sqrt(chi2 / n_meas),
        condition_number=condition,
        n_measurements=n_meas,
        position_fitted=position_m is None,
        converged=converged,
    )
