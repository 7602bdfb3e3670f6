"""The per-frame localization pipeline: warm-started joint fit, checks, re-initialisation.

Each frame (:meth:`Tracker.update`):

1. **Sensors.** Usable = flagged usable, finite, and below full scale (|Bx|+|By|+|Bz|, the
   overflow test). Fewer than ``min_sensors``: NO_DATA. The readings and sensor positions
   are then corrected by the online sensor calibration (:class:`SensorCalibration`), which
   every clean TRACKING frame teaches.
2. **Actuator prior.** The actuator correction is a calibration error that persists, so the
   last frame's posterior (mean and covariance of the 7 correction entries) is this frame's
   prior, widened by a random walk that regrows it to the station's prior in
   ``actuator_drift_time_s``. On its own each frame knows the correction only as well as a
   dozen sensors can tell it apart from the capsule; carried forward, it converges within a
   second or two and stops the capsule estimate from absorbing the actuator's error
   (measured on the simulator: 1.2 mm → 0.1 mm of position error from the arm's 0.2 mm /
   0.1° / 0.5 % errors alone).
3. **Warm fit.** From the previous solution, on the adaptive sub-array
   (:mod:`.subarray`) around the predicted position (previous position + velocity · Δt), or
   on all usable sensors.
4. **Checks** (any failure = divergence):

   - *residual*: χ, the RMS whitened residual per data row, must not exceed ``chi_fail``
     (6). The weights (:func:`.model.sensor_sigmas`) already hold the white noise and the
     calibration residuals, so a correct model gives χ ≈ 1 with a spread of
     1/sqrt(2 × rows) ≈ 0.06–0.1 for 25–80 sensors; χ² per row is then a χ²_ν/ν variable
     (ν = 3n − 5 ≥ 70), whose 1 − 10⁻⁶ quantile is below 2. Measured on the simulated
     station, whose errors the model only approximates (the 8 ms sweep of a capsule rolling
     at up to 70 rad/s in stick-slip, ring against dipole): χ ≈ 0.7–0.8, at most 1.1, before
     the sensor calibration is learnt, and 0.15–0.3 after (the weights keep the station's
     calibration σ, which the learnt calibration then beats). Hence the warning level
     ``chi_warn`` = 3 (DEGRADED) and the failure level 6: well above anything a correct
     pose gives, far below what a wrong one gives (a capsule 10 cm from where the fit puts
     it leaves its whole 100 µT field in the residual: χ ≫ 10; a garbage frame: χ ≈ 500);
   - *detection*: the capsule must explain the data: χ² with the capsule taken out minus χ²
     with it must exceed ``detection_chi2`` (100, a 10σ detection); pure noise fails this;
   - *jump*: the capsule cannot move faster than ``max_speed_m_s`` (0.2 m/s): a move from the
     last good estimate beyond max_speed · Δt + ``jump_margin_m`` + 3σ (σ combining the two
     estimates' position σ: a first estimate from the global search, before the actuator
     correction and the calibration have converged, can be a few mm off) is a jump;
   - *unphysical*: outside the workspace box (nothing lies below the sensor plane), within
     ``keep_out_radius_m`` of the actuator centre (inside the sphere or the capsule shell),
     an actuator correction beyond ``max_actuator_sigmas`` of the station's prior, or a
     refined moment outside 0.5–2 × the calibrated one.
5. **Re-initialisation.** On divergence the global search (:mod:`.initialization`) runs at
   once on all usable sensors (with the carried actuator prior, then, if that fails, with the
   station's): REINITIALISED if its result passes the checks (except the jump test: a
   re-initialisation may move the estimate). Otherwise the frame is LOST: the last good
   estimate is repeated with quality 0 (NaN pose if there never was one) — never a made-up
   pose. While lost, every frame tries a warm fit from the last good pose and, at most every
   ``reinit_interval_s``, the global search; the first success is REINITIALISED.
6. **Heading and velocity** from :class:`~.heading.HeadingEstimator` and
   :class:`~.velocity.VelocityFilter`, fed with every fresh estimate; both restart when a
   re-initialisation moved the estimate by more than a jump.

Status: TRACKING, DEGRADED (χ above ``chi_warn``, fewer than ``degraded_sensors`` sensors,
the fit hit its iteration cap, or position σ above ``degraded_sigma_m``), INITIALISED (first
estimate), REINITIALISED, LOST, NO_DATA. :func:`quality_of` gives the quality.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.localization import model as mm
from algorithms.localization.initialization import SearchGrid, global_search
from algorithms.localization.solver import solve_problem
from algorithms.localization.subarray import select_checked, select_subarray
from algorithms.localization.types import (
    ActuatorPrior,
    ArrayModel,
    Estimate,
    PoseState,
    SolveResult,
    Status,
    TrackerConfig,
)
from algorithms.magnetics import dipole_field, dipole_field_gradient

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


def quality_of(chi: float, position_sigma_m: float, config: TrackerConfig) -> float:
    """The quality of a fit, in [0, 1].

    quality = q_residual × q_geometry, with

    - q_residual = 1 for χ ≤ 1 (residual at the noise model), falling linearly to 0 at
      ``chi_fail`` (where the fit counts as diverged);
    - q_geometry = 1 / (1 + (σ_p / σ_ref)²), σ_p = sqrt(trace) of the position covariance
      (what the array's geometry and the weights allow), σ_ref = ``quality_sigma_ref_m``
      (5 mm: 1/2 there; 0.96 at 1 mm).

    Parameters
    ----------
    chi : float
        RMS whitened residual per data row.
    position_sigma_m : float
        Position standard deviation of the fit, m.
    config : TrackerConfig
        ``chi_fail``, ``quality_sigma_ref_m``.
    """
    if not (math.isfinite(chi) and math.isfinite(position_sigma_m)):
        return 0.0
    q_res = 1.0 if chi <= 1.0 else max(0.0, (config.chi_fail - chi) / (config.chi_fail - 1.0))
    q_geo = 1.0 / (1.0 + (position_sigma_m / config.quality_sigma_ref_m) ** 2)
    return float(min(1.0, max(0.0, q_res * q_geo)))


class SensorCalibration:
    """An online estimate of each sensor's calibration residual, learnt from the actuator.

    Why. After the factory calibration a sensor still reads the field through a gain and
    misalignment error of ~0.7 % and sits ~0.3 mm from its nominal place
    (:class:`ArrayModel`). Under a 1000 µT actuator field that is 5–10 µT per sensor, ten times
    the noise; it is static, so the capsule estimate inherits it as a bias that changes as the
    capsule moves (simulated station: 1.6–2.0 mm and 2.3–2.9° RMS, against 0.4 mm and 0.6°
    with the true calibration). But the actuator is a strong, known, moving source: as it
    rocks and travels, each sensor sees its field from many directions, which is what a
    calibration needs.

    Model. Sensor i reads b_i = (I + E_i) B(s_i + δ_i) ≈ B̂_i + E_i B̂_i + Ĝ_i δ_i, with B̂_i and
    Ĝ_i the field and gradient predicted from the frame's estimate (capsule and corrected
    actuator). The 12 unknowns (E_i, δ_i) per sensor follow from a recursive weighted least
    squares over the frames, with exponential forgetting (``calibration_time_s``) and the
    station's Gaussian prior (σ = ``sensor_scale_sigma_rel`` per entry of E_i,
    ``sensor_position_sigma_m`` per axis of δ_i). Each frame's rows are weighted by the
    noise *and by what the frame's own pose uncertainty does to the prediction*:

        σ_i² = σ_n² + (3|B_c,i|/r_c,i)² σ_p² + |B_c,i|² σ_θ² + (3|B_a,i|/r_a,i)² σ_δc²
               + |B_a,i|² (σ_R² + σ_κa²),

    σ_p, σ_θ the capsule's position and moment-direction σ from the fit, σ_δc, σ_R, σ_κa the
    actuator correction's. Without the capsule terms the calibration of the sensors near the
    capsule absorbs the capsule's own pose error (its moment rocks in step with the actuator
    under RRMA) and feeds it back: measured, 0.76 mm / 1.44° with a 1.85° drift in the second
    half of a run, against 0.52 mm / 0.83° with them. Both E_i and δ_i are needed: with E_i
    alone the gradient errors drive E_i away (6.5 mm).

    Safety. Only TRACKING frames with χ ≤ ``chi_warn`` teach it; each entry is clamped to
    5σ of its prior; :meth:`reset` forgets everything. The readings are corrected as
    b_i' = (I + E_i)⁻¹ (b_i − background_i) + background_i and the sensor positions moved by δ_i
    before each fit.

    Parameters
    ----------
    model : ArrayModel
        The station; the calibration is disabled when either prior σ is 0 (nothing to learn).
    time_constant_s : float
        Forgetting time of the statistics.
    solve_every : int
        Frames between re-solving the 12 × 12 systems (the statistics update every frame).
    enabled : bool
        False: a no-op (readings and positions pass unchanged).
    """

    def __init__(
        self, model: ArrayModel, time_constant_s: float, solve_every: int, enabled: bool = True
    ) -> None:
        self.model = model
        self.enabled = (
            enabled and model.sensor_scale_sigma_rel > 0 and model.sensor_position_sigma_m > 0
        )
        self.time_constant_s = float(time_constant_s)
        self.solve_every = int(solve_every)
        S = model.n_sensors
        if self.enabled:
            sigma = np.array(
                [model.sensor_scale_sigma_rel] * 9 + [model.sensor_position_sigma_m] * 3
            )
        else:
            sigma = np.ones(12)
        self._prior_info = np.diag(1.0 / sigma**2)
        self._limit = 5.0 * sigma
        # The statistics, sensors on the last axis (the layout of the per-frame update).
        # The statistics Σ Hᵀ H / σ² and Σ Hᵀ r / σ² in the compressed layout of
        # :func:`_normal_rows` (sensors on the last axis).
        self._stats = np.zeros((_STAT_ROWS, S))
        self._t = -math.inf
        self._frames = 0
        self.matrix: FloatArray = np.zeros((S, 3, 3))
        """E_i, shape (S, 3, 3)."""
        self.offset_m: FloatArray = np.zeros((S, 3))
        """δ_i, shape (S, 3), m."""
        self._inverse: FloatArray = np.broadcast_to(np.eye(3), (S, 3, 3)).copy()

    def reset(self) -> None:
        """Forget everything learnt."""
        self._stats[:] = 0.0
        self._t = -math.inf
        self._frames = 0
        self.matrix[:] = 0.0
        self.offset_m[:] = 0.0
        self._inverse[:] = np.eye(3)

    def correct(self, B_T: FloatArray) -> FloatArray:
        """Readings with the learnt gain/misalignment undone, shape (S, 3), T."""
        if not self.enabled or self._frames == 0:
            return B_T
        bg = self.model.background_T
        out: FloatArray = bg + np.einsum("sij,sj->si", self._inverse, B_T - bg)
        return out

    def positions_m(self) -> FloatArray:
        """Sensor positions with the learnt offsets, shape (S, 3), m."""
        out: FloatArray = self.model.sensor_positions_m + self.offset_m
        return out

    def learn(
        self,
        t: float,
        B_T: FloatArray,
        sensors: IntArray,
        result: SolveResult,
        centers: FloatArray,
        moments: FloatArray,
    ) -> bool:
        """Add one frame; returns True when the estimate was re-solved (positions moved).

        Parameters
        ----------
        t : float
            Frame time, s.
        B_T : ndarray, shape (S, 3)
            The raw readings (not corrected), T.
        sensors : ndarray of int
            Sensors with a valid, unsaturated reading this frame.
        result : SolveResult
            The accepted fit (its state and covariance).
        centers, moments : ndarray, shape (S, 3)
            The reported actuator pose per sensor.
        """
        if not self.enabled:
            return False
        model = self.model
        state = result.state
        cov = result.covariance
        n = sensors.size
        pos = model.sensor_positions_m[sensors]
        mc = (model.capsule_moment_Am2 * state.capsule_scale) * state.moment_dir
        c, m = mm.corrected_actuator(state, centers[sensors], moments[sensors])
        # Both magnets in one pass of the kernels (rows [0, n) the capsule, [n, 2n) the
        # actuator): the same values as two calls, for half the per-call overhead.
        rs = np.empty((2 * n, 3))
        np.subtract(pos, state.position_m, out=rs[:n])
        np.subtract(pos, c, out=rs[n:])
        ms = np.empty((2 * n, 3))
        ms[:n] = mc
        ms[n:] = m
        rc = rs[:n]
        ra = rs[n:]
        B2 = dipole_field(rs, ms)
        G2 = dipole_field_gradient(rs, ms)
        Bc = B2[:n]
        Ba = B2[n:]
        G = G2[:n] + G2[n:]
        Bh = Bc + Ba
        r = (B_T[sensors] - model.background_T[sensors]) - Bh
        # The frame's own pose uncertainty, as an error of the prediction (class docstring).
        var_p = max(float(np.trace(cov[mm.SLICE_POSITION, mm.SLICE_POSITION])), 0.0) / 3.0
        var_u = max(float(np.trace(cov[mm.SLICE_CHART, mm.SLICE_CHART])), 0.0) / 2.0
        var_o = max(float(np.trace(cov[mm.SLICE_ACT_OFFSET, mm.SLICE_ACT_OFFSET])), 0.0) / 3.0
        var_r = max(float(np.trace(cov[mm.SLICE_ACT_ROTATION, mm.SLICE_ACT_ROTATION])), 0.0) / 3.0
        var_s = max(float(cov[mm.INDEX_ACT_SCALE, mm.INDEX_ACT_SCALE]), 0.0)
        bc2 = (Bc * Bc).sum(axis=1)
        ba2 = (Ba * Ba).sum(axis=1)
        var = (
            model.noise_T**2
            + bc2 * (9.0 * var_p / (rc * rc).sum(axis=1) + var_u)
            + ba2 * (9.0 * var_o / (ra * ra).sum(axis=1) + var_r + var_s)
        )
        forget = math.exp(-max(t - self._t, 0.0) / self.time_constant_s)
        self._t = t
        self._stats *= forget
        rows = _normal_rows(
            np.ascontiguousarray(Bh.T),
            np.ascontiguousarray(G.transpose(1, 2, 0)),
            np.ascontiguousarray(r.T),
            var,
        )
        if sensors.size == model.n_sensors:
            # Every sensor (indices ascending and unique): no gather/scatter needed.
            self._stats += rows
        else:
            self._stats[:, sensors] += rows
        self._frames += 1
        if self._frames % self.solve_every:
            return False
        info, vec = _expand_stats(self._stats)
        theta = np.linalg.solve(self._prior_info + info.transpose(2, 0, 1), vec.T[:, :, None])[
            :, :, 0
        ]
        theta = np.clip(theta, -self._limit, self._limit)
        self.matrix = theta[:, :9].reshape(-1, 3, 3)
        self.offset_m = theta[:, 9:].copy()
        self._inverse = np.linalg.inv(np.eye(3) + self.matrix).astype(np.float64)
        return True


_STAT_ROWS = 84
"""Rows of the compressed calibration statistics (:func:`_normal_rows`)."""


def _normal_rows(Bh: FloatArray, G: FloatArray, r: FloatArray, var: FloatArray) -> FloatArray:
    """One frame's weighted normal equations of the sensor calibration, compressed.

    The rows of sensor i are H_i (3 × 12: row a holds B̂ in columns 3a..3a+2 and row a of Ĝ
    in columns 9..11), so Hᵀ H / σ² is made of 3 × 3 blocks: the three diagonal blocks of the
    E part are the same B̂ B̂ᵀ/σ², the blocks between different rows a are zero, and the rest
    are B̂ ⊗ Ĝ products. Only the distinct blocks are formed and accumulated (84 numbers per
    sensor instead of 156); :func:`_expand_stats` rebuilds the full matrices. Each entry is
    the same product, and the Ĝ–Ĝ block the same sum in the same order (a = 0, 1, 2), as in
    the dense ``einsum("sai,saj->sij", H / σ², H)`` and ``einsum("sai,sa->si", H / σ², r)``,
    and every entry goes through the same forgetting recurrence, so the rebuilt statistics
    are identical to the dense ones.

    Parameters
    ----------
    Bh : ndarray, shape (3, n)
        Predicted field per sensor, T.
    G : ndarray, shape (3, 3, n)
        Predicted field gradient per sensor, ``G[a, l] = ∂B_a/∂r_l``, T/m.
    r : ndarray, shape (3, n)
        Reading minus prediction, T.
    var : ndarray, shape (n,)
        Row variance per sensor, T².

    Returns
    -------
    ndarray, shape (84, n)
        Rows 0–8: B̂_k B̂_l/σ² (k, l); 9–35: B̂_k Ĝ_al/σ² (a, k, l), the E–δ blocks;
        36–62: Ĝ_ak B̂_l/σ² (a, k, l), the δ–E blocks; 63–71: Σ_a Ĝ_ak Ĝ_al/σ² (k, l);
        72–80: B̂_k r_a/σ² (a, k); 81–83: Σ_a Ĝ_ak r_a/σ² (k).
    """
    n = Bh.shape[1]
    Bw = Bh / var
    Gw = G / var
    out = np.empty((_STAT_ROWS, n))
    np.multiply(Bw[:, None, :], Bh[None, :, :], out=out[0:9].reshape(3, 3, n))
    np.multiply(Bw[None, :, None, :], G[:, None, :, :], out=out[9:36].reshape(3, 3, 3, n))
    np.multiply(Gw[:, :, None, :], Bh[None, None, :, :], out=out[36:63].reshape(3, 3, 3, n))
    gg = out[63:72].reshape(3, 3, n)
    np.multiply(Gw[0, :, None, :], G[0, None, :, :], out=gg)
    gg += Gw[1, :, None, :] * G[1, None, :, :]
    gg += Gw[2, :, None, :] * G[2, None, :, :]
    np.multiply(r[:, None, :], Bw[None, :, :], out=out[72:81].reshape(3, 3, n))
    gr = out[81:84]
    np.multiply(Gw[0], r[0], out=gr)
    gr += Gw[1] * r[1]
    gr += Gw[2] * r[2]
    return out


def _expand_stats(stats: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The full statistics from the compressed ones (:func:`_normal_rows`).

    Returns
    -------
    info : ndarray, shape (12, 12, S)
        Σ Hᵀ H / σ² per sensor.
    vec : ndarray, shape (12, S)
        Σ Hᵀ r / σ² per sensor.
    """
    S = stats.shape[1]
    info = np.zeros((12, 12, S))
    bb = stats[0:9].reshape(3, 3, S)
    for a in range(3):
        info[3 * a : 3 * a + 3, 3 * a : 3 * a + 3] = bb
    info[0:9, 9:12] = stats[9:36].reshape(9, 3, S)
    info[9:12, 0:9] = stats[36:63].reshape(3, 3, 3, S).transpose(1, 0, 2, 3).reshape(3, 9, S)
    info[9:12, 9:12] = stats[63:72].reshape(3, 3, S)
    vec = np.empty((12, S))
    vec[0:9] = stats[72:81]
    vec[9:12] = stats[81:84]
    return info, vec


