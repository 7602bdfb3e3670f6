"""Point-dipole magnetics: field, field gradient, force and torque.

The actuator (a uniformly magnetised sphere) is an exact dipole outside itself; the capsule's
ring is a dipole to within 0.1–0.5 % at the sensors (ref §1.1, stack.md §6). Everything is
vectorised: leading axes broadcast, so one call serves many observation points, many sources,
or one source per observation point (sensors sampled at different instants).

Conventions
-----------
SI throughout: positions in m, moments in A·m², fields in T, gradients in T/m, forces in N,
torques in N·m. ``r`` is always the displacement *from* the source *to* the observer.
At ``r = 0`` the point-dipole field is singular; the kernels return ``inf``/``nan`` there
rather than a made-up value, and callers never evaluate inside a magnet.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from algorithms import constants

FloatArray = NDArray[np.float64]

K_DIPOLE = constants.MU0 / (4.0 * np.pi)
"""µ0/4π, T·m/A."""


def dipole_field(r: FloatArray, m: FloatArray) -> FloatArray:
    """Field of point dipoles, B = k/|r|³ (3 r̂ r̂ᵀ − I) m.

    Parameters
    ----------
    r : ndarray, shape (..., 3)
        Displacement from each dipole to its observation point, m.
    m : ndarray, shape (..., 3)
        Dipole moments, A·m²; broadcast against ``r``.

    Returns
    -------
    ndarray, shape (..., 3)
        Flux density at each observation point, T.
    """
    r = np.asarray(r, dtype=float)
    m = np.asarray(m, dtype=float)
    r2 = np.einsum("...i,...i->...", r, r)
    rm = np.einsum("...i,...i->...", r, m)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r2 = 1.0 / r2
        inv_r3 = inv_r2 / np.sqrt(r2)
        return K_DIPOLE * inv_r3[..., None] * (3.0 * (rm * inv_r2)[..., None] * r - m)


def dipole_field_matrix(r: FloatArray) -> FloatArray:
    """The linear map from moment to field, ∂B/∂m = k/|r|³ (3 r̂ r̂ᵀ − I).

    Parameters
    ----------
    r : ndarray, shape (..., 3)
        Displacement from the dipole to the observation point, m.

    Returns
    -------
    ndarray, shape (..., 3, 3)
        T per A·m²; ``dipole_field(r, m) == dipole_field_matrix(r) @ m``.
    """
    r = np.asarray(r, dtype=float)
    r2 = np.einsum("...i,...i->...", r, r)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r2 = 1.0 / r2
        inv_r3 = inv_r2 / np.sqrt(r2)
        outer = np.einsum("...i,...j->...ij", r, r) * (3.0 * inv_r2)[..., None, None]
        return K_DIPOLE * inv_r3[..., None, None] * (outer - np.eye(3))


def dipole_field_gradient(r: FloatArray, m: FloatArray) -> FloatArray:
    """Spatial gradient of the dipole field with respect to the observation point.

    G_ij = ∂B_i/∂r_j = 3k/|r|⁴ [m r̂ᵀ + r̂ mᵀ + (r̂·m)(I − 5 r̂ r̂ᵀ)]: symmetric and traceless
    (the field is curl- and divergence-free outside the source). The gradient with respect to
    the *source* position is −G.

    Parameters
    ----------
    r : ndarray, shape (..., 3)
        Displacement from each dipole to its observation point, m.
    m : ndarray, shape (..., 3)
        Dipole moments, A·m²; broadcast against ``r``.

    Returns
    -------
    ndarray, shape (..., 3, 3)
        T/m, ``G[..., i, j] = ∂B_i / ∂r_j``.
    """
    r = np.asarray(r, dtype=float)
    m = np.asarray(m, dtype=float)
    r2 = np.einsum("...i,...i->...", r, r)
    with np.errstate(divide="ignore", invalid="ignore"):
        rn = np.sqrt(r2)
        u = r / rn[..., None]
        scale = 3.0 * K_DIPOLE / (r2 * r2)
        um = np.einsum("...i,...i->...", u, m)
        # Outer products by broadcasting, and the sum built in place: the same products and
        # sums as the textbook expression, with fewer temporaries (a hot path).
        term = m[..., :, None] * u[..., None, :]
        term = term + np.swapaxes(term, -1, -2)
        iso = u[..., :, None] * u[..., None, :]
        iso *= -5.0
        iso += np.eye(3)
        term += um[..., None, None] * iso
        term *= scale[..., None, None]
        return term


def field_of_sources(
    points: FloatArray, source_positions: FloatArray, source_moments: FloatArray
) -> FloatArray:
    """Total field of several dipoles at many points.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Observation points, m.
    source_positions : ndarray, shape (k, 3)
        Dipole positions, m.
    source_moments : ndarray, shape (k, 3)
        Dipole moments, A·m².

    Returns
    -------
    ndarray, shape (n, 3)
        Summed flux density at each point, T.
    """
    r = np.asarray(points, dtype=float)[:, None, :] - np.asarray(source_positions, dtype=float)
    return dipole_field(r, np.asarray(source_moments, dtype=float)[None, :, :]).sum(axis=1)


def force_on_dipole(gradient: FloatArray, moment: FloatArray) -> FloatArray:
    """Force on a point dipole in an external field, F = ∇(m·B) = G m.

    Valid because the external field is curl-free at the dipole, so G is symmetric.

    Parameters
    ----------
    gradient : ndarray, shape (..., 3, 3)
        External field gradient at the dipole, T/m.
    moment : ndarray, shape (..., 3)
        The dipole's moment, A·m².

    Returns
    -------
    ndarray, shape (..., 3)
        Force, N.
    """
    return np.einsum("...ij,...j->...i", gradient, moment)


def torque_on_dipole(field: FloatArray, moment: FloatArray) -> FloatArray:
    """Torque on a point dipole, τ = m × B.

    Parameters
    ----------
    field : ndarray, shape (..., 3)
        External field at the dipole, T.
    moment : ndarray, shape (..., 3)
        The dipole's moment, A·m².

    Returns
    -------
    ndarray, shape (..., 3)
        Torque, N·m.
    """
    return np.cross(moment, field)


def dipole_dipole_wrench(
    target_position: FloatArray,
    target_moment: FloatArray,
    source_position: FloatArray,
    source_moment: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Force and torque that a source dipole exerts on a target dipole.

    Parameters
    ----------
    target_position, source_position : ndarray, shape (..., 3)
        Positions, m.
    target_moment, source_moment : ndarray, shape (..., 3)
        Moments, A·m².

    Returns
    -------
    force : ndarray, shape (..., 3)
        Force on the target, N.
    torque : ndarray, shape (..., 3)
        Torque on the target about its own centre, N·m.
    """
    r = np.asarray(target_position, dtype=float) - np.asarray(source_position, dtype=float)
    B = dipole_field(r, source_moment)
    G = dipole_field_gradient(r, source_moment)
    return force_on_dipole(G, np.asarray(target_moment, dtype=float)), torque_on_dipole(
        B, np.asarray(target_moment, dtype=float)
    )


