"""Path generation: the insertion's recorded positions become a smooth path p(s), s ∈ [0, 1].

After automatic propulsion (AP) the capsule positions are clustered by a Gaussian mixture fitted
by expectation maximisation (paper §II-C.3; ref §7), the cluster means are put in the order in
which the capsule passed them, and a cubic spline through them represents the lumen. The spline
is re-parameterised by normalised arc length, so s is proportional to the distance travelled
along the path: p(0) is where the insertion started, p(1) where it ended, and arc lengths,
distance steps and truncation are exact linear maps of s.

Method of :func:`generate_path` (the [A] details of ref §7)
----------------------------------------------------------
1. **Speed.** From the given velocities, or else estimated on the raw samples as the difference
   of the mean positions in the half-windows before and after each sample divided by the
   difference of their mean times (window ``speed_window_s``, kept whole at the ends of the
   recording). Per axis its noise is 4σ/(W√(W f)) for position noise σ, window W and rate f:
   0.07 mm/s for 1 mm at 50 Hz over 4 s, well under the 0.3 mm/s stall threshold, whereas a
   plain finite difference would be tens of mm/s and no stall could be recognised.
2. **Thin** to ``downsample_hz`` by averaging the samples in consecutive time bins (position,
   velocity and time). Averaging rather than picking keeps the information and lowers the
   noise by √(samples per bin); at 2.5 mm/s a 0.1 s bin moves 0.25 mm, a negligible blur.
3. **Drop stalled bins** (|v| < ``min_speed_m_s``): a capsule stuck for a minute would
   otherwise gather hundreds of points in one spot and attract several mixture components.
4. **Number of components** K = round(travel / ``cluster_spacing_m``), at most one per three
   points. The travel is measured by walking along the time-ordered points and adding a step
   whenever the capsule has moved half a spacing from the last anchor, which is insensitive to
   noise (summing the raw point-to-point distances would add the noise's random walk). K is not
   refined by BIC: on a simulated 300 mm S-bend the BIC minimum moved from K = 20–25 to K = 8
   as the position noise grew from 0.3 to 2 mm, so the resolution along the path would follow
   the localizer's noise rather than the tube's shape; a fixed spacing (ref §7: 10–15 mm) gives
   a predictable one, and costs one EM fit instead of one per candidate K.
5. **EM** (:class:`sklearn.mixture.GaussianMixture`), in millimetres so that the library's
   covariance regulariser is negligible, initialised from K segments of equal travel of the
   time-ordered points instead of k-means: the order of the insertion is known, and a
   k-means start can put one component across the two legs of a U-turn.
6. **Order** the components by the mean time stamp of their members (hard labels); the
   insertion is monotone in time, so no ordering search is needed.
7. **Drop degenerate components**: fewer than max(3, 10 % of the average membership) members
   (a component fitted to a few outliers). **Merge near duplicates**: a component whose mean
   is closer than half a spacing to the previous kept one is merged into it (membership-
   weighted mean); two knots that close would make the spline kink.
8. **Ends**: the path starts where the recording starts and ends where it ends (so it covers
   the whole insertion, stalled ends included): the mean of the stalled stretch it begins with
   (at most ``speed_window_s`` of it), or, if it begins moving, the intercept of a straight line
   fitted in time to its first ``speed_window_s``/2 (see ``_end_point``). A component mean
   closer than half a spacing to an end is dropped for the same reason as in 7, so no span of
   the spline is shorter than half a spacing.
9. **Spline**: :class:`scipy.interpolate.CubicSpline` (not-a-knot) through the knots with the
   normalised chord length as parameter u; the arc length ℓ(u) is tabulated by 5-point
   Gauss–Legendre quadrature of |p'(u)| on 16 sub-intervals per span, and u(ℓ) is a cubic
   Hermite interpolant of that table with slopes 1/|p'(u)| (relative error ~1e-9).

Everything is SI: positions in m, lengths in m, times in s, speeds in m/s.
"""

from __future__ import annotations

import itertools
import math
import numbers
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicHermiteSpline, CubicSpline
from scipy.optimize import minimize_scalar
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

FloatArray = NDArray[np.float64]

SCHEMA = "capnav.path/1"
"""The ``schema`` tag of :meth:`Path.to_dict`."""

MIN_USABLE_POINTS = 5
"""Fewest moving, thinned points :func:`generate_path` accepts."""

