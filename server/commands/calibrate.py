"""``capnav calibrate``: the station's calibration procedures, run in the simulated world.

Each procedure drives the world the way the daemon will drive the real station, and hands the
algorithms (:mod:`algorithms.calibration`) only what the station would have: the frames, the
flange pose the arm reports and the motor's encoder angle. The world's ground truth
(``world.kinematics``, the sensors' true readings, the capsule's true pose) is used for one
thing only: to print how far each result is from the truth.

- ``background``: frames with both magnets absent -> background, noise, bad sensors.
- ``registration``: a background capture, then the arm visits the proposed poses with the
  capsule absent -> base → array transform, magnet offset, tilt, motor zero, actuator |m|.
- ``moments``: a background capture, the capsule at rest at its start with the actuator away
  -> the capsule's |m|; then the registration -> the actuator's |m|.

The starting point of the registration is the nominal geometry (``ArmParams``,
``PhysicsParams``) moved by a tape-measure error (``--start-error-mm``/``--start-error-deg``,
drawn from the seed): the simulated station's nominal geometry is only 0.2 mm from its truth,
and a real installer's is not.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from algorithms.calibration import (
    ActuatorRegistration,
    BackgroundResult,
    DipoleFitResult,
    RegistrationResult,
    capture_background,
    fit_capsule_moment,
    propose_calibration_poses,
    register_actuator,
    registration_residual,
    rotation_angle_between,
    rotation_from_rotvec,
)
from simulators.environments import builtin_scenarios, load_scenario
from simulators.world import Actuation, World

PROCEDURES = ("background", "registration", "moments")
DEFAULT_FRAMES = {"background": 100, "registration": 10, "moments": 50}
"""Frames per measurement: 1 s of background (σ/10 on the mean), 0.1 s per pose (27 poses:
σ/√10 per sensor-pose), 0.5 s of the resting capsule."""
BACKGROUND_FRAMES = 100
"""Frames of the background capture that precedes a registration or a moment fit."""
_SETTLE_TIMEOUT_S = 20.0
"""Simulated time allowed for the arm and motor to reach one pose."""
_MOTOR_SPEED_RAD_S = 2.0 * math.pi
_UT = 1e-6


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "calibrate",
        help="run a calibration procedure (in the simulated world)",
        description=(
            "Run one of the station's calibration procedures against the simulated world and "
            "report its result, its residual and its error against the simulation's truth. "
            f"Built-in scenarios: {', '.join(builtin_scenarios())}."
        ),
    )
    parser.add_argument("procedure", choices=PROCEDURES, help="what to calibrate")
    parser.add_argument("--scenario", required=True, help="a built-in name or a scenario JSON")
    parser.add_argument("--seed", type=int, default=0, help="fixes the station's errors and noise")
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        metavar="K",
        help="frames per measurement: background 100, registration 10 per pose, moments 50 "
        "of the resting capsule",
    )
    parser.add_argument(
        "--start-error-mm",
        type=float,
        default=20.0,
        help="tape-measure error of the registration's starting point (base translation; half "
        "of it on the magnet offset), mm",
    )
    parser.add_argument(
        "--start-error-deg",
        type=float,
        default=2.0,
        help="tape-measure error of the starting base rotation and motor zero, deg",
    )
    parser.add_argument("--json", type=Path, default=None, metavar="OUT.json")
    parser.set_defaults(run=run)


# --------------------------------------------------------------------------- procedures
def sensor_positions(world: World) -> np.ndarray:
    """The nominal sensor positions (S, 3), m: what the station knows (not the true ones)."""
    return world.sensors.layout.positions_m


def measure_frames(
    world: World, frames: int, *, actuator: bool, capsule: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Sweep the array ``frames`` times with the chosen magnets present at their true poses.

    Nothing moves during a static measurement, so the world is not stepped; the frames are
    stamped one frame period apart from now.

    Returns
    -------
    B_T : ndarray, shape (frames, S, 3)
    usable : ndarray of bool, shape (frames, S)
    """
    sensors = world.sensors
    pose = world.actuator_pose() if actuator else None
    state = world.capsule.state() if capsule else None
    readings, usable = [], []
    for k in range(frames):
        t = world.t_s + k * world.frame_period_s
        frame = sensors.measure(
            t,
            sensors.sample_times(t),
            None if state is None else state.position,
            None if state is None else state.axis,
            None if state is None else state.moment_dir,
            None if pose is None else pose.center_m,
            None if pose is None else pose.moment_Am2,
        )
        readings.append(frame.B_T)
        usable.append(frame.usable)
    return np.array(readings), np.array(usable)


