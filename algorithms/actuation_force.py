"""Rotating-magnet actuation: the force a rotation yields, where to stand for a wanted force, and
the three actuation strategies (DMA, CRMA, RRMA) as actuator commands.

Model (ref §3, §4). The actuator is a point dipole of fixed magnitude whose moment turns about
the spin axis ω̂_a (the motor shaft). The capsule rolls quasi-statically and synchronously: its
diametric moment m_c follows the part of the field perpendicular to its axis â,
m_c = |m_c| B⊥/|B⊥| with B⊥ = B − (B·â)â. The force on it is F = G m_c (algorithms.magnetics),
averaged over one spin turn (CRMA), one rocking cycle ψ = ψ0 + A sin 2πτ (RRMA), or taken at
the held angle (DMA). Flipping the actuator moment flips B, G and m_c together, so the force
does not depend on the moment's sign; the sign matters only for which way the capsule is
turned, which :meth:`ActuationStrategy.command` chooses so that the capsule is never flipped.

Swing angles are measured about ω̂_a (right hand) from the *swing centre*: the actuator moment
along the part of r̂ = (p_c − p_a)/|p_c − p_a| perpendicular to ω̂_a, the direction of
strongest attraction (ref §3.2). The motor's own zero is hardware: a driver turns the centre
direction into a motor angle ψ0 (for example ``ActuatorKinematics.motor_angle_for``) and adds
the command's swing angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal, cast

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from algorithms import magnetics
from algorithms.actuation import actuator_spin_axis
from algorithms.settings_checks import check_fields, finite_vector3

FloatArray = NDArray[np.float64]

Profile = Literal["continuous", "reciprocal", "static"]
StrategyKind = Literal["DMA", "CRMA", "RRMA"]
MotorMode = Literal["position", "speed"]

_UP = np.array([0.0, 0.0, 1.0])


def _unit3(value: object, name: str) -> FloatArray:
    v = finite_vector3(value, name)
    n = float(np.linalg.norm(v))
    if not n > 1e-12:
        raise ValueError(f"{name}: must not be zero")
    return v / n


def swing_frame(r_hat: FloatArray, spin_axis: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The swing-centre direction e1 and the quarter-turn-ahead direction e2 = ω̂_a × e1.

    Parameters
    ----------
    r_hat : ndarray, shape (3,)
        Unit vector from the actuator centre to the capsule.
    spin_axis : ndarray, shape (3,)
        Unit spin axis ω̂_a.

    Returns
    -------
    e1, e2 : ndarray, shape (3,)
        Orthonormal, both ⟂ ω̂_a; the moment at swing angle ψ is cos ψ e1 + sin ψ e2.
    """
    e1 = r_hat - (r_hat @ spin_axis) * spin_axis
    n = float(np.linalg.norm(e1))
    if n < 1e-9:
        # The capsule lies on the shaft: every moment direction is equivalent; pick any.
        trial = np.array([1.0, 0.0, 0.0]) if abs(spin_axis[0]) < 0.9 else np.array([0, 1.0, 0])
        e1 = trial - (trial @ spin_axis) * spin_axis
        n = float(np.linalg.norm(e1))
    e1 = e1 / n
    return e1, np.cross(spin_axis, e1)


def swing_angles(
    profile: Profile, amplitude_rad: float, center_angle_rad: float, samples: int
) -> FloatArray:
    """Actuator angles that sample one cycle uniformly in time.

    Parameters
    ----------
    profile : {"continuous", "reciprocal", "static"}
        One full spin, one rocking cycle ψ0 + A sin 2πτ, or the held angle ψ0.
    amplitude_rad : float
        Rocking amplitude A, rad (reciprocal only).
    center_angle_rad : float
        ψ0, rad, from the swing centre.
    samples : int
        Samples per cycle (the rectangle rule is spectrally exact for periodic integrands).

    Returns
    -------
    ndarray, shape (n,)
        Angles, rad.
    """
    if samples < 4:
        raise ValueError(f"samples: need at least 4, got {samples}")
    tau = np.arange(samples) / samples
    if profile == "continuous":
        return np.asarray(center_angle_rad + 2.0 * np.pi * tau, dtype=float)
    if profile == "reciprocal":
        return np.asarray(center_angle_rad + amplitude_rad * np.sin(2.0 * np.pi * tau))
    if profile == "static":
        return np.array([float(center_angle_rad)])
    raise ValueError(f"profile: expected 'continuous', 'reciprocal' or 'static', got {profile!r}")


