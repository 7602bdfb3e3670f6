"""Checking the rotation part of a pose, as both the UR driver and the simulated arm take one."""

from __future__ import annotations

from typing import Any

import numpy as np

ROTATION_TOLERANCE = 1e-6
"""Largest |RᵀR − I| entry accepted as a rotation (what float round-off leaves, not more)."""


def proper_rotation_floats(rotation: Any, name: str) -> tuple[float, ...]:
    """``rotation`` as 9 row-major floats, after checking it is a finite proper rotation.

    Plain floats: this runs for every streamed servo target.

    Raises
    ------
    ValueError
        Naming ``name``, for a wrong shape, a non-finite entry, a non-orthonormal matrix or a
        reflection (det < 0).
    """
    r = np.asarray(rotation, dtype=float)
    if r.shape != (3, 3):
        raise ValueError(f"{name}: expected a (3, 3) rotation matrix, got shape {r.shape}")
    (a, b, c), (d, e, f), (g, h, i) = r.tolist()
    # RᵀR − I and det R; NaN or inf fail the comparisons below.
    err = max(
        abs(a * a + d * d + g * g - 1.0),
        abs(b * b + e * e + h * h - 1.0),
        abs(c * c + f * f + i * i - 1.0),
        abs(a * b + d * e + g * h),
        abs(a * c + d * f + g * i),
        abs(b * c + e * f + h * i),
    )
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if not (err <= ROTATION_TOLERANCE and det > 0.0):
        raise ValueError(
            f"{name}: not a finite proper rotation matrix (|RᵀR − I| = {err:.1e}, det {det:.3f})"
        )
    return (a, b, c, d, e, f, g, h, i)
