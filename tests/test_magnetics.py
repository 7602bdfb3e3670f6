"""The dipole kernels against magpylib (an independent implementation) and finite differences."""

from __future__ import annotations

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms import magnetics
from algorithms.constants import MU0

RNG_SEED = 20261212


def _sphere(position: np.ndarray, moment: np.ndarray, diameter: float) -> magpy.magnet.Sphere:
    volume = np.pi * diameter**3 / 6.0
    # magpylib's polarization J = µ0 M, and M = m / V for a uniformly magnetised sphere.
    return magpy.magnet.Sphere(
        position=position, diameter=diameter, polarization=MU0 * moment / volume
    )


def test_field_matches_magpylib_sphere_outside_it() -> None:
    rng = np.random.default_rng(RNG_SEED)
    centre = np.array([0.02, -0.03, 0.25])
    moment = np.array([30.0, -50.0, 20.0])
    sphere = _sphere(centre, moment, 0.05)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = centre + directions * rng.uniform(0.03, 0.4, size=(200, 1))
    expected = sphere.getB(points)
    got = magnetics.dipole_field(points - centre, moment)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-15)


def test_several_sources_sum_like_a_magpylib_collection() -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    positions = np.array([[0.0, 0.0, 0.2], [0.05, 0.02, 0.09]])
    moments = np.array([[0.0, 67.7, 0.0], [0.96, 0.0, 0.1]])
    collection = magpy.Collection(
        *[_sphere(p, m, 0.01) for p, m in zip(positions, moments, strict=True)]
    )
    points = np.column_stack(
        [rng.uniform(-0.27, 0.27, 80), rng.uniform(-0.21, 0.21, 80), np.zeros(80)]
    )
    np.testing.assert_allclose(
        magnetics.field_of_sources(points, positions, moments), collection.getB(points), rtol=1e-9
    )


def test_field_matrix_is_the_linear_map_of_the_moment() -> None:
    rng = np.random.default_rng(RNG_SEED + 2)
    r = rng.normal(size=(50, 3)) * 0.1
    m = rng.normal(size=(50, 3))
    np.testing.assert_allclose(
        np.einsum("nij,nj->ni", magnetics.dipole_field_matrix(r), m),
        magnetics.dipole_field(r, m),
        rtol=1e-12,
    )


def test_gradient_matches_central_differences_and_is_symmetric_traceless() -> None:
    rng = np.random.default_rng(RNG_SEED + 3)
    r = rng.normal(size=(40, 3)) * 0.1 + np.array([0.0, 0.0, 0.15])
    m = rng.normal(size=(40, 3)) * 10.0
    G = magnetics.dipole_field_gradient(r, m)
    h = 1e-6
    numeric = np.empty_like(G)
    for j in range(3):
        step = np.zeros(3)
        step[j] = h
        numeric[:, :, j] = (
            magnetics.dipole_field(r + step, m) - magnetics.dipole_field(r - step, m)
        ) / (2 * h)
    np.testing.assert_allclose(G, numeric, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(G, np.swapaxes(G, 1, 2), rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(np.trace(G, axis1=1, axis2=2), 0.0, atol=1e-9 * np.abs(G).max())


def test_force_is_the_gradient_of_the_energy() -> None:
    """F = ∇(m_c·B) at the capsule, by central differences of the energy."""
    p_a = np.array([0.01, 0.02, 0.24])
    m_a = np.array([0.0, 67.7, 0.0])
    p_c = np.array([0.0, 0.0, 0.09])
    m_c = np.array([0.96, 0.0, 0.0])
    force, _ = magnetics.dipole_dipole_wrench(p_c, m_c, p_a, m_a)
    h = 1e-7
    energy_grad = np.array(
        [
            (
                m_c @ magnetics.dipole_field(p_c + e - p_a, m_a)
                - m_c @ magnetics.dipole_field(p_c - e - p_a, m_a)
            )
            / (2 * h)
            for e in np.eye(3) * h
        ]
    )
    np.testing.assert_allclose(force, energy_grad, rtol=1e-6)


def test_coaxial_dipoles_attract_with_the_textbook_force() -> None:
    """Two coaxial, parallel dipoles d apart attract with 6k·m_a·m_c/d⁴ (77 mN at 15 cm)."""
    d = 0.15
    force, torque = magnetics.dipole_dipole_wrench(
        np.array([0.0, 0.0, 0.09]),
        np.array([0.0, 0.0, 0.96]),
        np.array([0.0, 0.0, 0.09 + d]),
        np.array([0.0, 0.0, 67.7]),
    )
    expected = 6.0 * magnetics.K_DIPOLE * 67.7 * 0.96 / d**4
    np.testing.assert_allclose(force, [0.0, 0.0, expected], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(torque, 0.0, atol=1e-15)


def test_torque_is_minus_the_energy_derivative_under_rotation() -> None:
    p_a = np.array([0.03, -0.02, 0.25])
    m_a = np.array([40.0, 0.0, 50.0])
    p_c = np.array([0.0, 0.01, 0.1])
    m_c = np.array([0.0, 0.96, 0.0])
    B = magnetics.dipole_field(p_c - p_a, m_a)
    torque = magnetics.torque_on_dipole(B, m_c)
    h = 1e-6
    for axis in np.eye(3):
        plus = Rotation.from_rotvec(axis * h).apply(m_c)
        minus = Rotation.from_rotvec(-axis * h).apply(m_c)
        # U = -m·B, and τ·axis = -dU/dθ.
        dU = (-(plus @ B) + (minus @ B)) / (2 * h)
        assert torque @ axis == pytest.approx(-dU, rel=1e-6, abs=1e-12)


def test_singular_point_is_not_a_finite_made_up_value() -> None:
    B = magnetics.dipole_field(np.zeros(3), np.array([1.0, 0.0, 0.0]))
    assert not np.all(np.isfinite(B))


def test_scalar_hot_path_equals_the_vectorised_kernels() -> None:
    rng = np.random.default_rng(RNG_SEED + 4)
    for _ in range(50):
        p_a, p_c = rng.normal(size=3) * 0.1 + [0, 0, 0.25], rng.normal(size=3) * 0.05
        m_a, m_c = rng.normal(size=3) * 40.0, rng.normal(size=3)
        field, force = magnetics.field_and_force_at_point(tuple(p_c - p_a), tuple(m_a), tuple(m_c))
        expected_force, _ = magnetics.dipole_dipole_wrench(p_c, m_c, p_a, m_a)
        np.testing.assert_allclose(field, magnetics.dipole_field(p_c - p_a, m_a), rtol=1e-12)
        np.testing.assert_allclose(force, expected_force, rtol=1e-10, atol=1e-16)
