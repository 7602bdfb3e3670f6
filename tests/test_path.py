"""Path generation (GMM by EM + cubic spline) against known centrelines built from arcs.

The insertions are synthetic, not simulated: a capsule moves along a known track (the centreline
plus a slowly varying lateral offset of up to ±3 mm, as when it rests on the wall) at a varying
speed with stalls (repeated positions), and the localizer adds 1 mm Gaussian noise per axis at
50 Hz. The reference geometry is evaluated analytically and searched with a k-d tree, so it is
independent of the code under test.

Error budget for the path against the capsule's track (σ = 1 mm, 50 Hz, 12 mm spacing):

- a knot is a cluster mean over ≥ ~30 bins of 5 samples: σ/√150 ≈ 0.08 mm per axis;
- a cluster mean lies inside a bend by h²/(24R) ≈ 0.24 mm (h = 12 mm, R = 25 mm);
- a cubic spline cannot follow a jump Δκ of curvature (arc to arc at the S-bend's inflection,
  Δκ = 2/40 mm⁻¹) closer than about Δκ·h²/16 ≈ 0.45 mm;
- the ends average ≥ 2 s of samples: σ/√100 = 0.1 mm per axis.

Hence RMS < 0.5 mm and max < 1.5 mm against the track (about 0.24 + 0.45 + 4·0.08·√3 ≈ 1.2 mm);
against the centreline the triangle inequality adds the offset: max < 3 + 1.5 mm and
RMS < RMS(offset) + 0.5 mm. The length may fall short by the inward bias over the bends,
bias/R ≈ 1 %: within 2 %.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from algorithms.path import MIN_USABLE_POINTS, Path, PathConfig, generate_path, path_from_points

FloatArray = NDArray[np.float64]

NOISE_M = 1e-3
OFFSET_M = 3e-3
RATE_HZ = 50.0
SPACING_M = PathConfig().cluster_spacing_m

TRACK_RMS_TOL_M = 0.5e-3
TRACK_MAX_TOL_M = 1.5e-3
LENGTH_TOL = 0.02
# Stalled ends are averaged over ≥ 2 s (100 samples): 0.1 mm per axis, 0.4 mm at 4σ in 3-D.
END_TOL_M = 0.5e-3
# Knot errors δ ≲ 0.5 mm (the RMS budget) one spacing h apart bend a cubic spline by about
# 6δ/h² ≈ 21 m⁻¹ beyond the track's own curvature; a kink or loop at the scale of the noise
# (≤ 3 mm) would be ≥ 1/(3 mm) ≈ 330 m⁻¹.
CURVATURE_EXCESS_TOL = 6 * TRACK_RMS_TOL_M / SPACING_M**2


# --------------------------------------------------------------------------- references


@dataclass(frozen=True)
class Centreline:
    """A planar chain of straight segments and circular arcs, climbing at a constant slope."""

    segments: tuple[tuple[float, float], ...]  # (planar length m, signed curvature 1/m)
    start: tuple[float, float, float] = (-0.15, -0.05, 0.10)
    climb: float = 0.0  # dz per planar length

    @property
    def scale(self) -> float:
        return math.sqrt(1.0 + self.climb**2)

    @property
    def length(self) -> float:
        return sum(seg for seg, _ in self.segments) * self.scale

    def _planar(self, lam: FloatArray) -> tuple[FloatArray, FloatArray]:
        xy = np.zeros((*lam.shape, 2))
        heading = np.zeros(lam.shape)
        x0, y0, th0, lam0 = self.start[0], self.start[1], 0.0, 0.0
        for k, (seg, kap) in enumerate(self.segments):
            last = k == len(self.segments) - 1
            m = (lam >= lam0) & ((lam < lam0 + seg) | last)
            d = lam[m] - lam0
            th = th0 + kap * d
            if kap == 0.0:
                xy[m] = np.column_stack((x0 + d * np.cos(th0), y0 + d * np.sin(th0)))
            else:
                xy[m] = np.column_stack(
                    (x0 + (np.sin(th) - np.sin(th0)) / kap, y0 - (np.cos(th) - np.cos(th0)) / kap)
                )
            heading[m] = th
            th1 = th0 + kap * seg
            if kap == 0.0:
                x0, y0 = x0 + seg * np.cos(th0), y0 + seg * np.sin(th0)
            else:
                x0 += (np.sin(th1) - np.sin(th0)) / kap
                y0 -= (np.cos(th1) - np.cos(th0)) / kap
            th0, lam0 = th1, lam0 + seg
        return xy, heading

    def position(self, ell: FloatArray) -> FloatArray:
        lam = np.asarray(ell, dtype=float) / self.scale
        xy, _ = self._planar(lam)
        return np.column_stack((xy, self.start[2] + self.climb * lam))

    def offset(self, ell: FloatArray) -> FloatArray:
        """The capsule's lateral offset from the centreline, |offset| ≤ OFFSET_M, slowly varying
        in size (140 mm period) and direction (one turn per 0.63 m)."""
        ell = np.asarray(ell, dtype=float)
        _, th = self._planar(ell / self.scale)
        tangent = np.column_stack((np.cos(th), np.sin(th), np.full_like(th, self.climb)))
        tangent /= self.scale
        normal = np.column_stack((-np.sin(th), np.cos(th), np.zeros_like(th)))
        binormal = np.cross(tangent, normal)
        size = OFFSET_M * np.sin(2 * np.pi * ell / 0.14 + 0.3)
        turn = ell / 0.1
        return size[:, None] * (np.cos(turn)[:, None] * normal + np.sin(turn)[:, None] * binormal)

    def track(self, ell: FloatArray) -> FloatArray:
        """Where the capsule actually is after travelling ell along the tube."""
        return self.position(ell) + self.offset(ell)


R_S = 0.040
S_BEND = Centreline(
    segments=(
        (0.040, 0.0),
        (np.pi / 2 * R_S, 1 / R_S),
        (np.pi / 2 * R_S, -1 / R_S),
        (0.050, 0.0),
        (np.pi / 3 * 0.05, 1 / 0.05),
        (0.030, 0.0),
    ),
    climb=0.05,
)
SHORT = Centreline(segments=((0.02, 0.0), (0.05, 1 / 0.06)))
R_U = 0.025  # legs 50 mm apart: the 22 mm tubes of the scenarios, 28 mm of wall and gap between
U_TURN = Centreline(
    segments=((0.080, 0.0), (np.pi * R_U, 1 / R_U), (0.080, 0.0)), start=(-0.1, -0.06, 0.1)
)


def dense(f: Callable[[FloatArray], FloatArray], length: float, step: float = 5e-5) -> FloatArray:
    """f at arc lengths 0 … length in steps of ``step``."""
    return f(np.linspace(0.0, length, math.ceil(length / step) + 1))


def distances(points: FloatArray, reference: FloatArray) -> FloatArray:
    """Distance from each point to a dense reference polyline (k-d tree over its vertices; with
    0.05 mm vertex spacing this overestimates by < 0.03 mm)."""
    return np.asarray(cKDTree(reference).query(points)[0], dtype=float)


def curvature(points: FloatArray) -> FloatArray:
    """Discrete curvature of a polyline: turning angle per chord length, 1/m."""
    chords = np.diff(points, axis=0)
    lengths = np.linalg.norm(chords, axis=1)
    unit = chords / lengths[:, None]
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", unit[1:], unit[:-1]), -1.0, 1.0))
    return np.asarray(angle / lengths[1:], dtype=float)


def polyline_length(points: FloatArray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


@dataclass(frozen=True)
class Insertion:
    t_s: FloatArray
    positions_m: FloatArray
    velocities_m_s: FloatArray


def insertion(
    cl: Centreline,
    seed: int,
    stalls: tuple[tuple[float, float], ...] = ((20.0, 15.0), (70.0, 25.0), (115.0, 10.0)),
    start_stall_s: float = 4.0,
    end_stall_s: float = 6.0,
) -> Insertion:
    """Samples of an AP insertion: speed 1–4 mm/s, stalls (repeated positions), noise."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    t = np.arange(0.0, 2000.0, dt)
    speed = 2.5e-3 * (1.0 + 0.6 * np.sin(2 * np.pi * t / 29.0))
    for t0, duration in stalls:
        speed[(t >= t0) & (t < t0 + duration)] = 0.0
    speed[t < start_stall_s] = 0.0
    ell = np.concatenate(([0.0], np.cumsum(speed[:-1]) * dt))
    arrive = int(np.argmax(ell >= cl.length))
    n = arrive + int(end_stall_s * RATE_HZ) + 1
    t, ell, speed = t[:n], np.minimum(ell[:n], cl.length), speed[:n].copy()
    speed[arrive:] = 0.0
    h = 1e-5
    ahead, behind = np.clip(ell + h, 0, cl.length), np.clip(ell - h, 0, cl.length)
    direction = (cl.track(ahead) - cl.track(behind)) / (ahead - behind)[:, None]
    return Insertion(
        t_s=t,
        positions_m=cl.track(ell) + rng.normal(0.0, NOISE_M, (n, 3)),
        # The localizer's velocity: 0.1 mm/s of noise per axis.
        velocities_m_s=direction * speed[:, None] + rng.normal(0.0, 0.1e-3, (n, 3)),
    )


