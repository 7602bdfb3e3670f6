"""The measurement model of the joint capsule + actuator fit, with its analytic Jacobian.

Sensor i at s_i reads, after the background capture is subtracted,

    b_i = B(s_i − p, M κ m̂) + B(s_i − c_i − δc, σ R a_i) + n_i,

with B the point-dipole field (:mod:`algorithms.magnetics`), p and m̂ the capsule centre and
moment direction, M the calibrated |m_c| and κ its optional scale, c_i and a_i the actuator
centre and moment *as reported* at sensor i's own sample instant (the magnet turns during
the sweep), and (δc, R, σ) one common correction of that report: an offset, a rotation about
the magnet's centre and a magnitude factor.

Unknowns, in the order of the Jacobian's columns (the tangent coordinates of the solver):

    0–2 capsule position p (m) · 3–4 moment-direction chart u (rad, :mod:`.chart`)
    5–7 actuator offset δc (m) · 8–10 actuator rotation, left increment δω (rad)
    11 actuator scale σ · [12 capsule scale κ, only when refined]

Residual rows: e_i = (B̂_i − b_i)/σ_i for the used sensors (3 rows each, component-major:
all x rows, then y, then z), plus the prior rows L⁻¹(c − µ) on the actuator correction
c = (δc, log R, σ − 1) (:class:`~.types.ActuatorPrior`) [, (κ − 1)/σ_κ].

Weighting (:func:`sensor_sigmas`). The white noise is not the largest error. A sensor reads
the field through its calibration residual (gain and misalignment, relative error
c_s = ``sensor_scale_sigma_rel``) at a position known to σ_s = ``sensor_position_sigma_m``,
and near the actuator the field is a thousand µT, so each sensor gets

    σ_i² = σ_n² + c_s² |B_c,i + B_a,i|² + σ_s² · 9 (|B_c,i|²/r_c,i² + |B_a,i|²/r_a,i²)

(|∇B| ≈ 3|B|/r for a dipole), evaluated at the start of each solve and then held fixed. The
fit then trusts each sensor as far as its reading can be modelled: unweighted, the sensors
under the actuator, whose residuals are dominated by their calibration error on its field,
drive the capsule estimate (simulated station: 2.0 mm and 3.6° of error unweighted against
1.2 mm and 3.2° weighted, with the station's prior on the actuator alone).

The actuator's pose error (its prior: 0.2 mm, 0.1°, 0.5 %) is *not* in σ_i, though it is
proportional to the actuator field too: the fit estimates it (the correction unknowns), so
counting it as noise as well would double-count it, and it would starve the correction of
the very sensors that measure it. Measured on the simulator with only the arm's errors
switched on: 1.25 mm of capsule error with those terms in σ_i, 0.06 mm without.

Everything is vectorised over the used sensors in a structure-of-arrays layout (3, n), and
the residual and the Jacobian come out of one pass; the solver never builds anything per
sensor in Python.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from algorithms.localization.chart import so3_left_jacobian_inverse, so3_log, tangent_basis
from algorithms.localization.types import (
    ACTUATOR_PRIOR_SIZE,
    ActuatorPrior,
    ArrayModel,
    PoseState,
)
from algorithms.magnetics import K_DIPOLE

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

_Terms = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
"""r, m, B, 1/r², k/r³, r·m of one state (:func:`_dipole_terms`)."""

N_BASE_PARAMS = 12
"""Unknowns without the capsule moment scale."""
SLICE_POSITION = slice(0, 3)
SLICE_CHART = slice(3, 5)
SLICE_ACT_OFFSET = slice(5, 8)
SLICE_ACT_ROTATION = slice(8, 11)
INDEX_ACT_SCALE = 11
INDEX_CAPSULE_SCALE = 12


def as_per_sensor(value: FloatArray, n: int, name: str) -> FloatArray:
    """``value`` of shape (3,) or (n, 3) as an (n, 3) float array (a view when broadcast).

    Raises
    ------
    ValueError
        On another shape or non-finite entries.
    """
    arr = np.asarray(value, dtype=float)
    if arr.shape == (3,):
        arr = np.broadcast_to(arr, (n, 3))
    elif arr.shape != (n, 3):
        raise ValueError(f"{name}: expected shape ({n}, 3) or (3,), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values")
    return arr


def n_params(refine_capsule_moment: bool) -> int:
    """Number of unknowns P (12, or 13 with the capsule moment scale)."""
    return N_BASE_PARAMS + (1 if refine_capsule_moment else 0)


class Problem:
    """One frame's data on the used sensors, laid out for the hot path.

    Parameters
    ----------
    model : ArrayModel
        The station.
    B_T : ndarray, shape (S, 3)
        Raw readings of all sensors, T.
    sensors : ndarray of int, shape (n,)
        Indices of the sensors to fit.
    actuator_center_m, actuator_moment_Am2 : ndarray, shape (S, 3) or (3,)
        Reported actuator centre and moment, per sensor or common, m and A·m².
    refine_capsule_moment : bool
        Whether κ is an unknown.
    capsule_moment_sigma_rel : float
        Prior σ of κ.
    actuator_prior : ActuatorPrior, optional
        Prior on the actuator correction; the station's (:meth:`ActuatorPrior.from_model`)
        if omitted.
    pose_checked : bool
        The actuator pose arrays come from :func:`as_per_sensor` already ((S, 3), finite):
        skip re-checking them (a caller's hot path).

    Attributes
    ----------
    sensors : ndarray of int, shape (n,)
    positions, measured, act_center, act_moment : ndarray, shape (3, n)
        Sensor positions, readings minus background, reported actuator centres and moments.
    inv_sigma : ndarray, shape (n,)
        1/σ_i; set by :meth:`set_weights` (initially 1/noise_T).
    """

    __slots__ = (
        "_terms",
        "act_base",
        "act_center",
        "act_moment",
        "actuator_prior",
        "capsule_moment",
        "capsule_sigma",
        "inv_sigma",
        "measured",
        "model",
        "n_params",
        "positions",
        "refine",
        "sensors",
    )

    def __init__(
        self,
        model: ArrayModel,
        B_T: FloatArray,
        sensors: IntArray,
        actuator_center_m: FloatArray,
        actuator_moment_Am2: FloatArray,
        refine_capsule_moment: bool = False,
        capsule_moment_sigma_rel: float = 0.05,
        actuator_prior: ActuatorPrior | None = None,
        *,
        pose_checked: bool = False,
    ) -> None:
        S = model.n_sensors
        B = np.asarray(B_T, dtype=float)
        if B.shape != (S, 3):
            raise ValueError(f"B_T: expected shape ({S}, 3), got {B.shape}")
        idx = np.asarray(sensors, dtype=np.intp)
        if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= S:
            raise ValueError(f"sensors: expected a non-empty list of indices in 0..{S - 1}")
        if pose_checked:
            # The caller has passed both through as_per_sensor already (the tracker's hot
            # path): (S, 3) float arrays with finite entries.
            centers, moments = actuator_center_m, actuator_moment_Am2
        else:
            centers = as_per_sensor(actuator_center_m, S, "actuator_center_m")
            moments = as_per_sensor(actuator_moment_Am2, S, "actuator_moment_Am2")
        self.model = model
        self.sensors = idx
        self.positions = np.ascontiguousarray(model.sensor_positions_m[idx].T)
        self.measured = np.ascontiguousarray((B[idx] - model.background_T[idx]).T)
        if not np.isfinite(self.measured).all():
            raise ValueError("B_T: non-finite readings among the sensors to fit")
        self.act_center = np.ascontiguousarray(centers[idx].T)
        self.act_moment = np.ascontiguousarray(moments[idx].T)
        self.act_base = self.positions - self.act_center
        self.capsule_moment = model.capsule_moment_Am2
        self.refine = bool(refine_capsule_moment)
        self.capsule_sigma = float(capsule_moment_sigma_rel)
        self.n_params = n_params(self.refine)
        self.inv_sigma = np.full(idx.size, 1.0 / model.noise_T)
        self.actuator_prior = (
            actuator_prior if actuator_prior is not None else ActuatorPrior.from_model(model)
        )
        self._terms: tuple[PoseState, _Terms] | None = None

    @property
    def n_sensors(self) -> int:
        """n, the number of sensors fitted."""
        return int(self.sensors.size)

    def set_weights(self, state: PoseState) -> FloatArray:
        """Set 1/σ_i from the field predicted at ``state`` (:func:`sensor_sigmas`).

        The weights are then held fixed for the whole solve, so that the cost function the
        solver minimises does not move under it.

        Returns
        -------
        ndarray, shape (n,)
            σ_i, T.
        """
        n = self.n_sensors
        _, _, B, inv_r2, _, _ = _dipole_terms(self, state)
        sigma = sensor_sigmas(
            self.model, B[:, :n], B[:, n:], np.sqrt(inv_r2[:n]), np.sqrt(inv_r2[n:])
        )
        self.inv_sigma = 1.0 / sigma
        return sigma

    def predicted(self, state: PoseState) -> FloatArray:
        """Predicted field of both magnets at the used sensors, shape (3, n), T."""
        n = self.n_sensors
        B = _dipole_terms(self, state)[2]
        out: FloatArray = B[:, :n] + B[:, n:]
        return out


def sensor_sigmas(
    model: ArrayModel,
    capsule_T: FloatArray,
    actuator_T: FloatArray,
    inv_r_capsule: FloatArray,
    inv_r_actuator: FloatArray,
) -> FloatArray:
    """Effective per-sensor σ of the reading error (module docstring).

    Parameters
    ----------
    model : ArrayModel
        White noise and the calibration residuals.
    capsule_T, actuator_T : ndarray, shape (3, n)
        Predicted fields of the two magnets at the sensors, T.
    inv_r_capsule, inv_r_actuator : ndarray, shape (n,)
        1/distance from each magnet, 1/m.

    Returns
    -------
    ndarray, shape (n,)
        σ_i, T.
    """
    total = capsule_T + actuator_T
    b2 = (total * total).sum(axis=0)
    # |∇B| ≈ 3|B|/r for each dipole.
    g2 = 9.0 * (
        (capsule_T * capsule_T).sum(axis=0) * inv_r_capsule**2
        + (actuator_T * actuator_T).sum(axis=0) * inv_r_actuator**2
    )
    out: FloatArray = np.sqrt(
        model.noise_T**2
        + model.sensor_scale_sigma_rel**2 * b2
        + model.sensor_position_sigma_m**2 * g2
    )
    return out


def _dipole(r: FloatArray, m: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Dipole field in (3, N) layout: B, and the intermediates the Jacobian reuses.

    Parameters
    ----------
    r : ndarray, shape (3, N)
        Source-to-sensor displacements, m.
    m : ndarray, shape (3, N) or (3, 1)
        Moments, A·m².

    Returns
    -------
    B : ndarray, shape (3, N)
    inv_r2 : ndarray, shape (N,)
    k_r3 : ndarray, shape (N,)
        µ0/4π / r³.
    rm : ndarray, shape (N,)
        r·m.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r2 = 1.0 / (r * r).sum(axis=0)
        k_r3 = K_DIPOLE * inv_r2 * np.sqrt(inv_r2)
        rm = (r * m).sum(axis=0)
        B = k_r3 * ((3.0 * rm * inv_r2) * r - m)
    return B, inv_r2, k_r3, rm


def _displacements(problem: Problem, state: PoseState) -> tuple[FloatArray, FloatArray]:
    """Capsule and actuator displacements and moments side by side, shape (3, 2n) each:
    columns [0, n) the capsule, [n, 2n) the actuator, so one dipole pass serves both."""
    n = problem.n_sensors
    r = np.empty((3, 2 * n))
    r[:, :n] = problem.positions - state.position_m[:, None]
    r[:, n:] = problem.act_base - state.actuator_offset_m[:, None]
    m = np.empty((3, 2 * n))
    m[:, :n] = ((problem.capsule_moment * state.capsule_scale) * state.moment_dir)[:, None]
    m[:, n:] = state.actuator_rotation @ problem.act_moment
    m[:, n:] *= state.actuator_scale
    return r, m


def _dipole_terms(problem: Problem, state: PoseState) -> _Terms:
    """:func:`_displacements` and :func:`_dipole` at ``state``, remembered for one state.

    Within a frame the same state is evaluated more than once (the weights and the first
    solver step at the start; the last accepted step and the detection test at the end), so
    the problem keeps the terms of the state it last saw. A :class:`PoseState` is immutable
    and the problem's data do not change after construction, so the identity of the state
    is a sufficient key. The arrays returned are shared: callers must not modify them.

    Returns
    -------
    r, m : ndarray, shape (3, 2n)
        Displacements and moments (capsule columns, then actuator columns).
    B, inv_r2, k_r3, rm
        As :func:`_dipole`.
    """
    cached = problem._terms
    if cached is not None and cached[0] is state:
        return cached[1]
    r, m = _displacements(problem, state)
    terms = (r, m, *_dipole(r, m))
    problem._terms = (state, terms)
    return terms


def residual(problem: Problem, state: PoseState) -> FloatArray:
    """Whitened data residuals (B̂ − b)/σ, component-major, shape (3n,)."""
    n = problem.n_sensors
    B = _dipole_terms(problem, state)[2]
    out: FloatArray = ((B[:, :n] + B[:, n:] - problem.measured) * problem.inv_sigma).reshape(-1)
    return out


def evaluate_transposed(problem: Problem, state: PoseState) -> tuple[FloatArray, FloatArray]:
    """:func:`evaluate` with the Jacobian transposed, shape (P, 3n): the layout the solver
    wants (rows are contiguous per unknown, and JᵀJ = Jt Jtᵀ)."""
    n = problem.n_sensors
    r, m, B, inv_r2, k_r3, rm = _dipole_terms(problem, state)
    w = problem.inv_sigma
    e = ((B[:, :n] + B[:, n:] - problem.measured) * w).reshape(-1)

    # Blocks are written straight into Jt (``out=``): the same arithmetic, fewer copies.
    Jt = np.empty((problem.n_params, 3, n))
    # Positions: ∂B/∂(source position) = −G, G_ij = 3k/r⁵ [m_i r_j + r_i m_j + (r·m) δ_ij
    # − 5 (r·m) r_i r_j / r²]. G is symmetric, so its rows are the Jacobian's rows as well.
    c = 3.0 * k_r3 * inv_r2
    mr = m[:, None, :] * r[None, :, :]
    G = mr + mr.transpose(1, 0, 2)
    G -= (5.0 * rm * inv_r2) * (r[:, None, :] * r[None, :, :])
    G.reshape(9, -1)[::4] += rm
    minus_c = -c
    np.multiply(G[:, :, :n], minus_c[:n], out=Jt[SLICE_POSITION])
    np.multiply(G[:, :, n:], minus_c[n:], out=Jt[SLICE_ACT_OFFSET])
    # Chart: ∂B/∂u_k = M · D e_k, the field of the moment M e_k (k = 1, 2).
    rc = r[:, :n]
    M = problem.capsule_moment * state.capsule_scale
    e1, e2 = tangent_basis(state.moment_dir)
    E = np.array((e1, e2)) * M
    rE = E @ rc
    np.multiply(
        k_r3[:n],
        (3.0 * inv_r2[:n]) * rE[:, None, :] * rc[None, :, :] - E[:, :, None],
        out=Jt[SLICE_CHART],
    )
    # Actuator rotation (left increment δω): δB = k/r³ (3/r² r (a×r)ᵀ + [a]×) δω, so
    # row k, component i: 3k/r⁵ r_i (a×r)_k + k/r³ [a]×_ik.
    ra = r[:, n:]
    a = m[:, n:]
    q = np.empty((3, n))
    q[0] = a[1] * ra[2] - a[2] * ra[1]
    q[1] = a[2] * ra[0] - a[0] * ra[2]
    q[2] = a[0] * ra[1] - a[1] * ra[0]
    rot = Jt[SLICE_ACT_ROTATION]
    np.multiply(c[n:] * q[:, None, :], ra[None, :, :], out=rot)
    ka = k_r3[n:] * a
    rot[1, 0] -= ka[2]
    rot[2, 0] += ka[1]
    rot[0, 1] += ka[2]
    rot[2, 1] -= ka[0]
    rot[0, 2] -= ka[1]
    rot[1, 2] += ka[0]
    # Scales: the fields are linear in them.
    np.divide(B[:, n:], state.actuator_scale, out=Jt[INDEX_ACT_SCALE])
    if problem.refine:
        np.divide(B[:, :n], state.capsule_scale, out=Jt[INDEX_CAPSULE_SCALE])
    Jt *= w
    return e, Jt.reshape(problem.n_params, 3 * n)


def evaluate(problem: Problem, state: PoseState) -> tuple[FloatArray, FloatArray]:
    """Whitened data residuals and their Jacobian, in one pass.

    Parameters
    ----------
    problem : Problem
        The frame (weights included).
    state : PoseState
        Where to evaluate; the Jacobian is with respect to the solver's tangent coordinates
        at this state (the chart at u = 0, the rotation's left increment at 0).

    Returns
    -------
    e : ndarray, shape (3n,)
        (B̂ − b)/σ, component-major.
    J : ndarray, shape (3n, P)
        ∂e/∂x.
    """
    e, Jt = evaluate_transposed(problem, state)
    return e, Jt.T


def detection_chi2(problem: Problem, state: PoseState) -> tuple[float, float]:
    """χ² of the data with the capsule as fitted, and with the capsule taken away.

    Their difference says how much the capsule explains: a real capsule 9–20 cm above the
    array lowers χ² by thousands; a "capsule" fitted to data that hold none (noise, garbage)
    explains nothing and the difference is near zero or negative.

    Returns
    -------
    with_capsule, without_capsule : float
    """
    n = problem.n_sensors
    B = _dipole_terms(problem, state)[2]
    w = problem.inv_sigma
    without = (B[:, n:] - problem.measured) * w
    with_ = without + B[:, :n] * w
    return float((with_ * with_).sum()), float((without * without).sum())


def correction_vector(state: PoseState) -> FloatArray:
    """The actuator correction of ``state`` as the prior's 7-vector: offset (m), rotation
    vector (rad), scale − 1."""
    out = np.empty(ACTUATOR_PRIOR_SIZE)
    out[0:3] = state.actuator_offset_m
    out[3:6] = so3_log(state.actuator_rotation)
    out[6] = state.actuator_scale - 1.0
    return out


def prior(problem: Problem, state: PoseState) -> tuple[FloatArray, FloatArray]:
    """Prior residual rows and their Jacobian.

    Returns
    -------
    e : ndarray, shape (R,)
        L⁻¹ (c − µ) for the actuator correction c = (δc, log R, σ − 1) (7 rows)
        [, (κ − 1)/σ_κ (1 row)].
    J : ndarray, shape (R, P)
    """
    P = problem.n_params
    prior_ = problem.actuator_prior
    W = prior_.whitener
    c = correction_vector(state)
    e = np.empty(P - 5)
    e[:ACTUATOR_PRIOR_SIZE] = W @ (c - prior_.mean)
    J = np.zeros((P - 5, P))
    J[:ACTUATOR_PRIOR_SIZE, SLICE_ACT_OFFSET] = W[:, 0:3]
    J[:ACTUATOR_PRIOR_SIZE, SLICE_ACT_ROTATION] = W[:, 3:6] @ so3_left_jacobian_inverse(c[3:6])
    J[:ACTUATOR_PRIOR_SIZE, INDEX_ACT_SCALE] = W[:, 6]
    if problem.refine:
        e[7] = (state.capsule_scale - 1.0) / problem.capsule_sigma
        J[7, INDEX_CAPSULE_SCALE] = 1.0 / problem.capsule_sigma
    return e, J


def correction_in_sigmas(state: PoseState, model: ArrayModel) -> FloatArray:
    """The actuator correction in units of its prior σ: |δc|/σ_p (3), |log R|/σ_rot (3),
    |σ − 1|/σ_rel (1); for the tracker's unphysical-correction test."""
    out: FloatArray = np.abs(
        np.concatenate(
            [
                state.actuator_offset_m / model.actuator_position_sigma_m,
                so3_log(state.actuator_rotation) / model.actuator_rotation_sigma_rad,
                [(state.actuator_scale - 1.0) / model.actuator_moment_sigma_rel],
            ]
        )
    )
    return out


def corrected_actuator(
    state: PoseState, centers_m: FloatArray, moments_Am2: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The reported actuator pose with ``state``'s correction applied.

    Parameters
    ----------
    centers_m, moments_Am2 : ndarray, shape (..., 3)
        Reported centres and moments.

    Returns
    -------
    centers, moments : ndarray, shape (..., 3)
    """
    centers = np.asarray(centers_m, dtype=float) + state.actuator_offset_m
    moments = state.actuator_scale * (
        np.asarray(moments_Am2, dtype=float) @ state.actuator_rotation.T
    )
    return centers, moments
