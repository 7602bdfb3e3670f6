"""The capsule in the lumen: translation along it, roll about its axis, and wall contact.

Model (parameters and their sources in :mod:`simulators.parameters`):

- **Kinematics.** The capsule's axis follows the lumen. Its centre is the centreline point at
  arc length ``s`` plus a transverse offset: it rests against the wall in the direction of the
  net transverse load (gravity, buoyancy and the magnetic pull), as far as the clearance
  (lumen radius − capsule radius) allows. It rolls about its axis by ``roll``, measured from
  the tube's rotation-minimising ``normal`` toward its ``binormal``; the ring's moment, which
  is ⟂ the axis, points along ``roll``.
- **Loads.** The wall load N is the transverse load, plus the tissue's hoop load where the
  capsule opens a collapsed lumen, plus haustral folds (Gaussian bumps of extra load, drawn
  per seed), plus the bend load where the rigid capsule's chord does not fit a tight bend,
  plus the load of tissue twist wound in by rolling (malrotation).
- **Friction.** Coulomb friction µN opposes the slip velocity at the contact, which has an
  axial part (the capsule's speed v) and a tangential part (its roll rate times its radius,
  less the part of the roll the gripped tissue follows). Rolling therefore turns the axial
  friction into µN·v/√(v² + (ωR)²) (ref §4). A threaded capsule also has a screw coupling to
  the wall that pushes it toward the screw speed ω·pitch/2π.
- **Integration.** A velocity-level (Moreau) time step: the new axial speed and roll rate
  minimise the kinetic-energy metric subject to the friction disc, which gives exact sticking
  below the friction threshold and is stable for any step. The magnetic roll stiffness is
  taken implicitly (linearised), so the roll does not ring at the 2 ms step. The capsule can
  fall out of step: nothing forces it to follow the field except the magnetic torque.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from algorithms.constants import GRAVITY_M_S2
from algorithms.magnetics import field_and_force_at_point
from simulators.environments import Tube
from simulators.parameters import PhysicsParams, check_physics

_WATER_DENSITY_KG_M3 = 1000.0
_SOFT_TRANSVERSE_N = 1e-3
"""Transverse load below which the capsule is not pushed fully against the wall; keeps the
offset continuous when the load turns through zero."""


@dataclass(frozen=True)
class Fold:
    """A haustral fold: extra wall load ``load_N`` at ``s_m``, Gaussian of σ ``width_m``."""

    s_m: float
    load_N: float
    width_m: float


@dataclass
class CapsuleState:
    """Everything the physics knows about the capsule at one instant (world frame, SI)."""

    t_s: float
    s_m: float
    speed_m_s: float
    """Axial speed along increasing ``s``."""
    roll_rad: float
    roll_rate_rad_s: float
    twist_rad: float
    """Tissue twist wound in by the capsule's roll (0 in a rigid tube)."""
    position: np.ndarray
    axis: np.ndarray
    """Unit capsule axis, the lumen tangent (direction of increasing ``s``)."""
    moment_dir: np.ndarray
    """Unit direction of the ring's moment (⟂ ``axis``)."""


@dataclass
class ContactReport:
    """The loads of the last step, for tests, plots and the summary."""

    wall_load_N: float = 0.0
    axial_friction_N: float = 0.0
    magnetic_force_N: tuple[float, float, float] = (0.0, 0.0, 0.0)
    magnetic_axial_torque_Nm: float = 0.0
    axial_drive_N: float = 0.0
    """Axial load other than friction, drag and thread: magnetic, gravity, peristalsis, extra."""
    sticking: bool = False


_SPECIMEN_FIELDS = (
    "friction_coefficient",
    "tissue_hoop_stiffness_N_per_m",
    "twist_transfer",
    "twist_load_N_per_rad",
)
_MAX_TWIST_TRANSFER = 0.9


def draw_specimen(params: PhysicsParams, rng: np.random.Generator) -> PhysicsParams:
    """``params`` with the tissue properties of one specimen, drawn per seed.

    Each of the tissue's friction, hoop stiffness, twist transfer and twist load is scaled by
    an independent log-normal factor of median 1 and σ ``specimen_spread``; the twist
    transfer stays below 0.9 (some slip always remains at the contact).
    """
    if params.specimen_spread <= 0.0:
        return params
    factors = rng.lognormal(0.0, params.specimen_spread, len(_SPECIMEN_FIELDS))
    changes = {
        name: getattr(params, name) * float(factor)
        for name, factor in zip(_SPECIMEN_FIELDS, factors, strict=True)
    }
    changes["twist_transfer"] = min(changes["twist_transfer"], _MAX_TWIST_TRANSFER)
    return dataclasses.replace(params, **changes)


