"""Values that cross the driver boundary: what a device reports, in SI units and the array frame."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag

import numpy as np
from numpy.typing import NDArray


class SensorFlag(IntFlag):
    """Per-sensor status bits of one magnetometer frame."""

    VALID = 1
    """A fresh reading (AK8963 ST1.DRDY) that is usable."""
    OVERFLOW = 2
    """Magnetic overflow (AK8963 ST2.HOFL): |Bx|+|By|+|Bz| beyond 4912 µT; the value is wrong."""
    DATA_OVERRUN = 4
    """A reading was skipped since the last read (AK8963 ST1.DOR)."""
    DEAD = 8
    """The sensor did not answer; its value is meaningless."""


@dataclass(frozen=True)
class MagFrame:
    """One sweep of the magnetometer array.

    Attributes
    ----------
    t_s : float
        Frame time on the injected clock (the start of the sweep), s.
    sample_t_s : ndarray, shape (S,)
        The instant each sensor was sampled, s. The sweep takes several ms, so these differ.
    B_T : ndarray, shape (S, 3)
        Readings in the array frame (sensor axes as mounted), T, quantised by the sensor.
    flags : ndarray, shape (S,), uint8
        :class:`SensorFlag` bits per sensor.
    """

    t_s: float
    sample_t_s: NDArray[np.float64]
    B_T: NDArray[np.float64]
    flags: NDArray[np.uint8]

    @property
    def usable(self) -> NDArray[np.bool_]:
        """Sensors whose reading is valid and not overflowed, shape (S,)."""
        ok = (self.flags & SensorFlag.VALID) != 0
        bad = (self.flags & (SensorFlag.OVERFLOW | SensorFlag.DEAD)) != 0
        return np.asarray(ok & ~bad)
