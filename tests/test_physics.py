"""Capsule physics: friction thresholds, the rolling cut of axial friction, force balance,
step-out, screw thrust and tissue twist. Expected values come from the model's equations
(ref §4–5), evaluated independently of the integrator."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from algorithms.constants import GRAVITY_M_S2
from simulators.environments import Tube
from simulators.parameters import PhysicsParams, physics_for_material
from simulators.physics import CapsulePhysics

STRAIGHT = Tube(np.array([[-0.1, 0.0, 0.09], [0.1, 0.0, 0.09]]), 0.011)


def _physics(params: PhysicsParams, threaded: bool = False, s0: float = 0.05) -> CapsulePhysics:
    return CapsulePhysics(STRAIGHT, params, threaded, np.random.default_rng(0), s0_m=s0)


def _dry(**changes: object) -> PhysicsParams:
    return dataclasses.replace(PhysicsParams(), **changes)  # type: ignore[arg-type]


def _weight(params: PhysicsParams) -> float:
    return params.capsule_mass_g * 1e-3 * GRAVITY_M_S2


def test_capsule_at_rest_stays_at_rest_below_the_friction_threshold() -> None:
    params = _dry()
    cap = _physics(params)
    threshold = params.friction_coefficient * _weight(params)
    push = np.array([0.95 * threshold, 0.0, 0.0])
    s0 = cap.s_m
    for _ in range(1000):
        cap.step(0.002, None, None, extra_force_N=push)
        assert cap.contact.sticking
    assert cap.s_m == s0
    assert cap.speed_m_s == 0.0
    # The friction holds exactly what pushes, not µN.
    assert cap.contact.axial_friction_N == pytest.approx(-push[0], rel=1e-9)


def test_above_the_threshold_it_accelerates_at_the_net_force_over_mass() -> None:
    params = _dry()
    cap = _physics(params)
    threshold = params.friction_coefficient * _weight(params)
    push = 1.2 * threshold
    for _ in range(100):
        cap.step(0.002, None, None, extra_force_N=np.array([push, 0.0, 0.0]))
    expected_speed = (push - threshold) / (params.capsule_mass_g * 1e-3) * 0.2
    assert cap.speed_m_s == pytest.approx(expected_speed, rel=1e-6)
    assert cap.contact.wall_load_N == pytest.approx(_weight(params), rel=1e-9)


def test_rolling_cuts_the_axial_friction_by_v_over_slip_speed() -> None:
    """With the capsule spun by a torque, a push of half the friction threshold, which alone
    cannot move it, makes it slide at the speed where µN·v/√(v² + (ωR)²) equals the push."""
    params = _dry(roll_damping_Nms=2e-5)
    cap = _physics(params, s0=0.02)
    mu_n = params.friction_coefficient * _weight(params)
    push = 0.5 * mu_n
    R = params.capsule_radius_mm * 1e-3
    torque = 3e-4  # N·m: above µN·R, so it spins the capsule against the tangential friction
    for _ in range(1000):
        cap.step(
            0.002,
            None,
            None,
            extra_force_N=np.array([push, 0.0, 0.0]),
            extra_axial_torque_Nm=torque,
        )
    v, w = cap.speed_m_s, cap.roll_rate_rad_s
    assert v > 0.0 and w > 0.0
    slip = math.hypot(v, w * R)
    # The direction of friction is the slip direction: axial share v/|u|, tangential ωR/|u|.
    assert -cap.contact.axial_friction_N == pytest.approx(mu_n * v / slip, rel=1e-6)
    # Steady state: the push is balanced by the cut friction, giving v = ωR·F/√((µN)² − F²).
    assert v == pytest.approx(w * R * push / math.sqrt(mu_n**2 - push**2), rel=1e-3)
    # And the roll balances: torque = damping·ω + friction torque µN·(ωR/|u|)·R.
    assert torque == pytest.approx(
        params.roll_damping_Nms * w + mu_n * (w * R / slip) * R, rel=1e-3
    )


def test_forces_balance_along_the_tube_in_steady_sliding() -> None:
    """Drive = Coulomb friction + viscous drag once the speed is steady."""
    params = _dry(axial_damping_Ns_per_m=2.0, friction_coefficient=0.1)
    cap = _physics(params, s0=0.01)
    push = 0.02
    for _ in range(3000):
        cap.step(0.002, None, None, extra_force_N=np.array([push, 0.0, 0.0]))
    mu_n = params.friction_coefficient * _weight(params)
    assert cap.speed_m_s == pytest.approx((push - mu_n) / params.axial_damping_Ns_per_m, rel=1e-6)
    assert (
        cap.contact.axial_drive_N + cap.contact.axial_friction_N - 2.0 * cap.speed_m_s
        == pytest.approx(0.0, abs=1e-12)
    )


def test_buoyancy_and_lift_reduce_the_wall_load() -> None:
    wet = _dry(buoyancy_fraction=1.0)
    cap = _physics(wet)
    cap.step(0.002, None, None)
    buoyancy = 1000.0 * wet.capsule_volume_m3 * GRAVITY_M_S2
    assert cap.contact.wall_load_N == pytest.approx(abs(_weight(wet) - buoyancy), rel=1e-9)
    lifted = _physics(_dry())
    lifted.step(0.002, None, None, extra_force_N=np.array([0.0, 0.0, 0.5 * _weight(_dry())]))
    assert lifted.contact.wall_load_N == pytest.approx(0.5 * _weight(_dry()), rel=1e-9)


def test_capsule_rests_on_the_lumen_floor_and_is_pulled_to_the_roof() -> None:
    cap = _physics(_dry())
    clearance = 0.011 - 0.008
    for _ in range(3):
        cap.step(0.002, None, None)
    assert cap.state().position[2] == pytest.approx(0.09 - clearance, abs=1e-4)
    for _ in range(3):
        cap.step(0.002, None, None, extra_force_N=np.array([0.0, 0.0, 1.0]))
    assert cap.state().position[2] == pytest.approx(0.09 + clearance, abs=1e-4)


def _drive_by_field(
    cap: CapsulePhysics, angle_of_t: Callable[[float], float], seconds: float, dt: float = 0.0005
) -> list[float]:
    """Turn the moment of an actuator 15 cm above the capsule about the tube axis (x) by
    ``angle_of_t``; return the capsule's roll angle at every step."""
    center = cap.state().position + np.array([0.0, 0.0, 0.15])
    rolls = []
    for k in range(int(seconds / dt)):
        angle = angle_of_t(k * dt)
        cap.step(dt, center, 67.7 * np.array([0.0, math.cos(angle), math.sin(angle)]))
        rolls.append(cap.roll_rad)
    return rolls


