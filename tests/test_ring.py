"""The ring's quadrature field against magpylib's exact CylinderSegment (the independent oracle)."""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms.constants import MU0
from algorithms.magnetics import dipole_field
from simulators.parameters import PhysicsParams
from simulators.ring import RingMagnet

RNG_SEED = 20261213
DISTANCES_M = (0.05, 0.06, 0.08, 0.1, 0.15)
REQUIRED_RELATIVE_ERROR = 1e-3  # the accuracy target at >= 50 mm
DOCUMENTED_RELATIVE_ERROR = {0.05: 3.9e-5, 0.06: 1.3e-5, 0.08: 2.4e-6, 0.1: 6.4e-7, 0.15: 5.7e-8}
"""The default rule's maximum error in the module docstring's table (two significant digits).
Other modules rely on it (test_magnetometers takes 3.95e-5 as the ring's error at >= 50 mm)."""


@pytest.fixture(scope="module")
def ring() -> RingMagnet:
    return RingMagnet.from_params(PhysicsParams())


def _directions(n: int) -> np.ndarray:
    """Near-uniform unit vectors (a Fibonacci sphere): every direction within ~4°."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0**0.5) * i
    return np.column_stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)]
    )


def _magpylib_ring(
    ring: RingMagnet, center: np.ndarray, rotation: Rotation
) -> magpy.magnet.CylinderSegment:
    # CylinderSegment's axis is its local z; we magnetise it along its local x (diametric).
    # magpylib is SI and takes the polarisation J = µ0 M = µ0 m / V.
    J = MU0 * ring.moment_Am2 / ring.volume_m3
    return magpy.magnet.CylinderSegment(
        polarization=(J, 0.0, 0.0),
        dimension=(ring.inner_radius_m, ring.outer_radius_m, ring.length_m, 0.0, 360.0),
        position=center,
        orientation=rotation,
    )


def _relative_error(got: np.ndarray, expected: np.ndarray) -> np.ndarray:
    return np.linalg.norm(got - expected, axis=1) / np.linalg.norm(expected, axis=1)


def test_from_params_is_the_capsule_ring(ring: RingMagnet) -> None:
    physics = PhysicsParams()
    assert ring.outer_radius_m == pytest.approx(6.4e-3)
    assert ring.inner_radius_m == pytest.approx(4.5e-3)
    assert ring.length_m == pytest.approx(15e-3)
    assert ring.moment_Am2 == pytest.approx(physics.capsule_moment_Am2)
    assert ring.moment_Am2 == pytest.approx(0.96, rel=0.01)
    # The nodes carry the whole moment and lie inside the ring.
    assert ring.weights.sum() == pytest.approx(1.0, rel=1e-14)
    rho = np.hypot(ring.nodes_m[:, 0], ring.nodes_m[:, 1])
    assert (rho > ring.inner_radius_m).all() and (rho < ring.outer_radius_m).all()
    assert (np.abs(ring.nodes_m[:, 2]) < ring.length_m / 2).all()


@pytest.mark.parametrize("pose", range(4))
def test_matches_magpylib_cylinder_segment_in_any_pose_and_beats_a_dipole(
    ring: RingMagnet, pose: int
) -> None:
    rng = np.random.default_rng(RNG_SEED + pose)
    rotation = Rotation.identity() if pose == 0 else Rotation.random(random_state=rng)
    center = np.zeros(3) if pose == 0 else rng.uniform(-0.1, 0.1, 3)
    frame = rotation.as_matrix()
    axis, moment_dir = frame[:, 2], frame[:, 0]
    exact_ring = _magpylib_ring(ring, center, rotation)
    directions = _directions(1500)
    for distance in DISTANCES_M:
        points = center + distance * directions
        expected = exact_ring.getB(points)
        quadrature = ring.field(points, center, axis, moment_dir)
        dipole = dipole_field(points - center, ring.moment_Am2 * moment_dir)
        quad_error = _relative_error(quadrature, expected).max()
        dipole_error = _relative_error(dipole, expected).max()
        assert quad_error <= REQUIRED_RELATIVE_ERROR, (distance, quad_error)
        # The table is right to its last digit (plus half a unit of it, for the rounding).
        documented = DOCUMENTED_RELATIVE_ERROR[distance]
        half_unit = 0.05 * 10.0 ** math.floor(math.log10(documented))
        assert quad_error <= documented + half_unit, (distance, quad_error, documented)
        assert quad_error < dipole_error, (distance, quad_error, dipole_error)
        if distance == DISTANCES_M[0]:
            # Where the requirement bites, the point dipole fails it: the quadrature is needed.
            assert dipole_error > REQUIRED_RELATIVE_ERROR


def test_per_point_poses_give_each_point_the_field_of_its_own_pose(ring: RingMagnet) -> None:
    rng = np.random.default_rng(RNG_SEED + 10)
    n = 40
    rotations = Rotation.random(n, random_state=rng)
    frames = rotations.as_matrix()
    centers = rng.uniform(-0.02, 0.02, (n, 3)) + np.array([0.0, 0.0, 0.09])
    points = np.column_stack(
        [rng.uniform(-0.27, 0.27, n), rng.uniform(-0.21, 0.21, n), 0 * centers[:, 0]]
    )
    got = ring.field(points, centers, frames[:, :, 2], frames[:, :, 0])
    expected = np.array(
        [_magpylib_ring(ring, centers[i], rotations[i]).getB(points[i]) for i in range(n)]
    )
    assert _relative_error(got, expected).max() <= REQUIRED_RELATIVE_ERROR
    # The poses really differ: the field of the first pose alone is wrong for the others.
    shared = ring.field(points, centers[0], frames[0, :, 2], frames[0, :, 0])
    assert _relative_error(shared[1:], expected[1:]).max() > 0.1


def test_a_single_pose_broadcasts_over_points(ring: RingMagnet) -> None:
    rng = np.random.default_rng(RNG_SEED + 11)
    frame = Rotation.random(random_state=rng).as_matrix()
    points = rng.uniform(-0.2, 0.2, (30, 3)) + np.array([0.0, 0.0, 0.3])
    center = np.array([0.01, -0.02, 0.05])
    one = ring.field(points, center, frame[:, 2], frame[:, 0])
    many = ring.field(
        points,
        np.tile(center, (30, 1)),
        np.tile(frame[:, 2], (30, 1)),
        np.tile(frame[:, 0], (30, 1)),
    )
    # Equal up to the order of floating-point operations.
    np.testing.assert_allclose(one, many, rtol=1e-13, atol=1e-22)


def test_the_inlined_kernel_is_the_sum_of_library_dipoles(ring: RingMagnet) -> None:
    # field() writes the dipole kernel out in the ring frame for speed; it must equal summing
    # algorithms.magnetics.dipole_field over the same nodes and weights in the world frame.
    rng = np.random.default_rng(RNG_SEED + 12)
    frame = Rotation.random(random_state=rng).as_matrix()
    center = np.array([0.03, 0.01, 0.08])
    points = rng.uniform(-0.2, 0.2, (25, 3))
    nodes_world = center + ring.nodes_m @ frame.T
    moments = ring.moment_Am2 * ring.weights[:, None] * frame[:, 0]
    expected = dipole_field(points[:, None, :] - nodes_world, moments).sum(axis=1)
    got = ring.field(points, center, frame[:, 2], frame[:, 0])
    np.testing.assert_allclose(got, expected, rtol=1e-11, atol=1e-20)


def test_more_nodes_converge_on_the_exact_field() -> None:
    physics = PhysicsParams()
    coarse = RingMagnet.from_params(physics)
    fine = RingMagnet(
        coarse.outer_radius_m,
        coarse.inner_radius_m,
        coarse.length_m,
        coarse.moment_Am2,
        n_radial=3,
        n_angular=8,
        n_axial=4,
    )
    points = 0.05 * _directions(800)
    exact = _magpylib_ring(coarse, np.zeros(3), Rotation.identity()).getB(points)
    args = (np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert (
        _relative_error(fine.field(points, *args), exact).max()
        < _relative_error(coarse.field(points, *args), exact).max()
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"outer_radius_m": -1.0}, "outer_radius_m"),
        ({"inner_radius_m": 7e-3}, "inner_radius_m"),
        ({"length_m": 0.0}, "length_m"),
        ({"moment_Am2": float("nan")}, "moment_Am2"),
        ({"n_angular": 0}, "n_angular"),
    ],
)
def test_bad_geometry_is_refused(kwargs: dict[str, float], message: str) -> None:
    base = {
        "outer_radius_m": 6.4e-3,
        "inner_radius_m": 4.5e-3,
        "length_m": 15e-3,
        "moment_Am2": 0.96,
    }
    base.update(kwargs)
    with pytest.raises(ValueError, match=message):
        RingMagnet(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("points", "axis", "moment_dir", "message"),
    [
        (np.zeros((4, 2)), [0, 0, 1.0], [1.0, 0, 0], "points"),
        (np.ones((4, 3)), [0, 0, 2.0], [1.0, 0, 0], "axes"),
        (np.ones((4, 3)), [0, 0, 1.0], [0.6, 0, 0.8], "perpendicular"),
        (np.ones((4, 3)), [0, 0, 1.0], [[1.0, 0, 0]] * 3, "moment_dirs"),
        (np.ones((4, 3)), [0, 0, float("nan")], [1.0, 0, 0], "axes"),
    ],
)
def test_bad_field_arguments_are_refused(
    ring: RingMagnet, points: np.ndarray, axis: list[float], moment_dir: list[float], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        ring.field(points, np.zeros(3), axis, moment_dir)


def test_far_points_use_the_dipole_within_its_documented_error() -> None:
    """With ``dipole_beyond_m``, far points get the point dipole, which is within 1e-3 of the
    exact ring from 150 mm (module table), and near points keep the quadrature."""
    physics = PhysicsParams()
    hybrid = RingMagnet.from_params(physics, dipole_beyond_m=0.15)
    exact_rule = RingMagnet.from_params(physics)
    rng = np.random.default_rng(11)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    distances = rng.uniform(0.06, 0.3, size=(200, 1))
    center = np.array([0.01, -0.02, 0.09])
    points = center + directions * distances
    axis, moment = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.6, 0.8])
    got = hybrid.field(points, center, axis, moment)
    reference = exact_rule.field(points, center, axis, moment)
    near = distances[:, 0] <= 0.15
    np.testing.assert_array_equal(got[near], reference[near])
    rel = np.linalg.norm(got[~near] - reference[~near], axis=1) / np.linalg.norm(
        reference[~near], axis=1
    )
    assert rel.max() < 1e-3
    assert rel.max() > 0.0  # the far points really took the cheaper model
