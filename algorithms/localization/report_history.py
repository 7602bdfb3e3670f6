"""The actuator's reported pose at any instant, from the arm's and motor's timestamped reports.

Each magnetometer is sampled at its own instant within a sweep while the magnet rocks, so
the localizer needs the actuator's pose per sensor (a broadcast pose makes the fit diverge:
the magnet turns by up to 5° within an 8 ms sweep). This keeps the recent reports and
interpolates them.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class ActuatorReportHistory:
    """Recent (t, centre, moment) reports, interpolated linearly at requested instants.

    Parameters
    ----------
    capacity : int
        Reports kept; older ones are forgotten. At a 250 Hz report rate, 256 cover 1 s.
    """

    def __init__(self, capacity: int = 256) -> None:
        if capacity < 2:
            raise ValueError(f"capacity: expected at least 2, got {capacity}")
        # Rows t, centre (3), moment (3), |moment|, in a buffer twice the capacity: the live
        # rows are [start, start + count), and only when the buffer's end is reached are the
        # newest ``capacity − 1`` moved to its front (one copy per ``capacity`` reports
        # instead of one per report).
        self._buffer = np.zeros((2 * capacity, 8))
        self._start = 0
        self._count = 0
        self._capacity = capacity

    def add(self, t_s: float, center_m: ArrayLike, moment_Am2: ArrayLike) -> None:
        """Record a report; times must increase.

        Parameters
        ----------
        t_s : float
            When the report was valid, s.
        center_m : array_like, shape (3,)
            Actuator centre, m.
        moment_Am2 : array_like, shape (3,)
            Actuator moment, A·m².
        """
        buf = self._buffer
        if self._count and t_s <= buf[self._start + self._count - 1, 0]:
            last = buf[self._start + self._count - 1, 0]
            raise ValueError(f"t_s: reports must come in increasing time, got {t_s} after {last}")
        if self._count == self._capacity:
            self._start += 1
            self._count -= 1
        end = self._start + self._count
        if end == buf.shape[0]:
            buf[: self._count] = buf[self._start : end]
            self._start, end = 0, self._count
        row = buf[end]
        row[0] = t_s
        row[1:4] = center_m
        row[4:7] = moment_Am2
        # |moment| as np.linalg.norm(rows, axis=1) computes it (a sequential sum of squares).
        mx, my, mz = float(row[4]), float(row[5]), float(row[6])
        row[7] = math.sqrt(mx * mx + my * my + mz * mz)
        self._count += 1

    def at(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The reported pose at each instant (held at the ends of the record).

        Parameters
        ----------
        t_s : array_like, shape (S,)
            Instants, s.

        Returns
        -------
        centers : ndarray, shape (S, 3)
            m.
        moments : ndarray, shape (S, 3)
            A·m²; the interpolated direction keeps the interpolated magnitude (a chord between
            two moment directions would shorten the moment).
        """
        if self._count == 0:
            raise ValueError("no actuator report yet")
        t = np.asarray(t_s, dtype=float).reshape(-1)
        rows = self._buffer[self._start : self._start + self._count]
        out = _interp_rows(t, rows[:, 0], rows[:, 1:8])
        moments = out[:, 3:6]
        magnitude = out[:, 6]
        norm = np.linalg.norm(moments, axis=1)
        safe = norm > 0
        moments[safe] *= (magnitude[safe] / norm[safe])[:, None]
        return out[:, :3], moments


def _interp_rows(x: FloatArray, xp: FloatArray, fp: FloatArray) -> FloatArray:
    """``np.interp(x, xp, fp[:, k])`` for every column k at once, with its exact arithmetic.

    One bracket search serves all the columns. Per column the result is np.interp's: the end
    values outside [xp[0], xp[-1]] and at xp[-1], fp[j] where x equals xp[j], else
    slope · (x − xp[j]) + fp[j] with slope = (fp[j+1] − fp[j]) / (xp[j+1] − xp[j]) (and its
    fallback from the right end when that is NaN); NaN where x is NaN; fp[0] everywhere when
    there is a single point.

    Parameters
    ----------
    x : ndarray, shape (N,)
    xp : ndarray, shape (K,)
        Increasing.
    fp : ndarray, shape (K, C)

    Returns
    -------
    ndarray, shape (N, C)
    """
    K = xp.shape[0]
    if K == 1:
        out = np.empty((x.shape[0], fp.shape[1]))
        out[:] = fp[0]
    else:
        j = np.searchsorted(xp, x, side="right") - 1  # xp[j] <= x < xp[j + 1]
        lo = np.minimum(np.maximum(j, 0), K - 2)
        x0 = xp[lo]
        x1 = xp[lo + 1]
        y0 = fp[lo]
        y1 = fp[lo + 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = (y1 - y0) / (x1 - x0)[:, None]
            out = slope * (x - x0)[:, None] + y0
            bad = np.isnan(out)
            if bad.any():
                again = slope * (x - x1)[:, None] + y1
                out = np.where(bad, again, out)
                out = np.where(np.isnan(out) & (y0 == y1), y0, out)
        exact = (x == x0)[:, None]
        if exact.any():
            out = np.where(exact, y0, out)
        if (j < 0).any():
            out[j < 0] = fp[0]
        if (j >= K - 1).any():
            out[j >= K - 1] = fp[-1]
        nan = np.isnan(x)
        if nan.any():
            out[nan] = np.nan
    return out
