"""Capsule velocity from the stream of position estimates: a sliding-window least-squares slope.

Why a least-squares slope rather than a constant-velocity Kalman filter (ref §2.5 allows both):
it has one parameter with a plain meaning (the window), no process-noise guess to tune, a
finite memory (a sample older than the window has no influence at all, so a step change in
velocity is fully followed one window later and a gap simply empties the window), it is exact
for any linear motion (no bias at constant velocity, whatever the sample times), and its noise
gain is known in closed form for any set of sample times.

Noise gain. For samples p_k = p0 + v t_k + n_k with white noise of std σ per axis, the slope
v̂ = Σ (t_k − t̄)(p_k − p̄) / Σ (t_k − t̄)² has std σ / sqrt(Σ (t_k − t̄)²) per axis
(:meth:`VelocityFilter.noise_gain` returns 1 / sqrt(Σ (t_k − t̄)²), in 1/s). For N samples evenly
spread at rate r over a span T = (N − 1)/r, Σ (t_k − t̄)² = N (N² − 1) / (12 r²) ≈ r T³ / 12, so

    std(v̂) ≈ sqrt(12) σ / (T^1.5 sqrt(r)).

At σ = 0.3 mm, r = 100 Hz and the default 0.4 s window (41 samples, T = 0.4 s) that is
0.40 mm/s, against sqrt(2) σ r = 42 mm/s for the difference of consecutive samples.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_INITIAL_CAPACITY = 64
"""Rows of the sample buffer to start with (the default window at 100 Hz holds 41); it doubles
when a window holds more."""


class VelocityFilter:
    """Sliding-window least-squares slope of the position over the last ``window_s``.

    Parameters
    ----------
    window_s : float
        Length of the window, s. Samples older than ``t_s − window_s`` are dropped. The
        reference suggests 0.3–0.5 s (ref §2.5): long enough to average the position noise
        down (std ∝ T^−1.5, see the module docstring), short enough to follow a change of
        speed within that time.

    Notes
    -----
    Sample times may be irregular and may have gaps; they must strictly increase. With fewer
    than two samples in the window the velocity is unknown and :meth:`update` returns zeros.
    Right after a start or a gap the window holds only a few samples and the estimate is as
    noisy as :meth:`noise_gain` says (with two samples, a plain difference: 42 mm/s for
    0.3 mm at 100 Hz); a consumer that needs a direction should check it.
    """

    def __init__(self, window_s: float = 0.4) -> None:
        if not np.isfinite(window_s) or window_s <= 0.0:
            raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
        self.window_s = float(window_s)
        self._t = np.empty(_INITIAL_CAPACITY)
        self._p = np.empty((_INITIAL_CAPACITY, 3))
        self._start = 0
        self._end = 0
        self._last_t = -math.inf
        self._gain = math.inf

    def reset(self) -> None:
        """Forget every sample."""
        self._start = self._end = 0
        self._last_t = -math.inf
        self._gain = math.inf

    @property
    def sample_count(self) -> int:
        """Number of samples in the window after the last update."""
        return self._end - self._start

    def noise_gain(self) -> float:
        """Velocity noise per unit position noise of the last estimate, 1/s.

        The std of each velocity component is ``noise_gain() * σ`` for white position noise of
        std σ (m) per axis: 1 / sqrt(Σ (t_k − t̄)²) over the window's sample times. Infinite
        with fewer than two samples.
        """
        return self._gain

    def update(self, t_s: float, position_m: FloatArray) -> FloatArray:
        """Add one position estimate and return the velocity over the window.

        Parameters
        ----------
        t_s : float
            Time of the estimate, s; strictly later than the previous one.
        position_m : ndarray, shape (3,)
            Estimated capsule centre, m.

        Returns
        -------
        ndarray, shape (3,)
            Least-squares velocity, m/s (zeros with fewer than two samples in the window).
        """
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        p = np.asarray(position_m, dtype=float)
        if p.shape != (3,):
            raise ValueError(f"position_m must have shape (3,), got {p.shape}")
        x, y, z = p.tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError(f"position_m must be finite, got {p!r}")
        if t <= self._last_t:
            raise ValueError(f"t_s must increase: got {t} after {self._last_t}")
        self._append(t, p)
        # Drop what fell out of the window (a gap drops everything before it).
        times = self._t[self._start : self._end]
        self._start += int(np.searchsorted(times, t - self.window_s, side="left"))
        if self._end - self._start < 2:
            self._gain = math.inf
            return np.zeros(3)
        times = self._t[self._start : self._end]
        # Centred on the window's own mean time, so large t loses no digits; with Σ dt = 0 the
        # positions need no centring for the slope, and taking the newest off only keeps the
        # products small.
        dt = times - times.mean()
        sxx = float(dt @ dt)
        self._gain = 1.0 / math.sqrt(sxx)
        return np.asarray(dt @ (self._p[self._start : self._end] - p) / sxx, dtype=float)

    def _append(self, t: float, p: FloatArray) -> None:
        if self._end == self._t.shape[0]:
            n = self._end - self._start
            if n * 2 > self._t.shape[0]:
                # The window holds more than half the buffer: grow it.
                capacity = 2 * self._t.shape[0]
                t_new, p_new = np.empty(capacity), np.empty((capacity, 3))
            else:
                t_new, p_new = self._t, self._p
            t_new[:n] = self._t[self._start : self._end]
            p_new[:n] = self._p[self._start : self._end]
            self._t, self._p = t_new, p_new
            self._start, self._end = 0, n
        self._t[self._end] = t
        self._p[self._end] = p
        self._end += 1
        self._last_t = t
