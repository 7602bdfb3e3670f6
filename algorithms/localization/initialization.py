"""Global initialisation: where is the capsule when nothing says where to look?

Used on the first frame, and whenever the tracker's warm-started fit diverges. It needs no
starting guess and looks at every usable sensor.

Method. For a fixed capsule position q the field is *linear* in the capsule moment:
b_i = D(s_i − q) m with D(r) = k/r³ (3 r̂r̂ᵀ − I). So on a grid of candidate positions covering
the workspace, the best moment follows from a 3 × 3 weighted linear least squares, in closed
form and vectorised over all candidates and sensors at once:

    AᵀWA = Σ_i w_i k²/r_i⁶ (I + 3 r̂_i r̂_iᵀ)      (since D² = k²/r⁶ (I + 3 r̂r̂ᵀ))
    AᵀWb = Σ_i w_i k/r_i³ (3 r̂_i (r̂_i·b_i) − b_i)

after subtracting the background and the actuator's field (its reported pose with the current
correction) from the readings. Each candidate is scored by the χ² of the moment with the
calibrated magnitude along that best direction, which, unlike the free-magnitude fit, does
not let a deeper candidate with a stronger moment pass for the real one. The grid's local
minima, best first, seed full Levenberg–Marquardt fits (capsule and actuator together); the
lowest χ² wins. At the default 2 cm spacing the grid has 31 × 25 × 9 = 6975 candidates, well
inside the capsule field's basin of attraction (its scale is the 9–12 cm depth).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.localization import model as mm
from algorithms.localization.solver import solve_problem
from algorithms.localization.types import (
    ActuatorPrior,
    ArrayModel,
    PoseState,
    SolveResult,
    TrackerConfig,
)
from algorithms.magnetics import K_DIPOLE, dipole_field

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


class Initialisation(NamedTuple):
    """What :func:`initialise` found."""

    position_m: FloatArray
    """(3,) capsule centre, m."""
    moment_dir: FloatArray
    """(3,) unit moment direction."""
    cost: float
    """χ of the refined fit: RMS whitened residual per data row (1 at the noise model)."""


class SearchGrid:
    """The candidate positions of the global search, on a regular grid.

    Parameters
    ----------
    lower_m, upper_m : sequence of 3 floats
        Corners of the box, m.
    spacing_m : float
        Grid step, m (the box is covered inclusively; the last step may be shorter).

    Attributes
    ----------
    points : ndarray, shape (N, 3)
        Candidate positions, m, in C order of ``shape``.
    shape : tuple of 3 ints
        Candidates along x, y, z.
    """

    def __init__(self, lower_m: ArrayLike, upper_m: ArrayLike, spacing_m: float) -> None:
        lo = np.asarray(lower_m, dtype=float)
        hi = np.asarray(upper_m, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError("lower_m, upper_m: expected two (3,) corners with lower < upper")
        if not (math.isfinite(spacing_m) and spacing_m > 0):
            raise ValueError(f"spacing_m: expected a positive step, got {spacing_m!r}")
        axes = [
            np.linspace(a, b, max(2, math.ceil((b - a) / spacing_m - 1e-9) + 1))
            for a, b in zip(lo, hi, strict=True)
        ]
        self.shape = (axes[0].size, axes[1].size, axes[2].size)
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        self.points: FloatArray = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
        self.points.setflags(write=False)

    @staticmethod
    def from_config(config: TrackerConfig) -> SearchGrid:
        """The grid of ``config`` (``grid_min_m``, ``grid_max_m``, ``grid_spacing_m``)."""
        return SearchGrid(config.grid_min_m, config.grid_max_m, config.grid_spacing_m)

    def local_minima(self, cost: FloatArray) -> IntArray:
        """Indices of the candidates whose cost is no higher than any of their 26 neighbours',
        best first (finite costs only).

        Parameters
        ----------
        cost : ndarray, shape (N,)
        """
        c = cost.reshape(self.shape)
        padded = np.pad(c, 1, constant_values=np.inf)
        is_min = np.isfinite(c)
        nx, ny, nz = self.shape
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    if dx == dy == dz == 0:
                        continue
                    shifted = padded[
                        1 + dx : 1 + dx + nx, 1 + dy : 1 + dy + ny, 1 + dz : 1 + dz + nz
                    ]
                    is_min &= c <= shifted
        idx = np.flatnonzero(is_min.ravel())
        return idx[np.argsort(cost[idx])].astype(np.intp)


def grid_costs(
    model: ArrayModel,
    residual_T: FloatArray,
    inv_sigma2: FloatArray,
    sensors: IntArray,
    points_m: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Score every candidate position by the best capsule moment there.

    Parameters
    ----------
    model : ArrayModel
        The station (sensor positions, |m_c|).
    residual_T : ndarray, shape (n, 3)
        Readings of the used sensors minus background and actuator field, T.
    inv_sigma2 : ndarray, shape (n,)
        1/σ_i² per sensor.
    sensors : ndarray of int, shape (n,)
        Which sensors the rows are.
    points_m : ndarray, shape (N, 3)
        Candidate capsule positions, m.

    Returns
    -------
    cost : ndarray, shape (N,)
        χ² with the moment of calibrated magnitude along the best direction (module
        docstring); inf where the normal matrix is singular.
    moment_dir : ndarray, shape (N, 3)
        The best unit moment direction at each candidate.
    """
    s = model.sensor_positions_m[sensors]
    b = residual_T
    w = inv_sigma2
    c = points_m
    N = c.shape[0]
    # Every sum over sensors of (something per pair) × (polynomial in r = s_i − c) is expanded
    # into sums of (something) × (polynomial in s_i), i.e. matrix products with per-sensor
    # features: far fewer passes over the (N, n) arrays than forming r explicitly.
    r2 = (s * s).sum(axis=1)[None, :] - 2.0 * (c @ s.T) + (c * c).sum(axis=1)[:, None]
    inv_r2 = 1.0 / r2
    k_r3 = inv_r2 * np.sqrt(inv_r2)  # 1/r³ (k folded into the weights below)
    kk = k_r3 * k_r3
    # AᵀWA = Σ w k²/r⁶ I + 3 Σ w k²/r⁸ r rᵀ.
    s0 = kk @ (w * K_DIPOLE**2)
    q = (kk * inv_r2) * (w * (3.0 * K_DIPOLE**2))
    one = np.ones(s.shape[0])
    sx, sy, sz = s[:, 0], s[:, 1], s[:, 2]
    feats = np.column_stack([one, sx, sy, sz, sx * sx, sy * sy, sz * sz, sx * sy, sx * sz, sy * sz])
    Q = q @ feats  # (N, 10): Σ q, Σ q s_x, ..., Σ q s_y s_z
    cx, cy, cz = c[:, 0], c[:, 1], c[:, 2]
    q0, qx, qy, qz = Q[:, 0], Q[:, 1], Q[:, 2], Q[:, 3]

    def second(
        qab: FloatArray, qa: FloatArray, qb: FloatArray, ca: FloatArray, cb: FloatArray
    ) -> FloatArray:
        """Σ q (s_a − c_a)(s_b − c_b) from the feature sums."""
        out: FloatArray = qab - ca * qb - cb * qa + ca * cb * q0
        return out

    A = np.empty((N, 3, 3))
    A[:, 0, 0] = s0 + second(Q[:, 4], qx, qx, cx, cx)
    A[:, 1, 1] = s0 + second(Q[:, 5], qy, qy, cy, cy)
    A[:, 2, 2] = s0 + second(Q[:, 6], qz, qz, cz, cz)
    A[:, 0, 1] = A[:, 1, 0] = second(Q[:, 7], qx, qy, cx, cy)
    A[:, 0, 2] = A[:, 2, 0] = second(Q[:, 8], qx, qz, cx, cz)
    A[:, 1, 2] = A[:, 2, 1] = second(Q[:, 9], qy, qz, cy, cz)
    # AᵀWb = Σ w k/r³ (3 r (r·b)/r² − b), with r·b = s·b − c·b.
    p = k_r3 * (w * K_DIPOLE)
    rb = (s * b).sum(axis=1)[None, :] - c @ b.T
    t = (3.0 * p * inv_r2) * rb
    T = t @ np.column_stack([one, sx, sy, sz])  # Σ t, Σ t s_x, Σ t s_y, Σ t s_z
    v = T[:, 1:4] - c * T[:, 0:1] - p @ b
    bb = float((w * (b * b).sum(axis=1)).sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        m_free = np.linalg.solve(A, v[:, :, None])[:, :, 0]
        norm = np.sqrt((m_free * m_free).sum(axis=1))
        direction = m_free / norm[:, None]
        M = model.capsule_moment_Am2
        m = M * direction
        cost = bb - 2.0 * (m * v).sum(axis=1) + np.einsum("ni,nij,nj->n", m, A, m)
    cost[~np.isfinite(cost)] = np.inf
    return cost, direction


def global_search(
    model: ArrayModel,
    B_T: FloatArray,
    sensors: IntArray,
    actuator_center_m: FloatArray,
    actuator_moment_Am2: FloatArray,
    config: TrackerConfig,
    grid: SearchGrid,
    actuator_prior: ActuatorPrior | None = None,
    actuator_start: PoseState | None = None,
) -> SolveResult | None:
    """The grid search and the LM refinement of its best minima (module docstring).

    Parameters
    ----------
    model : ArrayModel
        The station.
    B_T : ndarray, shape (S, 3)
        Raw readings, T.
    sensors : ndarray of int, shape (n,)
        Usable sensors (at least 4).
    actuator_center_m, actuator_moment_Am2 : ndarray, shape (S, 3) or (3,)
        Reported actuator pose, per sensor or common.
    config : TrackerConfig
        Candidates to refine, iteration cap, moment refinement.
    grid : SearchGrid
        Candidate positions.
    actuator_prior : ActuatorPrior, optional
        Prior of the actuator correction (the station's if omitted).
    actuator_start : PoseState, optional
        Supplies the actuator correction to start from (zero if omitted).

    Returns
    -------
    SolveResult or None
        The refined fit with the lowest total χ² (data + prior); None if no candidate gave a
        finite fit.
    """
    problem = mm.Problem(
        model,
        B_T,
        sensors,
        actuator_center_m,
        actuator_moment_Am2,
        config.refine_capsule_moment,
        config.capsule_moment_sigma_rel,
        actuator_prior,
    )
    base = actuator_start or PoseState.start(np.zeros(3), np.array([1.0, 0.0, 0.0]))
    # The readings minus background and the (corrected) actuator field, and weights from the
    # actuator field alone (the capsule's is what we look for).
    a = base.actuator_scale * (base.actuator_rotation @ problem.act_moment)
    actuator = dipole_field((problem.act_base - base.actuator_offset_m[:, None]).T, a.T)
    residual = problem.measured.T - actuator
    inv_r = 1.0 / np.linalg.norm(problem.act_base.T - base.actuator_offset_m, axis=1)
    sigma = mm.sensor_sigmas(model, np.zeros_like(actuator.T), actuator.T, inv_r, inv_r)
    cost, direction = grid_costs(model, residual, 1.0 / sigma**2, problem.sensors, grid.points)
    # Candidates inside the actuator's keep-out are unphysical.
    centre = problem.act_center.mean(axis=1) + base.actuator_offset_m
    near = np.linalg.norm(grid.points - centre, axis=1) < config.keep_out_radius_m
    cost[near] = np.inf
    minima = grid.local_minima(cost)[: config.init_candidates]

    best: SolveResult | None = None
    best_total = math.inf
    for k in minima:
        start = PoseState(
            position_m=grid.points[k].copy(),
            moment_dir=direction[k].copy(),
            capsule_scale=1.0,
            actuator_offset_m=base.actuator_offset_m,
            actuator_rotation=base.actuator_rotation,
            actuator_scale=base.actuator_scale,
        )
        problem.set_weights(start)
        result = solve_problem(problem, start, config.max_iterations_cold)
        total = result.chi2 + result.prior_chi2
        if math.isfinite(total) and total < best_total:
            best, best_total = result, total
    if best is not None:
        # Re-weight at the winner and polish, so the reported fit is self-consistent.
        problem.set_weights(best.state)
        best = solve_problem(problem, best.state, config.max_iterations_warm)
    return best


def initialise(
    model: ArrayModel,
    B_T: ArrayLike,
    usable: ArrayLike,
    actuator_center_m: ArrayLike,
    actuator_moment_Am2: ArrayLike,
    config: TrackerConfig | None = None,
    grid: SearchGrid | None = None,
) -> Initialisation:
    """Find the capsule from all usable sensors with no prior (module docstring).

    Parameters
    ----------
    model : ArrayModel
        The station.
    B_T : array_like, shape (S, 3)
        Raw readings, T.
    usable : array_like of bool, shape (S,)
        Sensors that may be used (not dead, not saturated).
    actuator_center_m, actuator_moment_Am2 : array_like, shape (S, 3) or (3,)
        Reported actuator pose, per sensor or common, m and A·m².
    config : TrackerConfig, optional
        Grid and refinement settings (defaults if omitted).
    grid : SearchGrid, optional
        A prebuilt grid (saves building it on every call).

    Returns
    -------
    Initialisation
        Position, moment direction and the fit's χ; NaN position and inf cost if nothing
        could be fitted.

    Raises
    ------
    ValueError
        On wrong shapes, or fewer than 4 usable sensors.
    """
    cfg = config or TrackerConfig()
    S = model.n_sensors
    mask = np.asarray(usable)
    if mask.shape != (S,) or mask.dtype != np.bool_:
        raise ValueError(f"usable: expected a boolean array of shape ({S},), got {mask.shape}")
    B = np.asarray(B_T, dtype=float)
    if B.shape != (S, 3):
        raise ValueError(f"B_T: expected shape ({S}, 3), got {B.shape}")
    sensors = np.flatnonzero(mask & np.isfinite(B).all(axis=1)).astype(np.intp)
    if sensors.size < 4:
        raise ValueError(f"usable: expected at least 4 usable sensors, got {sensors.size}")
    result = global_search(
        model,
        B,
        sensors,
        np.asarray(actuator_center_m, dtype=float),
        np.asarray(actuator_moment_Am2, dtype=float),
        cfg,
        grid or SearchGrid.from_config(cfg),
    )
    if result is None:
        return Initialisation(np.full(3, np.nan), np.full(3, np.nan), math.inf)
    return Initialisation(
        result.state.position_m.copy(), result.state.moment_dir.copy(), result.chi
    )
