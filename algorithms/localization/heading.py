"""Capsule heading from the recent moment directions (normal-vector fitting, ref §2.4).

The capsule's ring is magnetised across its axis, so its moment m̂ is ⟂ the capsule axis ĥ,
and rolling sweeps m̂ in the plane ⟂ ĥ. Over a window of moment estimates, ĥ is the normal of
that plane: the eigenvector of the smallest eigenvalue of S = Σ w_k m̂_k m̂_kᵀ (NVF). A dipole
fit alone gives 5 DoF (the roll about m̂ is invisible), so this is what supplies the sixth.
The weights w_k rise linearly from 0 at the start of the window to 1 now: the mean age of the
data is a third of the window instead of a half, which matters in a bend (the axis turns
while the window fills), at the cost of N_eff = (Σw)²/Σw² = 3N/4 samples' worth of noise
averaging. In oracle runs through the scenario tubes (true poses plus 0.5° moment noise) this
cut the RRMA/CRMA heading RMSE by about a quarter (e.g. tube-no3 RRMA 2.7° → 1.9°).

Conditioning. With eigenvalues λ1 ≥ λ2 ≥ λ3 of S / Σw, λ2 measures how far the moment spread
within its plane and λ3 is (mostly) the estimation noise out of it. The swept angle is
reported as the arc α of a *uniformly* swept moment with the same in-plane spread,
(λ2 − λ3)/(λ1 − λ3) = (1/2 − sinc)/(1/2 + sinc) with sinc = sin α / (2α): 0 for a still moment,
≈ 25° for a ±10° sinusoidal rock (≈ 2.45 A for small amplitudes A: a sinusoid dwells at its
ends), ≈ 74° for ±30°, ≈ 134° for ±90°, and 180° (saturated: S cannot tell m̂ from −m̂) for a
half turn. Unlike the largest angle between any two samples it is not inflated by one bad
moment estimate, and it tracks what the fit's error depends on: for moments with white noise
of σ_m (rad) per axis, first-order perturbation of S gives an rms error of the normal of
about σ_m sqrt((1/λ1 + 1/λ2) / N_eff) (eigenvalues of S / Σw) — 0.2° for σ_m = 1° and a ±90°
rock at 100 Hz over 1 s, but unbounded as λ2 → 0. Making the normal ⟂ to the current
(noisy) moment then adds that moment's own σ_m, which dominates.

Sign convention. The fit gives ±ĥ, and the motion cannot fix it once and for all: backward AP
and the withdrawal (TF) move the capsule backward along its axis, and under RRMA the sense of
rotation alternates. But the capsule does not turn round inside the lumen. So:

* the heading is the capsule axis direction that **continuity** keeps (ĥ·ĥ_prev > 0);
* its sign is **initialised from the motion**: the first time the velocities fill the
  window (≥ 90 % of it) and ≥ 80 % of them move the same way along the axis faster than
  ``min_speed_m_s``, the heading points that way (the capsule is assumed to start by moving
  forward, as in the insertion). A single fast velocity is not enough: the first velocities
  after a start are nearly as noisy as differences, and a capsule settling at the start
  slips back and forth. Before that the heading carries a provisional sign (along the
  velocity of the moment it was first known, else arbitrary; then kept by continuity),
  which that first motion may flip once (:attr:`HeadingEstimator.sign_known` says which);
* after that it never flips by itself; :meth:`HeadingEstimator.reset` starts over.

No rolling (DMA). The moment barely moves, the plane is undefined, and the heading falls back
to the motion while the capsule moves faster than ``min_speed_m_s``: the principal line of the
window's velocities, weighted by speed and recency (Σ w v vᵀ/|v|: a reversal does not
cancel, one wild velocity does not dominate), made ⟂ to the current moment. It is used only
if the motion is sustained (at least half the window's velocities above the threshold,
spanning at least half the window) and along one line (≥ 90 % of that sum on it): a burst of
velocity noise while stopped is neither, nor are the differencing-grade first velocities
after a start or a gap. Otherwise the last heading from the fit or the motion is held,
re-orthogonalised to the current moment. Every heading returned is a unit vector ⟂ to the
current moment, as the true axis is.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_INITIAL_CAPACITY = 256
"""Rows of the sample buffer to start with (the default 1 s window at 100 Hz holds 101); it
doubles when a window holds more."""
_MIN_FIT_SAMPLES = 3
"""Fewest moments for a plane fit (two moments define a plane, but with no check at all)."""
_MIN_MOTION_PERP = 0.2
"""Smallest component ⟂ to the moment that a unit motion direction must keep to say where the
axis is (motion within ~12° of the moment says nothing about the roll about it)."""
_MIN_MOVING_FRACTION = 0.5
"""Share of the window's velocity samples that must exceed the speed threshold for the motion
to give the axis: the motion must be sustained, not a burst of velocity noise."""
_MIN_SPAN_FRACTION = 0.5
"""Least time span, as a share of the window, of the velocities that set a sign or an axis."""
_SIGN_SPAN_FRACTION = 0.9
"""Least time span, as a share of the window, of the velocities that set the sign."""
_SIGN_AGREEMENT = 0.8
"""Share of those velocities that must go the same way along the axis, faster than the
speed threshold, to set the sign."""
_MIN_LINEARITY = 0.9
"""Least share of Σ w v vᵀ/|v| along its principal direction for that line to be the axis:
the velocities within ~18° rms of one line (1 − share ≈ 2 (σ_v/V)², so about V ≥ 4.5 σ_v).
Slower, noisier motion would replace a good held axis with a worse one: in the stalled DMA
oracle runs (colon-200, tube-no4: the capsule crawls at 1–2 mm/s) 0.8 let 13° RMSE through
and 0.9 gives ~2°, while 0.97 never let such a crawl set the sign at all."""
_DEGENERATE = 1e-6
"""Norm below which a projected vector has no usable direction."""
_NO_VELOCITY = (math.nan, math.nan, math.nan)
"""Velocity row of a sample given without one."""

# Equivalent-uniform-arc table: the ratio (λ2 − λ3)/(λ1 − λ3) of an arc α swept uniformly,
# monotonic on [0, π]; _sweep_deg inverts it by linear interpolation.
_ARC = np.linspace(0.0, np.pi, 721)
_SINC = 0.5 * np.sinc(_ARC / np.pi)  # sin α / (2α); np.sinc(x) = sin(πx)/(πx)
_RATIO = (0.5 - _SINC) / (0.5 + _SINC)
_ARC_DEG_LIST: list[float] = np.degrees(_ARC).tolist()
_RATIO_LIST: list[float] = _RATIO.tolist()

Vec3 = tuple[float, float, float]


_MOTION_MAX_TURN_COSINE = math.cos(math.radians(30.0))
"""A heading from the motion may differ from the last good heading by at most 30°."""
_HINT_MIN_COSINE = 0.5
"""A direction hint sets the sign only if it lies within 60° of the fitted axis."""


def sweep_from_eigenvalues(eigenvalues: FloatArray) -> float:
    """Equivalent uniformly swept arc of a set of moments, deg, from the eigenvalues of S.

    Parameters
    ----------
    eigenvalues : ndarray, shape (3,)
        Eigenvalues of S = Σ w_k m̂_k m̂_kᵀ, any order, any positive scale.

    Returns
    -------
    float
        The arc in [0, 180] deg (see the module docstring).
    """
    lam = np.sort(np.asarray(eigenvalues, dtype=float))
    if lam.shape != (3,) or not np.all(np.isfinite(lam)) or lam[2] <= 0.0:
        raise ValueError(f"eigenvalues must be 3 finite values, the largest > 0, got {lam!r}")
    small, mid, large = lam.tolist()
    return _sweep_deg(small, mid, large)


def _sweep_deg(small: float, mid: float, large: float) -> float:
    """:func:`sweep_from_eigenvalues` for ascending eigenvalues (hot path, no checks)."""
    spread = large - small
    ratio = max(mid - small, 0.0) / spread if spread > 0.0 else 0.0
    if ratio >= 1.0:
        return 180.0
    i = bisect.bisect_right(_RATIO_LIST, ratio) - 1
    r0, r1 = _RATIO_LIST[i], _RATIO_LIST[i + 1]
    a0, a1 = _ARC_DEG_LIST[i], _ARC_DEG_LIST[i + 1]
    return a0 + (a1 - a0) * (ratio - r0) / (r1 - r0)


@dataclass(frozen=True)
class HeadingResult:
    """One heading estimate.

    Attributes
    ----------
    heading : ndarray, shape (3,), or None
        Unit capsule axis (sign: see the module docstring), ⟂ the current moment; None while
        nothing is known.
    sweep_deg : float
        Equivalent arc the moment swept within the window, deg (conditioning of the fit).
    source : str
        "nvf" (plane fit), "motion" (velocity direction made ⟂ to the moment), "held" (last
        heading re-orthogonalised to the current moment) or "none".
    """

    heading: FloatArray | None
    sweep_deg: float
    source: str


class HeadingEstimator:
    """Heading from the moments of the last ``window_s``, with the motion as fallback.

    Parameters
    ----------
    window_s : float
        Window of moment (and velocity) samples, s. It should span at least one RRMA rocking
        period, so that the whole arc is in it (1 s at the default 1 Hz).
    min_sweep_deg : float
        Smallest equivalent arc (see :func:`sweep_from_eigenvalues`) for which the plane fit
        is used; ref §2.4 suggests 30–45°.
    min_speed_m_s : float
        Speed above which the velocity is trusted for a direction (the fallback and the sign).
        It should sit above the velocity noise of the filter feeding it (0.4 mm/s per axis
        for :class:`~algorithms.localization.velocity.VelocityFilter` at its default window and
        0.3 mm position noise); the sustained-motion rule keeps noise bursts out at 1 mm/s.
    """

    def __init__(
        self, window_s: float = 1.0, min_sweep_deg: float = 30.0, min_speed_m_s: float = 1e-3
    ) -> None:
        if not np.isfinite(window_s) or window_s <= 0.0:
            raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
        if not np.isfinite(min_sweep_deg) or not 0.0 < min_sweep_deg < 180.0:
            raise ValueError(f"min_sweep_deg must be in (0, 180), got {min_sweep_deg!r}")
        if not np.isfinite(min_speed_m_s) or min_speed_m_s < 0.0:
            raise ValueError(f"min_speed_m_s must be >= 0, got {min_speed_m_s!r}")
        self.window_s = float(window_s)
        self.min_sweep_deg = float(min_sweep_deg)
        self.min_speed_m_s = float(min_speed_m_s)
        self._t = np.empty(_INITIAL_CAPACITY)
        self._m = np.empty((_INITIAL_CAPACITY, 3))
        self._v = np.empty((_INITIAL_CAPACITY, 3))  # NaN rows: no velocity given
        self._start = 0
        self._end = 0
        self._heading: Vec3 | None = None  # the last output (continuity)
        self._reference: Vec3 | None = None  # the last output from the fit or the motion
        self._last_t = -math.inf
        self._sign_known = False
        self._hint: Vec3 | None = None

    def set_direction_hint(self, direction: FloatArray) -> None:
        """Fix the sign from a known direction of the lumen instead of waiting for motion.

        At the start of an insertion the operator knows which way the lumen runs; with the hint
        the first fitted axis takes the sign with ``axis · direction > 0`` and the sign is known
        from then on (continuity keeps it). A hint ⟂ to the axis says nothing and is ignored.

        Parameters
        ----------
        direction : ndarray, shape (3,)
            Any vector pointing roughly forward along the lumen.
        """
        x, y, z = _finite3(direction, "direction")
        norm = math.sqrt(x * x + y * y + z * z)
        if norm == 0.0:
            raise ValueError("direction must not be zero")
        self._hint = (x / norm, y / norm, z / norm)

    def reset(self) -> None:
        """Forget the samples, the heading and its sign."""
        self._start = self._end = 0
        self._heading = self._reference = None
        self._sign_known = False
        self._last_t = -math.inf

    @property
    def sign_known(self) -> bool:
        """Whether the heading's sign has been set from the motion (else it is provisional)."""
        return self._sign_known

    def update(
        self, t_s: float, moment_dir: FloatArray, velocity_m_s: FloatArray | None
    ) -> HeadingResult:
        """Add the moment estimate of one frame and return the heading.

        Parameters
        ----------
        t_s : float
            Time of the estimate, s; strictly later than the previous one.
        moment_dir : ndarray, shape (3,)
            Estimated capsule moment direction (any non-zero length; normalised here).
        velocity_m_s : ndarray, shape (3,), or None
            Capsule velocity, m/s, or None when unknown.

        Returns
        -------
        HeadingResult
        """
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        mx, my, mz = _finite3(moment_dir, "moment_dir")
        m_norm = math.sqrt(mx * mx + my * my + mz * mz)
        if m_norm == 0.0:
            raise ValueError("moment_dir must not be zero")
        m: Vec3 = (mx / m_norm, my / m_norm, mz / m_norm)
        v: Vec3 | None = None
        if velocity_m_s is not None:
            v = _finite3(velocity_m_s, "velocity_m_s")
        if t <= self._last_t:
            raise ValueError(f"t_s must increase: got {t} after {self._last_t}")
        self._append(t, m, v)
        times = self._t[self._start : self._end]
        self._start += int(np.searchsorted(times, t - self.window_s, side="left"))

        moments = self._m[self._start : self._end]
        sweep = 0.0
        if moments.shape[0] >= _MIN_FIT_SAMPLES:
            w = self._recency(self._t[self._start : self._end])
            lam, vec = np.linalg.eigh((moments * w[:, None]).T @ moments)  # ascending
            small, mid, large = lam.tolist()
            sweep = _sweep_deg(small, mid, large)
            if sweep > self.min_sweep_deg:
                c0, c1, c2 = vec[:, 0].tolist()
                axis = _perp_unit((c0, c1, c2), m)
                if axis is not None:
                    return self._commit(axis, v, sweep, "nvf")

        if v is not None and math.sqrt(_dot(v, v)) > self.min_speed_m_s:
            axis = self._motion_axis(m)
            # The capsule's axis follows the lumen, which does not turn by tens of degrees
            # between two fits: a motion axis far from the last good heading is velocity
            # noise (a slow capsule high above the array), not a bend.
            if axis is not None and (
                self._reference is None
                or abs(_dot(axis, self._reference)) >= _MOTION_MAX_TURN_COSINE
            ):
                return self._commit(axis, v, sweep, "motion")

        if self._reference is None:
            return HeadingResult(None, sweep, "none")
        # Project the last *good* heading, not the last output, so that holding for a long time
        # does not random-walk with the moment noise.
        held = _perp_unit(self._reference, m)
        if held is None:
            # The held axis is (anti)parallel to the moment: any ⟂ direction is as good.
            held = _any_perp(m)
        self._heading = held
        return HeadingResult(np.array(held), sweep, "held")

    # ------------------------------------------------------------------ internals
    def _commit(self, axis: Vec3, v: Vec3 | None, sweep: float, source: str) -> HeadingResult:
        """Sign ``axis`` (continuity, or the motion while the sign is unknown) and keep it."""
        flip = False
        sign = 0.0
        if not self._sign_known and self._hint is not None:
            along = _dot(axis, self._hint)
            if abs(along) > _HINT_MIN_COSINE:
                sign = 1.0 if along > 0.0 else -1.0
        if sign == 0.0 and not self._sign_known and v is not None:
            sign = self._sign_from_motion(axis)
        if sign != 0.0:
            self._sign_known = True
            flip = sign < 0.0
        elif self._heading is not None:
            flip = _dot(axis, self._heading) < 0.0
        elif v is not None:
            # The very first (provisional) sign: along the newest velocity, if any.
            flip = _dot(axis, v) < 0.0
        if flip:
            axis = (-axis[0], -axis[1], -axis[2])
        self._heading = self._reference = axis
        return HeadingResult(np.array(axis), sweep, source)

    def _sign_from_motion(self, axis: Vec3) -> float:
        """+1 or −1 if the window's velocities say the capsule moves along ±``axis``, else 0.

        The motion must fill (nearly) the whole window and most of it must go one way faster
        than ``min_speed_m_s``: the first velocities after a start come from a handful of
        samples and are as noisy as differences, a capsule settling or slipping at the start
        rocks back and forth, and neither must fix the sign for good.
        """
        v, t = self._known_velocities()
        if t.shape[0] < _MIN_FIT_SAMPLES or t[-1] - t[0] < _SIGN_SPAN_FRACTION * self.window_s:
            return 0.0
        along = v @ np.array(axis)
        n = along.shape[0]
        if np.count_nonzero(along > self.min_speed_m_s) >= _SIGN_AGREEMENT * n:
            return 1.0
        if np.count_nonzero(along < -self.min_speed_m_s) >= _SIGN_AGREEMENT * n:
            return -1.0
        return 0.0

    def _motion_axis(self, m: Vec3) -> Vec3 | None:
        """Principal direction of the window's velocities, ⟂ to ``m``, or None if the motion is
        not sustained or not along one line."""
        v, t = self._known_velocities()
        speed2 = np.einsum("ij,ij->i", v, v)
        fast = speed2 > self.min_speed_m_s**2
        n_fast = int(np.count_nonzero(fast))
        # Sustained: a burst of velocity noise above the threshold while stopped is short, and
        # so are the noisy first velocities after a start or a gap.
        if n_fast < _MIN_FIT_SAMPLES or n_fast < _MIN_MOVING_FRACTION * t.shape[0]:
            return None
        t_fast = t[fast]
        if t_fast[-1] - t_fast[0] < _MIN_SPAN_FRACTION * self.window_s:
            return None
        # Weights ∝ speed (Σ w v vᵀ/|v|, w the recency): a fast velocity's direction is the
        # surer, but one wild velocity (the first after a start, as noisy as a difference) must
        # not outweigh all.
        u = v[fast] * np.sqrt(self._recency(t[fast]) / np.sqrt(speed2[fast]))[:, None]  # w v/|v|
        lam, vec = np.linalg.eigh(u.T @ u)
        # Along one line (either way): noise alone scatters in all directions.
        if float(lam[2]) < _MIN_LINEARITY * float(lam.sum()):
            return None
        c0, c1, c2 = vec[:, 2].tolist()
        k = c0 * m[0] + c1 * m[1] + c2 * m[2]
        perp = (c0 - k * m[0], c1 - k * m[1], c2 - k * m[2])
        if math.sqrt(_dot(perp, perp)) < _MIN_MOTION_PERP:
            return None
        return _perp_unit(perp, m)

    def _recency(self, times: FloatArray) -> FloatArray:
        """Weights of samples at ``times``: rising linearly from 0 at the window's start to 1 now
        (mean age a third of the window instead of a half, so less lag in a bend)."""
        return np.asarray((times - (self._last_t - self.window_s)) / self.window_s, dtype=float)

    def _known_velocities(self) -> tuple[FloatArray, FloatArray]:
        """The window's velocities (K, 3) and their times (K,), samples without one left out."""
        v = self._v[self._start : self._end]
        t = self._t[self._start : self._end]
        known = v[:, 0] == v[:, 0]  # NaN rows: no velocity given
        return v[known], t[known]

    def _append(self, t: float, m: Vec3, v: Vec3 | None) -> None:
        if self._end == self._t.shape[0]:
            n = self._end - self._start
            if n * 2 > self._t.shape[0]:
                # The window holds more than half the buffer: grow it.
                capacity = 2 * self._t.shape[0]
                t_new, m_new, v_new = (
                    np.empty(capacity),
                    np.empty((capacity, 3)),
                    np.empty((capacity, 3)),
                )
            else:
                t_new, m_new, v_new = self._t, self._m, self._v
            t_new[:n] = self._t[self._start : self._end]
            m_new[:n] = self._m[self._start : self._end]
            v_new[:n] = self._v[self._start : self._end]
            self._t, self._m, self._v = t_new, m_new, v_new
            self._start, self._end = 0, n
        self._t[self._end] = t
        self._m[self._end] = m
        self._v[self._end] = _NO_VELOCITY if v is None else v
        self._end += 1
        self._last_t = t