def draw_folds(length_m: float, params: PhysicsParams, rng: np.random.Generator) -> list[Fold]:
    """Haustral folds along a lumen of ``length_m``, drawn once per seed.

    Spacing is uniform within ±30 % of ``fold_spacing_mm`` [A]; loads are log-normal with mean
    ``fold_load_N`` and relative spread ``fold_load_spread``.
    """
    if params.fold_spacing_mm <= 0.0 or params.fold_load_N <= 0.0:
        return []
    spacing = params.fold_spacing_mm * 1e-3
    sigma = math.sqrt(math.log1p(params.fold_load_spread**2))
    mu = math.log(params.fold_load_N) - 0.5 * sigma * sigma
    folds = []
    s = spacing * rng.uniform(0.5, 1.0)
    while s < length_m - 0.5 * spacing:
        folds.append(Fold(s, float(rng.lognormal(mu, sigma)), params.fold_width_mm * 1e-3))
        s += spacing * rng.uniform(0.7, 1.3)
    return folds


class PeristalsisSource:
    """Peristaltic pulses: half-sine pushes toward the start of the lumen, arriving at
    ``peristalsis_rate_per_min`` on average.

    Pulses do not overlap: each is followed by an exponential pause of mean 1/rate − duration
    (a Poisson process with a dead time of one pulse), so the mean interval between their
    starts is 1/rate. In the colon, peristalsis carries content toward the anus, where
    insertion starts, so the pulses oppose insertion [A]. Rate, amplitudes and duration are in
    :class:`PhysicsParams`.
    """

    def __init__(self, params: PhysicsParams, rng: np.random.Generator) -> None:
        self._rate_hz = params.peristalsis_rate_per_min / 60.0
        self._low_N, self._high_N = (f * 1e-3 for f in params.peristalsis_force_mN)
        self._duration_s = params.peristalsis_duration_s
        # check_physics keeps the pulse shorter than the mean interval.
        self._pause_s = 1.0 / self._rate_hz - self._duration_s if self._rate_hz > 0 else math.inf
        self._rng = rng
        self._next_s = (
            float(rng.exponential(1.0 / self._rate_hz)) if self._rate_hz > 0 else math.inf
        )
        self._start_s = -math.inf
        self._amplitude_N = 0.0

    def axial_force(self, t_s: float) -> float:
        """Axial force at ``t_s``, N (negative: toward s = 0). Call with increasing ``t_s``."""
        if t_s >= self._next_s:
            self._start_s = self._next_s
            self._amplitude_N = float(self._rng.uniform(self._low_N, self._high_N))
            self._next_s += self._duration_s + float(self._rng.exponential(self._pause_s))
        phase = (t_s - self._start_s) / self._duration_s
        if 0.0 <= phase <= 1.0:
            return -self._amplitude_N * math.sin(math.pi * phase)
        return 0.0