_COVARIANCE_TYPES = ("full", "tied", "diag", "spherical")
_MIN_MEMBERS = 3  # a component with fewer hard members is fitted to outliers
_MEMBER_FRACTION = 0.1  # ... or with fewer than this fraction of the average membership
_MERGE_FRACTION = 0.5  # interior means closer than this × spacing are merged
_END_FRACTION = 0.5  # means closer than this × spacing to an end point are dropped
_POINTS_PER_COMPONENT = 3  # K ≤ usable points / this, so each component has data to fit
_REG_COVAR_MM2 = 1e-3  # EM covariance floor, mm² (σ ≥ 0.03 mm; only guards singular fits)
_INIT_SPREAD_FRACTION = 0.1  # the initial covariances get (this × spacing)² added, isotropic
_EM_MAX_ITER = 200
_DUPLICATE_KNOT_M = 1e-9  # consecutive knots closer than this are one point
_SUBDIVISIONS = 16  # arc-length table sub-intervals per spline span
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(5)
_CLOSEST_STEP_M = 0.5e-3  # spacing of the search polyline of Path.closest
_CLOSEST_MARGIN_M = 0.5e-3  # polyline minima this close to the best are refined too
_CLOSEST_MAX_CANDIDATES = 8
_NEWTON_MAX_ITER = 12
_S_SLACK = 1e-9  # s this far outside [0, 1] is rounding and is clamped


@dataclass(frozen=True)
class PathConfig:
    """Settings of :func:`generate_path` (ref §7; the values are [A]).

    Attributes
    ----------
    downsample_hz : float
        The AP points are averaged in bins of 1/downsample_hz seconds first (ref §7: ~10 Hz).
    min_speed_m_s : float
        Bins slower than this are stalled and dropped, so that a stuck capsule does not form
        artificial clusters. 0.3 mm/s is an eighth of the 2.48 mm/s AP speed of the paper and
        below the 0.5 mm/s the AP law itself calls a stall (ref §6).
    cluster_spacing_m : float
        K ≈ travel / spacing (ref §7: 10–15 mm); also sets the merge distances.
    covariance_type : str
        ``"full"``, ``"tied"``, ``"diag"`` or ``"spherical"`` (scikit-learn's names).
    random_state : int
        Seed passed to scikit-learn; with the deterministic EM start (module doc, step 5) the
        result does not depend on it.
    speed_window_s : float
        Window of the speed estimate used when no velocities are given, and the span averaged
        or fitted for the end points (module doc, steps 1 and 8). [A] added to the brief's
        fields.
    """

    downsample_hz: float = 10.0
    min_speed_m_s: float = 0.3e-3
    cluster_spacing_m: float = 0.012
    covariance_type: str = "full"
    random_state: int = 0
    speed_window_s: float = 4.0

    def __post_init__(self) -> None:
        for name in ("downsample_hz", "cluster_spacing_m", "speed_window_s", "min_speed_m_s"):
            value = getattr(self, name)
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
            ok = (
                ok
                and math.isfinite(value)
                and (value >= 0.0 if name == "min_speed_m_s" else value > 0.0)
            )
            if not ok:
                kind = "a number >= 0" if name == "min_speed_m_s" else "a positive number"
                raise ValueError(f"PathConfig.{name} must be {kind}, got {value!r}")
        if self.covariance_type not in _COVARIANCE_TYPES:
            raise ValueError(
                f"PathConfig.covariance_type must be one of {_COVARIANCE_TYPES}, "
                f"got {self.covariance_type!r}"
            )


# --------------------------------------------------------------------------- input checks


