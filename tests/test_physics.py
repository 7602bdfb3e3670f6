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
    return _record_in_field(cap, angle_of_t, seconds, dt)["roll"].tolist()


def _actuator_moment(angle: float) -> np.ndarray:
    return ACTUATOR_MOMENT_AM2 * np.array([0.0, math.cos(angle), math.sin(angle)])


ACTUATOR_MOMENT_AM2 = 67.7


def _record_in_field(
    cap: CapsulePhysics, angle_of_t: Callable[[float], float], seconds: float, dt: float
) -> dict[str, np.ndarray]:
    """:func:`_drive_by_field`, recording per step the pose the step acted on, the actuator's
    moment, the roll, the roll rate, the wall load and the reported magnetic axial torque."""
    center = cap.state().position + np.array([0.0, 0.0, 0.15])
    rows: dict[str, list[object]] = {
        k: [] for k in ("pose", "moment", "roll", "rate", "load", "torque")
    }
    for k in range(int(seconds / dt)):
        moment = _actuator_moment(angle_of_t(k * dt))
        cap.step(dt, center, moment)
        rows["pose"].append(cap.pose_floats)
        rows["moment"].append(moment)
        rows["roll"].append(cap.roll_rad)
        rows["rate"].append(cap.roll_rate_rad_s)
        rows["load"].append(cap.contact.wall_load_N)
        rows["torque"].append(cap.contact.magnetic_axial_torque_Nm)
    out = {k: np.array(v, dtype=float) for k, v in rows.items()}
    out["center"] = center
    return out


