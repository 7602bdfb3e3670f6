"""Every physical parameter of the simulated world, in one documented place.

Each field says where its value comes from:

- ``[S]`` stated by a source (named);
- ``[D]`` derived from sourced values (the derivation is given);
- ``[A]`` an assumption: a plausible value that no source gave us. Assumptions are the first
  thing to replace with measurements from the real station.

Nothing here is tuned to make the paper's tables come out. The values were chosen once, from
the sources and the physics, before any closed-loop run. ``../shared/reference/algorithms.md``
holds the sources and derivations referred to as "ref §n".

Scenario files override fields by name (``"physics": {...}`` -> :class:`PhysicsParams`,
``"sensors": {...}`` -> :class:`SensorParams`); :func:`apply_overrides` rejects unknown names.
Lengths in human-made files are in mm, as their names say; the simulator converts to SI.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

from algorithms.constants import MU0

Material = Literal["pvc", "colon"]


@dataclass(frozen=True)
class PhysicsParams:
    """The capsule, the actuator magnet and the lumen it moves in.

    The capsule's axis is held along the lumen; it translates along the lumen (arc length
    ``s``), sits against the wall in the direction of the net transverse load, and rolls about
    its axis. Friction is Coulomb friction opposing the slip velocity at the wall contact.
    """

    # --- capsule (paper §III-A unless noted) -------------------------------------------------
    capsule_radius_mm: float = 8.0
    """[S] paper: capsule diameter 16 mm."""
    capsule_length_mm: float = 35.0
    """[S] paper: capsule length 35 mm."""
    capsule_mass_g: float = 10.0
    """[D] ring 9.76e-7 m³ × 7.5 g/cm³ (sintered NdFeB 7.4–7.6 [S vendor tables]) = 7.3 g,
    plus a PLA shell and camera dummy of about 2.7 g [A]."""
    ring_outer_diameter_mm: float = 12.8
    """[S] paper: magnetic ring OD."""
    ring_inner_diameter_mm: float = 9.0
    """[S] paper: magnetic ring ID."""
    ring_length_mm: float = 15.0
    """[S] paper: magnetic ring length."""
    ring_remanence_T: float = 1.235
    """[S] N38 family Br 1.22–1.25 T (ref §1.2); the SH suffix raises coercivity, not Br.
    Gives m = Br·V/µ0 ≈ 0.96 A·m² [D]."""
    ring_dipole_beyond_mm: float = 150.0
    """[D] the simulated sensors see the ring's exact field (quadrature, simulators/ring.py)
    within this distance and its point-dipole field beyond, where the two differ by < 1e-3
    (< 0.06 µT, under half an LSB)."""
    shell_mass_g: float = 2.7
    """[A] the share of :attr:`capsule_mass_g` that is not the ring (for the roll inertia)."""
    thread_pitch_mm: float = 12.0
    """[A] helical thread of the CRMA capsule (the paper's CRMA capsule is threaded; its
    pitch is not given)."""
    thread_traction_coefficient: float = 0.10
    """[A] the most axial traction the thread's flanks can take from the wall, per newton of
    wall load (twice wet-tissue friction: the flanks interlock rather than slide). The thread
    pushes with ``coefficient × N × tanh(σ / slip speed)``, σ = pitch/2π · ω_rel − v the
    screw slip against the wall, ω_rel the roll relative to the tissue."""
    thread_slip_speed_mm_s: float = 2.0
    """[A] screw slip at which the thread's traction reaches 76 % (tanh 1) of its maximum."""

    # --- actuator (paper §III-A) -----------------------------------------------------------
    actuator_diameter_mm: float = 50.0
    """[S] paper: spherical N42 magnet, diameter 50 mm."""
    actuator_remanence_T: float = 1.30
    """[S] N42 Br 1.28–1.32 T (ref §1.2). Gives m ≈ 67.7 A·m² [D]."""
    magnet_offset_mm: float = 90.0
    """[A] distance from the UR flange to the magnet centre along the tool z axis (motor,
    coupling and half the sphere)."""

    # --- contact and environment -----------------------------------------------------------
    friction_coefficient: float = 0.30
    """[A] capsule on dry PVC, 0.2–0.4 (ref §5: no source found). The colon preset uses the
    tissue value."""
    buoyancy_fraction: float = 0.0
    """[A] fraction of the capsule volume immersed in water (0 for a dry phantom)."""
    roll_damping_Nms: float = 1.0e-7
    """[D] viscous roll resistance 2π·η·R³·L/gap of the medium in the 1 mm gap around the
    capsule: air (η = 1.8e-5 Pa·s) gives 2e-9; we keep 1e-7 for bearing-like losses [A]."""
    axial_damping_Ns_per_m: float = 0.0
    """[A] viscous drag along the lumen (tissue and fluid); zero in the dry tube."""
    bend_stiffness_N_per_m: float = 150.0
    """[A] wall load per metre of interference when the rigid 35 mm capsule is forced through
    a bend tighter than its clearance allows (chord sagitta L²κ/8 − clearance)."""
    bend_transition_mm: float = 0.5
    """[A] the interference (mm) over which the bend load fades in; it keeps the load smooth
    where the sagitta first exceeds the clearance."""

    # --- tissue (colon preset only; zero in PVC) -------------------------------------------
    tissue_hoop_stiffness_N_per_m: float = 0.0
    """[A] normal load per metre of interference when the capsule opens a collapsed lumen
    (lumen radius < capsule radius). Order of magnitude from the 0.1–0.4 N that an expanding
    body meets in bowel (He et al., Tribol. Lett. 2015, ref §5)."""
    fold_spacing_mm: float = 0.0
    """[A] mean spacing of haustral folds (0: none). Human haustra are 2–3 cm apart."""
    fold_load_N: float = 0.0
    """[A] mean extra normal load a fold puts on the capsule at its crest."""
    fold_load_spread: float = 0.5
    """[A] relative standard deviation of fold loads, drawn per seed (log-normal)."""
    fold_width_mm: float = 6.0
    """[A] half-width (Gaussian σ) of a fold along the lumen."""
    twist_transfer: float = 0.0
    """[A] fraction of the capsule's roll that the gripped tissue follows (0: rigid tube).
    The rest slips at the contact; only that part cuts the axial friction."""
    twist_relax_s: float = 30.0
    """[A] time constant with which twisted tissue relaxes back."""
    twist_limit_rad: float = 2.0 * math.pi
    """[A] the twist beyond which the tissue slips round instead of winding further."""
    twist_load_N_per_rad: float = 0.0
    """[A] extra normal load per radian of wound-in tissue twist (malrotation tightens the
    lumen around the capsule)."""
    specimen_spread: float = 0.0
    """[A] relative spread (log-normal σ) of the tissue's friction, hoop stiffness, twist
    transfer and twist load, drawn once per seed: no two ex-vivo specimens, nor two
    placements of one, are alike. 0: every seed sees the nominal tissue."""

    # --- peristalsis (optional disturbance) -----------------------------------------------
    peristalsis: bool = False
    """Whether peristaltic pulses push on the capsule."""
    peristalsis_rate_per_min: float = 6.0
    """[S] phase III of the migrating motor complex: up to 11–12 contractions/min in the
    small intestine, 3/min in the stomach (ref §5); we take the middle [A]."""
    peristalsis_force_mN: tuple[float, float] = (5.0, 30.0)
    """[A] range of pulse amplitudes (ref §5)."""
    peristalsis_duration_s: float = 3.0
    """[A] length of one contraction pulse."""

    # --- integration ----------------------------------------------------------------------
    physics_dt_s: float = 0.004
    """Physics step. The roll is integrated implicitly in the magnetic stiffness and the
    friction by a velocity-level (Moreau) step, so the step is stable; oracle insertions
    agree within 1.2 % in speed between 1, 2 and 4 ms, except CRMA in the colon, whose stiff
    thread traction makes 1 ms 8 % faster (BENCHMARKS.md); 4 ms still takes a dozen steps
    per swing of a 1 Hz rocking field. The arm's servo ticks (2 or 8 ms) run
    inside each step on their own schedule."""

    # --- derived quantities ----------------------------------------------------------------
    @property
    def capsule_moment_Am2(self) -> float:
        """[D] |m_c| = Br·V/µ0 of the ring (≈ 0.96 A·m²)."""
        return self.ring_remanence_T * self.ring_volume_m3 / MU0

    @property
    def ring_volume_m3(self) -> float:
        ro = self.ring_outer_diameter_mm * 5e-4
        ri = self.ring_inner_diameter_mm * 5e-4
        return math.pi * (ro * ro - ri * ri) * self.ring_length_mm * 1e-3

    @property
    def actuator_moment_Am2(self) -> float:
        """[D] |m_a| = Br·V/µ0 of the sphere (≈ 67.7 A·m²)."""
        r = self.actuator_diameter_mm * 5e-4
        return self.actuator_remanence_T * (4.0 / 3.0) * math.pi * r**3 / MU0

    @property
    def capsule_volume_m3(self) -> float:
        """[D] a cylinder of the capsule's radius and length."""
        r = self.capsule_radius_mm * 1e-3
        return math.pi * r * r * self.capsule_length_mm * 1e-3

    @property
    def roll_inertia_kgm2(self) -> float:
        """[D] thick ring m(ri²+ro²)/2 plus a thin shell m·R²."""
        ring_mass = self.capsule_mass_g * 1e-3 - self.shell_mass_g * 1e-3
        ro = self.ring_outer_diameter_mm * 5e-4
        ri = self.ring_inner_diameter_mm * 5e-4
        r = self.capsule_radius_mm * 1e-3
        return ring_mass * (ri * ri + ro * ro) / 2.0 + self.shell_mass_g * 1e-3 * r * r