def _finite(name: str, value: ArrayLike, shape: tuple[int | None, ...]) -> FloatArray:
    """``value`` as a float array of ``shape`` (None: any size), finite, or a ValueError."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from None
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        spec = "(" + ", ".join("N" if d is None else str(d) for d in shape) + ")"
        raise ValueError(f"{name} must have shape {spec}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name} contains {bad} non-finite value(s) (NaN or inf)")
    return arr


def _finite_scalar(name: str, value: float) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return x


def _check_s(name: str, s: float | ArrayLike) -> FloatArray:
    """s values in [0, 1] (rounding slack clamped), any shape."""
    arr = np.asarray(s, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {s!r}")
    if np.any(arr < -_S_SLACK) or np.any(arr > 1.0 + _S_SLACK):
        raise ValueError(f"{name} must lie in [0, 1], got {s!r}")
    return np.clip(arr, 0.0, 1.0)


def _unit_rows(v: FloatArray) -> FloatArray:
    return np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), dtype=float)


# --------------------------------------------------------------------------- the curve


class _Curve:
    """A cubic spline through knots, with its arc length tabulated both ways (immutable)."""

    def __init__(self, knots: FloatArray) -> None:
        chords = np.linalg.norm(np.diff(knots, axis=0), axis=1)
        total_chord = float(chords.sum())
        u_knots = np.concatenate(([0.0], np.cumsum(chords))) / total_chord
        u_knots[-1] = 1.0
        self.knots = knots
        self._spline = CubicSpline(u_knots, knots, axis=0, bc_type="not-a-knot")
        self._d1 = self._spline.derivative()
        self._d2 = self._spline.derivative(2)

        # Arc-length table on a sub-division of each span.
        fractions = np.linspace(0.0, 1.0, _SUBDIVISIONS + 1)[:-1]
        u_tab = np.concatenate(
            [u0 + fractions * (u1 - u0) for u0, u1 in itertools.pairwise(u_knots)]
            + [np.array([1.0])]
        )
        mid = 0.5 * (u_tab[1:] + u_tab[:-1])
        half = 0.5 * (u_tab[1:] - u_tab[:-1])
        nodes = mid[:, None] + half[:, None] * _GL_NODES[None, :]
        speed_nodes = np.linalg.norm(self._d1(nodes.ravel()), axis=1).reshape(nodes.shape)
        pieces = half * (speed_nodes @ _GL_WEIGHTS)
        ell_tab = np.concatenate(([0.0], np.cumsum(pieces)))
        speed_tab = np.linalg.norm(self._d1(u_tab), axis=1)
        # |p'(u)| ≈ total chord on a tame spline; a speed near zero is a cusp, where the
        # arc-length parameter (and the tangent) is undefined.
        if float(speed_tab.min()) <= 1e-6 * total_chord or float(speed_nodes.min()) <= 0.0:
            raise ValueError(
                "the knots make the spline cusp (it stops and turns back); "
                "remove points that double back on themselves"
            )
        self.length = float(ell_tab[-1])
        self._u_of_ell = CubicHermiteSpline(ell_tab, u_tab, 1.0 / speed_tab)

    def _u(self, sigma: FloatArray) -> FloatArray:
        return np.clip(self._u_of_ell(sigma * self.length), 0.0, 1.0)

    def point(self, sigma: FloatArray) -> FloatArray:
        """Points at normalised arc length σ ∈ [0, 1], shape σ.shape + (3,)."""
        return np.asarray(self._spline(self._u(sigma)), dtype=float)

    def tangent(self, sigma: FloatArray) -> FloatArray:
        """Unit tangents toward increasing σ, shape σ.shape + (3,)."""
        return _unit_rows(np.asarray(self._d1(self._u(sigma)), dtype=float))

    def frame(self, sigma: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Point, unit tangent T and curvature vector dT/dℓ (1/m) at one σ."""
        u = min(max(float(self._u_of_ell(sigma * self.length)), 0.0), 1.0)
        d1 = np.asarray(self._d1(u), dtype=float)
        d2 = np.asarray(self._d2(u), dtype=float)
        speed2 = float(d1 @ d1)
        t = d1 / math.sqrt(speed2)
        return np.asarray(self._spline(u), dtype=float), t, (d2 - (d2 @ t) * t) / speed2


# --------------------------------------------------------------------------- the path


