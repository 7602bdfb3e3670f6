"""The field-rotation-axis relation against a numerically rotated dipole field."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms import actuation, magnetics


def _numerical_field_axis(r: np.ndarray, spin_axis: np.ndarray) -> np.ndarray:
    """Spin a dipole about ``spin_axis`` and fit the normal of the plane its field sweeps at r,
    signed by the sense in which the field turns."""
    e1 = np.cross(spin_axis, [0.3, 0.5, 0.8])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(spin_axis, e1)
    angles = np.linspace(0.0, 2.0 * np.pi, 73)[:-1]
    moments = np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2
    fields = magnetics.dipole_field(np.broadcast_to(r, moments.shape), moments)
    normal = np.linalg.svd(fields, full_matrices=False)[2][-1]
    turning = np.cross(fields, np.roll(fields, -1, axis=0)).sum(axis=0)
    return normal * np.sign(normal @ turning)


def test_forward_and_inverse_axis_relations_match_a_rotated_field() -> None:
    rng = np.random.default_rng(7)
    for _ in range(30):
        r = rng.normal(size=3)
        r *= rng.uniform(0.1, 0.25) / np.linalg.norm(r)
        spin = rng.normal(size=3)
        spin /= np.linalg.norm(spin)
        r_hat = r / np.linalg.norm(r)
        expected = _numerical_field_axis(r, spin)
        assert actuation.field_rotation_axis(r_hat, spin) @ expected == pytest.approx(1.0, abs=1e-9)
        # The inverse gives back the spin axis that produces this field axis.
        assert actuation.actuator_spin_axis(r_hat, expected) @ spin == pytest.approx(1.0, abs=1e-9)


def test_special_positions() -> None:
    x, z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    # Axial: the field turns with the magnet; radial: against it.
    np.testing.assert_allclose(actuation.field_rotation_axis(z, z), z, atol=1e-12)
    np.testing.assert_allclose(actuation.field_rotation_axis(-z, x), -x, atol=1e-12)


def test_lead_placement_leans_forward_by_the_lead_angle() -> None:
    p = actuation.lead_placement(np.zeros(3), np.array([2.0, 0.0, 0.1]), 0.15, np.radians(30.0))
    np.testing.assert_allclose(p, [0.15 * 0.5, 0.0, 0.15 * np.sqrt(3) / 2], atol=1e-12)
    with pytest.raises(ValueError, match="parallel"):
        actuation.lead_placement(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.15, 0.3)


def test_nearest_turn_shifts_by_whole_turns_to_within_half_a_turn_of_the_reference() -> None:
    # A multi-turn motor told 0.1 rad while at 40 rad would unwind six turns; the same magnet
    # orientation is a whole number of turns away, and one of those is within half a turn.
    rng = np.random.default_rng(5)
    for _ in range(200):
        angle, reference = rng.uniform(-60.0, 60.0, size=2)
        shifted = actuation.nearest_turn(angle, reference)
        turns = (shifted - angle) / (2.0 * np.pi)
        assert turns == pytest.approx(round(turns), abs=1e-9)
        assert abs(shifted - reference) <= np.pi + 1e-9
    assert actuation.nearest_turn(0.1, 40.0) == pytest.approx(0.1 + 6 * 2.0 * np.pi, abs=1e-12)
