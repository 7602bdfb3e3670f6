"""The tube model: arc length, frames, curvature and nearest-point queries against analytic curves.

Tolerances come from interpolation error bounds, stated where used. ``h = RΔθ`` is the spacing
of the given points on a circle of radius R; ``step`` is the tube's dense-table spacing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulators.environments import Tube, TubeSample

RNG_SEED = 7


def circle_points(radius: float, stop_deg: float, every_deg: float, z: float = 0.09) -> np.ndarray:
    theta = np.radians(np.arange(0.0, stop_deg + 1e-9, every_deg))
    return np.c_[radius * np.cos(theta), radius * np.sin(theta), np.full_like(theta, z)]


def helix(radius: float, rise_per_rad: float, turns: float, every_deg: float) -> np.ndarray:
    theta = np.radians(np.arange(0.0, 360.0 * turns + 1e-9, every_deg))
    return np.c_[radius * np.cos(theta), radius * np.sin(theta), rise_per_rad * theta]


def hairpin() -> Tube:
    """A tube that doubles back: 200 mm out along +x, a 25 mm U-turn, 200 mm back, 50 mm from
    the outgoing leg (more than twice the 10 mm lumen radius, so the lumens do not overlap)."""
    out = np.c_[np.linspace(0.0, 0.2, 9), np.zeros(9), np.full(9, 0.09)]
    a = np.radians(np.arange(-90.0, 90.1, 15.0))[1:-1]
    turn = np.c_[0.2 + 0.025 * np.cos(a), 0.025 + 0.025 * np.sin(a), np.full(len(a), 0.09)]
    back = out[::-1] + np.array([0.0, 0.05, 0.0])
    return Tube(np.vstack((out, turn, back)), 0.01, name="hairpin")


# --- arc length ------------------------------------------------------------------------------
def test_straight_tube_has_the_chord_length_and_no_curvature() -> None:
    tube = Tube([[-0.09, 0.0, 0.09], [0.09, 0.0, 0.09]], 0.011)
    assert tube.length_m == pytest.approx(0.18, abs=1e-12)
    s = np.linspace(0.0, tube.length_m, 37)
    np.testing.assert_allclose(tube.points(s), np.c_[s - 0.09, 0 * s, 0 * s + 0.09], atol=1e-12)
    np.testing.assert_allclose(tube.curvature(s), 0.0, atol=1e-9)
    np.testing.assert_allclose(tube.tangents(s), np.tile([1.0, 0.0, 0.0], (37, 1)), atol=1e-12)


def test_collinear_points_unevenly_spaced_give_the_straight_line() -> None:
    x = np.array([0.0, 0.01, 0.05, 0.06, 0.2])
    tube = Tube(np.c_[x, 2 * x, -x], 0.01)
    assert tube.length_m == pytest.approx(math.sqrt(6.0) * 0.2, rel=1e-12)
    assert tube.max_curvature_1_m < 1e-6


def test_circle_arc_length_matches_r_theta() -> None:
    # A cubic spline through points every Δθ is within 5/384·h⁴·|c⁗| = 5/384·R·Δθ⁴ of the
    # circle; the length's first-order change is ∫κ·δ ds, so its relative error is at most
    # 5/384·Δθ⁴ (7.6e-7 at 5°).
    R, every = 0.1, 5.0
    tube = Tube(circle_points(R, 180.0, every), 0.011)
    assert tube.length_m == pytest.approx(math.pi * R, rel=5 / 384 * math.radians(every) ** 4)
    np.testing.assert_allclose(
        tube.knots_s_m, R * np.radians(np.arange(0.0, 180.1, every)), atol=1e-6
    )


def test_points_stay_on_the_circle() -> None:
    # The spline's position error bound 5/384·R·Δθ⁴ holds for a spline with exact end
    # derivatives; the not-a-knot ends are cruder, so keep two point spacings away from them.
    R, every = 0.1, 5.0
    tube = Tube(circle_points(R, 180.0, every), 0.011)
    margin = 2 * R * math.radians(every)
    p = tube.points(np.linspace(margin, tube.length_m - margin, 301))
    bound = 5 / 384 * R * math.radians(every) ** 4
    assert np.abs(np.hypot(p[:, 0], p[:, 1]) - R).max() < bound
    ends = tube.points([0.0, tube.length_m])
    np.testing.assert_allclose(ends, circle_points(R, 180.0, every)[[0, -1]], atol=1e-15)


# --- tangent, frame, curvature -----------------------------------------------------------------
def test_tangent_is_unit_and_matches_finite_differences() -> None:
    R, rise = 0.08, 0.03
    tube = Tube(helix(R, rise, 2.0, 5.0), 0.01)
    kappa = R / (R * R + rise * rise)
    s = np.linspace(0.01, tube.length_m - 0.01, 500)
    t = tube.tangents(s)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-12)
    h = 1e-5
    fd = (tube.points(s + h) - tube.points(s - h)) / (2 * h)
    # Linear interpolation of the tangent between table samples is off by O((step·κ)²);
    # the central difference by (h·κ)²/6 — both with constants below 1.
    assert np.abs(fd - t).max() < (tube.step_m * kappa) ** 2 + (h * kappa) ** 2


def test_frames_are_orthonormal_and_right_handed() -> None:
    tube = Tube(helix(0.08, 0.03, 2.0, 5.0), 0.01)
    F = tube.frames(np.linspace(0.0, tube.length_m, 333))
    np.testing.assert_allclose(
        F @ F.transpose(0, 2, 1), np.broadcast_to(np.eye(3), F.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)


def test_frame_is_rotation_minimising_on_a_helix() -> None:
    # A helix has torsion τ, so a Frenet frame would have n'·b = τ; a parallel-transport frame
    # has n'·b = 0. Piecewise-linear interpolation of the frame between table samples leaves a
    # first-order residue of at most step·κ·τ.
    R, rise = 0.08, 0.03
    w2 = R * R + rise * rise
    kappa, tau = R / w2, rise / w2
    tube = Tube(helix(R, rise, 2.0, 5.0), 0.01)
    s = np.linspace(0.02, tube.length_m - 0.02, 400)
    h = 1e-5
    dn = (tube.frames(s + h)[:, 1] - tube.frames(s - h)[:, 1]) / (2 * h)
    b = tube.frames(s)[:, 2]
    assert np.abs(np.einsum("ij,ij->i", dn, b)).max() < tube.step_m * kappa * tau


def test_frame_rotates_against_the_frenet_frame_at_minus_the_torsion() -> None:
    # Independent reference: relative to the analytic Frenet frame of a helix, the
    # rotation-minimising normal turns at exactly −τ per metre of arc length (Bishop 1975).
    R, rise = 0.08, 0.03
    w = math.hypot(R, rise)
    tau = rise / w**2
    tube = Tube(helix(R, rise, 2.0, 5.0), 0.01)
    s = np.linspace(0.02, tube.length_m - 0.02, 400)
    theta = s / w
    T = np.c_[-R * np.sin(theta), R * np.cos(theta), np.full_like(theta, rise)] / w
    N = np.c_[-np.cos(theta), -np.sin(theta), np.zeros_like(theta)]
    B = np.cross(T, N)
    n = tube.frames(s)[:, 1]
    phi = np.unwrap(np.arctan2(np.einsum("ij,ij->i", n, B), np.einsum("ij,ij->i", n, N)))
    # A frame that followed the Frenet frame would be off by τ·s (up to 4 rad here); 1 mrad
    # (0.06°, far below the degree-level roll the physics and control resolve) bounds the
    # spline's torsion error and the transport error together.
    np.testing.assert_allclose(phi - phi[0], -tau * (s - s[0]), atol=1e-3)


def test_horizontal_tube_starts_with_normal_up_and_vertical_start_uses_x() -> None:
    flat = Tube(circle_points(0.1, 90.0, 10.0), 0.01)
    first = flat.sample(0.0)
    np.testing.assert_allclose(first.normal, [0.0, 0.0, 1.0], atol=1e-12)
    # A planar horizontal curve keeps the normal up all along (transport never tilts it).
    np.testing.assert_allclose(
        flat.frames(np.linspace(0, flat.length_m, 50))[:, 1],
        np.tile([0, 0, 1.0], (50, 1)),
        atol=1e-9,
    )
    rising = Tube([[0.0, 0.0, 0.0], [0.0, 0.0, 0.1]], 0.01)
    np.testing.assert_allclose(rising.sample(0.05).normal, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rising.sample(0.05).binormal, [0.0, 1.0, 0.0], atol=1e-12)


def test_curvature_of_a_circular_arc_is_one_over_r() -> None:
    # The spline's second derivative is within 3/8·h²·|c⁗| = 3/8·Δθ²/R of the circle's; keep
    # two point spacings away from the ends, where the not-a-knot end condition is cruder.
    R, every = 0.1, 5.0
    tube = Tube(circle_points(R, 180.0, every), 0.011)
    margin = 2 * R * math.radians(every)
    s = np.linspace(margin, tube.length_m - margin, 200)
    np.testing.assert_allclose(tube.curvature(s), 1.0 / R, rtol=3 / 8 * math.radians(every) ** 2)


# --- radius ----------------------------------------------------------------------------------
def test_radius_per_point_is_interpolated_without_overshoot() -> None:
    radii = np.array([0.005, 0.004, 0.006, 0.0045, 0.005])
    tube = Tube(circle_points(0.1, 120.0, 30.0), radii)
    # The table is linear between samples one step apart, and PCHIP's slope is at most three
    # times the secant's (Fritsch & Carlson 1980), so at the points it is within this of them:
    slope = 3 * np.abs(np.diff(radii) / np.diff(tube.knots_s_m)).max()
    np.testing.assert_allclose(tube.radius(tube.knots_s_m), radii, atol=slope * tube.step_m)
    s = np.linspace(0.0, tube.length_m, 1000)
    r = tube.radius(s)
    piece = np.clip(np.searchsorted(tube.knots_s_m, s, side="right") - 1, 0, len(radii) - 2)
    lo = np.minimum(radii[piece], radii[piece + 1])
    hi = np.maximum(radii[piece], radii[piece + 1])
    assert np.all((r >= lo - 1e-15) & (r <= hi + 1e-15))


# --- sample() against the vectorised methods -----------------------------------------------
def test_sample_matches_the_vectorised_methods() -> None:
    tube = Tube(helix(0.08, 0.03, 1.0, 10.0), np.linspace(0.008, 0.012, 37))
    rng = np.random.default_rng(RNG_SEED)
    s_all = np.r_[0.0, tube.length_m, rng.uniform(0.0, tube.length_m, 200)]
    F = tube.frames(s_all)
    P = tube.points(s_all)
    r = tube.radius(s_all)
    k = tube.curvature(s_all)
    for j, s in enumerate(s_all):
        smp = tube.sample(float(s))
        assert isinstance(smp, TubeSample)
        assert smp.s_m == s
        np.testing.assert_allclose(smp.point, P[j], atol=1e-15)
        np.testing.assert_allclose(
            np.stack((smp.tangent, smp.normal, smp.binormal)), F[j], atol=1e-14
        )
        assert smp.radius_m == pytest.approx(r[j], abs=1e-15)
        assert smp.curvature_1_m == pytest.approx(k[j], rel=1e-12)


def test_sample_clamps_to_the_tube() -> None:
    tube = Tube(circle_points(0.1, 90.0, 15.0), 0.01)
    assert tube.sample(-0.5).s_m == 0.0
    assert tube.sample(5.0).s_m == tube.length_m
    np.testing.assert_allclose(tube.sample(5.0).point, [0.0, 0.1, 0.09], atol=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        tube.sample(float("nan"))


def test_vectorised_methods_keep_the_input_shape() -> None:
    tube = Tube(circle_points(0.1, 90.0, 15.0), 0.01)
    s = np.full((4, 5), 0.05)
    assert tube.points(s).shape == (4, 5, 3)
    assert tube.frames(s).shape == (4, 5, 3, 3)
    assert tube.radius(s).shape == (4, 5)
    assert tube.curvature(0.05).shape == ()


# --- nearest points -----------------------------------------------------------------------------
def _offset_points(tube: Tube, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points displaced from the centerline within its normal plane by less than the radius."""
    rng = np.random.default_rng(RNG_SEED)
    s = rng.uniform(0.0, tube.length_m, count)
    F = tube.frames(s)
    d = rng.uniform(0.0, 0.999, count) * tube.radius(s)
    a = rng.uniform(0.0, 2 * math.pi, count)
    p = tube.points(s) + d[:, None] * (np.cos(a)[:, None] * F[:, 1] + np.sin(a)[:, None] * F[:, 2])
    return p, s, d