def run_background(world: World, frames: int) -> BackgroundResult:
    """Background capture with both magnets absent."""
    readings, usable = measure_frames(world, frames, actuator=False, capsule=False)
    return capture_background(readings, usable)


def tape_measured(
    nominal: ActuatorRegistration, error_m: float, error_rad: float, rng: np.random.Generator
) -> ActuatorRegistration:
    """``nominal`` moved by tape-measure errors of the given sizes, in random directions."""

    def unit() -> np.ndarray:
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    return ActuatorRegistration(
        base_rotation=rotation_from_rotvec(unit() * error_rad) @ nominal.base_rotation,
        base_translation_m=nominal.base_translation_m + unit() * error_m,
        magnet_offset_m=nominal.magnet_offset_m + unit() * 0.5 * error_m,
        shaft_tilt_rad=nominal.shaft_tilt_rad,
        motor_zero_rad=nominal.motor_zero_rad + error_rad * float(rng.choice([-1.0, 1.0])),
        moment_Am2=nominal.moment_Am2,
    )


def true_registration(world: World) -> ActuatorRegistration:
    """The simulated station's TRUE geometry in the fitted model's terms (for reporting only)."""
    kin = world.kinematics
    e = kin.rotation_error
    shaft = e[:, 2]
    axis = np.cross([0.0, 0.0, 1.0], shaft)
    s = float(np.linalg.norm(axis))
    tilt = np.zeros(3) if s < 1e-15 else axis / s * math.atan2(s, float(shaft[2]))
    about_z = rotation_from_rotvec(tilt).T @ e
    return ActuatorRegistration(
        base_rotation=kin.base_rotation,
        base_translation_m=kin.base_translation,
        magnet_offset_m=np.array([0.0, 0.0, kin.offset_m]),
        shaft_tilt_rad=tilt[:2],
        motor_zero_rad=math.atan2(float(about_z[1, 0]), float(about_z[0, 0])),
        moment_Am2=kin.nominal_moment_Am2 * (1.0 + kin.moment_error),
    )


@dataclass(frozen=True)
class RegistrationRun:
    """A registration in the simulated world, with what is needed to judge it."""

    result: RegistrationResult
    start: ActuatorRegistration
    truth: ActuatorRegistration
    floor_T: float
    """RMS residual of the TRUE geometry on the same data, T: the level any fit of this model
    reaches, set by sensor noise and the sensors' own gain/alignment/placement errors."""
    floor_whitened_rms: float
    """The same, noise-whitened: the fit minimises this measure, so its ``whitened_rms``
    cannot exceed it once converged."""
    noise_floor_T: float
    """The sensor noise alone, averaged over the frames of one pose: σ/√K."""
    simulated_s: float


def _settle(world: World, angle_rad: float) -> None:
    """Step the world until the arm reports itself steady and the motor at rest on its
    set-point (its encoder within half an LSB), as the daemon would wait on the station."""
    deadline = world.t_s + _SETTLE_TIMEOUT_S
    half_lsb = 0.5 * math.radians(world.motor_params.encoder_lsb_deg)
    while True:
        world.advance_to(world.t_s + 0.05, frames=False)
        if world.arm.protective_stop:
            raise ValueError(f"calibration pose not reached: {world.arm.fault_reason}")
        motor = world.motor
        if (
            world.arm.steady
            and motor.speed_rad_s == 0.0
            and abs(motor.encoder_angle_rad() - angle_rad) <= half_lsb
        ):
            return
        if world.t_s > deadline:
            raise ValueError(f"calibration pose not reached within {_SETTLE_TIMEOUT_S:.0f} s")