@dataclass(frozen=True)
class SensorParams:
    """The 8 × 10 AK8963 array and its error model (the issue's defaults)."""

    rows: int = 8
    """[S] paper: 8 × 10 grid (8 along y)."""
    columns: int = 10
    """[S] paper: 10 along x."""
    pitch_mm: float = 60.0
    """[S] paper: 6 cm spacing."""
    rate_hz: float = 100.0
    """[S] AK8963 continuous mode 2 (ref §2.1)."""
    lsb_uT: float = 0.15
    """[S] AK8963 16-bit output: 0.15 µT/LSB."""
    full_scale_uT: float = 4912.0
    """[S] AK8963 range ±4912 µT; beyond it the HOFL flag is set."""
    max_counts: int = 32760
    """[S] AK8963 16-bit output range: each axis reads −32760…32760 counts (RM-MPU-9250A-00
    p. 50, ref peers_protocols §2c). At 0.15 µT/LSB that is ±4914 µT, just past the 4912 µT
    overflow sum, so a clipped axis always comes with the overflow flag."""
    noise_uT: float = 0.5
    """[A] white noise per axis (ref §2.1: 0.3–0.6 µT, 2–4 LSB)."""
    gain_error_pct: float = 0.5
    """[A] per-axis scale error after calibration, σ."""
    offset_uT: float = 0.5
    """[A] per-axis offset residual after background capture, σ."""
    misalignment_deg: float = 0.5
    """[A] per-sensor axis misalignment, σ of a random rotation angle."""
    position_error_mm: float = 0.3
    """[A] per-sensor placement error, σ per axis."""
    background_uT: tuple[float, float, float] = (18.0, 2.0, -44.0)
    """[A] geomagnetic field in the array frame (about 48 µT, inclined 66°, mid-latitude)."""
    background_spread_uT: float = 3.0
    """[A] per-sensor deviation of the static background (steel in the bed, the building)."""
    sweep_s: float = 0.008
    """[A] time to read all sensors once: 10 buses × 8 sensors at ~1 ms per read, as a
    USB-I2C adapter like the paper's (Ginkgo) takes per transfer; a native 400 kHz i2c-dev bus
    would take 4 ms (simulators/i2c_device.py's timing model). Sensors are therefore sampled
    at different moments within each 10 ms frame; we keep the slower, more skewed figure."""
    sample_jitter_s: float = 1.0e-4
    """[A] random jitter of each sensor's sample instant: σ of a half-normal delay (a read
    never starts early), capped at half the slot spacing so reads on a bus keep their order."""
    dead: tuple[int, ...] = ()
    """Sensors that return nothing (flagged dead)."""
    stuck: tuple[int, ...] = ()
    """Sensors that repeat their first reading forever (not flagged: the driver cannot tell)."""
    actuator_moment_error_pct: float = 0.5
    """[A] error of the actuator moment magnitude that the system believes, σ."""
    arm_position_error_mm: float = 0.2
    """[A] error of the actuator position that the arm reports, σ per axis (calibration
    residual of the base and tool registration)."""
    arm_rotation_error_deg: float = 0.1
    """[A] error of the actuator orientation that the arm reports, σ of a rotation angle."""