class Path:
    """A smooth path p(s), s ∈ [0, 1] by normalised arc length.

    p(0) is the start (for a generated path, where the insertion began) and p(1) the end; s is
    proportional to the distance along the path, so ``arc_length(s0, s1) = (s1 − s0)·length_m``
    exactly. A path is a cubic spline through its knots (see :func:`path_from_points`), or a
    part of one (:meth:`truncate`), which may run against the spline's own direction. Paths are
    immutable.

    Parameters
    ----------
    knots_m : array_like, shape (K, 3)
        Ordered points the spline passes through, m; K ≥ 2, consecutive points distinct.
    window : (float, float)
        The part of the spline through ``knots_m`` this path covers, as normalised arc lengths
        (σ0, σ1) of that spline: p(s) = spline(σ0 + s·(σ1 − σ0)). (0, 1) is the whole of it;
        σ1 < σ0 runs backward.
    """

    __slots__ = ("_curve", "_search", "_sigma0", "_sigma1")
    vectorised_queries: ClassVar[bool] = True
    """:meth:`point` and :meth:`tangent` take arrays of s (see algorithms.reference)."""

    def __init__(self, knots_m: ArrayLike, window: tuple[float, float] = (0.0, 1.0)) -> None:
        knots = _finite("knots_m", knots_m, (None, 3))
        if knots.shape[0] < 2:
            raise ValueError(f"knots_m needs at least 2 points, got {knots.shape[0]}")
        gaps = np.linalg.norm(np.diff(knots, axis=0), axis=1)
        if np.any(gaps <= _DUPLICATE_KNOT_M):
            raise ValueError(
                f"knots_m has consecutive duplicate points (at index {int(np.argmin(gaps))})"
            )
        self._init(_Curve(knots.copy()), window)

    def _init(self, curve: _Curve, window: tuple[float, float]) -> None:
        if len(window) != 2:
            raise ValueError(f"window must be two numbers (σ0, σ1), got {window!r}")
        sigma0, sigma1 = (float(x) for x in _check_s("window", window))
        if abs(sigma1 - sigma0) * curve.length <= _DUPLICATE_KNOT_M:
            raise ValueError(f"window {window!r} covers no length of the path")
        self._curve = curve
        self._sigma0 = sigma0
        self._sigma1 = sigma1
        self._search: tuple[FloatArray, FloatArray] | None = None

    @classmethod
    def _from_curve(cls, curve: _Curve, window: tuple[float, float]) -> Path:
        path = cls.__new__(cls)
        path._init(curve, window)
        return path

    # -- properties

    @property
    def length_m(self) -> float:
        """Length of the path, m."""
        return abs(self._sigma1 - self._sigma0) * self._curve.length

    @property
    def knots_m(self) -> FloatArray:
        """The knots of the underlying spline, shape (K, 3), m (a copy)."""
        return self._curve.knots.copy()

    @property
    def window(self) -> tuple[float, float]:
        """The (σ0, σ1) part of the spline through :attr:`knots_m` that this path covers."""
        return (self._sigma0, self._sigma1)

    def __repr__(self) -> str:
        return (
            f"Path(length_m={self.length_m:.4f}, knots={len(self._curve.knots)}, "
            f"window=({self._sigma0:.6g}, {self._sigma1:.6g}))"
        )

    # -- evaluation

    def _sigma(self, s: FloatArray) -> FloatArray:
        return self._sigma0 + s * (self._sigma1 - self._sigma0)

    def point(self, s: float | ArrayLike) -> FloatArray:
        """p(s).

        Parameters
        ----------
        s : float or array_like, shape (k,)
            Normalised arc length(s) in [0, 1].

        Returns
        -------
        ndarray, shape (3,) for a scalar s, else (k, 3)
            Points, m.
        """
        return self._curve.point(self._sigma(_check_s("s", s)))

    def tangent(self, s: float | ArrayLike) -> FloatArray:
        """Unit tangent at s, pointing toward increasing s; shape (3,) or (k, 3)."""
        t = self._curve.tangent(self._sigma(_check_s("s", s)))
        return t if self._sigma1 > self._sigma0 else -t

    def arc_length(self, s0: float, s1: float) -> float:
        """Signed distance along the path from s0 to s1, m: positive when s1 > s0.

        Use ``abs()`` for the unsigned length.
        """
        a, b = (float(x) for x in _check_s("s0, s1", [s0, s1]))
        return (b - a) * self.length_m

    def s_at_distance(self, s0: float, distance_m: float) -> float:
        """The s reached from s0 after moving ``distance_m`` along the path (negative: toward
        s = 0), clamped to [0, 1]."""
        a = float(_check_s("s0", s0))
        d = _finite_scalar("distance_m", distance_m)
        return float(np.clip(a + d / self.length_m, 0.0, 1.0))

    def sample(self, n: int) -> FloatArray:
        """n points uniformly spaced in arc length from p(0) to p(1), shape (n, 3), m."""
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 2:
            raise ValueError(f"n must be an integer >= 2, got {n!r}")
        return self.point(np.linspace(0.0, 1.0, int(n)))

    # -- closest point

    def _search_polyline(self) -> tuple[FloatArray, FloatArray]:
        if self._search is None:
            n = max(65, math.ceil(self.length_m / _CLOSEST_STEP_M) + 1)
            s = np.linspace(0.0, 1.0, n)
            self._search = (s, self._curve.point(self._sigma(s)))
        return self._search

    def closest(self, p: ArrayLike) -> tuple[float, float]:
        """The point of the path nearest to p, globally.

        The nearest segment of a polyline of the path at 0.5 mm steps is found first (its
        distance to the curve is ~κh²/8 < 1 µm); every local minimum within 0.5 mm of the best
        is then refined by Newton's method on d|p(s) − p|²/ds = 0 from its foot on the
        polyline (bounded Brent search if the curvature term makes it unsafe), so where the
        path doubles back (a U-turn) each leg is tried and the nearer one wins.

        Parameters
        ----------
        p : array_like, shape (3,)
            A point, m.

        Returns
        -------
        s : float
            Normalised arc length of the nearest point (to ~1e-12, i.e. sub-µm).
        distance_m : float
            Its distance to p, m.
        """
        q = _finite("p", p, (3,))
        s_tab, pts = self._search_polyline()
        seg = pts[1:] - pts[:-1]
        rel = q - pts[:-1]
        frac = np.clip(np.einsum("ij,ij->i", rel, seg) / np.einsum("ij,ij->i", seg, seg), 0, 1)
        dist = np.linalg.norm(rel - frac[:, None] * seg, axis=1)
        best = float(dist.min())
        padded = np.concatenate(([np.inf], dist, [np.inf]))
        # Strict on the left: a foot on a shared vertex makes two equal neighbours; take one.
        local_min = (dist < padded[:-2]) & (dist <= padded[2:])
        candidates = np.flatnonzero(local_min & (dist <= best + _CLOSEST_MARGIN_M))
        candidates = candidates[np.argsort(dist[candidates])][:_CLOSEST_MAX_CANDIDATES]
        last = len(s_tab) - 1
        best_s, best_d2 = 0.0, math.inf
        for j in candidates.tolist():
            lo, hi = float(s_tab[max(j - 1, 0)]), float(s_tab[min(j + 2, last)])
            start = float(s_tab[j] + frac[j] * (s_tab[j + 1] - s_tab[j]))
            s, d2 = self._refine(q, start, lo, hi)
            if d2 < best_d2:
                best_s, best_d2 = s, d2
        return best_s, math.sqrt(best_d2)

    def _refine(self, q: FloatArray, s: float, lo: float, hi: float) -> tuple[float, float]:
        """Local minimum of |p(s) − q|² in [lo, hi] near s: (s, squared distance)."""
        delta = self._sigma1 - self._sigma0
        scale = delta * self._curve.length  # dp/ds = scale·T, d²p/ds² = scale²·dT/dℓ
        for _ in range(_NEWTON_MAX_ITER):
            point, t, k = self._curve.frame(self._sigma0 + s * delta)
            r = point - q
            # f = |r|²/2: f' = scale (r·T), f'' = scale² (1 + r·dT/dℓ); f'' ≤ 0 only beyond
            # the centre of curvature, where Newton would climb: leave it to Brent.
            stiffness = 1.0 + float(r @ k)
            if stiffness < 0.1:
                break
            s_new = min(max(s - float(r @ t) / (scale * stiffness), lo), hi)
            if abs(s_new - s) <= 1e-13:
                return s, float(r @ r)
            s = s_new

        def squared_distance(x: float) -> float:
            d = self._curve.frame(self._sigma0 + x * delta)[0] - q
            return float(d @ d)

        res = minimize_scalar(
            squared_distance, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12}
        )
        # The bounded search never tries the bracket's ends, which can be the path's ends.
        return min(
            (
                (float(res.x), float(res.fun)),
                (lo, squared_distance(lo)),
                (hi, squared_distance(hi)),
            ),
            key=lambda pair: pair[1],
        )

    # -- derived paths and storage

    def truncate(self, s0: float, s1: float) -> Path:
        """The part of the path between s0 and s1, re-parameterised to [0, 1] from s0 to s1.

        s1 < s0 gives the part run backward (the withdrawal direction): its p(0) is this
        path's p(s0), its tangents are reversed, and its length is |arc_length(s0, s1)|.
        """
        a, b = (float(x) for x in _check_s("s0, s1", [s0, s1]))
        if abs(b - a) * self.length_m <= _DUPLICATE_KNOT_M:
            raise ValueError(f"truncate({s0!r}, {s1!r}) would be empty: s0 and s1 coincide")
        sig0, sig1 = (float(x) for x in self._sigma(np.array([a, b])))
        return Path._from_curve(self._curve, (sig0, sig1))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description: the knots and the window (and the length, for reading)."""
        return {
            "schema": SCHEMA,
            "knots_m": self._curve.knots.tolist(),
            "window": [self._sigma0, self._sigma1],
            "length_m": self.length_m,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Path:
        """Inverse of :meth:`to_dict` (``length_m`` is informational and not read)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"a path must be a mapping, got {type(data).__name__}")
        if data.get("schema") != SCHEMA:
            raise ValueError(f"path schema must be {SCHEMA!r}, got {data.get('schema')!r}")
        if "knots_m" not in data:
            raise ValueError("path is missing 'knots_m'")
        window = _finite("window", data.get("window", (0.0, 1.0)), (2,))
        return cls(data["knots_m"], (float(window[0]), float(window[1])))