@dataclass(frozen=True)
class RotationForce:
    """What a rotating actuator does to a synchronously rolling capsule over one cycle."""

    force_N: FloatArray
    """(3,) mean force on the capsule, N."""
    torque_Nm: FloatArray
    """(3,) mean torque m_c × B, N·m. It is ⟂ the capsule axis (the lumen reacts it): in the
    synchronous model the moment lies along B⊥, so the torque about the axis is zero."""
    torque_about_axis_Nm: float
    """Mean torque about the capsule axis, N·m (zero in this model; kept for the record)."""
    min_field_perp_T: float
    """Smallest |B⊥| over the cycle, T: the weakest grip on the capsule's roll."""
    max_field_perp_T: float
    """Largest |B⊥| over the cycle, T."""
    min_restoring_torque_Nm: float
    """|m_c|·min|B⊥|, N·m: the largest roll resistance the capsule can meet anywhere in the
    cycle without stepping out (the step-out margin)."""


def mean_force_over_rotation(
    capsule_position: FloatArray,
    capsule_axis: FloatArray,
    actuator_center: FloatArray,
    spin_axis: FloatArray,
    moment_Am2: float,
    capsule_moment_Am2: float,
    profile: Profile = "continuous",
    amplitude_rad: float = math.pi / 2.0,
    center_angle_rad: float = 0.0,
    samples: int = 72,
) -> RotationForce:
    """Mean force (and torque, field margin) on a capsule over one actuator cycle.

    Parameters
    ----------
    capsule_position : ndarray, shape (3,)
        Capsule centre p_c, m.
    capsule_axis : ndarray, shape (3,)
        Capsule axis â (any length; its sign does not matter).
    actuator_center : ndarray, shape (3,)
        Actuator centre p_a, m.
    spin_axis : ndarray, shape (3,)
        Shaft direction ω̂_a (any length).
    moment_Am2, capsule_moment_Am2 : float
        |m_a| and |m_c|, A·m².
    profile : {"continuous", "reciprocal", "static"}
        CRMA spin, RRMA rocking or DMA hold.
    amplitude_rad : float
        RRMA amplitude A, rad.
    center_angle_rad : float
        ψ0, rad, from the swing centre (0: the moment along the line to the capsule).
    samples : int
        Samples per cycle.

    Returns
    -------
    RotationForce
    """
    p_c = finite_vector3(capsule_position, "capsule_position")
    axis = _unit3(capsule_axis, "capsule_axis")
    p_a = finite_vector3(actuator_center, "actuator_center")
    w = _unit3(spin_axis, "spin_axis")
    if not moment_Am2 > 0.0 or not capsule_moment_Am2 > 0.0:
        raise ValueError("moment_Am2 and capsule_moment_Am2 must be positive")
    r = p_c - p_a
    dist = float(np.linalg.norm(r))
    if not dist > 0.0:
        raise ValueError("actuator_center: coincides with the capsule")
    e1, e2 = swing_frame(r / dist, w)
    psi = swing_angles(profile, amplitude_rad, center_angle_rad, samples)
    m_a = moment_Am2 * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
    B = magnetics.dipole_field(r, m_a)
    G = magnetics.dipole_field_gradient(r, m_a)
    b_perp = B - (B @ axis)[:, None] * axis
    b_perp_norm = np.linalg.norm(b_perp, axis=1)
    # Where B is along the axis the roll angle is undefined (a measure-zero event); such a
    # sample contributes no moment rather than an arbitrary one.
    with np.errstate(divide="ignore", invalid="ignore"):
        m_c = np.where(
            b_perp_norm[:, None] > 0.0,
            capsule_moment_Am2 * b_perp / b_perp_norm[:, None],
            0.0,
        )
    force = magnetics.force_on_dipole(G, m_c).mean(axis=0)
    torque = magnetics.torque_on_dipole(B, m_c).mean(axis=0)
    lo, hi = float(b_perp_norm.min()), float(b_perp_norm.max())
    return RotationForce(
        force_N=force,
        torque_Nm=torque,
        torque_about_axis_Nm=float(torque @ axis),
        min_field_perp_T=lo,
        max_field_perp_T=hi,
        min_restoring_torque_Nm=capsule_moment_Am2 * lo,
    )