@dataclass(frozen=True)
class ArmParams:
    """The simulated UR5 that carries the actuator."""

    reach_m: float = 0.85
    """[S] UR5 reach 850 mm (Universal Robots UR5 data sheet)."""
    base_position_m: tuple[float, float, float] = (0.0, 0.48, 0.12)
    """[A] the arm stands beside the bed, level with the patient."""
    base_yaw_deg: float = -90.0
    """[A] rotation of the robot base frame about the world z axis: the arm faces the bed, so
    its base x axis points along world −y. The daemon learns it by calibration."""
    min_reach_m: float = 0.15
    """[A] keep-out around the base column, where UR5 wrist singularities lie."""
    max_speed_m_s: float = 0.25
    """[A] tool speed cap for work next to a patient (the UR5 itself allows 1 m/s [S])."""
    max_accel_m_s2: float = 1.0
    """[A] tool acceleration cap."""
    max_angular_speed_rad_s: float = 1.0
    """[A] tool angular speed cap."""
    max_angular_accel_rad_s2: float = 4.0
    """[A] tool angular acceleration cap."""
    servo_rate_hz: float = 500.0
    """[S] e-Series controllers run at 500 Hz, CB3 at 125 Hz (ur_rtde docs)."""
    servo_lookahead_s: float = 0.1
    """[S] ur_rtde servoL lookahead range 0.03–0.2 s; the middle."""
    servo_gain: float = 300.0
    """[S] ur_rtde servoL gain range 100–2000; its default is 300."""