def _mean_roll_rate(
    params: PhysicsParams, frequency_hz: float, seconds: float, settle_s: float
) -> float:
    """Mean roll rate after ``settle_s`` under a field turning at ``frequency_hz``."""
    dt = 0.0005
    rolls = _drive_by_field(
        _physics(params), lambda t: 2.0 * math.pi * frequency_hz * t, seconds, dt
    )
    k0 = int(settle_s / dt)
    return (rolls[-1] - rolls[k0]) / ((len(rolls) - 1 - k0) * dt)


def test_capsule_follows_a_slow_field_and_falls_out_of_step_when_it_turns_too_fast() -> None:
    params = dataclasses.replace(
        physics_for_material("colon"), twist_transfer=0.0, tissue_hoop_stiffness_N_per_m=0.0
    )
    # The torque the field can give: |m_c|·|B_⊥| with |B| between B_eq and 2 B_eq at 15 cm.
    k = 1e-7
    b_eq = k * 67.7 / 0.15**3
    max_torque = params.capsule_moment_Am2 * 2.0 * b_eq
    # Above this rate damping alone exceeds the largest magnetic torque: synchrony is impossible.
    step_out_rate = max_torque / params.roll_damping_Nms
    slow = 1.0
    fast = 2.0 * step_out_rate / (2.0 * math.pi)
    slow_rate = _mean_roll_rate(params, slow, 3.0, settle_s=1.0)
    # The field at a radial point counter-rotates (ref §3.1): the capsule turns at −2π f.
    assert slow_rate == pytest.approx(-2.0 * math.pi * slow, rel=0.05)
    fast_rate = _mean_roll_rate(params, fast, 0.5, settle_s=0.1)
    assert abs(fast_rate) < 0.5 * 2.0 * math.pi * fast