# --- strategies and commands -------------------------------------------------------------


@dataclass(frozen=True)
class ActuatorCommand:
    """One actuator set-point: where the magnet goes, its shaft, and what the motor does."""

    center_m: FloatArray
    """(3,) actuator (magnet) centre, world frame, m."""
    spin_axis: FloatArray
    """(3,) unit shaft direction ω̂_a; positive motor rotation is right-handed about it."""
    moment_center_dir: FloatArray
    """(3,) unit actuator moment at the swing centre (motor angle ψ0), ⟂ ``spin_axis``: along
    the line to the capsule, with the sign whose field agrees with the capsule's moment."""
    motor_mode: MotorMode
    """"position" (DMA, RRMA) or "speed" (CRMA)."""
    motor_target: float
    """Position mode: motor angle, rad, = ψ0 + swing (ψ0 as passed to the strategy, 0 meaning
    "relative to the swing centre"); speed mode: shaft speed, rad/s."""
    swing_rad: float
    """Angle of the commanded moment from ``moment_center_dir`` about ``spin_axis``, rad (0 in
    speed mode, where the angle is not commanded)."""
    moment_dir: FloatArray
    """(3,) unit actuator moment commanded at this instant (the centre one in speed mode)."""
    strategy: StrategyKind
    field_axis: FloatArray
    """(3,) axis about which the field at the capsule turns (the capsule axis as used)."""
    moment_sign: int
    """+1 or −1: which of the two moments along the line to the capsule is the centre (pass it
    back as ``moment_sign_hint`` so the centre does not flip between steps)."""
    distance_m: float = float("nan")
    lead_angle_rad: float = float("nan")
    """Lean of the actuator from the vertical toward the commanded heading, rad."""
    azimuth_rad: float = float("nan")
    """Direction of the lean about the vertical, rad, from world x."""
    achieved_force_N: FloatArray | None = None
    """(3,) predicted mean force at this placement, N, when computed."""
    residual_N: float | None = None
    """|achieved − desired| force, N, when the placement was solved for a force."""