@dataclass(frozen=True)
class MotorParams:
    """The simulated GYEMS/MyActuator RMD-L-90 that turns the actuator magnet."""

    max_speed_dps: float = 720.0
    """[A] RMD-L-90 is a direct-drive pancake motor; 2 rev/s covers RRMA and CRMA here."""
    max_accel_dps2: float = 7200.0
    """[A] acceleration limit with the 0.5 kg magnet on the shaft."""
    position_gain_per_s: float = 40.0
    """[A] bandwidth of the motor's own position loop."""
    encoder_lsb_deg: float = 0.01
    """[S] multi-turn angle unit of 0.01°/LSB (RMD protocol, command 0x92)."""
    coast_time_constant_s: float = 0.5
    """[A] time constant of the speed decay with the torque off (0x80): bearing and seal drag
    on the magnet's 1.3e-4 kg·m² (2/5 · 0.5 kg · (25 mm)²) plus the rotor."""
    stream_window_s: float = 0.05
    """[A] position set-points less than this apart count as one stream, whose slope the
    drive feeds forward (a servo drive's velocity feed-forward); 5 missed 100 Hz commands."""


@dataclass(frozen=True)
class WorldParams:
    """Everything above, as one value a scenario produces."""

    physics: PhysicsParams = field(default_factory=PhysicsParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    arm: ArmParams = field(default_factory=ArmParams)
    motor: MotorParams = field(default_factory=MotorParams)


MATERIAL_PRESETS: dict[str, dict[str, Any]] = {
    # A dry, rigid PVC phantom: Coulomb friction only.
    "pvc": {},
    # An ex-vivo pig colon: wet tissue friction, a collapsed lumen to open, folds, tissue that
    # the capsule's roll winds up. All values [A] unless marked in PhysicsParams.
    "colon": {
        "friction_coefficient": 0.05,  # [S] 0.0004–0.054 on bowel (Lyle et al. 2013); upper end
        "buoyancy_fraction": 0.3,  # [A] partly filled with water and mucus
        "roll_damping_Nms": 1.0e-5,  # [D] mucus η ≈ 0.1 Pa·s in a 1 mm gap
        "axial_damping_Ns_per_m": 0.5,  # [A] tissue drag, 1.5 mN at 3 mm/s
        "tissue_hoop_stiffness_N_per_m": 60.0,  # [A] 0.24 N at 4 mm interference
        "fold_spacing_mm": 25.0,  # [A] haustra 2–3 cm apart
        "fold_load_N": 0.25,  # [A]
        "twist_transfer": 0.35,  # [A]
        "twist_load_N_per_rad": 0.05,  # [A]
        "specimen_spread": 0.3,  # [A]
    },
}

_P = TypeVar("_P", PhysicsParams, SensorParams)


def apply_overrides(params: _P, overrides: Mapping[str, Any], where: str) -> _P:
    """Return ``params`` with the named fields replaced.

    Parameters
    ----------
    params : PhysicsParams or SensorParams
        The defaults to start from.
    overrides : mapping of str to value
        Field names and their new values; lists become tuples where the field is a tuple.
    where : str
        How the caller names this group in error messages (``"physics"``, ``"sensors"``).

    Raises
    ------
    ValueError
        Naming the first unknown field or the first value of the wrong kind.
    """
    known = {f.name: f for f in dataclasses.fields(params)}
    changes: dict[str, Any] = {}
    for name, value in overrides.items():
        if name not in known:
            raise ValueError(
                f"{where}.{name}: unknown parameter (known: {', '.join(sorted(known))})"
            )
        current = getattr(params, name)
        changes[name] = _coerce(current, value, f"{where}.{name}")
    return dataclasses.replace(params, **changes)


def is_finite_number(value: Any) -> bool:
    """Whether ``value`` is an int or float (not a bool) that a float holds finitely (JSON
    allows integer literals too long for a float)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _coerce(current: Any, value: Any, where: str) -> Any:
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(current, int | float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        if not is_finite_number(value):
            raise ValueError(f"{where}: expected a finite number, got {value!r}")
        return type(current)(value) if isinstance(current, float) else _as_int(value, where)
    if isinstance(current, tuple):
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        items = tuple(value)
        for item in items:
            if not is_finite_number(item):
                raise ValueError(f"{where}: expected a list of finite numbers, got {value!r}")
        return items
    raise ValueError(f"{where}: cannot be overridden")


# Where each parameter may lie. A field not named here (other than the sign-free tuples
# below) must be >= 0: every other quantity is a size, a rate, a load or a spread.
_PHYSICS_POSITIVE = (
    "capsule_radius_mm",
    "capsule_length_mm",
    "capsule_mass_g",
    "ring_outer_diameter_mm",
    "ring_length_mm",
    "ring_remanence_T",
    "ring_dipole_beyond_mm",
    "thread_pitch_mm",
    "thread_slip_speed_mm_s",
    "actuator_diameter_mm",
    "actuator_remanence_T",
    "bend_transition_mm",
    "fold_width_mm",
    "twist_relax_s",
    "twist_limit_rad",
    "peristalsis_rate_per_min",
    "peristalsis_duration_s",
    "physics_dt_s",
)
_SENSOR_POSITIVE = ("rows", "columns", "pitch_mm", "rate_hz", "lsb_uT", "full_scale_uT", "sweep_s")
_SIGNED = ("background_uT", "dead", "stuck")
"""Tuples checked on their own (a field vector; sensor indices, checked against the array)."""


def _check_signs(params: Any, positive: tuple[str, ...], where: str) -> None:
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if f.name in _SIGNED or isinstance(value, bool):
            continue
        for item in value if isinstance(value, tuple) else (value,):
            if f.name in positive and not item > 0:
                raise ValueError(f"{where}.{f.name}: expected a positive number, got {value!r}")
            if not item >= 0:
                raise ValueError(f"{where}.{f.name}: expected a number >= 0, got {value!r}")


def check_physics(params: PhysicsParams) -> None:
    """Raise ``ValueError`` naming the first field of ``params`` outside its domain."""
    _check_signs(params, _PHYSICS_POSITIVE, "physics")
    p = params
    if not p.ring_inner_diameter_mm < p.ring_outer_diameter_mm <= 2.0 * p.capsule_radius_mm:
        raise ValueError(
            "physics.ring_inner_diameter_mm, ring_outer_diameter_mm: expected inner < outer <= "
            f"the capsule's diameter, got {p.ring_inner_diameter_mm} and "
            f"{p.ring_outer_diameter_mm} (capsule {2.0 * p.capsule_radius_mm})"
        )
    if p.ring_length_mm > p.capsule_length_mm:
        raise ValueError(
            f"physics.ring_length_mm: expected at most the capsule's length "
            f"{p.capsule_length_mm}, got {p.ring_length_mm}"
        )
    if not p.shell_mass_g < p.capsule_mass_g:
        raise ValueError(
            f"physics.shell_mass_g: expected less than capsule_mass_g {p.capsule_mass_g}, "
            f"got {p.shell_mass_g}"
        )
    if p.buoyancy_fraction > 1.0:
        raise ValueError(
            f"physics.buoyancy_fraction: expected a fraction in [0, 1], got {p.buoyancy_fraction}"
        )
    if p.twist_transfer >= 1.0:
        # All of the roll going into the tissue would leave no slip to cut the friction.
        raise ValueError(
            f"physics.twist_transfer: expected a fraction in [0, 1), got {p.twist_transfer}"
        )
    if p.peristalsis_duration_s >= 60.0 / p.peristalsis_rate_per_min:
        # Pulses that do not overlap cannot come more often than one per pulse length.
        raise ValueError(
            "physics.peristalsis_duration_s: expected less than the mean interval "
            f"60/peristalsis_rate_per_min = {60.0 / p.peristalsis_rate_per_min:g} s, "
            f"got {p.peristalsis_duration_s}"
        )
    forces = p.peristalsis_force_mN
    if len(forces) != 2 or forces[0] > forces[1]:
        raise ValueError(
            "physics.peristalsis_force_mN: expected [lowest, highest] amplitudes, got "
            f"{list(p.peristalsis_force_mN)}"
        )


def check_sensors(params: SensorParams) -> None:
    """Raise ``ValueError`` naming the first field of ``params`` outside its domain."""
    _check_signs(params, _SENSOR_POSITIVE, "sensors")
    if not 0 < params.max_counts <= 32767:
        raise ValueError(f"sensors.max_counts: expected 1..32767, got {params.max_counts!r}")
    if len(params.background_uT) != 3:
        raise ValueError(
            f"sensors.background_uT: expected 3 components, got {params.background_uT!r}"
        )
    if params.sweep_s > 1.0 / params.rate_hz:
        # The array sweeps its sensors once a frame: a sweep cannot outlast the frame.
        raise ValueError(
            f"sensors.sweep_s: expected at most the frame period 1/rate_hz = "
            f"{1.0 / params.rate_hz:g} s, got {params.sweep_s}"
        )


def _as_int(value: float, where: str) -> int:
    if float(value) != int(value):
        raise ValueError(f"{where}: expected an integer, got {value!r}")
    return int(value)


def physics_for_material(
    material: str, overrides: Mapping[str, Any] | None = None
) -> PhysicsParams:
    """The physics preset of ``material`` with ``overrides`` applied on top."""
    if material not in MATERIAL_PRESETS:
        raise ValueError(f"material: expected one of {sorted(MATERIAL_PRESETS)}, got {material!r}")
    params = apply_overrides(PhysicsParams(), MATERIAL_PRESETS[material], "material preset")
    return apply_overrides(params, overrides or {}, "physics")