@pytest.mark.parametrize(
    "tube",
    [Tube(helix(0.08, 0.03, 1.5, 10.0), 0.011, name="helix"), hairpin()],
    ids=["helix", "hairpin"],
)
def test_closest_recovers_s_and_distance(tube: Tube) -> None:
    p, s, d = _offset_points(tube, 300)
    s_found, dist = tube.closest(p)
    # Newton converges onto the foot of the interpolated centerline; the construction point is
    # that foot to within the tangent interpolation error (step·κ)²·d ≈ 1e-8 m. 1 µm is a
    # hundredth of the 0.1 mm the physics needs.
    np.testing.assert_allclose(s_found, s, atol=1e-6)
    np.testing.assert_allclose(dist, d, atol=1e-6)
    for j in range(0, 300, 30):
        one_s, one_d = tube.closest(p[j])
        assert isinstance(one_s, float)
        assert one_s == pytest.approx(s_found[j], abs=1e-9)
        assert one_d == pytest.approx(dist[j], abs=1e-9)


def test_closest_beyond_the_end_is_the_end() -> None:
    tube = Tube([[0.0, 0.0, 0.09], [0.1, 0.0, 0.09]], 0.01)
    s, d = tube.closest([0.13, 0.004, 0.09])
    assert s == tube.length_m
    assert d == pytest.approx(math.hypot(0.03, 0.004), abs=1e-12)