@dataclass(frozen=True)
class ActuationStrategy:
    """How the motor turns the magnet (ref §4)."""

    kind: StrategyKind = "RRMA"
    crma_frequency_hz: float = 1.0
    """[A] CRMA spin rate (ref §4; the oracle's value)."""
    rrma_amplitude_rad: float = math.radians(90.0)
    """[A] RRMA amplitude A of ψ(t) = ψ0 + A sin 2πft: ±90° (ref §4; the papers' value was
    not found)."""
    rrma_frequency_hz: float = 1.0
    """[A] RRMA frequency f (ref §4: 0.5–2 Hz; bounded above by step-out)."""
    flip_threshold: float = -0.5
    """[A] with a sign hint, the moment centre flips only when the field it makes at the
    capsule disagrees with the estimated capsule moment by more than 120° (cos < −0.5), so
    localization noise near the swing extremes (≈ 90°) cannot flip it back and forth."""

    def __post_init__(self) -> None:
        if self.kind not in ("DMA", "CRMA", "RRMA"):
            raise ValueError(f"kind: expected 'DMA', 'CRMA' or 'RRMA', got {self.kind!r}")
        check_fields(
            self,
            positive=("crma_frequency_hz", "rrma_frequency_hz", "rrma_amplitude_rad"),
            finite=("flip_threshold",),
        )
        if not self.rrma_amplitude_rad <= math.pi:
            raise ValueError("rrma_amplitude_rad: must be in (0, π]")
        if not -1.0 <= self.flip_threshold <= 1.0:
            raise ValueError(
                "ActuationStrategy.flip_threshold: expected a cosine in [-1, 1], "
                f"got {self.flip_threshold!r}"
            )

    @classmethod
    def named(cls, method: str) -> ActuationStrategy:
        """The strategy of the method named in any case ("rrma", "CRMA", ...), every other
        setting at its default."""
        if not isinstance(method, str):
            raise ValueError(f"method: expected 'DMA', 'CRMA' or 'RRMA', got {method!r}")
        return cls(kind=cast(StrategyKind, method.upper()))  # the check refuses the others

    @property
    def profile(self) -> Profile:
        """The cycle :func:`mean_force_over_rotation` averages over for this strategy."""
        return {"DMA": "static", "CRMA": "continuous", "RRMA": "reciprocal"}[self.kind]  # type: ignore[return-value]

    def swing_at(self, t_s: float) -> float:
        """Commanded swing angle from the centre at time t, rad (0 for DMA and CRMA)."""
        if self.kind == "RRMA":
            return self.rrma_amplitude_rad * math.sin(2.0 * math.pi * self.rrma_frequency_hz * t_s)
        return 0.0

    def command(
        self,
        t_s: float,
        capsule_position: FloatArray,
        capsule_axis: FloatArray,
        capsule_moment_dir: FloatArray | None,
        center_m: FloatArray,
        psi0_rad: float = 0.0,
        moment_sign_hint: int | None = None,
    ) -> ActuatorCommand:
        """The actuator command for an actuator centre, at time t.

        Parameters
        ----------
        t_s : float
            Time, s (the RRMA phase).
        capsule_position : ndarray, shape (3,)
            Estimated capsule centre, m.
        capsule_axis : ndarray, shape (3,)
            Axis the field at the capsule must turn about (the capsule axis; for CRMA its
            sign sets the screw direction: positive spin turns the field right-handed about
            it, which drives a right-handed thread along it [A]).
        capsule_moment_dir : ndarray, shape (3,), or None
            Estimated capsule moment direction; None keeps ``moment_sign_hint`` (or +1).
        center_m : ndarray, shape (3,)
            Actuator centre, m.
        psi0_rad : float
            Motor angle at which the moment is along the swing centre, if the caller knows it;
            ``motor_target`` is then absolute. 0 gives the target relative to the centre.
        moment_sign_hint : int, optional
            The previous command's ``moment_sign``, for hysteresis.
        """
        p_c = finite_vector3(capsule_position, "capsule_position")
        axis = _unit3(capsule_axis, "capsule_axis")
        center = finite_vector3(center_m, "center_m")
        r = p_c - center
        dist = float(np.linalg.norm(r))
        if not dist > 0.0:
            raise ValueError("center_m: coincides with the capsule")
        r_hat = r / dist
        spin = actuator_spin_axis(r_hat, axis)
        e1, e2 = swing_frame(r_hat, spin)
        swing = self.swing_at(t_s)
        now = math.cos(swing) * e1 + math.sin(swing) * e2
        sign = 1 if moment_sign_hint is None else (1 if moment_sign_hint >= 0 else -1)
        if capsule_moment_dir is not None:
            m_c = _unit3(capsule_moment_dir, "capsule_moment_dir")
            # Compare the roll angles: the field ⟂ the axis against the moment ⟂ the axis.
            b = 3.0 * (now @ r_hat) * r_hat - now
            b_perp = b - (b @ axis) * axis
            m_perp = m_c - (m_c @ axis) * axis
            denom = float(np.linalg.norm(b_perp) * np.linalg.norm(m_perp))
            if denom > 1e-12:
                agreement = sign * float(b_perp @ m_perp) / denom
                threshold = 0.0 if moment_sign_hint is None else self.flip_threshold
                if agreement < threshold:
                    sign = -sign
        centre_dir = sign * e1
        if self.kind == "CRMA":
            mode: MotorMode = "speed"
            target = 2.0 * math.pi * self.crma_frequency_hz
            swing = 0.0
            moment_now = centre_dir
        else:
            mode = "position"
            target = psi0_rad + swing
            moment_now = sign * now
        horizontal = -r_hat - (-r_hat @ _UP) * _UP
        return ActuatorCommand(
            center_m=center,
            spin_axis=spin,
            moment_center_dir=centre_dir,
            motor_mode=mode,
            motor_target=target,
            swing_rad=swing,
            moment_dir=moment_now,
            strategy=self.kind,
            field_axis=axis,
            moment_sign=sign,
            distance_m=dist,
            lead_angle_rad=math.acos(float(np.clip(-r_hat @ _UP, -1.0, 1.0))),
            azimuth_rad=math.atan2(float(horizontal[1]), float(horizontal[0])),
        )