def field_and_force_at_point(
    r: tuple[float, float, float],
    source_moment: tuple[float, float, float],
    target_moment: tuple[float, float, float],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Field and force of one dipole on another, in plain floats: the physics' hot path.

    The same equations as :func:`dipole_field` and :func:`dipole_dipole_wrench`, written for a
    single pair without numpy, because a simulation step evaluates one pair hundreds of times a
    second and numpy's per-call overhead would dominate. The tests hold the two forms equal.

    F = 3k/|r|⁴ [m_s(r̂·m_t) + m_t(r̂·m_s) + r̂(m_s·m_t) − 5 r̂(r̂·m_s)(r̂·m_t)].

    Parameters
    ----------
    r : tuple of 3 floats
        Displacement from the source dipole to the target dipole, m (must be non-zero).
    source_moment, target_moment : tuple of 3 floats
        Moments, A·m².

    Returns
    -------
    field : tuple of 3 floats
        Source field at the target, T.
    force : tuple of 3 floats
        Force on the target, N.
    """
    rx, ry, rz = r
    ax, ay, az = source_moment
    cx, cy, cz = target_moment
    d2 = rx * rx + ry * ry + rz * rz
    d = d2**0.5
    ux, uy, uz = rx / d, ry / d, rz / d
    ua = ux * ax + uy * ay + uz * az
    uc = ux * cx + uy * cy + uz * cz
    ac = ax * cx + ay * cy + az * cz
    kb = K_DIPOLE / (d2 * d)
    field = (kb * (3.0 * ua * ux - ax), kb * (3.0 * ua * uy - ay), kb * (3.0 * ua * uz - az))
    kf = 3.0 * K_DIPOLE / (d2 * d2)
    radial = ac - 5.0 * ua * uc
    force = (
        kf * (ax * uc + cx * ua + ux * radial),
        kf * (ay * uc + cy * ua + uy * radial),
        kf * (az * uc + cz * ua + uz * radial),
    )
    return field, force