@dataclass(frozen=True)
class Case:
    name: str
    cl: Centreline
    path: Path
    track: FloatArray  # dense true track of the capsule
    centreline: FloatArray  # dense true centreline


def _case(name: str, cl: Centreline, seed: int, with_velocities: bool) -> Case:
    ins = insertion(cl, seed)
    path = generate_path(ins.t_s, ins.positions_m, ins.velocities_m_s if with_velocities else None)
    return Case(name, cl, path, dense(cl.track, cl.length), dense(cl.position, cl.length))


@pytest.fixture(scope="module", params=["s-bend/localizer-velocity", "u-turn/estimated-velocity"])
def case(request: pytest.FixtureRequest) -> Case:
    if request.param.startswith("s-bend"):
        return _case(request.param, S_BEND, seed=1, with_velocities=True)
    return _case(request.param, U_TURN, seed=2, with_velocities=False)


@pytest.fixture(scope="module")
def u_path() -> Path:
    return _case("u", U_TURN, seed=3, with_velocities=True).path


# --------------------------------------------------------------------------- recovery


def test_path_follows_the_capsule_track(case: Case) -> None:
    on_path = case.path.sample(math.ceil(case.path.length_m / 5e-4) + 1)
    fine_path = case.path.sample(math.ceil(case.path.length_m / 5e-5) + 1)
    forward = distances(on_path, case.track)
    backward = distances(case.track[::10], fine_path)
    for d in (forward, backward):
        assert math.sqrt(float(np.mean(d**2))) < TRACK_RMS_TOL_M
        assert float(d.max()) < TRACK_MAX_TOL_M