def reversed_shaft(command: ActuatorCommand) -> ActuatorCommand:
    """The same actuation with the shaft direction reversed.

    A shaft and its reverse are the same line: turning by ψ about −ω̂ is turning by −ψ about
    ω̂, so the moment at every instant is unchanged when the swing (and a speed) changes sign.
    An arm holding the shaft one way round should not be asked to turn it over (the magnet,
    9 cm out on the shaft, would swing 18 cm through space).
    """
    return replace(
        command,
        spin_axis=-command.spin_axis,
        motor_target=-command.motor_target,
        swing_rad=-command.swing_rad,
    )


def limit_shaft_turn(
    command: ActuatorCommand, previous_axis: FloatArray | None, max_angle_rad: float
) -> ActuatorCommand:
    """The command with its shaft turned at most ``max_angle_rad`` from ``previous_axis``.

    Why: the shaft is the arm's tool axis and the magnet sits on it, ~9 cm from the flange.
    Near "straight above" the ideal shaft swings fast with the lean (−x̂ at 0°, nearly
    vertical at 30°, ref §3.2), and an arm that turns its tool slower than it moves it swings
    the magnet through space by the offset times the lag, dragging the capsule (measured: a
    100° turn at the start of an insertion threw the capsule 100 mm in half a second). The
    turned shaft is the great-circle step toward the wanted one; the moment's swing frame is
    rebuilt about it (:func:`swing_frame`), keeping the command's swing angle and sign.

    Parameters
    ----------
    command : ActuatorCommand
    previous_axis : ndarray, shape (3,), or None
        The shaft last commanded; None: no limit.
    max_angle_rad : float
        Largest turn allowed now, rad (rate × step).
    """
    if previous_axis is None:
        return command
    prev = _unit3(previous_axis, "previous_axis")
    if float(prev @ command.spin_axis) < 0.0:
        command = reversed_shaft(command)
    want = command.spin_axis
    angle = math.acos(float(np.clip(prev @ want, -1.0, 1.0)))
    if angle <= max_angle_rad:
        return command
    ortho = want - (want @ prev) * prev
    n = float(np.linalg.norm(ortho))
    axis = math.cos(max_angle_rad) * prev + math.sin(max_angle_rad) * ortho / n
    # The centre direction is ±(the part of r̂ ⟂ the shaft); its part ⟂ the new shaft is
    # the new centre with the same sign, and e2 = ω̂ × e1 carries the sign along.
    centre = command.moment_center_dir
    e1, e2 = swing_frame(centre, axis)
    swing = command.swing_rad
    return replace(
        command,
        spin_axis=axis,
        moment_center_dir=e1,
        moment_dir=math.cos(swing) * e1 + math.sin(swing) * e2,
    )


# --- placement for a wanted force --------------------------------------------------------


