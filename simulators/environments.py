"""Tube environments: the lumen the simulated capsule moves in, and the scenario files.

A :class:`Tube` is a smooth centerline with a lumen radius along it. The centerline is a C2
cubic spline through the given points, parameterised by chord length and re-sampled at
uniform arc length ``s`` (0 at the first point, :attr:`Tube.length_m` at the last), into dense
tables that :meth:`Tube.sample` interpolates with plain Python arithmetic: the physics calls
it at 500 Hz for each simulated second, so it must stay within a few microseconds.

Frame along the tube
--------------------
Each sample carries a rotation-minimising (parallel-transport) frame ``(tangent, normal,
binormal)``: the normal does not spin about the tangent as the tube bends and twists, so a
capsule that does not roll keeps its roll angle. The frame is propagated by the double
reflection method (Wang, Jüttler, Zheng & Liu, ACM TOG 27(1), 2008) from an initial normal that
is world +z made orthogonal to the first tangent (world +x if the tube starts vertical): for
a horizontal tube, ``normal`` points up. **The capsule's roll angle φ is measured from
``normal`` toward ``binormal``** (a right-handed rotation about ``tangent``).

Scenarios
---------
:func:`load_scenario` reads a scenario (DESIGN.md, "Scenario file") from a JSON file or from
the built-in library in ``simulators/scenarios/``; :func:`parse_scenario` validates an already
decoded mapping. A malformed scenario raises :class:`ScenarioError` with one line naming the
source and the field (``tube-x.json: radius_mm[2]: expected a positive number, got -1``).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.spatial import cKDTree

from simulators.parameters import (
    PhysicsParams,
    SensorParams,
    apply_overrides,
    check_physics,
    check_sensors,
    is_finite_number,
    physics_for_material,
)

FloatArray = NDArray[np.float64]

TABLE_STEP_M = 0.25e-3
"""Arc-length spacing of the dense tables (the actual step is ``length / ceil(length / this)``).
Interpolation errors scale as step²·κ²: about 1e-5 of the tangent at a 60 mm bend."""

MIN_CHORD_M = 1e-6
"""Consecutive centerline points closer than this count as repeated."""

# Gauss-Legendre nodes and weights on [0, 1] (5 points: exact for polynomials of degree 9),
# for the arc length of the spline pieces.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(5)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W

# Column layout of the dense table rows.
_P, _T, _N, _R, _K, _KV = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10, slice(11, 14)


@dataclass(frozen=True, slots=True)
class TubeSample:
    """The tube at one arc length.

    Attributes
    ----------
    s_m : float
        Arc length, clamped to ``[0, length_m]``, m.
    point : ndarray, shape (3,)
        Centerline point, m.
    tangent : ndarray, shape (3,)
        Unit tangent, in the direction of increasing ``s``.
    normal : ndarray, shape (3,)
        Unit normal of the rotation-minimising frame, orthogonal to ``tangent``.
    binormal : ndarray, shape (3,)
        ``tangent × normal``.
    radius_m : float
        Lumen radius, m.
    curvature_1_m : float
        Centerline curvature, 1/m.
    """

    s_m: float
    point: FloatArray
    tangent: FloatArray
    normal: FloatArray
    binormal: FloatArray
    radius_m: float
    curvature_1_m: float


class Tube:
    """A lumen: a smooth centerline through given points, and its radius along the way.

    Parameters
    ----------
    centerline_m : array_like, shape (n, 3)
        Points the centerline passes through, in order, m (n >= 2; 2 gives a straight tube).
    radius_m : float or array_like, shape (n,)
        Lumen radius, m: one value, or one per point (interpolated along the arc length by a
        shape-preserving PCHIP, so it never overshoots the given values).
    name : str
        A label for messages.

    Raises
    ------
    ValueError
        Fewer than 2 points, non-finite values, repeated consecutive points, a radius that is
        not positive or a radius list whose length is not the number of points.

    Attributes
    ----------
    name : str
    length_m : float
        Arc length of the centerline, m.
    step_m : float
        Spacing of the dense tables, m.
    knots_s_m : ndarray, shape (n,)
        Arc length at each given point, m.
    max_curvature_1_m : float
        Largest centerline curvature on the dense table, 1/m.
    """

    def __init__(
        self, centerline_m: ArrayLike, radius_m: float | ArrayLike, name: str = "tube"
    ) -> None:
        self.name = name
        pts = _validated_points(centerline_m)
        n = len(pts)
        radii = _validated_radii(radius_m, n)

        chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        u_knots = np.concatenate(([0.0], np.cumsum(chords)))
        # Two points: a natural spline through them is the straight segment itself. More: the
        # default not-a-knot end conditions, which reproduce a circle's curvature at the ends
        # better than natural ones (which force zero curvature there).
        spline = CubicSpline(u_knots, pts, axis=0, bc_type="natural" if n == 2 else "not-a-knot")
        d1 = spline.derivative(1)
        d2 = spline.derivative(2)

        # Arc length at the boundaries of fine sub-intervals (about 1 mm of chord each), each
        # integrated exactly enough by 5-point Gauss-Legendre.
        per_piece = np.maximum(np.ceil(chords / 1e-3).astype(int), 4)
        u_fine = np.concatenate(
            [np.linspace(u_knots[k], u_knots[k + 1], per_piece[k] + 1)[:-1] for k in range(n - 1)]
            + [u_knots[-1:]]
        )
        du = np.diff(u_fine)
        speed_fine = np.linalg.norm(d1(u_fine), axis=1)
        if speed_fine.min() < 1e-3 * speed_fine.max():
            k = int(np.searchsorted(u_knots, u_fine[int(speed_fine.argmin())]))
            raise ValueError(
                f"{name}: centerline_m: the spline through the points has a cusp near point "
                f"{max(k - 1, 0)}; space the points more evenly"
            )
        nodes = u_fine[:-1, None] + du[:, None] * _GL_X[None, :]
        seg_len = (np.linalg.norm(d1(nodes.ravel()), axis=1).reshape(nodes.shape) @ _GL_W) * du
        s_fine = np.concatenate(([0.0], np.cumsum(seg_len)))
        length = float(s_fine[-1])
        self.length_m = length
        self.knots_s_m: FloatArray = s_fine[np.concatenate(([0], np.cumsum(per_piece)))]

        # Uniform arc-length samples: invert s(u) by Newton on the exact integral.
        count = max(math.ceil(length / TABLE_STEP_M), 1)
        self._count = count
        self.step_m = length / count
        self._inv_step = count / length
        s_tab = np.linspace(0.0, length, count + 1)
        u = np.interp(s_tab, s_fine, u_fine)
        idx = np.clip(np.searchsorted(u_fine, u, side="right") - 1, 0, len(du) - 1)
        for _ in range(4):
            span = (u - u_fine[idx])[:, None]
            gl = u_fine[idx][:, None] + span * _GL_X[None, :]
            part = (np.linalg.norm(d1(gl.ravel()), axis=1).reshape(gl.shape) @ _GL_W) * span[:, 0]
            u = u - (s_fine[idx] + part - s_tab) / np.linalg.norm(d1(u), axis=1)
        u = np.clip(u, 0.0, u_knots[-1])

        points = spline(u)
        points[0], points[-1] = pts[0], pts[-1]
        c1 = d1(u)
        c2 = d2(u)
        speed = np.linalg.norm(c1, axis=1)
        tangents = c1 / speed[:, None]
        # dT/ds = (c'' − (c''·T) T) / |c'|²: the curvature vector, κ times the Frenet normal.
        kvec = (c2 - np.einsum("ij,ij->i", c2, tangents)[:, None] * tangents) / (speed**2)[:, None]
        curvature = np.linalg.norm(np.cross(c1, c2), axis=1) / speed**3
        normals = _parallel_transport(points, tangents)
        if radii.size == 1:
            radius_tab = np.full(count + 1, float(radii[0]))
        else:
            radius_tab = PchipInterpolator(self.knots_s_m, radii)(np.clip(s_tab, 0.0, length))

        table = np.empty((count + 1, 14))
        table[:, _P] = points
        table[:, _T] = tangents
        table[:, _N] = normals
        table[:, _R] = radius_tab
        table[:, _K] = curvature
        table[:, _KV] = kvec
        self._table = table
        self._rows: list[tuple[float, ...]] = [tuple(row) for row in table.tolist()]
        self._points = np.ascontiguousarray(points)
        self.max_curvature_1_m = float(curvature.max())
        self._tree: cKDTree | None = None

    def __repr__(self) -> str:
        return f"Tube({self.name!r}, length={self.length_m * 1e3:.1f} mm)"

    # --- one arc length (hot path) ------------------------------------------------------------
    def sample(self, s_m: float) -> TubeSample:
        """The tube at arc length ``s_m`` (clamped to the tube), m.

        Points are cubic Hermite interpolants of the table (C1, exact tangents at the nodes);
        the frame and the scalars are interpolated linearly, then re-orthonormalised.
        """
        v = self.sample_floats(s_m)
        return TubeSample(
            v[0],
            np.array(v[1:4]),
            np.array(v[4:7]),
            np.array(v[7:10]),
            np.array(v[10:13]),
            v[13],
            v[14],
        )

    def sample_floats(self, s_m: float) -> tuple[float, ...]:
        """:meth:`sample` as 15 plain floats, for the physics' hot path.

        Returns
        -------
        tuple of float
            ``(s, px, py, pz, tx, ty, tz, nx, ny, nz, bx, by, bz, radius_m, curvature_1_m)``.
        """
        s = self._clamp(s_m)
        x = s * self._inv_step
        i = int(x)
        if i >= self._count:
            i = self._count - 1
        f = x - i
        a = self._rows[i]
        b = self._rows[i + 1]
        g = 1.0 - f
        h = self.step_m
        f2 = f * f
        h01 = f2 * (3.0 - 2.0 * f)
        h00 = 1.0 - h01
        h10 = f * g * g * h
        h11 = -f2 * g * h
        tx = g * a[3] + f * b[3]
        ty = g * a[4] + f * b[4]
        tz = g * a[5] + f * b[5]
        inv = 1.0 / math.sqrt(tx * tx + ty * ty + tz * tz)
        tx *= inv
        ty *= inv
        tz *= inv
        nx = g * a[6] + f * b[6]
        ny = g * a[7] + f * b[7]
        nz = g * a[8] + f * b[8]
        d = nx * tx + ny * ty + nz * tz
        nx -= d * tx
        ny -= d * ty
        nz -= d * tz
        inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
        nx *= inv
        ny *= inv
        nz *= inv
        return (
            s,
            h00 * a[0] + h01 * b[0] + h10 * a[3] + h11 * b[3],
            h00 * a[1] + h01 * b[1] + h10 * a[4] + h11 * b[4],
            h00 * a[2] + h01 * b[2] + h10 * a[5] + h11 * b[5],
            tx,
            ty,
            tz,
            nx,
            ny,
            nz,
            ty * nz - tz * ny,
            tz * nx - tx * nz,
            tx * ny - ty * nx,
            g * a[9] + f * b[9],
            g * a[10] + f * b[10],
        )

    def closest_near(self, p: ArrayLike, s_guess_m: float, window_m: float) -> tuple[float, float]:
        """The nearest centerline point to ``p`` within ``s_guess_m ± window_m``.

        A local search for a caller that tracks a point along the tube (the physics, the
        capsule's own arc length). Where the true nearest point lies outside the window, the
        answer is the best point inside it.

        Parameters
        ----------
        p : array_like, shape (3,)
            The query point, m.
        s_guess_m : float
            Where to look, m.
        window_m : float
            Half-width of the arc-length window searched, m (at least one table step is used).

        Returns
        -------
        s_m : float
            Arc length of the nearest point, m.
        distance_m : float
            Distance from ``p`` to it, m.
        """
        x, y, z = np.asarray(p, dtype=float).reshape(3).tolist()
        s_guess = self._clamp(s_guess_m)
        w = max(float(window_m), self.step_m)
        lo = max(s_guess - w, 0.0)
        hi = min(s_guess + w, self.length_m)
        i0 = int(lo * self._inv_step)
        i1 = min(int(hi * self._inv_step) + 1, self._count)
        d = self._points[i0 : i1 + 1] - (x, y, z)
        j = i0 + int(np.einsum("ij,ij->i", d, d).argmin())
        return self._refine(x, y, z, j, lo, hi)

    # --- many arc lengths ---------------------------------------------------------------------
    def points(self, s_m: ArrayLike) -> FloatArray:
        """Centerline points at arc lengths ``s_m`` (any shape, clamped), shape (..., 3), m."""
        s, shape = self._flat_s(s_m)
        i, f = self._locate(s)
        return self._hermite(i, f).reshape(*shape, 3)

    def tangents(self, s_m: ArrayLike) -> FloatArray:
        """Unit tangents at arc lengths ``s_m``, shape (..., 3)."""
        s, shape = self._flat_s(s_m)
        i, f = self._locate(s)
        return self._frame_rows(i, f)[0].reshape(*shape, 3)

    def frames(self, s_m: ArrayLike) -> FloatArray:
        """Rotation-minimising frames at arc lengths ``s_m``, shape (..., 3, 3).

        Rows are ``tangent``, ``normal``, ``binormal``; as a matrix it maps world vectors into
        the frame (``frames(s) @ v`` gives the tangential, normal and binormal components).
        """
        s, shape = self._flat_s(s_m)
        i, f = self._locate(s)
        t, n = self._frame_rows(i, f)
        return np.stack((t, n, np.cross(t, n)), axis=1).reshape(*shape, 3, 3)

    def radius(self, s_m: ArrayLike) -> FloatArray:
        """Lumen radius at arc lengths ``s_m``, shape like ``s_m``, m."""
        s, shape = self._flat_s(s_m)
        i, f = self._locate(s)
        return self._lerp(i, f, _R).reshape(shape)

    def curvature(self, s_m: ArrayLike) -> FloatArray:
        """Centerline curvature at arc lengths ``s_m``, shape like ``s_m``, 1/m."""
        s, shape = self._flat_s(s_m)
        i, f = self._locate(s)
        return self._lerp(i, f, _K).reshape(shape)

    def closest(self, p: ArrayLike) -> tuple[Any, Any]:
        """The globally nearest centerline point to each query point.

        Correct for a tube that doubles back on itself: the coarse search is over the whole
        dense table (a k-d tree), then Newton refines the arc length to well below 1 µm.

        Parameters
        ----------
        p : array_like, shape (3,) or (k, 3)
            Query points, m.

        Returns
        -------
        s_m : float or ndarray, shape (k,)
            Arc length of the nearest centerline point, m.
        distance_m : float or ndarray, shape (k,)
            Distance to it, m.
        """
        q = np.asarray(p, dtype=float)
        if q.shape[-1:] != (3,) or q.ndim > 2:
            raise ValueError(f"p: expected shape (3,) or (k, 3), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("p: expected finite coordinates")
        if self._tree is None:
            self._tree = cKDTree(self._points)
        _, j = self._tree.query(q)
        if q.ndim == 1:
            x, y, z = q.tolist()
            return self._refine(x, y, z, int(j), 0.0, self.length_m)
        return self._refine_many(q, np.asarray(j, dtype=int))

    # --- internals ------------------------------------------------------------------------------
    def _clamp(self, s_m: float) -> float:
        s = float(s_m)
        if s > 0.0:
            return s if s < self.length_m else self.length_m
        if s != s:
            raise ValueError(f"{self.name}: s_m is NaN")
        return 0.0

    def _eval(self, s: float) -> tuple[float, ...]:
        """Point, unit tangent and curvature vector at ``s`` (already clamped), as floats."""
        x = s * self._inv_step
        i = int(x)
        if i >= self._count:
            i = self._count - 1
        f = x - i
        a = self._rows[i]
        b = self._rows[i + 1]
        g = 1.0 - f
        h = self.step_m
        f2 = f * f
        h01 = f2 * (3.0 - 2.0 * f)
        h00 = 1.0 - h01
        h10 = f * g * g * h
        h11 = -f2 * g * h
        tx = g * a[3] + f * b[3]
        ty = g * a[4] + f * b[4]
        tz = g * a[5] + f * b[5]
        inv = 1.0 / math.sqrt(tx * tx + ty * ty + tz * tz)
        return (
            h00 * a[0] + h01 * b[0] + h10 * a[3] + h11 * b[3],
            h00 * a[1] + h01 * b[1] + h10 * a[4] + h11 * b[4],
            h00 * a[2] + h01 * b[2] + h10 * a[5] + h11 * b[5],
            tx * inv,
            ty * inv,
            tz * inv,
            g * a[11] + f * b[11],
            g * a[12] + f * b[12],
            g * a[13] + f * b[13],
        )

    def _refine(
        self, x: float, y: float, z: float, j: int, lo: float, hi: float
    ) -> tuple[float, float]:
        """From table sample ``j``, the nearest point to (x, y, z) with s in [lo, hi]."""
        # Start from the best projection onto the two chords that meet at sample j ...
        pts = self._points
        best_s = j * self.step_m
        best_d2 = math.inf
        for k in (j - 1, j):
            if k < 0 or k >= self._count:
                continue
            ax, ay, az = pts[k].tolist()
            bx, by, bz = pts[k + 1].tolist()
            ex, ey, ez = bx - ax, by - ay, bz - az
            e2 = ex * ex + ey * ey + ez * ez
            f = ((x - ax) * ex + (y - ay) * ey + (z - az) * ez) / e2
            f = 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)
            dx, dy, dz = ax + f * ex - x, ay + f * ey - y, az + f * ez - z
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best_d2:
                best_d2, best_s = d2, (k + f) * self.step_m
        s = min(max(best_s, lo), hi)
        # ... then Newton on g(s) = (c(s) − p)·T(s), whose derivative is 1 + (c − p)·κN.
        for _ in range(3):
            cx, cy, cz, tx, ty, tz, kx, ky, kz = self._eval(s)
            dx, dy, dz = cx - x, cy - y, cz - z
            g = dx * tx + dy * ty + dz * tz
            dg = 1.0 + dx * kx + dy * ky + dz * kz
            step = -g / dg if dg > 0.1 else -g
            s_new = min(max(s + step, lo), hi)
            done = abs(s_new - s) < 1e-10
            s = s_new
            if done:
                break
        cx, cy, cz = self._eval(s)[:3]
        return s, math.sqrt((cx - x) ** 2 + (cy - y) ** 2 + (cz - z) ** 2)

    def _refine_many(self, q: FloatArray, j: NDArray[np.int_]) -> tuple[FloatArray, FloatArray]:
        """Vectorised :meth:`_refine` over the whole tube."""
        best_s = j * self.step_m
        best_d2 = np.full(len(q), np.inf)
        for k in (j - 1, j):
            ok = (k >= 0) & (k < self._count)
            kk = np.clip(k, 0, self._count - 1)
            a = self._points[kk]
            e = self._points[kk + 1] - a
            f = np.clip(np.einsum("ij,ij->i", q - a, e) / np.einsum("ij,ij->i", e, e), 0.0, 1.0)
            d = a + f[:, None] * e - q
            d2 = np.where(ok, np.einsum("ij,ij->i", d, d), np.inf)
            better = d2 < best_d2
            best_d2 = np.where(better, d2, best_d2)
            best_s = np.where(better, (kk + f) * self.step_m, best_s)
        s = np.clip(best_s, 0.0, self.length_m)
        for _ in range(3):
            i, f = self._locate(s)
            c = self._hermite(i, f)
            t = self._frame_rows(i, f)[0]
            kv = self._lerp(i, f, _KV)
            d = c - q
            g = np.einsum("ij,ij->i", d, t)
            dg = 1.0 + np.einsum("ij,ij->i", d, kv)
            s = np.clip(
                s - np.where(dg > 0.1, g / np.where(dg > 0.1, dg, 1.0), g), 0.0, self.length_m
            )
        i, f = self._locate(s)
        return s, np.linalg.norm(self._hermite(i, f) - q, axis=1)

    def _flat_s(self, s_m: ArrayLike) -> tuple[FloatArray, tuple[int, ...]]:
        s = np.asarray(s_m, dtype=float)
        if np.isnan(s).any():
            raise ValueError(f"{self.name}: s_m contains NaN")
        return np.clip(s.ravel(), 0.0, self.length_m), s.shape

    def _locate(self, s: FloatArray) -> tuple[NDArray[np.int_], FloatArray]:
        x = s * self._inv_step
        i = np.minimum(x.astype(int), self._count - 1)
        return i, x - i

    def _lerp(self, i: NDArray[np.int_], f: FloatArray, col: slice | int) -> FloatArray:
        a = self._table[i, col]
        b = self._table[i + 1, col]
        w = f if a.ndim == 1 else f[:, None]
        out: FloatArray = (1.0 - w) * a + w * b
        return out

    def _hermite(self, i: NDArray[np.int_], f: FloatArray) -> FloatArray:
        a = self._table[i]
        b = self._table[i + 1]
        g = 1.0 - f
        f2 = f * f
        h01 = f2 * (3.0 - 2.0 * f)
        h00 = 1.0 - h01
        h10 = f * g * g * self.step_m
        h11 = -f2 * g * self.step_m
        out: FloatArray = (
            h00[:, None] * a[:, _P]
            + h01[:, None] * b[:, _P]
            + h10[:, None] * a[:, _T]
            + h11[:, None] * b[:, _T]
        )
        return out

    def _frame_rows(self, i: NDArray[np.int_], f: FloatArray) -> tuple[FloatArray, FloatArray]:
        t = self._lerp(i, f, _T)
        t /= np.linalg.norm(t, axis=1)[:, None]
        n = self._lerp(i, f, _N)
        n -= np.einsum("ij,ij->i", n, t)[:, None] * t
        n /= np.linalg.norm(n, axis=1)[:, None]
        return t, n


def _validated_points(centerline_m: ArrayLike) -> FloatArray:
    try:
        pts = np.array(centerline_m, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"centerline_m: expected an (n, 3) array of numbers ({exc})") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise ValueError(f"centerline_m: expected shape (n, 3) with n >= 2, got {pts.shape}")
    bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
    if bad.size:
        raise ValueError(f"centerline_m[{bad[0]}]: non-finite coordinate {pts[bad[0]].tolist()}")
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    rep = np.flatnonzero(chords < MIN_CHORD_M)
    if rep.size:
        raise ValueError(
            f"centerline_m[{rep[0] + 1}]: repeats the previous point (closer than 1 µm)"
        )
    return pts


def _validated_radii(radius_m: float | ArrayLike, n: int) -> FloatArray:
    try:
        radii = np.array(radius_m, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"radius_m: expected a number or {n} numbers ({exc})") from None
    if radii.ndim == 0:
        radii = radii.reshape(1)
    elif radii.ndim != 1 or radii.size != n:
        raise ValueError(
            f"radius_m: expected one value or {n} (one per centerline point), got shape "
            f"{radii.shape}"
        )
    bad = np.flatnonzero(~(np.isfinite(radii) & (radii > 0.0)))
    if bad.size:
        where = "radius_m" if radii.size == 1 and np.ndim(radius_m) == 0 else f"radius_m[{bad[0]}]"
        raise ValueError(f"{where}: expected a positive finite number, got {radii[bad[0]]}")
    return radii


def _parallel_transport(points: FloatArray, tangents: FloatArray) -> FloatArray:
    """Rotation-minimising normals along the samples by double reflection (Wang et al. 2008).

    Each step reflects the frame in the plane bisecting the chord, then in the plane that maps
    the reflected tangent onto the next tangent; the global error is O(step⁴).
    """
    t0 = tangents[0]
    n0 = np.array([0.0, 0.0, 1.0]) - t0[2] * t0
    if np.linalg.norm(n0) < 1e-6:  # a vertical start: use world x instead
        n0 = np.array([1.0, 0.0, 0.0]) - t0[0] * t0
    n0 /= np.linalg.norm(n0)
    out = np.empty_like(tangents)
    out[0] = n0
    P = points.tolist()
    T = tangents.tolist()
    rx, ry, rz = n0.tolist()
    for i in range(len(P) - 1):
        p0, p1, t0_, t1 = P[i], P[i + 1], T[i], T[i + 1]
        vx, vy, vz = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
        c1 = vx * vx + vy * vy + vz * vz
        k = 2.0 * (vx * rx + vy * ry + vz * rz) / c1
        lx, ly, lz = rx - k * vx, ry - k * vy, rz - k * vz
        k = 2.0 * (vx * t0_[0] + vy * t0_[1] + vz * t0_[2]) / c1
        ux = t1[0] - (t0_[0] - k * vx)
        uy = t1[1] - (t0_[1] - k * vy)
        uz = t1[2] - (t0_[2] - k * vz)
        c2 = ux * ux + uy * uy + uz * uz
        if c2 > 1e-30:
            k = 2.0 * (ux * lx + uy * ly + uz * lz) / c2
            lx, ly, lz = lx - k * ux, ly - k * uy, lz - k * uz
        # Keep it exactly orthonormal to the tangent (round-off would otherwise accumulate).
        d = lx * t1[0] + ly * t1[1] + lz * t1[2]
        lx, ly, lz = lx - d * t1[0], ly - d * t1[1], lz - d * t1[2]
        inv = 1.0 / math.sqrt(lx * lx + ly * ly + lz * lz)
        rx, ry, rz = lx * inv, ly * inv, lz * inv
        out[i + 1] = (rx, ry, rz)
    return out


# === scenarios ===================================================================================

SCENARIO_KEYS = (
    "name",
    "material",
    "centerline_mm",
    "radius_mm",
    "goals_s",
    "physics",
    "sensors",
    "description",
)
"""Top-level keys a scenario file may have."""

_BUILTIN_PREFIX = "builtin:"


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message is one line naming the source and field."""


@dataclass(frozen=True)
class Scenario:
    """A tube environment and the simulator parameters that go with it.

    Attributes
    ----------
    name : str
    material : {"pvc", "colon"}
    tube : Tube
        The lumen, in metres.
    goals_s : tuple of float
        Withdrawal goals as fractions of the path length, in [0, 1], in the order given.
    physics : PhysicsParams
        The material's preset with the file's ``physics`` overrides.
    sensors : SensorParams
        The defaults with the file's ``sensors`` overrides.
    source : str
        The file path, or ``"builtin:<name>"``.
    description : str
        What the scenario mirrors ("" if the file gives none).
    """

    name: str
    material: Literal["pvc", "colon"]
    tube: Tube
    goals_s: tuple[float, ...]
    physics: PhysicsParams
    sensors: SensorParams
    source: str
    description: str


def builtin_scenarios() -> list[str]:
    """Names of the built-in scenarios (``simulators/scenarios/*.json``), sorted."""
    return sorted(
        entry.name.removesuffix(".json")
        for entry in _builtin_dir().iterdir()
        if entry.name.endswith(".json")
    )


def load_scenario(name_or_path: str | os.PathLike[str]) -> Scenario:
    """Load a built-in scenario by name, or a scenario JSON file.

    A plain name (no directory part, no ``.json``) that is a built-in loads the built-in;
    anything else is read as a file path.

    Raises
    ------
    ScenarioError
        An unknown name or missing file (the message lists the built-ins), invalid JSON (with
        its line and column), or any malformed field.
    """
    text, source = scenario_source(name_or_path)
    return _parse_text(text, source)


def scenario_source(name_or_path: str | os.PathLike[str]) -> tuple[str, str]:
    """The text of a scenario (built-in by name, or a file) and where it came from
    (``"builtin:<name>"`` or the path), as :func:`load_scenario` reads it.

    Raises
    ------
    ScenarioError
        An unknown name or a missing or unreadable file.
    """
    text_name = os.fspath(name_or_path)
    builtins = builtin_scenarios()
    looks_like_name = (
        isinstance(name_or_path, str)
        and os.sep not in text_name
        and "/" not in text_name
        and not text_name.endswith(".json")
    )
    if looks_like_name and text_name.removeprefix(_BUILTIN_PREFIX) in builtins:
        name = text_name.removeprefix(_BUILTIN_PREFIX)
        resource = _builtin_dir().joinpath(f"{name}.json")
        return resource.read_text(encoding="utf-8"), f"{_BUILTIN_PREFIX}{name}"
    path = Path(text_name)
    if not path.is_file():
        what = "not a built-in scenario nor a file" if looks_like_name else "no such file"
        if path.is_dir():
            what = "is a directory, not a scenario file"
        raise ScenarioError(f"{text_name}: {what} (built-in scenarios: {', '.join(builtins)})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{text_name}: cannot be read ({exc})") from None
    return text, text_name


def parse_scenario(data: Mapping[str, Any], source: str) -> Scenario:
    """Validate a decoded scenario and build it.

    Parameters
    ----------
    data : mapping
        The decoded JSON object (DESIGN.md, "Scenario file").
    source : str
        Where it came from (a path, or ``"builtin:<name>"``): the prefix of every error.

    Raises
    ------
    ScenarioError
        One line: ``"<source>: <field path>: <what is wrong>"``.
    """
    try:
        return _parse(data, source)
    except ScenarioError:
        raise
    except ValueError as exc:  # from apply_overrides, physics_for_material or Tube
        raise ScenarioError(f"{source}: {_one_line(str(exc))}") from None


def _builtin_dir() -> Any:
    return importlib.resources.files("simulators").joinpath("scenarios")


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _parse_text(text: str, source: str) -> Scenario:
    def no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in pairs:
            if key in out:
                raise ScenarioError(f"{source}: {key}: duplicate key")
            out[key] = value
        return out

    try:
        data = json.loads(text, object_pairs_hook=no_duplicates)
    except json.JSONDecodeError as exc:
        raise ScenarioError(
            f"{source}: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
        ) from None
    return parse_scenario(data, source)


def _parse(data: Mapping[str, Any], source: str) -> Scenario:
    def fail(field: str, message: str) -> ScenarioError:
        return ScenarioError(f"{source}: {field}: {message}")

    if not isinstance(data, Mapping):
        raise ScenarioError(f"{source}: expected a JSON object at the top level, got {_kind(data)}")
    unknown = [str(k) for k in data if k not in SCENARIO_KEYS]
    if unknown:
        raise ScenarioError(
            f"{source}: unknown key{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(k) for k in unknown)} (allowed: {', '.join(SCENARIO_KEYS)})"
        )
    for key in ("name", "material", "centerline_mm", "radius_mm"):
        if key not in data:
            raise fail(key, "missing (required)")

    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise fail("name", f"expected a non-empty string, got {_show(name)}")
    material = data["material"]
    if material not in ("pvc", "colon"):
        raise fail("material", f'expected "pvc" or "colon", got {_show(material)}')
    description = data.get("description", "")
    if not isinstance(description, str):
        raise fail("description", f"expected a string, got {_show(description)}")

    points = _parse_points(data["centerline_mm"], fail)
    radii = _parse_radius(data["radius_mm"], len(points), fail)
    goals = _parse_goals(data.get("goals_s", []), fail)

    physics_over = data.get("physics", {})
    if not isinstance(physics_over, Mapping):
        raise fail("physics", f"expected an object of parameter names, got {_show(physics_over)}")
    physics = physics_for_material(material, physics_over)
    _check_tuple_lengths(PhysicsParams(), physics, "physics", fail)
    check_physics(physics)

    sensor_over = data.get("sensors", {})
    if not isinstance(sensor_over, Mapping):
        raise fail("sensors", f"expected an object of parameter names, got {_show(sensor_over)}")
    sensors = apply_overrides(SensorParams(), sensor_over, "sensors")
    _check_tuple_lengths(SensorParams(), sensors, "sensors", fail)
    if sensors.rows < 1 or sensors.columns < 1:
        raise fail(
            "sensors", f"rows and columns must be >= 1, got {sensors.rows} x {sensors.columns}"
        )
    count = sensors.rows * sensors.columns
    indices = {}
    for key in ("dead", "stuck"):
        values = []
        for k, v in enumerate(getattr(sensors, key)):
            if not is_finite_number(v) or float(v) != int(v) or not 0 <= int(v) < count:
                raise fail(
                    f"sensors.{key}[{k}]",
                    f"expected an integer sensor index in [0, {count}), got {_show(v)}",
                )
            values.append(int(v))
        indices[key] = tuple(values)
    sensors = dataclasses.replace(sensors, dead=indices["dead"], stuck=indices["stuck"])
    check_sensors(sensors)

    try:
        radius_m = (
            radii[0] * 1e-3
            if isinstance(data["radius_mm"], int | float)
            else np.asarray(radii) * 1e-3
        )
        tube = Tube(np.asarray(points) * 1e-3, radius_m, name=name)
    except ValueError as exc:
        raise fail("centerline_mm", _one_line(str(exc))) from None
    _check_above_the_array(tube, fail)
    return Scenario(
        name=name,
        material=cast(Literal["pvc", "colon"], material),
        tube=tube,
        goals_s=goals,
        physics=physics,
        sensors=sensors,
        source=source,
        description=description,
    )


def _check_above_the_array(tube: Tube, fail: Any) -> None:
    """The lumen lies above the sensor plane z = 0 (the patient lies on the array) along
    its whole length, wall included, between the given points too (the spline may dip)."""
    for s_m in np.linspace(0.0, tube.length_m, 400):
        sample = tube.sample(float(s_m))
        if sample.point[2] - sample.radius_m < 0.0:
            raise fail(
                "centerline_mm",
                f"the lumen dips below the sensor plane (z = 0) {s_m * 1e3:.0f} mm along it "
                f"(centre z = {sample.point[2] * 1e3:.1f} mm, radius "
                f"{sample.radius_m * 1e3:.1f} mm): the patient lies on the array, above it",
            )


def _parse_points(value: Any, fail: Any) -> list[list[float]]:
    if not isinstance(value, list) or len(value) < 2:
        raise fail(
            "centerline_mm", f"expected a list of at least 2 points [x, y, z], got {_show(value)}"
        )
    points: list[list[float]] = []
    for i, point in enumerate(value):
        if not isinstance(point, list) or len(point) != 3:
            raise fail(f"centerline_mm[{i}]", f"expected a point [x, y, z], got {_show(point)}")
        for j, c in enumerate(point):
            if not is_finite_number(c):
                raise fail(f"centerline_mm[{i}][{j}]", f"expected a finite number, got {_show(c)}")
        if points and math.dist(points[-1], point) < MIN_CHORD_M * 1e3:
            raise fail(f"centerline_mm[{i}]", f"repeats the previous point {_show(point)}")
        points.append([float(c) for c in point])
    return points


def _parse_radius(value: Any, n: int, fail: Any) -> list[float]:
    if isinstance(value, list):
        if len(value) != n:
            raise fail(
                "radius_mm",
                f"expected one number or {n} (one per centerline point), "
                f"got a list of {len(value)}",
            )
        for i, r in enumerate(value):
            if not (is_finite_number(r) and r > 0):
                raise fail(f"radius_mm[{i}]", f"expected a positive number, got {_show(r)}")
        return [float(r) for r in value]
    if not (is_finite_number(value) and value > 0):
        raise fail("radius_mm", f"expected a positive number or a list of them, got {_show(value)}")
    return [float(value)]


def _parse_goals(value: Any, fail: Any) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise fail("goals_s", f"expected a list of numbers in [0, 1], got {_show(value)}")
    for i, g in enumerate(value):
        if not (is_finite_number(g) and 0.0 <= g <= 1.0):
            raise fail(f"goals_s[{i}]", f"expected a number in [0, 1], got {_show(g)}")
    return tuple(float(g) for g in value)


def _check_tuple_lengths(default: Any, params: Any, where: str, fail: Any) -> None:
    """Fixed-size tuple parameters (a field vector, a range) must keep their size."""
    for f in dataclasses.fields(default):
        before = getattr(default, f.name)
        after = getattr(params, f.name)
        if isinstance(before, tuple) and before and len(after) != len(before):
            raise fail(
                f"{where}.{f.name}", f"expected {len(before)} numbers, got {_show(list(after))}"
            )


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}.get(
        type(value), "null" if value is None else type(value).__name__
    )


def _show(value: Any) -> str:
    """A short JSON-like rendering of a value for an error message."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    text = _one_line(text)
    return text if len(text) <= 60 else text[:57] + "..."


__all__ = [
    "SCENARIO_KEYS",
    "Scenario",
    "ScenarioError",
    "Tube",
    "TubeSample",
    "builtin_scenarios",
    "load_scenario",
    "parse_scenario",
]