def test_threaded_capsule_screws_forward_and_a_smooth_one_does_not() -> None:
    params = _dry(friction_coefficient=0.05, roll_damping_Nms=1e-5)
    torque = 3e-4
    results = {}
    for threaded in (False, True):
        cap = _physics(params, threaded=threaded, s0=0.01)
        for _ in range(500):
            cap.step(0.002, None, None, extra_axial_torque_Nm=torque)
        results[threaded] = (cap.speed_m_s, cap.roll_rate_rad_s)
    assert results[False][0] == pytest.approx(0.0, abs=1e-9)
    v, w = results[True]
    screw_speed = w * params.thread_pitch_mm * 1e-3 / (2.0 * math.pi)
    # The thread pushes until the friction it meets balances it: forward, below screw speed.
    assert 0.3 * screw_speed < v < screw_speed


def test_continuous_rotation_winds_tissue_while_reciprocal_rotation_does_not() -> None:
    params = physics_for_material("colon")
    tube = Tube(np.array([[-0.1, 0.0, 0.09], [0.1, 0.0, 0.09]]), 0.005)
    drives: dict[str, Callable[[float], float]] = {
        "continuous": lambda t: 2.0 * math.pi * 1.0 * t,
        "reciprocal": lambda t: 0.5 * math.pi * math.sin(2.0 * math.pi * 1.0 * t),
    }
    twists = {}
    for name, drive in drives.items():
        cap = CapsulePhysics(tube, params, False, np.random.default_rng(0), s0_m=0.1)
        _drive_by_field(cap, drive, 30.0, dt=0.002)
        twists[name] = cap.max_abs_twist_rad
    # 30 s of 1 Hz rotation would wind 0.35 × 60π rad unrelaxed: the tissue reaches its limit.
    assert twists["continuous"] == pytest.approx(params.twist_limit_rad, rel=1e-6)
    # Rocking ±90° winds at most the transferred share of the swing, ±0.35 × π/2, and unwinds.
    assert twists["reciprocal"] <= params.twist_transfer * math.pi * 1.01


def test_collapsed_lumen_and_folds_add_wall_load() -> None:
    params = dataclasses.replace(physics_for_material("colon"), twist_transfer=0.0)
    tube = Tube(np.array([[-0.1, 0.0, 0.09], [0.1, 0.0, 0.09]]), 0.005)
    cap = CapsulePhysics(tube, params, False, np.random.default_rng(3), s0_m=0.0)
    assert cap.folds, "the colon preset has haustral folds"
    fold = cap.folds[0]
    cap.s_m = fold.s_m
    cap.step(0.002, None, None)
    weight = (
        params.capsule_mass_g * 1e-3 - params.buoyancy_fraction * 1000.0 * params.capsule_volume_m3
    ) * GRAVITY_M_S2
    hoop = params.tissue_hoop_stiffness_N_per_m * (0.008 - 0.005)
    assert cap.contact.wall_load_N == pytest.approx(
        weight + hoop + cap.fold_load_N(fold.s_m), rel=1e-6
    )
    assert cap.fold_load_N(fold.s_m) >= fold.load_N


def test_a_tight_bend_loads_the_rigid_capsule() -> None:
    cap = _physics(_dry())
    clearance = 0.003
    gentle = cap.bend_load_N(1.0 / 0.5, clearance)
    # Sagitta L²κ/8 = 3 mm at κ = 8·0.003/0.035²: tighter bends jam the capsule.
    tight = cap.bend_load_N(2.0 * 8.0 * clearance / 0.035**2, clearance)
    assert gentle == 0.0
    assert tight == pytest.approx(_dry().bend_stiffness_N_per_m * (clearance - 0.25e-3), rel=1e-9)


def test_specimens_vary_per_seed_with_the_configured_spread() -> None:
    from simulators.physics import draw_specimen

    colon = physics_for_material("colon")
    draws = np.array(
        [
            draw_specimen(colon, np.random.default_rng(seed)).friction_coefficient
            for seed in range(400)
        ]
    )
    log_ratio = np.log(draws / colon.friction_coefficient)
    # Log-normal of median 1: the log has mean 0 and σ = spread (standard errors for n = 400).
    assert abs(log_ratio.mean()) < 4.0 * colon.specimen_spread / np.sqrt(400)
    assert log_ratio.std() == pytest.approx(colon.specimen_spread, rel=0.15)
    pvc = PhysicsParams()
    assert draw_specimen(pvc, np.random.default_rng(1)) == pvc
    assert (
        max(
            draw_specimen(
                dataclasses.replace(colon, twist_transfer=0.85), np.random.default_rng(s)
            ).twist_transfer
            for s in range(50)
        )
        <= 0.9
    )
