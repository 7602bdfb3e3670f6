"""The adaptive sub-array: the sensors that best observe the capsule where it is about to be.

The capsule's field falls as 1/r³, so the sensors within a pitch or two of it carry nearly
all of its information, while the far ones mostly see the actuator (10–100× stronger at the
array, ref §1.3) and that field's model error. Fitting only the near ones makes the solve
3× cheaper and loses little (ref §2.2: the 5 × 5 sub-array is 10–20 % less precise than
the full 80 in the noise-only case).

The rule, applied to the *predicted* fields (the previous estimate of the capsule, the
reported actuator pose with the current correction, and the background capture):

1. **Window**: the ``size`` sensors (25: 5 × 5 on the 60 mm grid) nearest to the predicted
   capsule position in the horizontal (x, y) plane. On a grid this is the 5 × 5 block under
   the capsule (shifted inwards at the array's edge); it needs no grid, so any layout works.
2. **Unusable** sensors leave the window: dead, flagged, overflowed (``usable`` False).
3. **Near saturation**: a sensor whose predicted reading |Bx| + |By| + |Bz| (the quantity
   the AK8963's overflow flag tests) exceeds ``saturation_fraction`` (80 %) of full scale
   leaves, and so does one whose *measured* reading does: close to full scale a sensor's
   error grows and a small pose error of the actuator would push it over.
4. **Actuator-dominated**: a sensor where the predicted actuator field exceeds the
   predicted capsule field by more than ``dominance_ratio`` (30) leaves. Its capsule signal
   is then below 1/30 of the actuator field, i.e. below the 0.7 % calibration residual
   (:attr:`ArrayModel.sensor_scale_sigma_rel`) with which that field itself is read, a
   quarter of a standard deviation: it adds almost nothing on the capsule but ties the fit
   to the actuator model.
5. **Floor**: if fewer than ``min_count`` (12) remain, the nearest (horizontally) usable,
   unsaturated sensors outside the window are added, non-dominated ones first, until the
   floor is reached or none are left. With fewer than ``min_count`` usable sensors overall
   the caller gets what there is (the tracker then reports DEGRADED or NO_DATA).

The actuator correction is still estimated on the sub-array; its prior keeps it well-posed.

Measured on the simulated station (pvc-straight, RRMA, 3 seeds × 15 s; its sensors carry
gain, misalignment and placement residuals the localizer does not know): with the online
sensor calibration (:class:`~.tracker.SensorCalibration`) the sub-array is the more accurate,
0.68 mm against 0.86 mm RMS for all 80 — the far sensors add more actuator-model error than
capsule signal; without it, all 80 average the calibration errors down better (1.66 mm
against 1.97 mm). The solve itself costs about the same (0.41 ms against 0.45 ms median:
the per-call overhead dominates at these sizes).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.localization.model import as_per_sensor
from algorithms.localization.types import ArrayModel
from algorithms.magnetics import dipole_field

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


def select_subarray(
    model: ArrayModel,
    usable: ArrayLike,
    capsule_position_m: ArrayLike,
    capsule_moment_dir: ArrayLike,
    actuator_center_m: ArrayLike,
    actuator_moment_Am2: ArrayLike,
    *,
    size: int = 25,
    min_count: int = 12,
    saturation_fraction: float = 0.8,
    dominance_ratio: float = 30.0,
    measured_T: ArrayLike | None = None,
    capsule_moment_Am2: float | None = None,
) -> IntArray:
    """The sensors to fit, by the rule of the module docstring.

    Parameters
    ----------
    model : ArrayModel
        Sensor positions, background, full scale, |m_c|.
    usable : array_like of bool, shape (S,)
        Sensors that returned a valid reading.
    capsule_position_m : array_like, shape (3,)
        Predicted capsule centre, m.
    capsule_moment_dir : array_like, shape (3,)
        Predicted unit moment direction.
    actuator_center_m, actuator_moment_Am2 : array_like, shape (S, 3) or (3,)
        Actuator pose at each sensor's sample instant (with the fit's correction applied).
    size, min_count : int
        Window size and floor.
    saturation_fraction : float
        Fraction of full scale above which a sensor is left out.
    dominance_ratio : float
        Largest |B_actuator| / |B_capsule| kept in the window.
    measured_T : array_like, shape (S, 3), optional
        The frame's raw readings, for the measured saturation test.
    capsule_moment_Am2 : float, optional
        |m_c| to predict with (default ``model.capsule_moment_Am2``).

    Returns
    -------
    ndarray of int
        Sensor indices, ascending.

    Raises
    ------
    ValueError
        On wrong shapes or settings.
    """
    S = model.n_sensors
    mask = np.asarray(usable)
    if mask.shape != (S,) or mask.dtype != np.bool_:
        raise ValueError(f"usable: expected a boolean array of shape ({S},), got {mask.shape}")
    if size < 1 or min_count < 1:
        raise ValueError(f"size, min_count: expected positive counts, got {size}, {min_count}")
    p = np.asarray(capsule_position_m, dtype=float)
    d = np.asarray(capsule_moment_dir, dtype=float)
    if p.shape != (3,) or d.shape != (3,) or not (np.isfinite(p).all() and np.isfinite(d).all()):
        raise ValueError("capsule_position_m, capsule_moment_dir: expected finite (3,) vectors")
    centers = as_per_sensor(np.asarray(actuator_center_m, dtype=float), S, "actuator_center_m")
    moments = as_per_sensor(np.asarray(actuator_moment_Am2, dtype=float), S, "actuator_moment_Am2")
    M = model.capsule_moment_Am2 if capsule_moment_Am2 is None else float(capsule_moment_Am2)
    measured: FloatArray | None = None
    if measured_T is not None:
        measured = np.asarray(measured_T, dtype=float)
        if measured.shape != (S, 3):
            raise ValueError(f"measured_T: expected shape ({S}, 3), got {measured.shape}")
    return select_checked(
        model, mask, p, d, centers, moments, size, min_count, saturation_fraction,
        dominance_ratio, measured, M,
    )  # fmt: skip


def select_checked(
    model: ArrayModel,
    usable: NDArray[np.bool_],
    p: FloatArray,
    d: FloatArray,
    centers: FloatArray,
    moments: FloatArray,
    size: int,
    min_count: int,
    saturation_fraction: float,
    dominance_ratio: float,
    measured: FloatArray | None,
    capsule_moment_Am2: float,
) -> IntArray:
    """:func:`select_subarray` on inputs its caller has already checked (the tracker's hot
    path): ``usable`` a bool (S,) array, ``p`` and ``d`` finite (3,) float arrays,
    ``centers`` and ``moments`` finite (S, 3) float arrays, ``measured`` (S, 3) or None."""
    S = model.n_sensors
    positions = model.sensor_positions_m
    # Both magnets in one pass of the kernel (rows [0, S) the capsule, [S, 2S) the actuator):
    # the same values as two calls, for half the per-call overhead.
    r = np.empty((2 * S, 3))
    np.subtract(positions, p, out=r[:S])
    np.subtract(positions, centers, out=r[S:])
    m = np.empty((2 * S, 3))
    m[:S] = capsule_moment_Am2 * d / np.linalg.norm(d)
    m[S:] = moments
    fields = dipole_field(r, m)
    capsule = fields[:S]
    actuator = fields[S:]
    limit = saturation_fraction * model.full_scale_T
    saturated = np.abs(model.background_T + capsule + actuator).sum(axis=1) > limit
    if measured is not None:
        with np.errstate(invalid="ignore"):
            saturated |= ~(np.abs(measured).sum(axis=1) <= limit)
    dominated = np.linalg.norm(actuator, axis=1) > dominance_ratio * np.linalg.norm(capsule, axis=1)
    candidates = usable & ~saturated

    order = np.argsort(np.hypot(positions[:, 0] - p[0], positions[:, 1] - p[1]), kind="stable")
    window = order[:size]
    chosen = window[candidates[window] & ~dominated[window]]
    if chosen.size < min_count:
        rest = order[size:]
        extra = np.concatenate(
            [
                rest[candidates[rest] & ~dominated[rest]],
                window[candidates[window] & dominated[window]],
                rest[candidates[rest] & dominated[rest]],
            ]
        )
        chosen = np.concatenate([chosen, extra[: min_count - chosen.size]])
    return np.sort(chosen).astype(np.intp)