def path_from_points(points_m: ArrayLike) -> Path:
    """A path through ordered points (manually specified trajectories, Table II of the paper).

    Consecutive duplicates are dropped; the cubic spline (not-a-knot, chord-length parameter)
    passes through every point, p(0) at the first and p(1) at the last.

    Parameters
    ----------
    points_m : array_like, shape (K, 3)
        Ordered points, m; at least 2 distinct ones.
    """
    pts = _finite("points_m", points_m, (None, 3))
    if pts.shape[0] >= 2:
        keep = np.concatenate(
            ([True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > _DUPLICATE_KNOT_M)
        )
        pts = pts[keep]
    if pts.shape[0] < 2:
        raise ValueError(f"points_m needs at least 2 distinct points, got {pts.shape[0]}")
    return Path(pts)


# --------------------------------------------------------------------------- generation


def _window_velocity(t: FloatArray, p: FloatArray, window_s: float) -> FloatArray:
    """Velocity of each sample from the mean positions of the two half-windows around it, m/s.

    The split point is the sample's time, moved inward near the ends of the recording so that
    the window stays whole (a one-sided half-window of a few samples would be all noise).
    Each half holds at least one sample, so their mean times differ.
    """
    n = len(t)
    half = 0.5 * window_s
    if t[-1] - t[0] > window_s:
        split = np.clip(t, t[0] + half, t[-1] - half)
    else:
        split = np.full(n, 0.5 * (t[0] + t[-1]))
    mid = np.clip(np.searchsorted(t, split, side="left"), 1, n - 1)
    lo = np.minimum(np.searchsorted(t, split - half, side="left"), mid - 1)
    hi = np.maximum(np.searchsorted(t, split + half, side="right"), mid + 1)
    # Cumulative sums of centred values keep the rounding small on long recordings.
    ct = np.concatenate(([0.0], np.cumsum(t - t.mean())))
    cp = np.vstack((np.zeros((1, 3)), np.cumsum(p - p.mean(axis=0), axis=0)))
    n_left = (mid - lo).astype(float)
    n_right = (hi - mid).astype(float)
    dt = (ct[hi] - ct[mid]) / n_right - (ct[mid] - ct[lo]) / n_left
    dp = (cp[hi] - cp[mid]) / n_right[:, None] - (cp[mid] - cp[lo]) / n_left[:, None]
    return np.asarray(dp / dt[:, None], dtype=float)


def _thin(
    t: FloatArray, p: FloatArray, v: FloatArray, rate_hz: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Means of (t, p, v) over consecutive bins of 1/rate_hz seconds (empty bins skipped),
    and the number of samples in each bin."""
    bins = np.floor((t - t[0]) * rate_hz).astype(np.int64)
    _, inverse, counts = np.unique(bins, return_inverse=True, return_counts=True)

    def mean(x: FloatArray) -> FloatArray:
        return np.bincount(inverse, weights=x) / counts

    return (
        mean(t),
        np.column_stack([mean(p[:, i]) for i in range(3)]),
        np.column_stack([mean(v[:, i]) for i in range(3)]),
        counts.astype(float),
    )


def _end_point(
    t: FloatArray,
    p: FloatArray,
    tb: FloatArray,
    pb: FloatArray,
    counts: FloatArray,
    moving: NDArray[np.bool_],
    span_s: float,
) -> FloatArray:
    """Where the recording starts (call it on time-reversed arrays for the end), m.

    If it starts stalled: the mean position over the stalled bins it begins with, at most
    span_s of them (so a creep below the stall speed biases it by < min_speed·span_s/2). If it
    starts moving: the intercept at t[0] of a straight line fitted in time to the samples of
    the first span_s/2, whose noise is 2σ/√n against σ/√n_bin for the first bin's mean; its
    bias on a bend, a·T²/12 for T = span_s/2 and a = v²/R, is 0.08 mm at 2.5 mm/s on R = 25 mm.
    """
    first_moving = int(np.argmax(moving))
    if first_moving > 0:
        n = max(1, min(first_moving, int(np.searchsorted(np.abs(tb - tb[0]), span_s, "right"))))
        return np.asarray(counts[:n] @ pb[:n] / counts[:n].sum(), dtype=float)
    n = int(np.searchsorted(np.abs(t - t[0]), 0.5 * span_s, side="right"))
    if n < 3:
        return np.asarray(pb[0], dtype=float)
    dt = t[:n] - t[0]
    design = np.column_stack((np.ones(n), dt))
    coef, *_ = np.linalg.lstsq(design, p[:n], rcond=None)
    return np.asarray(coef[0], dtype=float)


def _travel(x: FloatArray, step_m: float) -> FloatArray:
    """Distance travelled up to each time-ordered point, counted in steps of ≥ step_m.

    A step is added when a point is step_m from the last anchor, which then moves there; the
    noise of each point enters once instead of accumulating as it would in Σ|x_i+1 − x_i|.
    """
    out = np.empty(len(x))
    anchor = x[0]
    base = 0.0
    for i, xi in enumerate(x):
        d = float(np.linalg.norm(xi - anchor))
        if d >= step_m:
            base += d
            anchor = xi
            d = 0.0
        out[i] = base + d
    return np.maximum.accumulate(out)


def _initial_precisions(covs: FloatArray, weights: FloatArray, kind: str) -> FloatArray:
    """Precisions in scikit-learn's layout for ``kind`` from full covariances (K, 3, 3)."""
    if kind == "full":
        return np.asarray(np.linalg.inv(covs), dtype=float)
    if kind == "tied":
        return np.asarray(np.linalg.inv(np.einsum("k,kij->ij", weights, covs)), dtype=float)
    diag = np.einsum("kii->ki", covs)
    if kind == "diag":
        return 1.0 / diag
    return 1.0 / diag.mean(axis=1)


def _cluster_means(x: FloatArray, t: FloatArray, cfg: PathConfig) -> FloatArray:
    """Time-ordered, de-duplicated GMM means of the moving points x (m, 3) at times t."""
    m = len(x)
    spacing = cfg.cluster_spacing_m
    travel = _travel(x, 0.5 * spacing)
    total = float(travel[-1])
    k_max = max(1, m // _POINTS_PER_COMPONENT)
    k = int(np.clip(round(total / spacing), 1, k_max))
    segment = np.minimum((travel / total * k).astype(int), k - 1) if total > 0 else np.zeros(m)
    _, segment = np.unique(segment, return_inverse=True)  # drop empty segments
    k = int(segment.max()) + 1

    centre = x.mean(axis=0)
    x_mm = (x - centre) * 1e3
    resp = np.zeros((m, k))
    resp[np.arange(m), segment] = 1.0
    counts = resp.sum(axis=0)
    means0 = (resp.T @ x_mm) / counts[:, None]
    dev = x_mm[:, None, :] - means0[None, :, :]
    covs0 = np.einsum("nk,nki,nkj->kij", resp, dev, dev) / counts[:, None, None]
    covs0 += (_INIT_SPREAD_FRACTION * spacing * 1e3) ** 2 * np.eye(3)
    weights0 = counts / m
    gmm = GaussianMixture(
        n_components=k,
        covariance_type=cfg.covariance_type,
        reg_covar=_REG_COVAR_MM2,
        max_iter=_EM_MAX_ITER,
        init_params="random_from_data",  # overridden by the three *_init below
        weights_init=weights0,
        means_init=means0,
        precisions_init=_initial_precisions(covs0, weights0, cfg.covariance_type),
        random_state=cfg.random_state,
    )
    # EM on 3-D points is thousands of tiny 3×3 BLAS/LAPACK calls: a multi-threaded BLAS
    # spends longer waking its threads than computing (0.4–2.3 s instead of 0.06 s measured on
    # a busy 2-core machine) and would compete with the daemon's real-time loops.
    with warnings.catch_warnings(), threadpool_limits(limits=1, user_api="blas"):
        # EM that has not met its tolerance after 200 iterations from this start still gives
        # usable means; the path does not depend on the last 1e-3 of log-likelihood.
        warnings.simplefilter("ignore", ConvergenceWarning)
        labels = gmm.fit_predict(x_mm)
    means = gmm.means_ / 1e3 + centre

    members = np.bincount(labels, minlength=k)
    min_members = max(_MIN_MEMBERS, _MEMBER_FRACTION * m / k)
    alive = np.flatnonzero(members >= min_members)
    mean_time = np.array([t[labels == j].mean() for j in alive])
    kept: list[FloatArray] = []
    weight: list[float] = []
    for j in alive[np.argsort(mean_time)]:
        if kept and float(np.linalg.norm(means[j] - kept[-1])) < _MERGE_FRACTION * spacing:
            w = weight[-1] + members[j]
            kept[-1] = (kept[-1] * weight[-1] + means[j] * members[j]) / w
            weight[-1] = w
        else:
            kept.append(means[j].copy())
            weight.append(float(members[j]))
    return np.array(kept).reshape(-1, 3)


def generate_path(
    t_s: ArrayLike,
    positions_m: ArrayLike,
    velocities_m_s: ArrayLike | None = None,
    config: PathConfig | None = None,
) -> Path:
    """The path of an insertion from its recorded capsule positions (GMM by EM + cubic spline).

    See the module docstring for the method.

    Parameters
    ----------
    t_s : array_like, shape (N,)
        Time stamps, s, strictly increasing.
    positions_m : array_like, shape (N, 3)
        Capsule positions, m, in the array frame.
    velocities_m_s : array_like, shape (N, 3), optional
        Capsule velocities, m/s (from the localizer). Estimated from the positions if None.
    config : PathConfig, optional

    Returns
    -------
    Path
        p(0) at the start of the insertion, p(1) at its end.

    Raises
    ------
    ValueError
        Malformed or non-finite input, time stamps not increasing, every sample stalled, or
        fewer than :data:`MIN_USABLE_POINTS` moving points after thinning.
    """
    cfg = PathConfig() if config is None else config
    if not isinstance(cfg, PathConfig):
        raise ValueError(f"config must be a PathConfig, got {type(cfg).__name__}")
    t = _finite("t_s", t_s, (None,))
    n = t.shape[0]
    p = _finite("positions_m", positions_m, (n, 3))
    if n < 2:
        raise ValueError(f"need at least {MIN_USABLE_POINTS} samples, got {n}")
    steps = np.diff(t)
    if np.any(steps <= 0.0):
        raise ValueError(
            f"t_s must be strictly increasing (first violation at index "
            f"{int(np.argmax(steps <= 0.0)) + 1})"
        )
    if velocities_m_s is None:
        v = _window_velocity(t, p, cfg.speed_window_s)
    else:
        v = _finite("velocities_m_s", velocities_m_s, (n, 3))

    tb, pb, vb, cb = _thin(t, p, v, cfg.downsample_hz)
    moving = np.linalg.norm(vb, axis=1) >= cfg.min_speed_m_s
    n_moving = int(np.count_nonzero(moving))
    if n_moving == 0:
        raise ValueError(
            f"all {n} samples are stalled (speed below "
            f"{cfg.min_speed_m_s * 1e3:g} mm/s): the capsule did not move"
        )
    if n_moving < MIN_USABLE_POINTS:
        raise ValueError(
            f"only {n_moving} usable point(s) after thinning to {cfg.downsample_hz:g} Hz and "
            f"dropping stalls; need at least {MIN_USABLE_POINTS}"
        )
    means = _cluster_means(pb[moving], tb[moving], cfg)
    start = _end_point(t, p, tb, pb, cb, moving, cfg.speed_window_s)
    end = _end_point(
        t[::-1], p[::-1], tb[::-1], pb[::-1], cb[::-1], moving[::-1], cfg.speed_window_s
    )
    near = _END_FRACTION * cfg.cluster_spacing_m
    # Only the first means can crowd the start and only the last ones the end.
    first, stop = 0, len(means)
    while first < stop and float(np.linalg.norm(means[first] - start)) < near:
        first += 1
    while stop > first and float(np.linalg.norm(means[stop - 1] - end)) < near:
        stop -= 1
    interior = means[first:stop]
    knots = np.vstack([start, interior, end])
    if float(np.linalg.norm(end - start)) <= _DUPLICATE_KNOT_M and len(interior) == 0:
        raise ValueError("the recorded positions span no distance: no path")
    return path_from_points(knots)


__all__ = [
    "MIN_USABLE_POINTS",
    "SCHEMA",
    "Path",
    "PathConfig",
    "generate_path",
    "path_from_points",
]
