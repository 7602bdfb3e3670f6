"""The actuator's reported pose at any instant, from the arm's and motor's timestamped reports.

Each magnetometer is sampled at its own instant within a sweep while the magnet rocks, so
the localizer needs the actuator's pose per sensor (a broadcast pose makes the fit diverge:
the magnet turns by up to 5° within an 8 ms sweep). This keeps the recent reports and
interpolates them.
"""

from __future__ import annotations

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
        self._rows = np.zeros((capacity, 7))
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
        if self._count and t_s <= self._rows[self._count - 1, 0]:
            last = self._rows[self._count - 1, 0]
            raise ValueError(f"t_s: reports must come in increasing time, got {t_s} after {last}")
        if self._count == self._capacity:
            self._rows[:-1] = self._rows[1:]
            self._count -= 1
        self._rows[self._count, 0] = t_s
        self._rows[self._count, 1:4] = center_m
        self._rows[self._count, 4:7] = moment_Am2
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
        t = np.asarray(t_s, dtype=float)
        rows = self._rows[: self._count]
        times = rows[:, 0]
        out = np.empty((t.size, 6))
        for k in range(6):
            out[:, k] = np.interp(t, times, rows[:, k + 1])
        moments = out[:, 3:]
        magnitude = np.interp(t, times, np.linalg.norm(rows[:, 4:7], axis=1))
        norm = np.linalg.norm(moments, axis=1)
        safe = norm > 0
        moments[safe] *= (magnitude[safe] / norm[safe])[:, None]
        return out[:, :3], moments
