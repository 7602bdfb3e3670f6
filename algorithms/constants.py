"""Physical constants shared by the algorithms, in SI units."""

import math

MU0 = 4e-7 * math.pi
"""Vacuum permeability, T·m/A (the pre-2019 exact value; the CODATA 2018 value differs by 5e-10)."""

GRAVITY_M_S2 = 9.81
"""Standard gravity, m/s². The world z axis points up, away from gravity."""