@dataclass(frozen=True)
class PlacementLimits:
    """Where the actuator may stand relative to the capsule (all [A], ref §3.2, §6)."""

    min_distance_m: float = 0.12
    """[A] closest centre-to-centre distance (ref §3.2: 12–20 cm; the sensors saturate within
    11–14 cm of the actuator, ref §1.3)."""
    max_distance_m: float = 0.25
    """[A] farthest distance: beyond it the force (∝ 1/r⁴) is a few mN (ref §1.3)."""
    max_lean_rad: float = math.radians(60.0)
    """[A] largest lean from the vertical: the actuator stays above the capsule."""
    min_height_m: float = 0.12
    """[A] lowest actuator centre above the sensor plane (keeps the sensors out of saturation,
    ref §1.3 / §6 "keep every active sensor ≥ 11–14 cm from the actuator")."""

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("min_distance_m", "max_distance_m", "max_lean_rad"),
            finite=("min_height_m",),
        )
        if not 0.0 < self.min_distance_m < self.max_distance_m:
            raise ValueError("PlacementLimits: need 0 < min_distance_m < max_distance_m")
        if not 0.0 < self.max_lean_rad < math.pi / 2.0:
            raise ValueError("PlacementLimits: max_lean_rad must be in (0, π/2)")


@dataclass(frozen=True)
class PlacementSolution:
    """A solved actuator placement."""

    command: ActuatorCommand
    """The command at the placement (for the strategy, at the time asked)."""
    distance_m: float
    lead_angle_rad: float
    """Lean from the vertical, rad (≥ 0)."""
    azimuth_rad: float
    """Direction of the lean about the vertical, from world x, rad."""
    achieved_force_N: FloatArray
    residual_N: float
    """|achieved − desired|, N."""
    converged: bool
    """Whether the residual is below ``tolerance_N``."""
    unknowns: FloatArray = field(repr=False)
    """(3,) solver state (d, β cos φ, β sin φ): pass as ``initial`` to warm-start."""


def _placement_center(p_c: FloatArray, x: FloatArray) -> FloatArray:
    d, lx, ly = float(x[0]), float(x[1]), float(x[2])
    beta = math.hypot(lx, ly)
    horiz = np.array([lx / beta, ly / beta, 0.0]) if beta > 1e-12 else np.zeros(3)
    return p_c + d * (math.sin(beta) * horiz + math.cos(beta) * _UP)


