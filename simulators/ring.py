"""The capsule's diametrically magnetised ring: its external field by volume quadrature.

A uniformly magnetised body's external field is exactly the superposition of point dipoles
``M dV`` over its volume, so the ring's field is the dipole kernel integrated over the ring:

    B(p) = ∫ k (3 r̂ r̂ᵀ − I) M / |r|³ dV,   r = p − s,  k = µ0/4π.

We integrate it with a product rule in the ring's own cylindrical coordinates (ρ, θ, z):
Gauss–Legendre in ρ over [r_in, r_out] with the Jacobian ρ folded into the weights,
the uniform (trapezoid) rule in θ, which is spectrally accurate for the periodic integrand,
and Gauss–Legendre in z over [−L/2, L/2]. The weights are normalised to sum to 1 (the radial
rule integrates ρ exactly), so the nodes carry exactly the ring's total moment; a single node
at the centre would be the point-dipole model.

Accuracy
--------
Maximum relative error |B − B_exact| / |B_exact| over 4000 directions (a Fibonacci sphere)
at each distance from the ring centre, against magpylib's exact ``magnet.CylinderSegment``
(dimension (4.5, 6.4, 15 mm, 0°, 360°), diametric polarisation). The kernel is rotation
invariant, so the figures hold for every pose of the ring.

==========  ======================  ====================  ====================
distance    quadrature 2 × 6 × 3    quadrature 2 × 5 × 2  single point dipole
==========  ======================  ====================  ====================
50 mm       3.9e-5                  6.8e-4                7.5e-3
60 mm       1.3e-5                  3.4e-4                5.5e-3
80 mm       2.4e-6                  1.1e-4                3.3e-3
100 mm      6.4e-7                  4.7e-5                2.2e-3
150 mm      5.7e-8                  9.4e-6                9.9e-4
==========  ======================  ====================  ====================

The default orders (``n_radial=2, n_angular=6, n_axial=3``: 36 nodes) meet the 1e-3 target
with a 25× margin at 50 mm; the 20-node rule would meet it by only 1.5×. Fewer than 6
angular nodes, or fewer than 3 axial ones, leave a degree-4 moment of the ring wrong, and the
error then falls only as d⁻⁴ or d⁻⁵ instead of d⁻⁶. Closer in, the kernel varies faster
over the ring and the default rule degrades: 1.4e-4 at 40 mm, 7.7e-4 at 30 mm, 9.3e-3 at
20 mm (the dipole: 1.1e-2, 1.9e-2, 5.6e-2). In the station the capsule rides on the patient,
several centimetres above the sensor plane.

Speed
-----
The kernel is evaluated in the ring's local frame, where the moment is along x: the (n, K)
arrays then need no moment dot product, and each observer is rotated in and its field
rotated out once. This is the same formula as :func:`algorithms.magnetics.dipole_field`
(a test holds them equal); calling that general kernel on (n, K, 3) arrays costs about
170 µs for 80 points, over this module's 120 µs budget, while :meth:`RingMagnet.field` takes
about 76 µs (median, 80 points with per-point poses, one core of a 2-core x86-64).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.magnetics import K_DIPOLE, dipole_field
from simulators.parameters import PhysicsParams

FloatArray = NDArray[np.float64]

FRAME_TOLERANCE = 1e-6
"""How far an axis or moment direction may be from unit length, or from perpendicular to
each other (|a·u|), before :meth:`RingMagnet.field` refuses it."""


class RingMagnet:
    """A uniformly, diametrically magnetised ring (hollow cylinder).

    Parameters
    ----------
    outer_radius_m, inner_radius_m : float
        Radii of the ring, m; ``0 <= inner < outer`` (0: a solid cylinder).
    length_m : float
        Length along the ring axis, m.
    moment_Am2 : float
        Magnitude of the total magnetic moment, A·m² (M = m / V inside).
    n_radial, n_angular, n_axial : int
        Quadrature orders: Gauss–Legendre nodes in radius, uniform nodes in angle,
        Gauss–Legendre nodes along the axis. The defaults meet 1e-3 relative error at
        50 mm (see the module docstring).
    dipole_beyond_m : float, optional
        Points farther than this from the ring centre get the single point dipole instead of
        the quadrature (None: the quadrature everywhere). From 150 mm the dipole is within
        1e-3 of the exact ring (module docstring), which spares most of the cost for an array
        whose far sensors see the capsule from 20–40 cm.

    Attributes
    ----------
    nodes_m : ndarray, shape (K, 3)
        Quadrature nodes in the ring frame (x along the moment, z along the axis), m.
    weights : ndarray, shape (K,)
        Volume fractions of the nodes; they sum to 1.
    """

    def __init__(
        self,
        outer_radius_m: float,
        inner_radius_m: float,
        length_m: float,
        moment_Am2: float,
        n_radial: int = 2,
        n_angular: int = 6,
        n_axial: int = 3,
        dipole_beyond_m: float | None = None,
    ) -> None:
        if dipole_beyond_m is not None and not dipole_beyond_m > 0:
            raise ValueError(
                f"dipole_beyond_m: expected a positive distance, got {dipole_beyond_m!r}"
            )
        self.dipole_beyond_m = dipole_beyond_m
        if not (math.isfinite(outer_radius_m) and outer_radius_m > 0):
            raise ValueError(f"outer_radius_m: expected a positive length, got {outer_radius_m!r}")
        if not (math.isfinite(inner_radius_m) and 0 <= inner_radius_m < outer_radius_m):
            raise ValueError(
                f"inner_radius_m: expected 0 <= inner < outer ({outer_radius_m!r}), "
                f"got {inner_radius_m!r}"
            )
        if not (math.isfinite(length_m) and length_m > 0):
            raise ValueError(f"length_m: expected a positive length, got {length_m!r}")
        if not math.isfinite(moment_Am2):
            raise ValueError(f"moment_Am2: expected a finite moment, got {moment_Am2!r}")
        for name, order in (("n_radial", n_radial), ("n_angular", n_angular), ("n_axial", n_axial)):
            if isinstance(order, bool) or not isinstance(order, int) or order < 1:
                raise ValueError(f"{name}: expected a positive integer, got {order!r}")
        self.outer_radius_m = float(outer_radius_m)
        self.inner_radius_m = float(inner_radius_m)
        self.length_m = float(length_m)
        self.moment_Am2 = float(moment_Am2)
        self.nodes_m, self.weights = _ring_rule(
            self.inner_radius_m, self.outer_radius_m, self.length_m, n_radial, n_angular, n_axial
        )
        # Node coordinates as separate contiguous rows, and k·m·w, for the hot path.
        self._sx, self._sy, self._sz = (np.ascontiguousarray(c) for c in self.nodes_m.T)
        self._coef = K_DIPOLE * self.moment_Am2 * self.weights

    @classmethod
    def from_params(
        cls, physics: PhysicsParams, dipole_beyond_m: float | None = None
    ) -> RingMagnet:
        """The capsule's ring as :class:`PhysicsParams` describes it (≈ 0.96 A·m²)."""
        return cls(
            outer_radius_m=physics.ring_outer_diameter_mm * 5e-4,
            inner_radius_m=physics.ring_inner_diameter_mm * 5e-4,
            length_m=physics.ring_length_mm * 1e-3,
            moment_Am2=physics.capsule_moment_Am2,
            dipole_beyond_m=dipole_beyond_m,
        )

    @property
    def volume_m3(self) -> float:
        """π (r_out² − r_in²) L."""
        return math.pi * (self.outer_radius_m**2 - self.inner_radius_m**2) * self.length_m

    def field(
        self,
        points: ArrayLike,
        centers: ArrayLike,
        axes: ArrayLike,
        moment_dirs: ArrayLike,
    ) -> FloatArray:
        """Flux density of the ring at each point, with one ring pose per point if wanted.

        Parameters
        ----------
        points : array_like, shape (n, 3)
            Observation points, m. They must lie outside the ring (see the module docstring
            for how the accuracy depends on the distance).
        centers : array_like, shape (n, 3) or (3,)
            Ring centre for each point (or one for all), m.
        axes : array_like, shape (n, 3) or (3,)
            Unit ring axis for each point.
        moment_dirs : array_like, shape (n, 3) or (3,)
            Unit moment direction for each point, perpendicular to its axis.

        Returns
        -------
        ndarray, shape (n, 3)
            Flux density, T.

        Raises
        ------
        ValueError
            On wrong shapes, non-finite points, non-unit directions or a moment that is not
            perpendicular to the axis (within :data:`FRAME_TOLERANCE`).
        """
        p = np.asarray(points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points: expected shape (n, 3), got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError("points: expected finite coordinates")
        n = p.shape[0]
        c = _per_point(centers, n, "centers")
        a = _per_point(axes, n, "axes")
        u = _per_point(moment_dirs, n, "moment_dirs")
        if not np.isfinite(c).all():
            raise ValueError("centers: expected finite coordinates")
        _check_frame(a, u)
        return self.field_unchecked(p - c, a, u)

    def field_unchecked(self, d: FloatArray, a: FloatArray, u: FloatArray) -> FloatArray:
        """:meth:`field` without input checks, for a caller that guarantees them.

        Parameters
        ----------
        d : ndarray, shape (n, 3)
            Displacement of each observation point from its ring centre, m.
        a, u : ndarray, shape (n, 3)
            Unit ring axis and unit moment direction (perpendicular) for each point.
        """
        if self.dipole_beyond_m is None:
            return self._quadrature(d, u, a)
        # The dipole everywhere (cheap), then the quadrature over it where it matters.
        out: FloatArray = dipole_field(d, self.moment_Am2 * u)
        near = np.flatnonzero(np.einsum("ij,ij->i", d, d) <= self.dipole_beyond_m**2)
        if near.size:
            out[near] = self._quadrature(d[near], u[near], a[near])
        return out

    def _quadrature(self, d: FloatArray, u: FloatArray, a: FloatArray) -> FloatArray:
        """The quadrature field at displacements ``d`` (n, 3) from centres with frames u, a."""
        # Third axis of the ring frame, v = a × u (written out: np.cross is slower here).
        ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
        ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
        v = np.empty_like(u)
        v[:, 0] = ay * uz - az * uy
        v[:, 1] = az * ux - ax * uz
        v[:, 2] = ax * uy - ay * ux
        # Observer in the ring frame, then its displacement from every node, (n, K).
        rx = np.einsum("ij,ij->i", d, u)[:, None] - self._sx
        ry = np.einsum("ij,ij->i", d, v)[:, None] - self._sy
        rz = np.einsum("ij,ij->i", d, a)[:, None] - self._sz
        # k w m (3 r̂ r̂ᵀ − I) e_x / |r|³ summed over the nodes.
        inv_r2 = 1.0 / (rx * rx + ry * ry + rz * rz)
        scaled = self._coef * (inv_r2 * np.sqrt(inv_r2))
        t = 3.0 * rx * inv_r2 * scaled
        bx = (t * rx).sum(axis=1) - scaled.sum(axis=1)
        by = (t * ry).sum(axis=1)
        bz = (t * rz).sum(axis=1)
        # Back to the world frame: B = bx u + by v + bz a.
        out: FloatArray = bx[:, None] * u + by[:, None] * v + bz[:, None] * a
        return out


def _ring_rule(
    r_in: float, r_out: float, length: float, n_radial: int, n_angular: int, n_axial: int
) -> tuple[FloatArray, FloatArray]:
    """Product quadrature nodes (K, 3) in the ring frame and their volume fractions (K,)."""
    xr, wr = np.polynomial.legendre.leggauss(n_radial)
    half_span = 0.5 * (r_out - r_in)
    rho = 0.5 * (r_out + r_in) + half_span * xr
    w_rho = wr * half_span * rho  # the cylindrical Jacobian ρ
    theta = 2.0 * math.pi * np.arange(n_angular) / n_angular  # a node on the moment direction
    w_theta = np.full(n_angular, 2.0 * math.pi / n_angular)
    xz, wz = np.polynomial.legendre.leggauss(n_axial)
    z = 0.5 * length * xz
    w_z = 0.5 * length * wz
    R, T, Z = np.meshgrid(rho, theta, z, indexing="ij")
    nodes = np.column_stack([(R * np.cos(T)).ravel(), (R * np.sin(T)).ravel(), Z.ravel()])
    w = (w_rho[:, None, None] * w_theta[None, :, None] * w_z[None, None, :]).ravel()
    # Gauss–Legendre integrates ρ exactly, so w sums to the volume; normalise rounding away.
    return nodes, w / w.sum()


def _per_point(value: ArrayLike, n: int, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=float)
    if arr.shape == (3,):
        return np.broadcast_to(arr, (n, 3))
    if arr.shape != (n, 3):
        raise ValueError(f"{name}: expected shape ({n}, 3) or (3,), got {arr.shape}")
    return arr


def _check_frame(a: FloatArray, u: FloatArray) -> None:
    # Written as "not (err <= tol)" so that NaN fails too.
    if not (np.abs(np.einsum("ij,ij->i", a, a) - 1.0) <= 2 * FRAME_TOLERANCE).all():
        raise ValueError("axes: expected unit vectors")
    if not (np.abs(np.einsum("ij,ij->i", u, u) - 1.0) <= 2 * FRAME_TOLERANCE).all():
        raise ValueError("moment_dirs: expected unit vectors")
    if not (np.abs(np.einsum("ij,ij->i", a, u)) <= FRAME_TOLERANCE).all():
        raise ValueError("moment_dirs: expected directions perpendicular to axes")