def test_path_recovers_the_centreline_within_the_wall_offset(case: Case) -> None:
    offset = np.linalg.norm(dense(case.cl.offset, case.cl.length), axis=1)
    rms_offset = math.sqrt(float(np.mean(offset**2)))
    on_path = case.path.sample(math.ceil(case.path.length_m / 5e-4) + 1)
    fine_path = case.path.sample(math.ceil(case.path.length_m / 5e-5) + 1)
    for d in (distances(on_path, case.centreline), distances(case.centreline[::10], fine_path)):
        assert math.sqrt(float(np.mean(d**2))) < rms_offset + TRACK_RMS_TOL_M
        assert float(d.max()) < OFFSET_M + TRACK_MAX_TOL_M


def test_length_matches_the_travel(case: Case) -> None:
    track_length = polyline_length(case.track)
    assert abs(case.path.length_m / track_length - 1.0) < LENGTH_TOL
    # Against the centreline, plus whatever the wall offset itself changes the length by.
    drift = abs(track_length / case.cl.length - 1.0)
    assert abs(case.path.length_m / case.cl.length - 1.0) < LENGTH_TOL + drift


def test_ends_and_orientation(case: Case) -> None:
    path = case.path
    assert np.linalg.norm(path.point(0.0) - case.track[0]) < END_TOL_M
    assert np.linalg.norm(path.point(1.0) - case.track[-1]) < END_TOL_M
    start_dir = case.track[200] - case.track[0]
    end_dir = case.track[-1] - case.track[-201]
    assert path.tangent(0.0) @ start_dir / np.linalg.norm(start_dir) > 0.99
    assert path.tangent(1.0) @ end_dir / np.linalg.norm(end_dir) > 0.99


