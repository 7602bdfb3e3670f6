"""Levenberg–Marquardt on the small normal equations of the joint fit.

Why not ``scipy.optimize.least_squares``: MINPACK's LM is fine numerically, but each
function/Jacobian call costs ~100 µs of Python and wrapper overhead (ref stack.md §5), about as
much as the whole model, which would eat the 1 ms budget of a warm-started sub-array solve.
Here the model returns the residual and the Jacobian in one pass, the 12 × 12 (13 × 13)
normal equations are solved directly, and a solve from the previous frame's pose typically
takes two model evaluations.

Algorithm (Marquardt's scaling, Nielsen's damping update): at x, with A = JᵀJ (data and
prior rows) and g = Jᵀe, solve (A + λ diag A) δ = −g; the linear model predicts the χ²
decrease δᵀ(λ diag(A) δ − g). A step is accepted if χ² falls; then λ shrinks by
max(1/3, 1 − (2ρ − 1)³), ρ the actual over the predicted decrease; otherwise λ grows by ν,
ν doubling. The moment direction and the actuator rotation are updated on their manifolds
(:mod:`.chart`), so the tangent coordinates are re-centred after every accepted step.

Stopping: when the predicted χ² decrease of the next step is below ``chi2_tol`` (default
0.01). Near the minimum the predicted decrease is ≈ Σ(δ_k/σ_k)², so the remaining distance to
the optimum is then about a tenth of a standard deviation in every unknown: further
iterations would only move the estimate within its own noise.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.localization import model as mm
from algorithms.localization.chart import retract_direction, so3_exp
from algorithms.localization.types import ActuatorPrior, ArrayModel, PoseState, SolveResult

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

DEFAULT_CHI2_TOL = 1e-2
"""Stop when the next step would lower χ² by less than this (module docstring)."""
_LAMBDA0 = 1e-3
_LAMBDA_MAX = 1e12


def retract(state: PoseState, delta: FloatArray, refine_capsule_moment: bool) -> PoseState:
    """Apply a step in tangent coordinates (the column order of :mod:`.model`).

    Parameters
    ----------
    state : PoseState
        The current unknowns.
    delta : ndarray, shape (P,)
        The step.
    refine_capsule_moment : bool
        Whether ``delta`` has the 13th (capsule scale) entry.
    """
    return PoseState(
        position_m=state.position_m + delta[mm.SLICE_POSITION],
        moment_dir=retract_direction(state.moment_dir, delta[mm.SLICE_CHART]),
        capsule_scale=(
            state.capsule_scale + float(delta[mm.INDEX_CAPSULE_SCALE])
            if refine_capsule_moment
            else state.capsule_scale
        ),
        actuator_offset_m=state.actuator_offset_m + delta[mm.SLICE_ACT_OFFSET],
        actuator_rotation=so3_exp(delta[mm.SLICE_ACT_ROTATION]) @ state.actuator_rotation,
        actuator_scale=state.actuator_scale + float(delta[mm.INDEX_ACT_SCALE]),
    )


def solve_problem(
    problem: mm.Problem,
    start: PoseState,
    max_iterations: int = 20,
    chi2_tol: float = DEFAULT_CHI2_TOL,
) -> SolveResult:
    """Levenberg–Marquardt from ``start`` on a prepared :class:`~.model.Problem`.

    The problem's weights are used as they are (see :meth:`~.model.Problem.set_weights`).

    Parameters
    ----------
    problem : Problem
        The frame on the used sensors.
    start : PoseState
        Initial unknowns.
    max_iterations : int
        Cap on model evaluations after the first.
    chi2_tol : float
        Stopping tolerance on the predicted χ² decrease.

    Returns
    -------
    SolveResult
        ``converged`` False if the cap was hit or the model became non-finite (then the last
        finite state is returned).
    """
    if max_iterations < 0:
        raise ValueError(f"max_iterations: expected >= 0, got {max_iterations}")
    refine = problem.refine
    x = start
    e, Jt = mm.evaluate_transposed(problem, x)
    ep, Jp = mm.prior(problem, x)
    cost = float(e @ e + ep @ ep)
    lam, nu = _LAMBDA0, 2.0
    iterations = 0
    converged = False
    stuck = not math.isfinite(cost)
    A_at_x: FloatArray | None = None  # JᵀJ at x, once formed (reused for the covariance)
    while not (converged or stuck) and iterations < max_iterations:
        A = Jt @ Jt.T + Jp.T @ Jp
        A_at_x = A
        g = Jt @ e + Jp.T @ ep
        scale = np.maximum(np.diag(A), 1e-30)
        accepted = False
        while not (accepted or converged or stuck) and iterations < max_iterations:
            delta: FloatArray | None
            try:
                damped = A.copy()
                damped.flat[:: damped.shape[0] + 1] += lam * scale
                delta = np.linalg.solve(damped, -g).astype(np.float64, copy=False)
            except np.linalg.LinAlgError:
                delta = None
            if delta is not None:
                predicted = float(delta @ (lam * scale * delta - g))
                if predicted < chi2_tol:
                    converged = True
                    break
                trial = retract(x, delta, refine)
                e_t, Jt_t = mm.evaluate_transposed(problem, trial)
                ep_t, Jp_t = mm.prior(problem, trial)
                iterations += 1
                cost_t = float(e_t @ e_t + ep_t @ ep_t)
                if math.isfinite(cost_t) and cost_t < cost:
                    rho = (cost - cost_t) / predicted
                    lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                    nu = 2.0
                    converged = cost - cost_t < chi2_tol
                    x, e, Jt, ep, Jp, cost = trial, e_t, Jt_t, ep_t, Jp_t, cost_t
                    A_at_x = None
                    accepted = True
                    continue
            lam *= nu
            nu *= 2.0
            stuck = lam > _LAMBDA_MAX

    A_final = A_at_x if A_at_x is not None else Jt @ Jt.T + Jp.T @ Jp
    covariance: FloatArray
    try:
        covariance = np.linalg.inv(A_final).astype(np.float64, copy=False)
    except np.linalg.LinAlgError:
        covariance = np.full_like(A_final, np.inf)
    chi2 = float(e @ e)
    rows = e.size
    capsule_unknowns = 6 if refine else 5
    return SolveResult(
        state=x,
        chi2=chi2,
        prior_chi2=float(ep @ ep),
        dof=max(rows - capsule_unknowns, 1),
        rms_residual_T=problem.model.noise_T * math.sqrt(chi2 / rows) if rows else math.nan,
        iterations=iterations,
        converged=converged and math.isfinite(chi2),
        covariance=covariance,
        sensors=problem.sensors,
    )


def solve_pose(
    model: ArrayModel,
    B_T: ArrayLike,
    sensors: ArrayLike,
    actuator_center_m: ArrayLike,
    actuator_moment_Am2: ArrayLike,
    start: PoseState,
    *,
    refine_capsule_moment: bool = False,
    capsule_moment_sigma_rel: float = 0.05,
    actuator_prior: ActuatorPrior | None = None,
    weighted: bool = True,
    max_iterations: int = 20,
    chi2_tol: float = DEFAULT_CHI2_TOL,
) -> SolveResult:
    """One Levenberg–Marquardt solve of the joint capsule + actuator fit from ``start``.

    Parameters
    ----------
    model : ArrayModel
        The station.
    B_T : array_like, shape (S, 3)
        Raw readings of all sensors (background included), T.
    sensors : array_like of int, or bool mask of shape (S,)
        The sensors to fit (e.g. :func:`~.subarray.select_subarray`, or ``usable``).
    actuator_center_m, actuator_moment_Am2 : array_like, shape (S, 3) or (3,)
        The actuator pose as reported, per sensor sample instant or common, m and A·m².
    start : PoseState
        Initial unknowns (the previous frame's solution, or a search candidate).
    refine_capsule_moment : bool
        Also fit |m_c| (prior σ ``capsule_moment_sigma_rel``).
    actuator_prior : ActuatorPrior, optional
        Prior on the actuator correction; the station's (zero mean, σ of ``model``) if omitted.
    weighted : bool
        Per-sensor σ_i from the fields predicted at ``start`` (:func:`~.model.sensor_sigmas`);
        False: every sensor at the white-noise σ.
    max_iterations, chi2_tol
        See :func:`solve_problem`.

    Raises
    ------
    ValueError
        On wrong shapes, no sensors, or non-finite data on the chosen sensors.
    """
    idx = _as_indices(sensors, model.n_sensors)
    problem = mm.Problem(
        model,
        np.asarray(B_T, dtype=float),
        idx,
        np.asarray(actuator_center_m, dtype=float),
        np.asarray(actuator_moment_Am2, dtype=float),
        refine_capsule_moment,
        capsule_moment_sigma_rel,
        actuator_prior,
    )
    if weighted:
        problem.set_weights(start)
    return solve_problem(problem, start, max_iterations, chi2_tol)


def _as_indices(sensors: ArrayLike, n: int) -> IntArray:
    arr = np.asarray(sensors)
    if arr.dtype == np.bool_:
        if arr.shape != (n,):
            raise ValueError(f"sensors: expected a mask of shape ({n},), got {arr.shape}")
        return np.flatnonzero(arr).astype(np.intp)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError("sensors: expected a 1-D array of indices or a boolean mask")
    return arr.astype(np.intp)