def test_closest_near_agrees_with_closest() -> None:
    tube = hairpin()
    p, s, _ = _offset_points(tube, 200)
    rng = np.random.default_rng(RNG_SEED + 1)
    guess = s + rng.uniform(-0.005, 0.005, len(s))
    s_global, d_global = tube.closest(p)
    for j in range(len(s)):
        s_local, d_local = tube.closest_near(p[j], float(guess[j]), 0.02)
        assert s_local == pytest.approx(s_global[j], abs=1e-9)
        assert d_local == pytest.approx(d_global[j], abs=1e-9)


def test_closest_near_stays_in_its_window() -> None:
    tube = hairpin()
    # A point on the return leg, searched for near the outgoing leg: the answer is the best
    # point of the window there, not the global one.
    q = tube.sample(tube.length_m - 0.05).point
    s, d = tube.closest_near(q, 0.05, 0.01)
    assert 0.04 <= s <= 0.06
    assert d == pytest.approx(0.05, abs=1e-6)
    assert tube.closest(q)[0] == pytest.approx(tube.length_m - 0.05, abs=1e-9)


# --- construction errors ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("points", "radius", "match"),
    [
        ([[0.0, 0.0, 0.0]], 0.01, r"n >= 2"),
        ([[0.0, 0.0], [1.0, 0.0]], 0.01, r"\(n, 3\)"),
        ([[0.0, 0.0, 0.0], [0.1, np.nan, 0.0]], 0.01, r"centerline_m\[1\]: non-finite"),
        ([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0]], 0.01, r"centerline_m\[2\]: repeats"),
        ([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], 0.0, r"radius_m: expected a positive"),
        ([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], [0.01, -0.01], r"radius_m\[1\]: expected a positive"),
        (
            [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]],
            [0.01, 0.01, 0.01],
            r"radius_m: expected one value or 2",
        ),
    ],
)
def test_bad_tubes_are_rejected(points: list[list[float]], radius: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Tube(points, radius)  # type: ignore[arg-type]