def test_stalls_make_no_kink_or_loop(case: Case) -> None:
    step = 0.5e-3
    track_kappa = curvature(case.track[:: round(step / 5e-5)]).max()
    path_kappa = curvature(case.path.sample(math.ceil(case.path.length_m / step) + 1)).max()
    assert path_kappa < track_kappa + CURVATURE_EXCESS_TOL
    # No loop or back-tracking: walking along the track, the nearest s never goes backward by
    # more than the track-to-path error allows.
    walk = np.vstack((case.track[::100], case.track[-1]))
    s = np.array([case.path.closest(p)[0] for p in walk])
    assert np.all(np.diff(s) * case.path.length_m > -TRACK_MAX_TOL_M)
    assert s[0] < 0.01
    assert s[-1] > 0.99


def test_ends_when_the_recording_starts_and_stops_moving() -> None:
    ins = insertion(S_BEND, seed=4, start_stall_s=0.0, end_stall_s=0.0)
    path = generate_path(ins.t_s, ins.positions_m, ins.velocities_m_s)
    track = dense(S_BEND.track, S_BEND.length)
    # Line fit over the first/last 2 s (100 samples): 2σ/√100 = 0.2 mm per axis, 0.8 mm at 4σ
    # in 3-D, plus a·T²/12 ≤ 0.2 mm of bias at 4 mm/s on the 40 mm bends: 1 mm.
    assert np.linalg.norm(path.point(0.0) - track[0]) < 1e-3
    assert np.linalg.norm(path.point(1.0) - track[-1]) < 1e-3
    d = distances(path.sample(601), track)
    assert float(d.max()) < TRACK_MAX_TOL_M


def test_an_end_reached_moving_is_the_line_fit_not_the_first_bin() -> None:
    """Coarse 1 s bins at a steady 2.5 mm/s: the first bin's mean lies v·0.49 s ≈ 1.2 mm
    inside the path, the intercept of the line fitted to the first 2 s (100 samples) at the
    recording's first instant. With 0.1 mm of noise that intercept is good to 2σ/√100 = 0.02
    mm per axis, under 0.15 mm at 4σ in 3-D; the track is straight, so the fit has no bias."""
    rng = np.random.default_rng(12)
    t = np.arange(0.0, 40.0, 1.0 / RATE_HZ)
    speed = 2.5e-3
    true = np.column_stack((-0.05 + speed * t, np.zeros_like(t), np.full_like(t, 0.1)))
    positions = true + rng.normal(0.0, 0.1e-3, true.shape)
    velocities = np.tile([speed, 0.0, 0.0], (len(t), 1)) + rng.normal(0.0, 0.1e-3, true.shape)
    path = generate_path(t, positions, velocities, PathConfig(downsample_hz=1.0))
    assert np.linalg.norm(path.point(0.0) - true[0]) < 0.15e-3
    assert np.linalg.norm(path.point(1.0) - true[-1]) < 0.15e-3