def run_registration(
    world: World,
    background: BackgroundResult,
    frames: int,
    start: ActuatorRegistration,
) -> RegistrationRun:
    """Visit the proposed poses with the capsule absent and fit the actuator's geometry."""
    poses = propose_calibration_poses(
        start, reach_m=world.arm_params.reach_m, min_reach_m=world.arm_params.min_reach_m
    )
    t_begin = world.t_s
    positions: list[np.ndarray] = []
    rotations: list[np.ndarray] = []
    angles: list[float] = []
    readings: list[np.ndarray] = []
    usable: list[np.ndarray] = []
    for k in range(len(poses)):
        world.arm.servo_l(poses.flange_positions_base[k], poses.flange_rotations_base[k])
        world.motor.command_position(float(poses.motor_angles_rad[k]), _MOTOR_SPEED_RAD_S)
        _settle(world, float(poses.motor_angles_rad[k]))
        b, ok = measure_frames(world, frames, actuator=True, capsule=False)
        # The arm holds still while the array records.
        world.advance_to(world.t_s + frames * world.frame_period_s, frames=False)
        # What the station knows: the reported flange pose and the encoder.
        positions.append(world.arm.position_base)
        rotations.append(world.arm.rotation_base)
        angles.append(world.motor.encoder_angle_rad())
        readings.append(b)
        usable.append(ok)
    p, r, a = np.array(positions), np.array(rotations), np.array(angles)
    data = (np.array(readings), np.array(usable), sensor_positions(world), background.noise_std_T)
    options: dict[str, Any] = {
        "background_T": background.background_T,
        "sensor_ok": background.healthy,
    }
    result = register_actuator(p, r, a, *data, start, **options)
    truth = true_registration(world)
    floor, floor_whitened = registration_residual(truth, p, r, a, *data, **options)
    noise = background.residual_T / math.sqrt(frames)
    return RegistrationRun(result, start, truth, floor, floor_whitened, noise, world.t_s - t_begin)


def run_capsule_moment(world: World, background: BackgroundResult, frames: int) -> DipoleFitResult:
    """The capsule at rest where it is, the actuator absent: a free dipole fit."""
    readings, usable = measure_frames(world, frames, actuator=False, capsule=True)
    return fit_capsule_moment(
        readings,
        usable,
        sensor_positions(world),
        background.noise_std_T,
        background_T=background.background_T,
        sensor_ok=background.healthy,
    )


# --------------------------------------------------------------------------- reporting
def background_truth(world: World, result: BackgroundResult) -> dict[str, Any]:
    """How the capture compares with the simulated sensors' truth."""
    healthy = result.healthy
    error = (result.background_T - world.sensors.static_reading_T)[healthy]
    params = world.scenario.sensors
    return {
        "background_error_rms_uT": float(np.sqrt(np.mean(error**2))) / _UT,
        "background_error_max_uT": float(np.abs(error).max()) / _UT,
        "noise_true_uT": params.noise_uT,
        "dead_true": sorted(int(i) for i in params.dead),
        "stuck_true": sorted(int(i) for i in params.stuck),
    }


def registration_truth(run: RegistrationRun) -> dict[str, Any]:
    """Recovered minus true geometry (and the start's error, for scale)."""
    fit, truth, start = run.result.registration, run.truth, run.start

    def errors(reg: ActuatorRegistration) -> dict[str, Any]:
        dt = (reg.base_translation_m - truth.base_translation_m) * 1e3
        do = (reg.magnet_offset_m - truth.magnet_offset_m) * 1e3
        dpsi = math.remainder(reg.motor_zero_rad - truth.motor_zero_rad, 2.0 * math.pi)
        tilt = reg.tilt_rotation @ truth.tilt_rotation.T
        return {
            "base_translation_error_mm": dt.tolist(),
            "base_translation_error_norm_mm": float(np.linalg.norm(dt)),
            "base_rotation_error_deg": math.degrees(
                rotation_angle_between(reg.base_rotation, truth.base_rotation)
            ),
            "magnet_offset_error_mm": do.tolist(),
            "magnet_offset_error_norm_mm": float(np.linalg.norm(do)),
            "shaft_tilt_error_deg": math.degrees(rotation_angle_between(tilt, np.eye(3))),
            "motor_zero_error_deg": math.degrees(dpsi),
            "moment_error_pct": 100.0 * (reg.moment_Am2 / truth.moment_Am2 - 1.0),
        }

    return {
        "true": truth.as_dict(),
        "fit": errors(fit),
        "start": errors(start),
        "floor_uT": run.floor_T / _UT,
        "floor_whitened_rms": run.floor_whitened_rms,
        "noise_floor_uT": run.noise_floor_T / _UT,
        "simulated_s": run.simulated_s,
    }


def capsule_truth(world: World, result: DipoleFitResult) -> dict[str, Any]:
    true_moment = world.scenario.physics.capsule_moment_Am2
    position = world.capsule.state().position
    return {
        "magnitude_true_Am2": true_moment,
        "magnitude_error_pct": 100.0 * (result.magnitude_Am2 / true_moment - 1.0),
        "position_error_mm": float(np.linalg.norm(result.position_m - position)) * 1e3,
    }


