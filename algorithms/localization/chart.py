"""Local charts for the two curved unknowns: the capsule's moment direction and the actuator's
small rotation.

The moment direction lives on the unit sphere. Spherical angles (θ, φ) are singular at the
poles, which for this array is exactly the common case of a moment along the sensor normal
(ref stack.md §5). Instead every solver step is taken in the tangent plane at the current
direction m0 and mapped back by the exponential map of the sphere,

    m(u) = cos|u| · m0 + sin|u| · (u1 e1 + u2 e2) / |u|,

with (e1, e2) an orthonormal basis of the plane ⟂ m0. The solver re-centres after each
accepted step (m0 ← m(u), u ← 0), so the chart is only ever used near u = 0, where it is a
perfect local coordinate system wherever m0 is: there is no singular direction. At u = 0,
∂m/∂u = [e1 e2].

The actuator's rotation correction is a rotation matrix updated on the left by the
exponential map of so(3), R ← exp([δω]×) R; its prior acts on log(R).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def tangent_basis(m0: FloatArray) -> tuple[FloatArray, FloatArray]:
    """An orthonormal basis (e1, e2) of the plane perpendicular to the unit vector ``m0``.

    e1 is built from the coordinate axis least aligned with ``m0`` (so the projection never
    degenerates: its length is at least sqrt(2/3)), e2 = m0 × e1; (e1, e2, m0) is
    right-handed.

    Parameters
    ----------
    m0 : ndarray, shape (3,)
        Unit vector.

    Returns
    -------
    e1, e2 : ndarray, shape (3,)
    """
    x, y, z = float(m0[0]), float(m0[1]), float(m0[2])
    ax, ay, az = abs(x), abs(y), abs(z)
    # e1 = normalise(a − (a·m0) m0) for the least aligned axis a.
    if ax <= ay and ax <= az:
        u = (1.0 - x * x, -x * y, -x * z)
    elif ay <= az:
        u = (-y * x, 1.0 - y * y, -y * z)
    else:
        u = (-z * x, -z * y, 1.0 - z * z)
    inv = 1.0 / math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    e1x, e1y, e1z = u[0] * inv, u[1] * inv, u[2] * inv
    e1 = np.array((e1x, e1y, e1z))
    e2 = np.array((y * e1z - z * e1y, z * e1x - x * e1z, x * e1y - y * e1x))
    return e1, e2


def retract_direction(m0: FloatArray, u: FloatArray) -> FloatArray:
    """The exponential map of the sphere at ``m0``: m(u) in the module docstring.

    Parameters
    ----------
    m0 : ndarray, shape (3,)
        Unit vector, the chart's centre.
    u : ndarray, shape (2,)
        Tangent coordinates in the basis of :func:`tangent_basis` ``(m0)``, rad.

    Returns
    -------
    ndarray, shape (3,)
        Unit vector at angle |u| from ``m0`` (renormalised against rounding).
    """
    e1, e2 = tangent_basis(m0)
    u1, u2 = float(u[0]), float(u[1])
    angle = math.hypot(u1, u2)
    if angle < 1e-12:
        c, s = 1.0, 1.0
    else:
        c, s = math.cos(angle), math.sin(angle) / angle
    out = c * m0 + s * (u1 * e1 + u2 * e2)
    normalised: FloatArray = out / math.sqrt(float(out @ out))
    return normalised


def _hat(w: FloatArray) -> FloatArray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: FloatArray) -> FloatArray:
    """Rotation matrix exp([w]×) (Rodrigues), shape (3, 3); ``w`` a rotation vector, rad."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    t2 = x * x + y * y + z * z
    if t2 < 1e-16:
        # Series: a = 1 − θ²/6, b = 1/2 − θ²/24, exact to rounding here.
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        theta = math.sqrt(t2)
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / t2
    # I + a K + b K², with K² = w wᵀ − θ² I.
    return np.array(
        (
            (1.0 - b * (t2 - x * x), -a * z + b * x * y, a * y + b * x * z),
            (a * z + b * x * y, 1.0 - b * (t2 - y * y), -a * x + b * y * z),
            (-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (t2 - z * z)),
        )
    )


def so3_log(R: FloatArray) -> FloatArray:
    """Rotation vector of ``R`` (the inverse of :func:`so3_exp` for angles below π), rad.

    Only small corrections are expected here; angles near π, where the axis is ambiguous,
    fall back to the eigenvector of R for eigenvalue 1.
    """
    trace = float(R[0, 0] + R[1, 1] + R[2, 2])
    cos_theta = min(1.0, max(-1.0, 0.5 * (trace - 1.0)))
    vx = float(R[2, 1] - R[1, 2])
    vy = float(R[0, 2] - R[2, 0])
    vz = float(R[1, 0] - R[0, 1])
    sin_theta = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    theta = math.atan2(sin_theta, cos_theta)
    if theta < 1e-6:
        f = 0.5 * (1.0 + theta * theta / 6.0)
    elif math.pi - theta < 1e-6:
        vals, vecs = np.linalg.eigh(0.5 * (R + R.T))
        near_pi: FloatArray = theta * vecs[:, int(np.argmax(vals))]
        return near_pi
    else:
        f = theta / (2.0 * sin_theta)
    return np.array((f * vx, f * vy, f * vz))


def so3_left_jacobian_inverse(w: FloatArray) -> FloatArray:
    """∂ log(exp([δ]×) exp([w]×)) / ∂δ at δ = 0, shape (3, 3).

    J_l⁻¹(w) = I − ½[w]× + (1/θ² − (1 + cos θ)/(2 θ sin θ)) [w]×², θ = |w|; it tends to
    I − ½[w]× + [w]×²/12 as θ → 0.
    """
    theta = math.sqrt(float(w @ w))
    K = _hat(w)
    if theta < 1e-4:
        c = 1.0 / 12.0 + theta * theta / 720.0
    else:
        c = 1.0 / (theta * theta) - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))
    out: FloatArray = np.eye(3) - 0.5 * K + c * (K @ K)
    return out