def _rocking_insertion(seed: int, amplitude_m: float) -> Insertion:
    """An insertion that rocks back and forth along SHORT by ±amplitude at 0.2 Hz while it
    advances at 1 mm/s: its travel, counted out and back, makes K too large for the track."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, SHORT.length / 1e-3 + 10.0, 1.0 / RATE_HZ)
    omega = 2.0 * np.pi * 0.2
    ell = np.clip(1e-3 * t + amplitude_m * np.sin(omega * t), 0.0, SHORT.length)
    speed = 1e-3 + amplitude_m * omega * np.cos(omega * t)
    h = 1e-5
    ahead, behind = np.clip(ell + h, 0, SHORT.length), np.clip(ell - h, 0, SHORT.length)
    direction = (SHORT.track(ahead) - SHORT.track(behind)) / (ahead - behind)[:, None]
    return Insertion(
        t_s=t,
        positions_m=SHORT.track(ell) + rng.normal(0.0, NOISE_M, (len(t), 3)),
        velocities_m_s=direction * speed[:, None],
    )


@pytest.mark.parametrize("amplitude_m", [4e-3, 6e-3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_crowded_components_are_merged_and_none_crowds_an_end(
    seed: int, amplitude_m: float
) -> None:
    """Components that land on top of each other are merged, and those next to an end point
    dropped, so no span of the spline is shorter than half a spacing. Knot errors δ ≤ 0.5 mm
    then bend it by at most 6δ/(h/2)² beyond the track, four times the bound for spans of a
    full spacing; knots a millimetre apart would kink it by hundreds of 1/m."""
    ins = _rocking_insertion(seed, amplitude_m)
    path = generate_path(ins.t_s, ins.positions_m, ins.velocities_m_s)
    spans = np.linalg.norm(np.diff(path.knots_m, axis=0), axis=1)
    assert spans.min() >= 0.5 * SPACING_M
    track = dense(SHORT.track, SHORT.length)
    assert float(distances(path.sample(601), track).max()) < TRACK_MAX_TOL_M
    step = 0.5e-3
    track_kappa = curvature(track[:: round(step / 5e-5)]).max()
    path_kappa = curvature(path.sample(math.ceil(path.length_m / step) + 1)).max()
    assert path_kappa < track_kappa + 4.0 * CURVATURE_EXCESS_TOL


def test_a_brief_localizer_glitch_does_not_pull_the_path() -> None:
    """0.2 s of positions 40 mm off the track (10 samples, 2–3 bins) while moving: EM may give
    them a component of their own, but with fewer than 3 members it is fitted to outliers
    and dropped; kept, it would pull the spline out to them."""
    ins = insertion(S_BEND, seed=0)
    positions = ins.positions_m.copy()
    glitch = int(50.0 * RATE_HZ)  # t = 50 s: moving, between the stalls
    positions[glitch : glitch + 10] += [0.0, 0.0, 0.04]
    path = generate_path(ins.t_s, positions, ins.velocities_m_s)
    d = distances(path.sample(601), dense(S_BEND.track, S_BEND.length))
    assert float(d.max()) < TRACK_MAX_TOL_M


def test_stalled_samples_do_not_shape_the_path() -> None:
    # While stalled for 40 s (400 bins, against ~50 per component), the recorded positions
    # sit 5 mm off the track. Dropped as stalled, they cannot pull a knot; kept, they would
    # drag one component mean ~4 mm off.
    ins = insertion(SHORT, seed=10, stalls=((12.0, 40.0),))
    stalled = (ins.t_s >= 12.0) & (ins.t_s < 52.0)
    positions = ins.positions_m.copy()
    positions[stalled] += [0.0, 0.0, 0.005]
    path = generate_path(ins.t_s, positions, ins.velocities_m_s)
    d = distances(path.sample(301), dense(SHORT.track, SHORT.length))
    assert float(d.max()) < TRACK_MAX_TOL_M


def test_generation_is_deterministic() -> None:
    ins = insertion(SHORT, seed=5, stalls=((10.0, 5.0),))
    a = generate_path(ins.t_s, ins.positions_m)
    b = generate_path(ins.t_s, ins.positions_m)
    np.testing.assert_array_equal(a.knots_m, b.knots_m)


# --------------------------------------------------------------------------- closest point


def test_closest_recovers_s_for_points_off_the_path_on_a_u_turn(u_path: Path) -> None:
    rng = np.random.default_rng(7)
    tol_s = 1e-7 / u_path.length_m  # 0.1 µm
    for s_true in np.linspace(0.0, 1.0, 41)[1:-1]:
        t = u_path.tangent(s_true)
        n = rng.normal(size=3)
        n -= (n @ t) * t
        n /= np.linalg.norm(n)
        # Up to 8 mm off: inside the local radius of curvature (≥ 16 mm on this path) and well
        # nearer this leg than the other one (50 mm away).
        r = rng.uniform(0.0, 8e-3)
        s, d = u_path.closest(u_path.point(s_true) + r * n)
        assert abs(s - s_true) < tol_s
        assert abs(d - r) < 1e-7


def test_closest_is_global_against_brute_force(u_path: Path) -> None:
    s_dense = np.linspace(0.0, 1.0, 100_001)  # 2.4 µm steps
    pts = u_path.point(s_dense)
    tree = cKDTree(pts)
    lo, hi = pts.min(axis=0) - 0.01, pts.max(axis=0) + 0.01
    for q in np.random.default_rng(8).uniform(lo, hi, (60, 3)):
        s, d = u_path.closest(q)
        d_ref, i = tree.query(q)
        assert d <= d_ref + 1e-9  # never worse than the dense search
        assert d == pytest.approx(d_ref, abs=1e-6)
        assert abs(s - s_dense[i]) * u_path.length_m < 1e-5
        assert np.linalg.norm(u_path.point(s) - q) == pytest.approx(d, abs=1e-12)
    # Points between the legs, nearly equidistant from both: either leg may win, not a point
    # in between.
    between = 0.5 * (u_path.point(0.1) + u_path.point(0.9))
    for q in (between, between + np.array([0.0, 0.0, 0.004])):
        s, d = u_path.closest(q)
        assert d == pytest.approx(float(tree.query(q)[0]), abs=1e-6)
        assert min(abs(s - 0.1), abs(s - 0.9)) < 0.02
    # Near the centre of the turn, where the whole half circle is almost equally near.
    centre = 0.5 * (u_path.point(0.335) + u_path.point(0.665))
    for q in (centre, centre + np.array([0.002, 0.0, 0.003])):
        s, d = u_path.closest(q)
        assert d == pytest.approx(float(tree.query(q)[0]), abs=1e-6)
        assert np.linalg.norm(u_path.point(s) - q) == pytest.approx(d, abs=1e-12)


def test_closest_beyond_the_ends(u_path: Path) -> None:
    for s_end in (0.0, 1.0):
        outward = u_path.tangent(s_end) * (1.0 if s_end else -1.0)
        s, d = u_path.closest(u_path.point(s_end) + 0.005 * outward)
        assert s == s_end
        assert d == pytest.approx(0.005, abs=1e-9)


# --------------------------------------------------------------------------- parameterisation


def test_s_is_proportional_to_arc_length(u_path: Path) -> None:
    pts = u_path.sample(20_001)
    cumulative = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    # The chord of a 12 µm step misses the arc by κ²h²/24 relative: ~1e-11.
    assert cumulative[-1] == pytest.approx(u_path.length_m, rel=1e-8)
    s = np.linspace(0.0, 1.0, 20_001)
    assert np.max(np.abs(cumulative / cumulative[-1] - s)) < 1e-8
    assert u_path.arc_length(0.2, 0.7) == pytest.approx(0.5 * u_path.length_m, rel=1e-12)
    assert u_path.arc_length(0.7, 0.2) == pytest.approx(-0.5 * u_path.length_m, rel=1e-12)


def test_tangent_is_the_unit_derivative(u_path: Path) -> None:
    s = np.linspace(0.05, 0.95, 19)
    h = 1e-6
    numeric = (u_path.point(s + h) - u_path.point(s - h)) / (2 * h * u_path.length_m)
    np.testing.assert_allclose(np.linalg.norm(u_path.tangent(s), axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(u_path.tangent(s), numeric, atol=1e-6)


def test_s_at_distance_round_trips_and_clamps(u_path: Path) -> None:
    rng = np.random.default_rng(9)
    for s0, d in zip(rng.uniform(0.1, 0.9, 10), rng.uniform(-0.02, 0.02, 10), strict=True):
        s1 = u_path.s_at_distance(s0, d)
        assert u_path.arc_length(s0, s1) == pytest.approx(d, abs=1e-12)
        assert u_path.s_at_distance(s1, -d) == pytest.approx(s0, abs=1e-12)
        # Measured independently along the curve.
        part = u_path.truncate(min(s0, s1), max(s0, s1)).sample(4001)
        assert polyline_length(part) == pytest.approx(abs(d), rel=1e-6)
    assert u_path.s_at_distance(0.9, 10 * u_path.length_m) == 1.0
    assert u_path.s_at_distance(0.1, -10 * u_path.length_m) == 0.0


def test_truncate_forward(u_path: Path) -> None:
    part = u_path.truncate(0.2, 0.7)
    assert part.length_m == pytest.approx(u_path.arc_length(0.2, 0.7), rel=1e-12)
    s = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(part.point(s), u_path.point(0.2 + 0.5 * s), atol=1e-12)
    np.testing.assert_allclose(part.tangent(s), u_path.tangent(0.2 + 0.5 * s), atol=1e-12)
    assert polyline_length(part.sample(4001)) == pytest.approx(part.length_m, rel=1e-6)


def test_truncate_backward_reverses_the_orientation(u_path: Path) -> None:
    back = u_path.truncate(0.7, 0.2)  # withdrawal: from s = 0.7 back to s = 0.2
    assert back.length_m == pytest.approx(abs(u_path.arc_length(0.7, 0.2)), rel=1e-12)
    s = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(back.point(s), u_path.point(0.7 - 0.5 * s), atol=1e-12)
    np.testing.assert_allclose(back.tangent(s), -u_path.tangent(0.7 - 0.5 * s), atol=1e-12)
    np.testing.assert_allclose(back.point(0.0), u_path.point(0.7), atol=1e-12)
    np.testing.assert_allclose(back.point(1.0), u_path.point(0.2), atol=1e-12)
    # closest() and s_at_distance() work in the reversed frame too.
    s_back, d = back.closest(u_path.point(0.6))
    assert s_back == pytest.approx(0.2, abs=1e-8)
    assert d < 1e-9
    assert back.s_at_distance(0.0, 0.1 * u_path.length_m) == pytest.approx(0.2)
    # A part of a part, reversed again, is the plain part.
    again = back.truncate(0.8, 0.2)  # u_path s from 0.3 to 0.6
    np.testing.assert_allclose(again.point(s), u_path.point(0.3 + 0.3 * s), atol=1e-12)


def test_to_dict_round_trips_through_json(u_path: Path) -> None:
    for path in (u_path, u_path.truncate(0.8, 0.1)):
        data = json.loads(json.dumps(path.to_dict()))
        back = Path.from_dict(data)
        s = np.linspace(0.0, 1.0, 101)
        np.testing.assert_array_equal(back.point(s), path.point(s))
        assert back.length_m == path.length_m
        assert data["length_m"] == path.length_m


# --------------------------------------------------------------------------- from points


def test_path_from_points_interpolates_a_quarter_circle() -> None:
    radius = 0.05
    angles = np.linspace(0.0, np.pi / 2, 10)
    pts = np.column_stack((radius * np.cos(angles), radius * np.sin(angles), np.full(10, 0.1)))
    path = path_from_points(pts)
    for p in pts:
        assert path.closest(p)[1] < 1e-9
    np.testing.assert_allclose(path.point(0.0), pts[0], atol=1e-15)
    np.testing.assert_allclose(path.point(1.0), pts[-1], atol=1e-15)
    # Cubic interpolation of a circle with knots h = 8.7 mm apart: error ~ 5h⁴/(384 R³) = 0.6 µm.
    radial = np.linalg.norm(path.sample(1001)[:, :2], axis=1)
    assert np.max(np.abs(radial - radius)) < 5e-6
    assert path.length_m == pytest.approx(np.pi / 2 * radius, rel=1e-4)


def test_path_from_points_two_points_and_duplicates() -> None:
    a, b = np.array([0.0, 0.0, 0.1]), np.array([0.03, 0.04, 0.1])
    path = path_from_points([a, a, b, b])
    assert path.length_m == pytest.approx(0.05, rel=1e-12)
    np.testing.assert_allclose(path.point(0.5), 0.5 * (a + b), atol=1e-15)
    np.testing.assert_allclose(path.tangent(0.3), (b - a) / 0.05, atol=1e-12)


# --------------------------------------------------------------------------- errors


def test_bad_generation_input_raises_naming_it() -> None:
    ins = insertion(S_BEND, seed=6, stalls=())
    t, p, v = ins.t_s, ins.positions_m, ins.velocities_m_s
    bad_p = p.copy()
    bad_p[10, 1] = np.nan
    with pytest.raises(ValueError, match="positions_m"):
        generate_path(t, bad_p, v)
    bad_t = t.copy()
    bad_t[3] = np.inf
    with pytest.raises(ValueError, match="t_s"):
        generate_path(bad_t, p, v)
    bad_v = v.copy()
    bad_v[0, 0] = np.nan
    with pytest.raises(ValueError, match="velocities_m_s"):
        generate_path(t, p, bad_v)
    with pytest.raises(ValueError, match=r"positions_m must have shape \(.*3\)"):
        generate_path(t, p[:-1], v)
    with pytest.raises(ValueError, match="strictly increasing"):
        generate_path(t[::-1], p, v)
    with pytest.raises(ValueError, match="stalled"):
        generate_path(t, np.repeat(p[:1], len(t), axis=0), np.zeros_like(v))
    with pytest.raises(ValueError, match="stalled"):  # estimated speeds
        generate_path(t, np.repeat(p[:1], len(t), axis=0))
    with pytest.raises(ValueError, match=f"at least {MIN_USABLE_POINTS}"):
        generate_path(t[1000:1020], p[1000:1020], v[1000:1020])  # 0.4 s moving: 4 bins
    with pytest.raises(ValueError, match="PathConfig"):
        generate_path(t, p, v, config={"downsample_hz": 5})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"downsample_hz": 0.0},
        {"cluster_spacing_m": -0.01},
        {"min_speed_m_s": float("nan")},
        {"covariance_type": "banana"},
        {"speed_window_s": float("inf")},
    ],
)
def test_bad_config_raises(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        PathConfig(**kwargs)  # type: ignore[arg-type]


def test_bad_path_queries_raise(u_path: Path) -> None:
    with pytest.raises(ValueError, match="s must lie in"):
        u_path.point(1.1)
    with pytest.raises(ValueError, match="s must be finite"):
        u_path.tangent(np.nan)
    with pytest.raises(ValueError, match="empty"):
        u_path.truncate(0.4, 0.4)
    with pytest.raises(ValueError, match="p must have shape"):
        u_path.closest([0.0, 0.0])
    with pytest.raises(ValueError, match="distance_m"):
        u_path.s_at_distance(0.5, np.nan)
    with pytest.raises(ValueError, match="n must be an integer"):
        u_path.sample(1)
    with pytest.raises(ValueError, match="at least 2 distinct"):
        path_from_points([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="points_m contains"):
        path_from_points([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match="schema"):
        Path.from_dict({"knots_m": [[0, 0, 0], [1, 0, 0]]})
    with pytest.raises(ValueError, match="knots_m"):
        Path.from_dict({"schema": "capnav.path/1", "knots_m": [[0, 0, 0]]})