class CapsulePhysics:
    """The capsule in one tube, stepped with :meth:`step`.

    Parameters
    ----------
    tube : Tube
        The lumen.
    params : PhysicsParams
        Capsule, contact and tissue parameters.
    threaded : bool
        Whether the capsule carries the helical thread (CRMA's capsule).
    rng : numpy.random.Generator
        Draws the folds and the peristalsis; a seed fixes the environment.
    s0_m : float
        Starting arc length.
    """

    def __init__(
        self,
        tube: Tube,
        params: PhysicsParams,
        threaded: bool,
        rng: np.random.Generator,
        s0_m: float = 0.0,
    ) -> None:
        check_physics(params)
        self.tube = tube
        self.params = params
        self.threaded = threaded
        self.folds = draw_folds(tube.length_m, params, rng)
        self._fold_s = [f.s_m for f in self.folds]
        self._fold_load = [f.load_N for f in self.folds]
        self._fold_width = params.fold_width_mm * 1e-3
        self._peristalsis = PeristalsisSource(params, rng) if params.peristalsis else None

        self.mass_kg = params.capsule_mass_g * 1e-3
        self.inertia_kgm2 = params.roll_inertia_kgm2
        self.radius_m = params.capsule_radius_mm * 1e-3
        self.length_m = params.capsule_length_mm * 1e-3
        self.moment_Am2 = params.capsule_moment_Am2
        self._pitch_per_rad = params.thread_pitch_mm * 1e-3 / (2.0 * math.pi)
        # Net weight: gravity less the buoyancy of the immersed fraction, N (acts along −z).
        buoyancy = params.buoyancy_fraction * _WATER_DENSITY_KG_M3 * params.capsule_volume_m3
        self._net_weight_N = (self.mass_kg - buoyancy) * GRAVITY_M_S2

        self.t_s = 0.0
        self.s_m = float(np.clip(s0_m, 0.0, tube.length_m))
        self.speed_m_s = 0.0
        self.roll_rad = 0.0
        self.roll_rate_rad_s = 0.0
        self.twist_rad = 0.0
        self.max_abs_twist_rad = 0.0
        self._offset = (0.0, 0.0, 0.0)
        self.contact = ContactReport()
        self.pose_floats: tuple[float, ...] = ()

    # ------------------------------------------------------------------ geometry
    def state(self) -> CapsuleState:
        """The capsule's pose and rates now."""
        sample = self.tube.sample(self.s_m)
        c, sn = math.cos(self.roll_rad), math.sin(self.roll_rad)
        return CapsuleState(
            t_s=self.t_s,
            s_m=self.s_m,
            speed_m_s=self.speed_m_s,
            roll_rad=self.roll_rad,
            roll_rate_rad_s=self.roll_rate_rad_s,
            twist_rad=self.twist_rad,
            position=sample.point + np.array(self._offset),
            axis=sample.tangent.copy(),
            moment_dir=c * sample.normal + sn * sample.binormal,
        )

    def fold_load_N(self, s_m: float) -> float:
        """Extra wall load of the haustral folds at ``s_m``, N."""
        # Only folds within 6σ matter (e^-18 ≈ 1.5e-8 of their load); the list is sorted.
        reach = 6.0 * self._fold_width
        lo = bisect.bisect_left(self._fold_s, s_m - reach)
        hi = bisect.bisect_right(self._fold_s, s_m + reach)
        total = 0.0
        for i in range(lo, hi):
            z = (s_m - self._fold_s[i]) / self._fold_width
            total += self._fold_load[i] * math.exp(-0.5 * z * z)
        return total

    def bend_load_N(self, curvature_1_m: float, clearance_m: float) -> float:
        """Wall load where the rigid capsule's chord sagitta L²κ/8 exceeds the clearance, N."""
        interference = self.length_m**2 * curvature_1_m / 8.0 - clearance_m
        if interference <= 0.0:
            return 0.0
        width = self.params.bend_transition_mm * 1e-3
        # A quadratic fade-in over ``width`` keeps the load's slope continuous at contact.
        if interference < width:
            smooth = interference * interference / (2.0 * width)
        else:
            smooth = interference - 0.5 * width
        return self.params.bend_stiffness_N_per_m * smooth

    # ------------------------------------------------------------------ dynamics
    def step(
        self,
        dt_s: float,
        actuator_center: np.ndarray | None,
        actuator_moment: np.ndarray | None,
        extra_force_N: np.ndarray | None = None,
        extra_axial_torque_Nm: float = 0.0,
    ) -> None:
        """Advance by ``dt_s`` under the actuator's field (``None``: no actuator).

        ``extra_force_N`` (world frame) and ``extra_axial_torque_Nm`` are loads for tests and
        disturbances beyond the modelled ones. The arithmetic is on plain floats: this runs
        500 times per simulated second and numpy's per-call overhead would dominate.
        """
        p = self.params
        _, cx, cy, cz, tx, ty, tz, nx, ny, nz, bx, by, bz, radius, curvature = (
            self.tube.sample_floats(self.s_m)
        )
        cr, sr = math.cos(self.roll_rad), math.sin(self.roll_rad)
        mx, my, mz = cr * nx + sr * bx, cr * ny + sr * by, cr * nz + sr * bz
        ox, oy, oz = self._offset
        px, py, pz = cx + ox, cy + oy, cz + oz

        fx, fy, fz = 0.0, 0.0, -self._net_weight_N
        if extra_force_N is not None:
            fx += float(extra_force_N[0])
            fy += float(extra_force_N[1])
            fz += float(extra_force_N[2])
        torque_axial = extra_axial_torque_Nm
        roll_stiffness = 0.0  # dτ_axial/dφ, N·m/rad
        magnetic_force = (0.0, 0.0, 0.0)
        magnetic_torque = 0.0
        if actuator_center is not None and actuator_moment is not None:
            mc = self.moment_Am2
            (Bx, By, Bz), magnetic_force = field_and_force_at_point(
                (
                    px - float(actuator_center[0]),
                    py - float(actuator_center[1]),
                    pz - float(actuator_center[2]),
                ),
                (float(actuator_moment[0]), float(actuator_moment[1]), float(actuator_moment[2])),
                (mc * mx, mc * my, mc * mz),
            )
            fx += magnetic_force[0]
            fy += magnetic_force[1]
            fz += magnetic_force[2]
            # τ·t = (m × B)·t; with m = |m|(cos φ n + sin φ b): τ·t = |m|(cos φ B·b − sin φ B·n).
            Bn = Bx * nx + By * ny + Bz * nz
            Bb = Bx * bx + By * by + Bz * bz
            magnetic_torque = mc * (cr * Bb - sr * Bn)
            torque_axial += magnetic_torque
            roll_stiffness = -mc * (sr * Bb + cr * Bn)
        if self._peristalsis is not None:
            push = self._peristalsis.axial_force(self.t_s)
            fx += push * tx
            fy += push * ty
            fz += push * tz

        axial = fx * tx + fy * ty + fz * tz
        qx, qy, qz = fx - axial * tx, fy - axial * ty, fz - axial * tz
        transverse_N = math.sqrt(qx * qx + qy * qy + qz * qz)

        clearance = max(radius - self.radius_m, 0.0)
        interference = max(self.radius_m - radius, 0.0)
        wall_load = (
            transverse_N
            + p.tissue_hoop_stiffness_N_per_m * interference
            + self.fold_load_N(self.s_m)
            + self.bend_load_N(curvature, clearance)
            + p.twist_load_N_per_rad * abs(self.twist_rad)
        )

        # Tissue follows a share of the roll until it has wound up to its limit; there it
        # stays, following only what offsets its own relaxation, and the rest of the roll
        # slips. (A transfer of 0 at the limit let the tissue relax for a step and wind back
        # the next: every other step slipped by the whole roll plus the relaxation.)
        transfer = p.twist_transfer
        relax_rate = self.twist_rad / p.twist_relax_s if p.twist_transfer > 0.0 else 0.0
        held_at_limit = False
        if transfer > 0.0 and self.twist_rad * self.roll_rate_rad_s > 0.0:
            # Winding further: the share that brings the twist just to its limit this step.
            room_rad = max(p.twist_limit_rad - abs(self.twist_rad), 0.0)
            to_limit = (room_rad / dt_s + abs(relax_rate)) / abs(self.roll_rate_rad_s)
            held_at_limit = to_limit < transfer
            transfer = min(transfer, to_limit)

        v_new, w_new, friction_axial, sticking = self._contact_step(
            dt_s, axial, torque_axial, roll_stiffness, wall_load, transfer, relax_rate
        )
        self.contact = ContactReport(
            wall_load_N=wall_load,
            axial_friction_N=friction_axial,
            magnetic_force_N=magnetic_force,
            magnetic_axial_torque_Nm=magnetic_torque,
            axial_drive_N=axial,
            sticking=sticking,
        )
        # The pose this step acted on, for the world's record and the sensors.
        self.pose_floats = (px, py, pz, tx, ty, tz, mx, my, mz)

        self.speed_m_s = v_new
        self.roll_rate_rad_s = w_new
        self.roll_rad += dt_s * w_new
        if held_at_limit:
            # At the limit, whatever the roll ended at this step (the share above used the
            # roll it began with).
            self.twist_rad = math.copysign(p.twist_limit_rad, self.twist_rad)
        elif p.twist_transfer > 0.0:
            twist = self.twist_rad + dt_s * (transfer * w_new - relax_rate)
            self.twist_rad = max(-p.twist_limit_rad, min(p.twist_limit_rad, twist))
        self.max_abs_twist_rad = max(self.max_abs_twist_rad, abs(self.twist_rad))
        s_new = self.s_m + dt_s * v_new
        if s_new <= 0.0 or s_new >= self.tube.length_m:
            # The tube is closed at both ends: the capsule stops against them.
            s_new = min(max(s_new, 0.0), self.tube.length_m)
            self.speed_m_s = 0.0
        self.s_m = s_new
        # The capsule settles against the wall along the transverse load.
        k = clearance / (transverse_N + _SOFT_TRANSVERSE_N)
        self._offset = (qx * k, qy * k, qz * k)
        self.t_s += dt_s

    def _contact_step(
        self,
        dt: float,
        axial_N: float,
        torque_Nm: float,
        roll_stiffness: float,
        wall_load_N: float,
        transfer: float,
        relax_rate: float,
    ) -> tuple[float, float, float, bool]:
        """Solve the new (v, ω) of one Moreau step with the Coulomb friction disc.

        The unknowns x = (v⁺, ω⁺) satisfy A x = b + Cᵀ P with the friction impulse P in the
        disc |P| ≤ µN·dt, opposing the contact slip y = C x + y0 (axial speed, tangential
        slip). Equivalently y minimises ½ yᵀ M y − q·y + µN·dt·|y|, with M = C⁻ᵀAC⁻¹; the
        minimiser is y = 0 (stick) if |q| ≤ µN·dt, else y = (M + κI)⁻¹q with κ|y| = µN·dt,
        a scalar equation solved by Newton's method.

        Returns
        -------
        v, ω, axial friction (N, along +s), whether the contact sticks.
        """
        p = self.params
        m, J = self.mass_kg, self.inertia_kgm2
        v, w = self.speed_m_s, self.roll_rate_rad_s
        lead = self._pitch_per_rad

        # A x = b without friction.
        a11 = m + dt * p.axial_damping_Ns_per_m
        a22 = J + dt * p.roll_damping_Nms + dt * dt * max(-roll_stiffness, 0.0)
        a12 = 0.0
        b1 = m * v + dt * axial_N
        b2 = J * w + dt * torque_Nm
        if self.threaded:
            # The thread's traction F(σ) acts on the screw slip σ = c·x + e against the wall,
            # c = (−1, lead·(1 − transfer)), e = lead·relax; it pushes along −c. Linearised
            # about the present slip, it is taken implicitly: (A + dt·k·c cᵀ) x = b − dt·c·F̃.
            c2 = lead * (1.0 - transfer)
            e = lead * relax_rate
            sigma0 = c2 * w + e - v
            cap = p.thread_traction_coefficient * wall_load_N
            v_slip = p.thread_slip_speed_mm_s * 1e-3
            tanh0 = math.tanh(sigma0 / v_slip)
            k = cap * (1.0 - tanh0 * tanh0) / v_slip
            f_tilde = cap * tanh0 + k * (e - sigma0)
            a11 += dt * k
            a22 += dt * k * c2 * c2
            a12 -= dt * k * c2
            b1 += dt * f_tilde
            b2 -= dt * c2 * f_tilde

        # Contact slip y = (v, R_eff·ω + R·relax): the gripped tissue follows ``transfer`` of
        # the roll and unwinds at ``relax_rate``.
        r_eff = self.radius_m * (1.0 - transfer)
        y0_2 = self.radius_m * relax_rate
        # M = C⁻ᵀ A C⁻¹ with C = diag(1, r_eff); q = C⁻ᵀ b + M y0.
        m11, m12, m22 = a11, a12 / r_eff, a22 / (r_eff * r_eff)
        q1 = b1 + m12 * y0_2
        q2 = b2 / r_eff + m22 * y0_2
        limit = p.friction_coefficient * wall_load_N * dt
        q_norm = math.hypot(q1, q2)
        if q_norm <= limit:
            y1 = y2 = 0.0
            sticking = True
        else:
            kappa = self._solve_friction_scale(m11, m12, m22, q1, q2, limit)
            det = (m11 + kappa) * (m22 + kappa) - m12 * m12
            y1 = ((m22 + kappa) * q1 - m12 * q2) / det
            y2 = ((m11 + kappa) * q2 - m12 * q1) / det
            sticking = False
        v_new = y1
        w_new = (y2 - y0_2) / r_eff
        # The axial friction impulse is what A x − b leaves over on the first row.
        friction_axial = (a11 * v_new + a12 * w_new - b1) / dt
        return v_new, w_new, friction_axial, sticking

    @staticmethod
    def _solve_friction_scale(
        m11: float, m12: float, m22: float, q1: float, q2: float, limit: float
    ) -> float:
        """κ > 0 with κ·|(M + κI)⁻¹ q| = limit, by Newton's method (g(κ) rises, concave)."""
        kappa = limit * max(m11, m22) / max(math.hypot(q1, q2) - limit, 1e-300)
        for _ in range(60):
            a, c = m11 + kappa, m22 + kappa
            det = a * c - m12 * m12
            y1 = (c * q1 - m12 * q2) / det
            y2 = (a * q2 - m12 * q1) / det
            ny = math.hypot(y1, y2)
            g = kappa * ny - limit
            # dy/dκ = −(M + κI)⁻¹ y
            d1 = -(c * y1 - m12 * y2) / det
            d2 = -(a * y2 - m12 * y1) / det
            dg = ny + kappa * (y1 * d1 + y2 * d2) / ny
            step = g / dg
            kappa_next = kappa - step
            if kappa_next <= 0.0:
                kappa_next = 0.5 * kappa
            if abs(kappa_next - kappa) <= 1e-12 * kappa:
                return kappa_next
            kappa = kappa_next
        return kappa