def _magpylib_field(center: np.ndarray, moments: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The field of the actuator sphere (magpylib, exact) with ``moments[i]`` at ``points[i]``:
    B is linear in the moment, so three unit-moment spheres give every step's field."""
    import magpylib as magpy

    from algorithms.constants import MU0

    params = PhysicsParams()
    diameter = params.actuator_diameter_mm * 1e-3
    volume = math.pi * diameter**3 / 6.0
    per_axis = [
        magpy.getB(
            magpy.magnet.Sphere(
                position=center, diameter=diameter, polarization=MU0 * np.eye(3)[i] / volume
            ),
            points,
        )
        for i in range(3)
    ]
    return np.asarray(sum(moments[:, i : i + 1] * per_axis[i] for i in range(3)), dtype=float)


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


def test_a_capsule_in_step_points_its_moment_along_the_field_with_the_torque_of_m_cross_b() -> None:
    """Rolling at the mean rate is not enough: a capsule locked antiparallel to the field
    rolls at the same rate. In step, the moment leads B_⊥ only by the lag δ whose torque
    |m_c||B_⊥| sin δ holds the resisting torques, and the torque the contact reports is
    (m_c × B)·axis of magpylib's field at the pose the step acted on."""
    params = dataclasses.replace(
        physics_for_material("colon"), twist_transfer=0.0, tissue_hoop_stiffness_N_per_m=0.0
    )
    dt, settle = 0.0005, 1.0
    run = _record_in_field(_physics(params), lambda t: 2.0 * math.pi * t, 2.0, dt)
    pose = run["pose"]
    position, axis, moment_dir = pose[:, 0:3], pose[:, 3:6], pose[:, 6:9]
    field = _magpylib_field(run["center"], run["moment"], position)
    m_c = params.capsule_moment_Am2
    expected_torque = m_c * np.einsum("ij,ij->i", np.cross(moment_dir, field), axis)
    # magpylib's sphere is exactly a dipole outside it: agreement to floating point.
    np.testing.assert_allclose(
        run["torque"], expected_torque, rtol=1e-9, atol=1e-12 * np.abs(expected_torque).max()
    )

    settled = slice(int(settle / dt), None)
    b_perp = field - np.einsum("ij,ij->i", field, axis)[:, None] * axis
    b_perp_norm = np.linalg.norm(b_perp, axis=1)
    cos_lag = np.einsum("ij,ij->i", moment_dir, b_perp) / b_perp_norm
    # What the lag must supply: roll damping, sliding friction at the wall, and the inertia
    # (the implicit step's own change of rate).
    rate = run["rate"]
    accel = np.diff(rate, prepend=rate[0]) / dt
    resisting = (
        params.roll_damping_Nms * np.abs(rate)
        + params.friction_coefficient * run["load"] * params.capsule_radius_mm * 1e-3
        + params.roll_inertia_kgm2 * np.abs(accel)
    )
    sin_lag = resisting / (m_c * b_perp_norm)
    assert np.all(sin_lag[settled] < 0.5)  # the slow field is far from step-out
    # The step takes the magnetic torque implicitly, at its end: a roll of |ω|·dt after the
    # pose it acted on, so that much more lag at this pose.
    lag_max = np.arcsin(sin_lag) + np.abs(rate) * dt
    assert np.all(cos_lag[settled] >= np.cos(lag_max[settled]) - 1e-9)


def _thread_steady_state(params: PhysicsParams, torque_Nm: float) -> tuple[float, float]:
    """The steady (v, ω) of a threaded capsule spun by ``torque_Nm`` in the dry tube, from the
    documented laws solved by a root finder: the thread pushes with c·N·tanh(σ/v_slip) on the
    screw slip σ = pitch/2π·ω − v (its reaction on the roll is −pitch/2π times that); Coulomb
    friction µN opposes the slip (v, ωR); roll damping c_r·ω."""
    from scipy.optimize import root

    n = _weight(params)
    mu_n = params.friction_coefficient * n
    lead = params.thread_pitch_mm * 1e-3 / (2.0 * math.pi)
    radius = params.capsule_radius_mm * 1e-3
    v_slip = params.thread_slip_speed_mm_s * 1e-3

    def residual(x: np.ndarray) -> list[float]:
        v, w = float(x[0]), float(x[1])
        thrust = params.thread_traction_coefficient * n * math.tanh((lead * w - v) / v_slip)
        slip = math.hypot(v, w * radius)
        return [
            thrust - mu_n * v / slip,
            torque_Nm - params.roll_damping_Nms * w - lead * thrust - mu_n * radius**2 * w / slip,
        ]

    solution = root(residual, x0=[1e-3, torque_Nm / params.roll_damping_Nms])
    assert solution.success
    # Residuals in N and N·m against loads of ~5 mN and ~0.3 mN·m.
    assert np.all(np.abs(solution.fun) < 1e-12)
    return float(solution.x[0]), float(solution.x[1])


def test_threaded_capsule_screws_forward_at_the_speed_its_traction_law_gives() -> None:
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
    v_ref, w_ref = _thread_steady_state(params, torque)
    assert 0.0 < v_ref < w_ref * params.thread_pitch_mm * 1e-3 / (2.0 * math.pi)
    # The implicit step's fixed point is the model's steady state; after 1 s, some 25 time
    # constants of the roll (J/c_r ≈ 40 ms), what is left of the transient is < 1e-6.
    assert v == pytest.approx(v_ref, rel=1e-4)
    assert w == pytest.approx(w_ref, rel=1e-4)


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


def test_a_gentle_bend_fades_its_load_in_smoothly() -> None:
    """Past the contact the load is k·(i − w/2) (the tight branch); below the transition width
    w it is the quadratic that meets it with a continuous value and slope and starts from zero
    load and slope at first contact: k·i²/(2w), never negative."""
    params = _dry()
    cap = _physics(params)
    k, w = params.bend_stiffness_N_per_m, params.bend_transition_mm * 1e-3
    clearance, length = 0.003, params.capsule_length_mm * 1e-3

    def load(interference: float) -> float:
        # The sagitta L²κ/8 exceeds the clearance by ``interference`` at this curvature.
        return cap.bend_load_N(8.0 * (clearance + interference) / length**2, clearance)

    for fraction in (0.1, 0.25, 0.5, 0.75, 0.99):
        i = fraction * w
        assert load(i) == pytest.approx(k * i * i / (2.0 * w), rel=1e-9)
    h = 1e-3 * w  # one-sided differences: slope errors of k·h/(2w)
    assert load(0.0) == 0.0
    assert load(h) / h == pytest.approx(0.0, abs=k * h / w)
    slope_below = (load(w) - load(w - h)) / h
    slope_above = (load(w + h) - load(w)) / h
    assert slope_below == pytest.approx(k, rel=1e-3)
    assert slope_above == pytest.approx(k, rel=1e-9)


def test_the_capsule_stops_against_the_closed_ends_of_the_tube() -> None:
    params = _dry()
    push = 3.0 * params.friction_coefficient * _weight(params)
    length = STRAIGHT.length_m
    for s0, direction, end in ((length - 1e-3, 1.0, length), (1e-3, -1.0, 0.0)):
        cap = _physics(params, s0=s0)
        # Unopposed, the net push would carry it 0.5·a·t² ≈ 2 m in 1 s, far past the end.
        for _ in range(500):
            cap.step(0.002, None, None, extra_force_N=np.array([direction * push, 0.0, 0.0]))
            assert 0.0 <= cap.s_m <= length
        assert cap.s_m == end
        assert cap.speed_m_s == 0.0
        np.testing.assert_allclose(
            cap.state().position[0], STRAIGHT.sample(end).point[0], atol=1e-12
        )


def _colon_in_wide_tube(**changes: object) -> CapsulePhysics:
    """The colon's tissue (transfer, relaxation, twist load) without hoop load or folds."""
    params = dataclasses.replace(
        physics_for_material("colon"),
        tissue_hoop_stiffness_N_per_m=0.0,
        fold_load_N=0.0,
        **changes,  # type: ignore[arg-type]
    )
    return _physics(params)


def test_wound_in_twist_adds_its_load_to_the_wall_load() -> None:
    for twist in (1.5, -2.5):
        cap = _colon_in_wide_tube()
        p = cap.params
        cap.twist_rad = twist
        cap.step(0.002, None, None)
        buoyancy = p.buoyancy_fraction * 1000.0 * p.capsule_volume_m3
        net_weight = (p.capsule_mass_g * 1e-3 - buoyancy) * GRAVITY_M_S2
        assert cap.contact.wall_load_N == pytest.approx(
            net_weight + p.twist_load_N_per_rad * abs(twist), rel=1e-9
        )


def test_held_still_the_twisted_tissue_relaxes_with_its_time_constant() -> None:
    """dθ/dt = transfer·ω − θ/τ: with the capsule's roll held by a static field, the twist
    decays as θ0·e^(−t/τ). What the capsule still rolls winds in at most 2·transfer·max|Δφ|
    (θ0·e^(−t/τ) + transfer·∫e^(−(t−s)/τ) ω ds, integrated by parts); the explicit Euler
    update adds a relative n·(dt/τ)²/2 = 1e-3."""
    tau, dt = 2.0, 0.002
    cap = _colon_in_wide_tube(twist_relax_s=tau)
    center = cap.state().position + np.array([0.0, 0.0, 0.15])
    hold = _actuator_moment(0.0)
    for _ in range(250):  # let the moment swing onto the field first
        cap.step(dt, center, hold)
    theta0 = 3.0
    cap.twist_rad = theta0
    roll0 = cap.roll_rad
    max_roll_change = 0.0
    n = int(2.0 * tau / dt)
    for _ in range(n):
        cap.step(dt, center, hold)
        max_roll_change = max(max_roll_change, abs(cap.roll_rad - roll0))
    transfer = cap.params.twist_transfer
    expected = theta0 * math.exp(-n * dt / tau)
    tol = 2.0 * transfer * max_roll_change + 0.5 * n * (dt / tau) ** 2 * expected
    assert max_roll_change < 0.05  # the field does hold it
    assert cap.twist_rad == pytest.approx(expected, abs=tol)


def test_the_tissue_follows_a_share_of_the_roll_until_its_limit_then_the_roll_slips() -> None:
    """The contact slips by the roll the tissue does not follow, R·((1 − transfer)·ω + θ/τ);
    at the twist limit, winding further, the tissue stays there (it follows only what offsets
    its relaxation, θ/τ) and the whole roll slips: R·ω. The friction on a pushed, spinning
    capsule takes the slip's axial share µN·v/|slip|."""
    push = 2e-3
    for twist_fraction, followed in ((0.0, True), (1.0, False)):
        cap = _colon_in_wide_tube()
        p = cap.params
        cap.twist_rad = twist_fraction * p.twist_limit_rad
        cap.roll_rate_rad_s = 20.0
        cap.speed_m_s = 1e-3
        cap.step(0.002, None, None, extra_force_N=np.array([push, 0.0, 0.0]))
        assert not cap.contact.sticking
        radius = p.capsule_radius_mm * 1e-3
        relax = twist_fraction * p.twist_limit_rad / p.twist_relax_s
        transfer = p.twist_transfer if followed else relax / 20.0  # the roll rate it met
        v, w = cap.speed_m_s, cap.roll_rate_rad_s
        tangential = radius * ((1.0 - transfer) * w + relax)
        mu_n = p.friction_coefficient * cap.contact.wall_load_N
        assert -cap.contact.axial_friction_N == pytest.approx(
            mu_n * v / math.hypot(v, tangential), rel=1e-9
        )


def test_a_roll_kept_up_at_the_twist_limit_holds_the_tissue_there_step_after_step() -> None:
    """Wound to its limit, the tissue stays at it while the roll goes on: the twist and the
    friction do not alternate from one step to the next (they did, the tissue relaxing one
    step at a transfer of 0 and winding back the next, the friction cut overstated on every
    other step)."""
    cap = _colon_in_wide_tube()
    p = cap.params
    cap.twist_rad = p.twist_limit_rad
    twists, frictions = [], []
    for _ in range(200):
        cap.roll_rate_rad_s = 20.0  # a roll the field keeps up
        cap.speed_m_s = 1e-3
        cap.step(0.002, None, None, extra_force_N=np.array([2e-3, 0.0, 0.0]))
        twists.append(cap.twist_rad)
        frictions.append(cap.contact.axial_friction_N)
    # Floating point only: the share that holds it is computed from the twist each step.
    assert np.ptp(twists) <= 1e-12 * p.twist_limit_rad
    assert twists[-1] == pytest.approx(p.twist_limit_rad, rel=1e-12)
    assert np.ptp(frictions) <= 1e-9 * abs(float(np.mean(frictions)))


def test_peristalsis_pushes_toward_the_start_at_the_configured_rate() -> None:
    from simulators.physics import PeristalsisSource

    params = _dry(peristalsis=True)
    source = PeristalsisSource(params, np.random.default_rng(11))
    duration_s, dt = 20_000.0, 0.05
    force = np.array([source.axial_force(k * dt) for k in range(int(duration_s / dt))])
    # Toward s = 0 (against insertion), never beyond the largest amplitude.
    assert np.all(force <= 0.0)
    assert -force.min() <= params.peristalsis_force_mN[1] * 1e-3
    # A pulse is a half sine: count the runs of rising |F| (one per pulse, even back to back).
    magnitude = -force
    rising = magnitude[1:] > magnitude[:-1]
    pulses = int(np.count_nonzero(rising[1:] & ~rising[:-1])) + int(rising[0])
    expected = params.peristalsis_rate_per_min / 60.0 * duration_s
    # Poisson spread √n (pulses that cannot overlap spread less): 4σ.
    assert abs(pulses - expected) < 4.0 * math.sqrt(expected)
    # And on the capsule: with no actuator the pulses drive it back toward the start.
    cap = _physics(_dry(peristalsis=True, friction_coefficient=0.01), s0=0.15)
    for _ in range(15_000):
        cap.step(0.004, None, None)
        assert cap.speed_m_s <= 0.0
    assert cap.s_m < 0.15


def test_pulses_longer_than_their_mean_interval_are_refused() -> None:
    from simulators.parameters import check_physics

    with pytest.raises(ValueError, match=r"physics\.peristalsis_duration_s"):
        check_physics(_dry(peristalsis_rate_per_min=20.0, peristalsis_duration_s=3.0))