def _finite3(x: FloatArray, name: str) -> Vec3:
    """``x`` as three finite floats, or a ValueError naming ``name``."""
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    x0, x1, x2 = a.tolist()
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        raise ValueError(f"{name} must be finite, got {a!r}")
    return x0, x1, x2


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _perp_unit(a: Vec3, m: Vec3) -> Vec3 | None:
    """``a`` made ⟂ to the unit vector ``m`` and normalised, or None if it is ∥ ``m``."""
    p = a
    for _ in range(2):  # the second pass takes the residual m-component down to rounding
        k = _dot(p, m)
        p = (p[0] - k * m[0], p[1] - k * m[1], p[2] - k * m[2])
        norm = math.sqrt(_dot(p, p))
        if norm < _DEGENERATE:
            return None
        p = (p[0] / norm, p[1] / norm, p[2] / norm)
    return p


def _any_perp(m: Vec3) -> Vec3:
    """A unit vector ⟂ to the unit vector ``m`` (crossed with the least aligned basis axis)."""
    i = min(range(3), key=lambda j: abs(m[j]))
    e = [0.0, 0.0, 0.0]
    e[i] = 1.0
    c = (m[1] * e[2] - m[2] * e[1], m[2] * e[0] - m[0] * e[2], m[0] * e[1] - m[1] * e[0])
    n = math.sqrt(_dot(c, c))
    return (c[0] / n, c[1] / n, c[2] / n)