@dataclasses.dataclass(frozen=True)
class _Fit:
    """A solve and what it was made on."""

    result: SolveResult
    problem: mm.Problem


class Tracker:
    """Tracks the capsule frame by frame (module docstring).

    Parameters
    ----------
    model : ArrayModel
        The station.
    config : TrackerConfig, optional
        Settings (defaults if omitted).

    Attributes
    ----------
    last_failure : str or None
        Why this frame's warm fit (or search) was rejected, if it was (diagnostics).
    """

    def __init__(self, model: ArrayModel, config: TrackerConfig | None = None) -> None:
        # Imported here: the heading and velocity estimators are separate modules with their
        # own owners, and the tracker is their only user in this package.
        from algorithms.localization.heading import HeadingEstimator
        from algorithms.localization.velocity import VelocityFilter

        self.model = model
        self.config = config or TrackerConfig()
        self._model = model
        self._calibration = SensorCalibration(
            model,
            self.config.calibration_time_s,
            self.config.calibration_solve_every,
            self.config.self_calibration,
        )
        self._grid = SearchGrid.from_config(self.config)
        self._workspace = (
            np.asarray(self.config.workspace_min_m),
            np.asarray(self.config.workspace_max_m),
        )
        self._station_prior = ActuatorPrior.from_model(model)
        self._drift_rate = self._station_prior.covariance / self.config.actuator_drift_time_s
        self._heading = HeadingEstimator(
            window_s=self.config.heading_window_s, min_sweep_deg=self.config.heading_min_sweep_deg
        )
        self._velocity = VelocityFilter(window_s=self.config.velocity_window_s)
        self.last_failure: str | None = None
        self._frame: tuple[FloatArray, IntArray] = (np.zeros((0, 3)), np.zeros(0, dtype=np.intp))
        self.reset()

    def hint_direction(self, direction: np.ndarray) -> None:
        """Tell the heading estimator which way the lumen runs (the sign of the heading)."""
        self._heading.set_direction_hint(direction)

    def reset(self) -> None:
        """Forget the track, the actuator correction, the learnt sensor calibration, the
        heading and the velocity."""
        self._state: PoseState | None = None
        self._t_good = -math.inf
        self._sigma_good = 0.0
        self._t_last = -math.inf
        self._t_search = -math.inf
        self._lost = False
        self._prior = self._station_prior
        self._last: Estimate | None = None
        self._velocity_now = np.zeros(3)
        self._heading.reset()
        self._velocity.reset()
        self._calibration.reset()
        self._model = self.model
        self.last_failure = None

    @property
    def calibration(self) -> SensorCalibration:
        """The online sensor calibration (its current E_i and δ_i)."""
        return self._calibration

    @property
    def actuator_prior(self) -> ActuatorPrior:
        """The actuator correction as the tracker currently knows it."""
        return self._prior

    # ------------------------------------------------------------------ the frame
    def update(
        self,
        t_s: float,
        B_T: ArrayLike,
        usable: ArrayLike,
        actuator_center_m: ArrayLike,
        actuator_moment_Am2: ArrayLike,
    ) -> Estimate:
        """Localize the capsule in one frame.

        Parameters
        ----------
        t_s : float
            Frame time, s; strictly increasing from call to call.
        B_T : array_like, shape (S, 3)
            Raw readings in the array frame (background included), T.
        usable : array_like of bool, shape (S,)
            Sensors whose reading is valid (``MagFrame.usable``).
        actuator_center_m, actuator_moment_Am2 : array_like, shape (S, 3) or (3,)
            The actuator's centre and moment as the arm and motor report them, at each
            sensor's sample instant (or one pose for all), m and A·m².

        Returns
        -------
        Estimate
            ``solve_time_s`` is 0: the caller, who owns the clock, fills it in.

        Raises
        ------
        ValueError
            On wrong shapes, a non-finite time or actuator pose, or a time that does not
            increase.
        """
        estimate = self._localize(t_s, B_T, usable, actuator_center_m, actuator_moment_Am2)
        if self.last_failure is not None:
            estimate = dataclasses.replace(estimate, failure=self.last_failure)
        return estimate

    def _localize(
        self,
        t_s: float,
        B_T: ArrayLike,
        usable: ArrayLike,
        actuator_center_m: ArrayLike,
        actuator_moment_Am2: ArrayLike,
    ) -> Estimate:
        t, raw, mask, centers, moments = self._validate(
            t_s, B_T, usable, actuator_center_m, actuator_moment_Am2
        )
        self._t_last = t
        self.last_failure = None
        with np.errstate(invalid="ignore"):
            ok = mask & np.isfinite(raw).all(axis=1)
            ok &= np.abs(np.where(np.isfinite(raw), raw, 0.0)).sum(axis=1) < self.model.full_scale_T
        sensors = np.flatnonzero(ok).astype(np.intp)
        masked = np.where(ok[:, None], raw, 0.0)
        B = self._calibration.correct(masked)
        self._frame = (raw, sensors)
        if sensors.size < self.config.min_sensors:
            self.last_failure = f"{sensors.size} usable sensors"
            return self._stale(t, Status.NO_DATA, math.nan, int(sensors.size), 0, centers, moments)

        prior = self._prior_at(t)
        iterations = 0
        if self._state is not None and not self._lost:
            fit = self._warm_fit(self._state, t, B, masked, ok, sensors, centers, moments, prior)
            iterations += fit.result.iterations
            failure = self._check(fit, t, centers, jump=True)
            if failure is None:
                return self._accept(t, fit, centers, moments, None, iterations)
            self.last_failure = failure
            found, its = self._search(t, B, sensors, centers, moments, prior)
            iterations += its
            if found is not None:
                return self._accept(t, found, centers, moments, Status.REINITIALISED, iterations)
            self._lost = True
            self._t_search = t
            return self._stale(
                t,
                Status.LOST,
                fit.result.rms_residual_T,
                int(sensors.size),
                iterations,
                centers,
                moments,
            )

        # No track: lost, or nothing yet.
        residual = math.nan
        if self._state is not None:
            fit = self._solve(B, sensors, centers, moments, self._state, prior, cold=False)
            iterations += fit.result.iterations
            residual = fit.result.rms_residual_T
            failure = self._check(fit, t, centers, jump=True)
            if failure is None:
                return self._accept(t, fit, centers, moments, Status.REINITIALISED, iterations)
            self.last_failure = failure
        if t - self._t_search >= self.config.reinit_interval_s:
            self._t_search = t
            found, its = self._search(t, B, sensors, centers, moments, prior)
            iterations += its
            if found is not None:
                status = Status.INITIALISED if self._last is None else Status.REINITIALISED
                return self._accept(t, found, centers, moments, status, iterations)
        elif self.last_failure is None:
            self.last_failure = "lost; next global search due later"
        self._lost = True
        if t - self._t_good > self.config.calibration_reset_after_lost_s:
            # Long lost: if the learnt calibration is to blame, start it over (it is relearnt
            # within a calibration time once tracking resumes).
            self._calibration.reset()
            self._model = self.model
        return self._stale(
            t, Status.LOST, residual, int(sensors.size), iterations, centers, moments
        )

    # ------------------------------------------------------------------ steps
    def _validate(
        self,
        t_s: float,
        B_T: ArrayLike,
        usable: ArrayLike,
        actuator_center_m: ArrayLike,
        actuator_moment_Am2: ArrayLike,
    ) -> tuple[float, FloatArray, NDArray[np.bool_], FloatArray, FloatArray]:
        S = self.model.n_sensors
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s: expected a finite time, got {t_s!r}")
        if t <= self._t_last:
            raise ValueError(f"t_s: expected increasing times, got {t} after {self._t_last}")
        B = np.asarray(B_T, dtype=float)
        if B.shape != (S, 3):
            raise ValueError(f"B_T: expected shape ({S}, 3), got {B.shape}")
        mask = np.asarray(usable)
        if mask.shape != (S,) or mask.dtype != np.bool_:
            raise ValueError(f"usable: expected a boolean array of shape ({S},)")
        centers = mm.as_per_sensor(
            np.asarray(actuator_center_m, dtype=float), S, "actuator_center_m"
        )
        moments = mm.as_per_sensor(
            np.asarray(actuator_moment_Am2, dtype=float), S, "actuator_moment_Am2"
        )
        return t, B, mask, centers, moments

    def _prior_at(self, t: float) -> ActuatorPrior:
        """The carried actuator prior, widened by the random walk since the last good frame."""
        if self._prior is self._station_prior or not math.isfinite(self._t_good):
            return self._prior
        cov = self._prior.covariance + self._drift_rate * max(t - self._t_good, 0.0)
        if np.any(np.diag(cov) > np.diag(self._station_prior.covariance)):
            return ActuatorPrior._trusted(self._prior.mean, self._station_prior.covariance)
        return ActuatorPrior._trusted(self._prior.mean, cov)

    def _solve(
        self,
        B: FloatArray,
        sensors: IntArray,
        centers: FloatArray,
        moments: FloatArray,
        start: PoseState,
        prior: ActuatorPrior,
        cold: bool,
    ) -> _Fit:
        cfg = self.config
        problem = mm.Problem(
            self._model,
            B,
            sensors,
            centers,
            moments,
            cfg.refine_capsule_moment,
            cfg.capsule_moment_sigma_rel,
            prior,
            pose_checked=True,  # by _validate
        )
        problem.set_weights(start)
        iterations = cfg.max_iterations_cold if cold else cfg.max_iterations_warm
        return _Fit(solve_problem(problem, start, iterations), problem)

    def _warm_fit(
        self,
        state: PoseState,
        t: float,
        B: FloatArray,
        masked: FloatArray,
        ok: NDArray[np.bool_],
        sensors: IntArray,
        centers: FloatArray,
        moments: FloatArray,
        prior: ActuatorPrior,
    ) -> _Fit:
        cfg = self.config
        if cfg.use_subarray:
            predicted = state.position_m + self._velocity_now * (t - self._t_good)
            c, m = mm.corrected_actuator(state, centers, moments)
            moment = self.model.capsule_moment_Am2 * state.capsule_scale
            if np.isfinite(predicted).all():
                # Everything else is checked already (the frame's inputs in _validate, the
                # state by the last _check): skip the public function's re-validation.
                chosen = select_checked(
                    self._model,
                    ok,
                    predicted,
                    state.moment_dir,
                    c,
                    m,
                    cfg.subarray_size,
                    cfg.subarray_min,
                    cfg.saturation_fraction,
                    cfg.dominance_ratio,
                    masked,
                    moment,
                )
            else:
                chosen = select_subarray(
                    self._model,
                    ok,
                    predicted,
                    state.moment_dir,
                    c,
                    m,
                    size=cfg.subarray_size,
                    min_count=cfg.subarray_min,
                    saturation_fraction=cfg.saturation_fraction,
                    dominance_ratio=cfg.dominance_ratio,
                    measured_T=masked,
                    capsule_moment_Am2=moment,
                )
            if chosen.size >= cfg.min_sensors:
                sensors = chosen
        return self._solve(B, sensors, centers, moments, state, prior, cold=False)

    def _search(
        self,
        t: float,
        B: FloatArray,
        sensors: IntArray,
        centers: FloatArray,
        moments: FloatArray,
        prior: ActuatorPrior,
    ) -> tuple[_Fit | None, int]:
        """The global search with the carried prior, then with the station's prior."""
        iterations = 0
        priors = [(prior, self._state)]
        if prior is not self._station_prior:
            priors.append((self._station_prior, None))
        for attempt_prior, start in priors:
            result = global_search(
                self._model,
                B,
                sensors,
                centers,
                moments,
                self.config,
                self._grid,
                attempt_prior,
                start,
            )
            if result is None:
                continue
            iterations += result.iterations
            problem = mm.Problem(
                self._model,
                B,
                sensors,
                centers,
                moments,
                self.config.refine_capsule_moment,
                self.config.capsule_moment_sigma_rel,
                attempt_prior,
            )
            problem.set_weights(result.state)
            fit = _Fit(result, problem)
            failure = self._check(fit, t, centers, jump=False)
            if failure is None:
                if attempt_prior is self._station_prior:
                    self._prior = self._station_prior
                return fit, iterations
            self.last_failure = f"search: {failure}"
        return None, iterations

    def _check(self, fit: _Fit, t: float, centers: FloatArray, jump: bool) -> str | None:
        """None if the fit passes every check of the module docstring, else the reason."""
        cfg = self.config
        r = fit.result
        state = r.state
        p = state.position_m
        if not (math.isfinite(r.chi2) and np.isfinite(p).all()):
            return "non-finite fit"
        if r.chi > cfg.chi_fail:
            return f"residual χ = {r.chi:.2f} > {cfg.chi_fail}"
        # Before the unphysical checks: a "capsule" fitted to data that hold none wanders off
        # anywhere (typically out of the workspace), and the reason to give is that there is
        # no capsule, not where the fit wandered to.
        with_capsule, without = mm.detection_chi2(fit.problem, state)
        if without - with_capsule < cfg.detection_chi2:
            return "no capsule in the data"
        lo, hi = self._workspace
        if np.any(p < lo) or np.any(p > hi):
            return "outside the workspace"
        actuator_centre = centers.mean(axis=0) + state.actuator_offset_m
        if np.linalg.norm(p - actuator_centre) < cfg.keep_out_radius_m:
            return "inside the actuator"
        if np.any(mm.correction_in_sigmas(state, self.model) > cfg.max_actuator_sigmas):
            return "actuator correction beyond its prior"
        if cfg.refine_capsule_moment and not 0.5 <= state.capsule_scale <= 2.0:
            return f"capsule moment scale {state.capsule_scale:.2f}"
        if jump and self._state is not None:
            allowed = self._jump_allowance(t, r.position_sigma_m)
            moved = float(np.linalg.norm(p - self._state.position_m))
            if moved > allowed:
                return f"jump of {moved * 1e3:.1f} mm (allowed {allowed * 1e3:.1f} mm)"
        return None

    def _jump_allowance(self, t: float, sigma_now_m: float) -> float:
        """How far the estimate may move from the last good one: the distance the capsule can
        travel, the margin, and 3σ of the two estimates' position uncertainty (a first
        estimate from the global search can be millimetres off)."""
        cfg = self.config
        sigma = math.hypot(self._sigma_good, sigma_now_m)
        return cfg.max_speed_m_s * (t - self._t_good) + cfg.jump_margin_m + 3.0 * sigma

    def _accept(
        self,
        t: float,
        fit: _Fit,
        centers: FloatArray,
        moments: FloatArray,
        status: Status | None,
        iterations: int,
    ) -> Estimate:
        cfg = self.config
        r = fit.result
        state = r.state
        n_used = int(r.sensors.size)
        sigma_p = r.position_sigma_m
        if status is None:
            degraded = (
                r.chi > cfg.chi_warn
                or n_used < cfg.degraded_sensors
                or not r.converged
                or sigma_p > cfg.degraded_sigma_m
            )
            status = Status.DEGRADED if degraded else Status.TRACKING
        else:
            # A re-initialisation that moved the estimate starts a new track.
            if self._state is not None:
                allowed = self._jump_allowance(t, sigma_p)
                if np.linalg.norm(state.position_m - self._state.position_m) > allowed:
                    self._heading.reset()
                    self._velocity.reset()
        self._state = state
        self._t_good = t
        self._sigma_good = sigma_p if math.isfinite(sigma_p) else 0.0
        self._lost = False
        try:
            block = r.covariance[mm.SLICE_ACT_OFFSET.start : mm.INDEX_ACT_SCALE + 1]
            block = block[:, mm.SLICE_ACT_OFFSET.start : mm.INDEX_ACT_SCALE + 1]
            self._prior = ActuatorPrior._trusted(mm.correction_vector(state), block)
        except ValueError:
            self._prior = self._station_prior
        if status is Status.TRACKING and r.chi <= cfg.chi_warn:
            raw, usable_sensors = self._frame
            if self._calibration.learn(t, raw, usable_sensors, r, centers, moments):
                self._model = dataclasses.replace(
                    self.model, sensor_positions_m=self._calibration.positions_m()
                )
        velocity = np.asarray(self._velocity.update(t, state.position_m), dtype=float)
        heading = self._heading.update(t, state.moment_dir, velocity).heading
        self._velocity_now = velocity
        c, m = mm.corrected_actuator(state, centers, moments)
        estimate = Estimate(
            t_s=t,
            position_m=_frozen(state.position_m),
            moment_dir=_frozen(state.moment_dir),
            heading=None if heading is None else _frozen(heading),
            velocity_m_s=_frozen(velocity),
            residual_T=r.rms_residual_T,
            quality=quality_of(r.chi, sigma_p, cfg),
            status=status,
            sensors_used=n_used,
            solve_time_s=0.0,
            actuator_position_m=_frozen(c.mean(axis=0)),
            actuator_moment_Am2=_frozen(m.mean(axis=0)),
            iterations=iterations,
        )
        self._last = estimate
        return estimate

    def _stale(
        self,
        t: float,
        status: Status,
        residual_T: float,
        sensors_used: int,
        iterations: int,
        centers: FloatArray,
        moments: FloatArray,
    ) -> Estimate:
        """The last good estimate, re-stamped with quality 0 (NaN pose if there is none)."""
        if self._last is not None:
            return dataclasses.replace(
                self._last,
                t_s=t,
                status=status,
                quality=0.0,
                residual_T=residual_T,
                sensors_used=sensors_used,
                iterations=iterations,
                solve_time_s=0.0,
            )
        nan3 = _frozen(np.full(3, np.nan))
        correction = self._state or PoseState.start(np.zeros(3), np.array([1.0, 0.0, 0.0]))
        c, m = mm.corrected_actuator(correction, centers, moments)
        return Estimate(
            t_s=t,
            position_m=nan3,
            moment_dir=nan3,
            heading=None,
            velocity_m_s=_frozen(np.zeros(3)),
            residual_T=residual_T,
            quality=0.0,
            status=status,
            sensors_used=sensors_used,
            solve_time_s=0.0,
            actuator_position_m=_frozen(c.mean(axis=0)),
            actuator_moment_Am2=_frozen(m.mean(axis=0)),
            iterations=iterations,
        )


def _frozen(value: FloatArray) -> FloatArray:
    out = np.array(value, dtype=float)
    out.setflags(write=False)
    return out