def place_actuator_for_force(
    capsule_position: FloatArray,
    capsule_axis: FloatArray,
    desired_force_N: FloatArray,
    strategy: ActuationStrategy,
    moment_Am2: float,
    capsule_moment_Am2: float,
    limits: PlacementLimits | None = None,
    initial: FloatArray | PlacementSolution | None = None,
    t_s: float = 0.0,
    capsule_moment_dir: FloatArray | None = None,
    moment_sign_hint: int | None = None,
    samples: int = 36,
    tolerance_N: float = 1e-4,
    vertical_free: bool = False,
    preferred_distance_m: float = 0.15,
    distance_weight: float = 0.1,
    max_evaluations: int = 200,
) -> PlacementSolution:
    """Actuator placement whose mean force over the strategy's cycle best matches a force.

    The unknowns are the distance d and the lean vector β(cos φ, sin φ) (lean β from the
    vertical toward azimuth φ; a vector, so straight above is not a singular point):
    p_a = p_c + d[sin β (cos φ, sin φ, 0) + cos β ẑ]. The spin axis at each trial placement
    is the one that rolls the capsule about its axis (:func:`actuator_spin_axis`). A bounded
    trust-region least-squares solve (scipy, finite-difference Jacobian) minimises the force
    error; the lean and height limits enter as stiff penalty residuals.

    Parameters
    ----------
    capsule_position, capsule_axis : ndarray, shape (3,)
        Capsule centre (m) and axis.
    desired_force_N : ndarray, shape (3,)
        Wanted mean force, N.
    strategy : ActuationStrategy
        Sets the cycle averaged over and the command returned.
    moment_Am2, capsule_moment_Am2 : float
        |m_a| and |m_c|, A·m².
    limits : PlacementLimits, optional
    initial : ndarray (3,) or PlacementSolution, optional
        Warm start (the previous solution); otherwise a guess from the force's direction and
        magnitude.
    t_s, capsule_moment_dir, moment_sign_hint
        Passed to :meth:`ActuationStrategy.command` for the returned command.
    samples : int
        Samples per cycle in the force average.
    tolerance_N : float
        Residual under which the force counts as reached.
    vertical_free : bool
        Match only the horizontal part of the force (world x, y), for a capsule that rests on
        the lumen wall: the wall carries whatever vertical pull the placement makes (the
        pull's lift only unloads the contact). Two equations then leave one unknown free, so a
        weak prior ``distance_weight·(d − preferred_distance_m)/preferred_distance_m`` (in
        units of the relative force error) picks the placement nearest the preferred distance:
        the lean makes small forces, and the distance changes only once the lean is at its
        limit. ``residual_N`` is then the horizontal mismatch.
    preferred_distance_m, distance_weight : float
        The prior of ``vertical_free`` (unused otherwise).
    max_evaluations : int
        Cap on the solve's evaluations (scipy's ``max_nfev``), shared by the warm-started
        solve and, when that one ends short of ``tolerance_N``, the retry from the cold
        guess (a control loop caps its time with it).

    Returns
    -------
    PlacementSolution
    """
    lim = limits or PlacementLimits()
    p_c = finite_vector3(capsule_position, "capsule_position")
    axis = _unit3(capsule_axis, "capsule_axis")
    f_des = finite_vector3(desired_force_N, "desired_force_N")
    if vertical_free:
        if not (math.isfinite(preferred_distance_m) and preferred_distance_m > 0.0):
            raise ValueError(f"preferred_distance_m: expected > 0, got {preferred_distance_m!r}")
        if not (math.isfinite(distance_weight) and distance_weight > 0.0):
            raise ValueError(f"distance_weight: expected > 0, got {distance_weight!r}")
        # Only the horizontal part is matched; its size scales the error (at least 1 mN, so
        # a near-zero wish — hold still — does not blow the relative error up).
        f_norm = max(float(np.linalg.norm(f_des[:2])), 1e-3)
    else:
        f_norm = float(np.linalg.norm(f_des))
    if not f_norm > 0.0:
        raise ValueError("desired_force_N: must not be zero")
    if p_c[2] + lim.max_distance_m < lim.min_height_m:
        raise ValueError("capsule_position: too low for any placement to clear min_height_m")

    def force_at(x: FloatArray) -> FloatArray:
        center = _placement_center(p_c, x)
        r_hat = (p_c - center) / float(x[0])
        spin = actuator_spin_axis(r_hat, axis)
        return mean_force_over_rotation(
            p_c,
            axis,
            center,
            spin,
            moment_Am2,
            capsule_moment_Am2,
            strategy.profile,
            strategy.rrma_amplitude_rad,
            0.0,
            samples,
        ).force_N

    scale = f_norm
    penalty = 1e3  # per metre / radian of violation, relative to a unit force error

    def residuals(x: FloatArray) -> FloatArray:
        err = (force_at(x) - f_des) / scale
        beta = math.hypot(float(x[1]), float(x[2]))
        centre_z = p_c[2] + float(x[0]) * math.cos(beta)
        lean_excess = max(0.0, beta - lim.max_lean_rad)
        low = max(0.0, lim.min_height_m - centre_z)
        limits_violation = [penalty * lean_excess, penalty * low]
        if vertical_free:
            prior = distance_weight * (float(x[0]) - preferred_distance_m) / preferred_distance_m
            return np.concatenate([err[:2], [prior], limits_violation])
        return np.concatenate([err, limits_violation])

    def cold_guess() -> FloatArray:
        if vertical_free:
            # At the preferred distance the horizontal pull grows about linearly with the
            # lean, 0.6 mN per degree at 15 cm (ref §3.2 table: 18 mN at 30°).
            horiz = f_des[:2]
            h_norm = float(np.linalg.norm(horiz))
            beta0 = min(math.radians(h_norm / 0.6e-3), 0.9 * lim.max_lean_rad)
            phi0 = math.atan2(float(horiz[1]), float(horiz[0])) if h_norm > 0.0 else 0.0
            return np.array([preferred_distance_m, beta0 * math.cos(phi0), beta0 * math.sin(phi0)])
        # The mean force points roughly at the actuator, leaning about 1.4x less than it
        # (ref §3.2 table); its size falls as 1/d⁴ from a probe at 15 cm.
        horiz = f_des - (f_des @ _UP) * _UP
        tilt = math.atan2(float(np.linalg.norm(horiz)), max(float(f_des @ _UP), 1e-9))
        beta0 = min(1.4 * tilt, 0.9 * lim.max_lean_rad)
        phi0 = math.atan2(float(horiz[1]), float(horiz[0]))
        probe = np.array([0.15, beta0 * math.cos(phi0), beta0 * math.sin(phi0)])
        f_probe = float(np.linalg.norm(force_at(probe)))
        d0 = 0.15 * (f_probe / f_norm) ** 0.25 if f_probe > 0.0 else 0.15
        return np.array([d0, probe[1], probe[2]])

    bound = lim.max_lean_rad * 1.2

    def solve_from(x0: FloatArray, budget: int) -> tuple[FloatArray, float, int]:
        x0 = x0.copy()
        x0[0] = float(np.clip(x0[0], lim.min_distance_m, lim.max_distance_m))
        x0[1:] = np.clip(x0[1:], -bound, bound)
        sol = least_squares(
            residuals,
            x0,
            bounds=([lim.min_distance_m, -bound, -bound], [lim.max_distance_m, bound, bound]),
            method="trf",
            x_scale=[0.01, 0.1, 0.1],
            diff_step=1e-6,
            xtol=1e-10,
            ftol=1e-10,
            gtol=1e-10,
            max_nfev=budget,
        )
        x = np.asarray(sol.x, dtype=float)
        mismatch = force_at(x) - f_des
        residual = float(np.linalg.norm(mismatch[:2] if vertical_free else mismatch))
        return x, residual, int(sol.nfev)

    if isinstance(initial, PlacementSolution):
        x, residual, used = solve_from(np.array(initial.unknowns, dtype=float), max_evaluations)
    elif initial is not None:
        x, residual, used = solve_from(finite_vector3(initial, "initial"), max_evaluations)
    else:
        x, residual, used = solve_from(cold_guess(), max_evaluations)
    if initial is not None and not residual <= tolerance_N and used < max_evaluations:
        # A warm start far from the answer (the wish swung across the vertical, say) can
        # strand the trust region on a slope it has shrunk on; the cold guess from the
        # force's direction does not depend on where the last solve ended. It gets what is
        # left of the budget, so the cap still holds for the call.
        x_cold, residual_cold, _ = solve_from(cold_guess(), max_evaluations - used)
        if residual_cold < residual:
            x, residual = x_cold, residual_cold
    achieved = force_at(x)
    center = _placement_center(p_c, x)
    cmd = strategy.command(t_s, p_c, axis, capsule_moment_dir, center, 0.0, moment_sign_hint)
    beta = math.hypot(float(x[1]), float(x[2]))
    phi = math.atan2(float(x[2]), float(x[1])) if beta > 1e-12 else 0.0
    cmd = _with_force(cmd, achieved, residual, beta, phi)
    return PlacementSolution(
        command=cmd,
        distance_m=float(x[0]),
        lead_angle_rad=beta,
        azimuth_rad=phi,
        achieved_force_N=achieved,
        residual_N=residual,
        converged=residual <= tolerance_N,
        unknowns=x,
    )


def _with_force(
    cmd: ActuatorCommand, force: FloatArray, residual: float, beta: float, phi: float
) -> ActuatorCommand:
    return replace(
        cmd, achieved_force_N=force, residual_N=residual, lead_angle_rad=beta, azimuth_rad=phi
    )