def _format_registration_truth(truth: dict[str, Any]) -> str:
    fit, start = truth["fit"], truth["start"]
    return (
        "  vs truth (simulation): base translation "
        f"{fit['base_translation_error_norm_mm']:.3f} mm (start "
        f"{start['base_translation_error_norm_mm']:.1f} mm), base rotation "
        f"{fit['base_rotation_error_deg']:.4f} deg (start {start['base_rotation_error_deg']:.2f}),"
        f" magnet offset {fit['magnet_offset_error_norm_mm']:.3f} mm, shaft tilt "
        f"{fit['shaft_tilt_error_deg']:.4f} deg, motor zero {fit['motor_zero_error_deg']:.4f} "
        f"deg, moment {fit['moment_error_pct']:+.3f} %\n"
        f"  residual floor: {truth['floor_uT']:.3f} µT with the true geometry "
        f"(sensor noise alone {truth['noise_floor_uT']:.3f} µT; the rest is the sensors' gain, "
        f"alignment and placement errors)"
    )


# --------------------------------------------------------------------------- command
def run(args: argparse.Namespace) -> int:
    procedure: str = args.procedure
    frames = DEFAULT_FRAMES[procedure] if args.frames is None else args.frames
    if frames < 2:
        raise ValueError(f"--frames: expected at least 2 frames, got {frames}")
    for name in ("start_error_mm", "start_error_deg"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"--{name.replace('_', '-')}: expected a number >= 0, got {value}")
    scenario = load_scenario(args.scenario)
    world = World(scenario, Actuation.RRMA, seed=args.seed)
    document: dict[str, Any] = {
        "schema": "capnav.calibrate/1",
        "procedure": procedure,
        "scenario": scenario.name,
        "seed": args.seed,
        "frames": frames,
    }
    lines = [f"calibrate {procedure}: {scenario.name}, seed {args.seed}"]
    if procedure == "background":
        background = run_background(world, frames)
        truth = background_truth(world, background)
        document.update(result=background.as_dict(), truth=truth)
        lines += [
            background.summary(),
            f"  vs truth (simulation): background error {truth['background_error_rms_uT']:.3f}"
            f" µT RMS, {truth['background_error_max_uT']:.3f} µT max; noise σ "
            f"{truth['noise_true_uT']:.3f} µT; dead {truth['dead_true']}, stuck "
            f"{truth['stuck_true']}",
        ]
    else:
        background = run_background(world, BACKGROUND_FRAMES)
        document["background"] = {
            "residual_uT": background.residual_T / _UT,
            "unhealthy": np.flatnonzero(~background.healthy).tolist(),
        }
        lines.append(background.summary())
        if procedure == "moments":
            # The capsule first, where it rests at the start, before the arm moves anything.
            capsule = run_capsule_moment(world, background, frames)
            c_truth = capsule_truth(world, capsule)
            document["capsule"] = {"result": capsule.as_dict(), "truth": c_truth}
            lines += [
                "capsule " + capsule.summary(),
                f"  vs truth (simulation): |m| {c_truth['magnitude_error_pct']:+.3f} % of "
                f"{c_truth['magnitude_true_Am2']:.4f} A·m², position "
                f"{c_truth['position_error_mm']:.3f} mm",
            ]
        rng = np.random.default_rng(np.random.SeedSequence([args.seed, 0xCA1]))
        start = tape_measured(
            world.kinematics.nominal_registration(),
            args.start_error_mm * 1e-3,
            math.radians(args.start_error_deg),
            rng,
        )
        reg_frames = DEFAULT_FRAMES["registration"] if procedure == "moments" else frames
        reg = run_registration(world, background, reg_frames, start)
        r_truth = registration_truth(reg)
        document["registration"] = {"result": reg.result.as_dict(), "truth": r_truth}
        if procedure == "moments":
            m = reg.result.registration.moment_Am2
            lines.append(
                f"actuator moment (from the registration): {m:.3f} ± "
                f"{reg.result.moment_se_Am2:.3f} A·m², vs truth "
                f"{r_truth['fit']['moment_error_pct']:+.3f} %"
            )
        else:
            lines += [reg.result.summary(), _format_registration_truth(r_truth)]
    print("\n".join(lines))
    if args.json is not None:
        args.json.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    return 0
