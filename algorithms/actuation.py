"""Rotating-magnet actuation geometry: which way the field turns, where to put the actuator.

A dipole spinning about ω̂_a makes the field at a point r̂ away rotate about
ω̂_h = normalize((3 r̂r̂ᵀ − 2I) ω̂_a); the inverse is ω̂_a = normalize((3 r̂r̂ᵀ − I) ω̂_h)
(ref §3.1, Mahoney & Abbott 2014). det(3 r̂r̂ᵀ − I) = 2 > 0, so the sense of rotation is kept.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def _unit(v: FloatArray) -> FloatArray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm == 0.0):
        raise ValueError("zero-length vector has no direction")
    return np.asarray(v / norm, dtype=float)


def field_rotation_axis(r_hat: FloatArray, spin_axis: FloatArray) -> FloatArray:
    """The axis about which the field at r̂ turns when the actuator spins about ``spin_axis``.

    Parameters
    ----------
    r_hat : ndarray, shape (..., 3)
        Unit vector from the actuator centre to the point (the capsule).
    spin_axis : ndarray, shape (..., 3)
        Unit spin axis ω̂_a of the actuator; its moment stays ⟂ to it.

    Returns
    -------
    ndarray, shape (..., 3)
        Unit axis ω̂_h, with the same sense of rotation.
    """
    r = _unit(np.asarray(r_hat, dtype=float))
    w = np.asarray(spin_axis, dtype=float)
    rw = np.einsum("...i,...i->...", r, w)
    return _unit(3.0 * rw[..., None] * r - 2.0 * w)


def actuator_spin_axis(r_hat: FloatArray, field_axis: FloatArray) -> FloatArray:
    """The actuator spin axis that makes the field at r̂ turn about ``field_axis``.

    Parameters
    ----------
    r_hat : ndarray, shape (..., 3)
        Unit vector from the actuator centre to the capsule.
    field_axis : ndarray, shape (..., 3)
        Desired unit rotation axis ω̂_h of the field at the capsule (its heading, to roll it).

    Returns
    -------
    ndarray, shape (..., 3)
        Unit spin axis ω̂_a.
    """
    r = _unit(np.asarray(r_hat, dtype=float))
    h = np.asarray(field_axis, dtype=float)
    rh = np.einsum("...i,...i->...", r, h)
    return _unit(3.0 * rh[..., None] * r - h)


def lead_placement(
    capsule_position: FloatArray,
    heading: FloatArray,
    distance_m: float,
    lead_angle_rad: float,
    up: FloatArray | None = None,
) -> FloatArray:
    """Actuator centre above the capsule, tilted forward by a lead angle.

    p_a = p_c + d [sin β ĥ_⊥ + cos β û], with ĥ_⊥ the heading made ⟂ to ``up`` (ref §3.2).
    The forward tilt turns part of the mean magnetic attraction into propulsion.

    Parameters
    ----------
    capsule_position : ndarray, shape (3,)
        Capsule centre, m.
    heading : ndarray, shape (3,)
        Direction the capsule should move (need not be unit, must not be parallel to ``up``).
    distance_m : float
        Centre-to-centre distance d, m.
    lead_angle_rad : float
        β, rad: 0 puts the actuator straight above, positive leans it forward.
    up : ndarray, shape (3,), optional
        The direction away from the patient; world +z by default.

    Returns
    -------
    ndarray, shape (3,)
        Actuator centre, m.
    """
    u = np.array([0.0, 0.0, 1.0]) if up is None else _unit(np.asarray(up, dtype=float))
    h = np.asarray(heading, dtype=float)
    h_perp = h - (h @ u) * u
    if np.linalg.norm(h_perp) < 1e-9:
        raise ValueError("heading is parallel to the up direction; no forward lead exists")
    h_perp = _unit(h_perp)
    offset = distance_m * (np.sin(lead_angle_rad) * h_perp + np.cos(lead_angle_rad) * u)
    return np.asarray(capsule_position, dtype=float) + offset


def nearest_turn(angle_rad: float, reference_rad: float) -> float:
    """``angle_rad`` shifted by whole turns to lie within half a turn of ``reference_rad``.

    A multi-turn motor given an absolute angle would otherwise unwind whole turns to reach the
    same magnet orientation.
    """
    return angle_rad + 2.0 * np.pi * round((reference_rad - angle_rad) / (2.0 * np.pi))
