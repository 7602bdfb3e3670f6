"""Mean force over a rotation, force placement and the actuation strategies' commands."""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from algorithms import actuation_force, magnetics
from algorithms.actuation import actuator_spin_axis, field_rotation_axis
from algorithms.actuation_force import (
    ActuationStrategy,
    PlacementLimits,
    Profile,
    mean_force_over_rotation,
    place_actuator_for_force,
    swing_frame,
)

M_A = 67.7  # A·m², the Ø50 mm N42 sphere (ref §1.2)
M_C = 0.96  # A·m², the capsule ring (ref §1.2)
X = np.array([1.0, 0.0, 0.0])


def _lean(p_c: np.ndarray, d: float, beta: float, phi: float = 0.0) -> np.ndarray:
    return p_c + d * np.array(
        [math.sin(beta) * math.cos(phi), math.sin(beta) * math.sin(phi), math.cos(beta)]
    )


@pytest.mark.parametrize(
    ("beta_deg", "fx_mN", "fz_mN", "b_min_mT", "b_max_mT"),
    [(0.0, 0.0, 59.0, 2.0, 4.0), (30.0, 18.0, 46.0, 2.0, 3.0), (45.0, 26.0, 35.0, 2.0, 2.5)],
)
def test_mean_force_reproduces_the_reference_table(
    beta_deg: float, fx_mN: float, fz_mN: float, b_min_mT: float, b_max_mT: float
) -> None:
    # ref §3.2: r = 15 cm, heading x, actuator above leaning forward by β, continuous spin.
    # The table was computed with another implementation and rounded to 1 mN / 0.1 or 0.5 mT,
    # so ±1 mN and ±0.1 mT cover the rounding alone.
    p_c = np.zeros(3)
    p_a = _lean(p_c, 0.15, math.radians(beta_deg))
    spin = actuator_spin_axis((p_c - p_a) / 0.15, X)
    out = mean_force_over_rotation(p_c, X, p_a, spin, M_A, M_C, "continuous")
    assert out.force_N[0] * 1e3 == pytest.approx(fx_mN, abs=1.0)
    assert out.force_N[1] == pytest.approx(0.0, abs=1e-9)  # mirror symmetry about y = 0
    assert out.force_N[2] * 1e3 == pytest.approx(fz_mN, abs=1.0)
    # The field turns about the heading, so B⊥ = B and the table's |B| range applies.
    assert out.min_field_perp_T * 1e3 == pytest.approx(b_min_mT, abs=0.1)
    assert out.max_field_perp_T * 1e3 == pytest.approx(b_max_mT, abs=0.1)
    assert out.min_restoring_torque_Nm == pytest.approx(M_C * out.min_field_perp_T)
    assert out.torque_about_axis_Nm == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("shaft", ["rolling the capsule", "any"])
@pytest.mark.parametrize("profile", ["continuous", "reciprocal", "static"])
def test_mean_force_is_the_gradient_of_the_mean_roll_energy_from_magpylib(
    profile: Profile, shaft: str
) -> None:
    # For a moment that follows B⊥, F = |m_c| ∇|B⊥| (m̂ ⟂ â so m̂·∂B⊥ = m̂·∂B = (G m̂)).
    # Here |B⊥| comes from magpylib's dipole and the gradient from central differences, holding
    # the actuator's sampled moments fixed: an independent route to the same mean force.
    # The relation holds for any shaft, and the arm does serve shafts that do not roll the
    # capsule exactly (limit_shaft_turn); only then does the field have a part along the axis
    # for B⊥ to leave out.
    rng = np.random.default_rng(3)
    for _ in range(3):
        p_c = np.array([0.02, -0.01, 0.08])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        p_a = _lean(p_c, rng.uniform(0.12, 0.2), rng.uniform(0.0, 0.8), rng.uniform(-3, 3))
        spin = actuator_spin_axis((p_c - p_a) / np.linalg.norm(p_c - p_a), axis)
        if shaft == "any":
            spin = rng.normal(size=3)
            spin /= np.linalg.norm(spin)
        n = 36
        out = mean_force_over_rotation(
            p_c,
            axis,
            p_a,
            spin,
            M_A,
            M_C,
            profile,
            math.radians(90),
            0.3,
            samples=n,
        )
        e1, e2 = swing_frame((p_c - p_a) / np.linalg.norm(p_c - p_a), spin)
        tau = np.arange(n) / n
        psi = {
            "continuous": 0.3 + 2 * np.pi * tau,
            "reciprocal": 0.3 + math.radians(90) * np.sin(2 * np.pi * tau),
            "static": np.array([0.3]),
        }[profile]
        moments = M_A * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)

        def mean_b_perp(
            p: np.ndarray,
            moments: np.ndarray = moments,
            p_a: np.ndarray = p_a,
            axis: np.ndarray = axis,
        ) -> float:
            B = magpy.func.dipole_field(
                "B",
                observers=np.broadcast_to(p, moments.shape),
                moments=moments,
                positions=np.broadcast_to(p_a, moments.shape),
                squeeze=False,
            )
            b_perp = B - (B @ axis)[:, None] * axis
            return float(np.linalg.norm(b_perp, axis=1).mean())

        h = 1e-5  # m: truncation ~h²·|∂³B| ≈ 1e-8 relative at 15 cm
        grad = np.array(
            [(mean_b_perp(p_c + h * e) - mean_b_perp(p_c - h * e)) / (2 * h) for e in np.eye(3)]
        )
        np.testing.assert_allclose(out.force_N, M_C * grad, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("profile", ["continuous", "reciprocal", "static"])
def test_mean_force_and_torque_are_magpylibs_on_a_moment_that_follows_the_field(
    profile: Profile,
) -> None:
    # At each sampled actuator moment the capsule moment is |m_c| B⊥/|B⊥| with B from
    # magpylib, and magpylib's getFT gives the force and torque on it (torque m × B about the
    # capsule centre). The shaft is arbitrary: on a shaft that rolls the capsule B has no part
    # along the axis and the torque vanishes, so only an unmatched shaft shows its size and sign.
    rng = np.random.default_rng(11)
    n = 24
    for _ in range(3):
        p_c = np.array([0.01, 0.03, 0.07])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        spin = rng.normal(size=3)
        spin /= np.linalg.norm(spin)
        p_a = _lean(p_c, rng.uniform(0.12, 0.2), rng.uniform(0.0, 0.8), rng.uniform(-3, 3))
        amplitude, centre = 1.2, -0.4
        out = mean_force_over_rotation(
            p_c, axis, p_a, spin, M_A, M_C, profile, amplitude, centre, samples=n
        )
        e1, e2 = swing_frame((p_c - p_a) / np.linalg.norm(p_c - p_a), spin)
        tau = np.arange(n) / n
        psi = {
            "continuous": centre + 2 * np.pi * tau,
            "reciprocal": centre + amplitude * np.sin(2 * np.pi * tau),
            "static": np.array([centre]),
        }[profile]
        forces, torques, fields = [], [], []
        for angle in psi:
            source = magpy.misc.Dipole(
                moment=M_A * (math.cos(angle) * e1 + math.sin(angle) * e2), position=p_a
            )
            B = np.asarray(source.getB(p_c))
            b_perp = B - (B @ axis) * axis
            capsule = magpy.misc.Dipole(moment=M_C * b_perp / np.linalg.norm(b_perp), position=p_c)
            force, torque = magpy.getFT(source, capsule)
            forces.append(force)
            torques.append(torque)
            fields.append(np.linalg.norm(B))
        # Torque: the same analytic field, but magpylib's µ0 (CODATA) differs from 4π·10⁻⁷ by
        # 1.3e-10 relative, so 1e-9 of the largest per-sample torque |m_c||B|. Force: getFT
        # differentiates with a 1e-5 m step, truncation ~(1e-5 / 0.12)² ≈ 1e-8 relative, so 1e-6
        # of the largest per-sample force.
        torque_scale = M_C * max(fields)
        np.testing.assert_allclose(
            out.torque_Nm, np.mean(torques, axis=0), rtol=0, atol=1e-9 * torque_scale
        )
        assert np.linalg.norm(out.torque_Nm) > 1e-3 * torque_scale  # a torque worth checking
        force_scale = float(np.max(np.abs(forces)))
        np.testing.assert_allclose(
            out.force_N, np.mean(forces, axis=0), rtol=0, atol=1e-6 * force_scale
        )
        # The moment lies in the plane ⟂ the axis along B⊥, so the torque has no part along the
        # axis: the lumen reacts all of it.
        assert out.torque_about_axis_Nm == pytest.approx(0.0, abs=1e-12 * torque_scale)


def test_the_force_does_not_depend_on_the_moment_sign_or_the_axis_sign() -> None:
    p_c = np.zeros(3)
    p_a = _lean(p_c, 0.15, 0.4, 0.5)
    spin = actuator_spin_axis((p_c - p_a) / 0.15, X)
    a = mean_force_over_rotation(p_c, X, p_a, spin, M_A, M_C, "static", center_angle_rad=0.2)
    b = mean_force_over_rotation(
        p_c, -X, p_a, spin, M_A, M_C, "static", center_angle_rad=0.2 + math.pi
    )
    np.testing.assert_allclose(a.force_N, b.force_N, rtol=1e-12)


def test_mean_force_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="capsule_axis"):
        mean_force_over_rotation(np.zeros(3), np.zeros(3), X, X, M_A, M_C)
    with pytest.raises(ValueError, match="profile"):
        mean_force_over_rotation(np.zeros(3), X, X, X, M_A, M_C, "wobble")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="coincides"):
        mean_force_over_rotation(np.zeros(3), X, np.zeros(3), X, M_A, M_C)


@pytest.mark.parametrize("kind", ["RRMA", "CRMA", "DMA"])
def test_placement_round_trip(kind: str) -> None:
    strategy = ActuationStrategy(kind)  # type: ignore[arg-type]
    p_c = np.array([0.05, 0.02, 0.09])
    axis = np.array([0.8, 0.6, 0.0])
    for d, beta, phi in [(0.16, 0.5, 0.6), (0.21, 0.15, -2.0), (0.13, 0.8, 0.1)]:
        p_a = _lean(p_c, d, beta, phi)
        spin = actuator_spin_axis((p_c - p_a) / d, axis)
        force = mean_force_over_rotation(
            p_c,
            axis,
            p_a,
            spin,
            M_A,
            M_C,
            strategy.profile,
            strategy.rrma_amplitude_rad,
            samples=36,
        ).force_N
        sol = place_actuator_for_force(p_c, axis, force, strategy, M_A, M_C)
        assert sol.converged
        # 1e-4 N on ~20–60 mN forces (∝ 1/d⁴) bounds the placement error to ~0.1 %.
        assert sol.residual_N < 1e-6
        np.testing.assert_allclose(sol.command.center_m, p_a, atol=1e-6)
        assert sol.distance_m == pytest.approx(d, abs=1e-6)
        assert sol.lead_angle_rad == pytest.approx(beta, abs=1e-5)
        # The command rolls the capsule about its axis from the solved centre.
        r_hat = (p_c - sol.command.center_m) / sol.distance_m
        np.testing.assert_allclose(
            field_rotation_axis(r_hat, sol.command.spin_axis), axis, atol=1e-9
        )
        assert sol.command.achieved_force_N is not None
        np.testing.assert_allclose(sol.command.achieved_force_N, force, atol=1e-6)
        # Warm start from the solution of a slightly different force.
        again = place_actuator_for_force(p_c, axis, 1.03 * force, strategy, M_A, M_C, initial=sol)
        assert again.converged


def test_placement_respects_the_bounds_and_reports_unreachable_forces() -> None:
    strategy = ActuationStrategy("RRMA")
    p_c = np.array([0.0, 0.0, 0.08])
    limits = PlacementLimits()
    # Far too weak for 25 cm: the solver stops at the largest distance and says so.
    weak = place_actuator_for_force(p_c, X, np.array([0.0, 0.0, 1e-4]), strategy, M_A, M_C)
    assert weak.distance_m == pytest.approx(limits.max_distance_m, abs=1e-9)
    assert not weak.converged
    assert weak.residual_N > 1e-3
    # Far too strong for 12 cm.
    strong = place_actuator_for_force(p_c, X, np.array([0.0, 0.0, 1.0]), strategy, M_A, M_C)
    assert strong.distance_m == pytest.approx(limits.min_distance_m, abs=1e-9)
    assert not strong.converged
    # A push away from the actuator (down) is never a mean attraction.
    down = place_actuator_for_force(p_c, X, np.array([0.0, 0.0, -0.03]), strategy, M_A, M_C)
    assert not down.converged
    assert down.residual_N >= 0.03
    # A low capsule with a high floor: the centre stays above the floor (penalty ~1 µm).
    high = PlacementLimits(min_height_m=0.2)
    low = place_actuator_for_force(
        np.array([0.0, 0.0, 0.02]), X, np.array([0.03, 0.0, 0.02]), strategy, M_A, M_C, high
    )
    assert low.command.center_m[2] >= 0.2 - 1e-5
    assert limits.min_distance_m - 1e-12 <= low.distance_m <= limits.max_distance_m + 1e-12


def test_a_warm_start_on_the_far_side_of_the_vertical_still_reaches_the_force() -> None:
    # The follower warm-starts every placement from the last one. Here the last wish leaned
    # the other way (-5 mN): from there scipy's trust region shrank on its way across the
    # vertical and stopped (xtol) 4 mN short of a force the cold guess reaches exactly.
    strategy = ActuationStrategy("RRMA")
    p_c = np.array([0.0, 0.0, 0.09])
    wanted = np.array([20e-3, -4e-3, 0.0])
    last = np.array([0.15, -0.1335762211, -1.8352953e-12])  # the -5 mN solution
    calls = {"n": 0}
    real = actuation_force.least_squares

    def counting(*args: object, **kwargs: object) -> object:
        calls["n"] += 1
        return real(*args, **kwargs)

    warm = place_actuator_for_force(
        p_c, X, wanted, strategy, M_A, M_C, vertical_free=True, initial=last
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(actuation_force, "least_squares", counting)
        cold = place_actuator_for_force(p_c, X, wanted, strategy, M_A, M_C, vertical_free=True)
    assert warm.converged and warm.residual_N < 1e-9
    assert warm.unknowns == pytest.approx(cold.unknowns, abs=1e-6)
    # A cold solve that converged is not solved again.
    assert calls["n"] == 1
    # The retry shares the call's budget: with none left there is no second solve.
    calls["n"] = 0
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(actuation_force, "least_squares", counting)
        capped = place_actuator_for_force(
            p_c, X, wanted, strategy, M_A, M_C, vertical_free=True, initial=last,
            max_evaluations=3,
        )  # fmt: skip
    assert calls["n"] == 1 and not capped.converged


def test_rrma_command_rocks_about_the_centre_moment() -> None:
    strategy = ActuationStrategy("RRMA")
    assert strategy.rrma_amplitude_rad == pytest.approx(math.pi / 2)
    assert strategy.rrma_frequency_hz == 1.0
    p_c = np.array([0.0, 0.0, 0.08])
    p_a = _lean(p_c, 0.15, 0.5)
    r_hat = (p_c - p_a) / 0.15
    spin = actuator_spin_axis(r_hat, X)
    along = r_hat - (r_hat @ spin) * spin
    along /= np.linalg.norm(along)
    field_of_along = magnetics.dipole_field(p_c - p_a, M_A * along)
    psi0 = 1.234
    for t in np.linspace(0.0, 2.0, 17):
        cmd = strategy.command(t, p_c, X, field_of_along, p_a, psi0_rad=psi0)
        swing = math.radians(90) * math.sin(2 * math.pi * t)
        assert cmd.motor_mode == "position"
        assert cmd.motor_target == pytest.approx(psi0 + swing)
        assert cmd.moment_sign == 1  # the capsule moment agrees with the centre's field
        np.testing.assert_allclose(cmd.moment_center_dir, along, atol=1e-12)
        rotated = math.cos(swing) * along + math.sin(swing) * np.cross(spin, along)
        np.testing.assert_allclose(cmd.moment_dir, rotated, atol=1e-12)
    # A capsule moment the other way picks the opposite centre, so the capsule is not flipped.
    flipped = strategy.command(0.0, p_c, X, -field_of_along, p_a)
    assert flipped.moment_sign == -1
    np.testing.assert_allclose(flipped.moment_center_dir, -along, atol=1e-12)
    # With a hint, a moment at right angles (the swing's extreme) keeps the centre.
    right = np.cross(X, field_of_along)
    kept = strategy.command(0.0, p_c, X, right, p_a, moment_sign_hint=-1)
    assert kept.moment_sign == -1


@pytest.mark.parametrize(("frequency_hz", "amplitude_deg"), [(0.5, 60.0), (1.7, 35.0)])
def test_rrma_rocks_at_the_configured_frequency_and_amplitude(
    frequency_hz: float, amplitude_deg: float
) -> None:
    # ψ(t) = ψ0 + A sin 2πft (ref §4): the extremes ±A a quarter period either side of the
    # centre crossings, and the whole command repeating every 1/f.
    amplitude = math.radians(amplitude_deg)
    strategy = ActuationStrategy(
        "RRMA", rrma_frequency_hz=frequency_hz, rrma_amplitude_rad=amplitude
    )
    p_c = np.array([0.0, 0.0, 0.08])
    p_a = _lean(p_c, 0.15, 0.5)
    psi0 = -0.7
    period = 1.0 / frequency_hz
    for t, swing in [
        (0.0, 0.0),
        (period / 4, amplitude),
        (period / 2, 0.0),
        (0.75 * period, -amplitude),
    ]:
        cmd = strategy.command(t, p_c, X, None, p_a, psi0_rad=psi0)
        assert cmd.swing_rad == pytest.approx(swing, abs=1e-12)
        assert cmd.motor_target == pytest.approx(psi0 + swing, abs=1e-12)
    for t in np.linspace(0.0, period, 7)[1:-1]:
        cmd = strategy.command(t, p_c, X, None, p_a, psi0_rad=psi0)
        later = strategy.command(t + period, p_c, X, None, p_a, psi0_rad=psi0)
        swing = amplitude * math.sin(2 * math.pi * frequency_hz * t)
        assert cmd.motor_target == pytest.approx(psi0 + swing, abs=1e-12)
        assert later.motor_target == pytest.approx(cmd.motor_target, abs=1e-12)
        rotated = _turned(cmd.moment_center_dir, cmd.spin_axis, swing)
        np.testing.assert_allclose(cmd.moment_dir, rotated, atol=1e-12)


def test_dma_holds_and_crma_spins() -> None:
    p_c = np.zeros(3)
    p_a = _lean(p_c, 0.15, 0.3)
    dma = ActuationStrategy("DMA").command(3.7, p_c, X, None, p_a, psi0_rad=0.5)
    assert (dma.motor_mode, dma.motor_target) == ("position", 0.5)
    crma = ActuationStrategy("CRMA", crma_frequency_hz=1.5).command(3.7, p_c, X, None, p_a)
    assert crma.motor_mode == "speed"
    assert crma.motor_target == pytest.approx(2 * math.pi * 1.5)
    with pytest.raises(ValueError, match="kind"):
        ActuationStrategy("SPIN")  # type: ignore[arg-type]


def test_a_strategy_named_in_any_case_is_that_method_with_its_defaults() -> None:
    assert ActuationStrategy.named("crma") == ActuationStrategy("CRMA")
    assert ActuationStrategy.named("Rrma") == ActuationStrategy()
    for bad in ("spin", "", None, 3):
        with pytest.raises(ValueError, match="expected 'DMA', 'CRMA' or 'RRMA'"):
            ActuationStrategy.named(bad)  # type: ignore[arg-type]


def _turned(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """``v`` turned right-handedly by ``angle`` about the unit ``axis`` (scipy, not the code)."""
    return np.asarray(Rotation.from_rotvec(angle * axis).apply(v))


def test_a_reversed_shaft_is_the_same_actuation_at_every_instant() -> None:
    from algorithms.actuation_force import reversed_shaft

    p_c = np.array([0.0, 0.0, 0.09])
    center = p_c + 0.15 * np.array([math.sin(0.4), 0.0, math.cos(0.4)])
    # Position mode: a motor puts the magnet at its angle θ turned about the shaft from a zero
    # direction z0; turned end over end about z0 the motor keeps z0 and counts θ about −ω̂.
    # Both ways round the magnet must point the same way at every instant (a nonzero ψ0 and
    # swing make the motor angle nonzero, so its sign matters).
    psi0 = 0.9
    strategy = ActuationStrategy(kind="RRMA")
    for t in (0.0, 0.1, 0.37, 0.8):
        cmd = strategy.command(t, p_c, X, None, center, psi0_rad=psi0)
        rev = reversed_shaft(cmd)
        np.testing.assert_allclose(rev.spin_axis, -cmd.spin_axis, atol=0)
        zero = _turned(cmd.moment_center_dir, cmd.spin_axis, -psi0)
        np.testing.assert_allclose(
            _turned(zero, cmd.spin_axis, cmd.motor_target), cmd.moment_dir, atol=1e-12
        )
        np.testing.assert_allclose(
            _turned(zero, rev.spin_axis, rev.motor_target), cmd.moment_dir, atol=1e-12
        )
        # The moment at the commanded swing: cos ψ e1 + sin ψ (ω̂ × e1), recomputed from the
        # reversed command's own fields, is the original moment.
        e1 = rev.moment_center_dir
        moment = math.cos(rev.swing_rad) * e1 + math.sin(rev.swing_rad) * np.cross(
            rev.spin_axis, e1
        )
        np.testing.assert_allclose(moment, cmd.moment_dir, atol=1e-12)
    # Speed mode: spinning at the target speed about either shaft from the same start, the
    # magnet points the same way at every later instant (so the field turns the same way).
    cmd = ActuationStrategy(kind="CRMA", crma_frequency_hz=0.8).command(0.0, p_c, X, None, center)
    rev = reversed_shaft(cmd)
    assert rev.motor_mode == "speed"
    for t in (0.05, 0.2, 0.5, 0.9):
        np.testing.assert_allclose(
            _turned(rev.moment_dir, rev.spin_axis, rev.motor_target * t),
            _turned(cmd.moment_dir, cmd.spin_axis, cmd.motor_target * t),
            atol=1e-12,
        )


def _degrees(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between unit vectors, degrees."""
    return math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))


def test_the_shaft_turns_at_most_the_allowed_angle_and_keeps_a_valid_moment() -> None:
    from algorithms.actuation_force import limit_shaft_turn

    strategy = ActuationStrategy(kind="RRMA")
    p_c = np.array([0.0, 0.0, 0.09])
    center = p_c + 0.15 * np.array([math.sin(0.5), 0.0, math.cos(0.5)])
    cmd = strategy.command(0.2, p_c, np.array([1.0, 0.0, 0.0]), None, center)
    previous = np.array([1.0, 0.0, 0.0])  # straight-above shaft, the other way round
    limited = limit_shaft_turn(cmd, previous, math.radians(5.0))
    angle = math.degrees(math.acos(float(np.clip(limited.spin_axis @ previous, -1, 1))))
    assert angle == pytest.approx(5.0, abs=1e-9)
    # ... and toward the wanted shaft the way round the arm holds it (−ω̂), not over.
    assert _degrees(limited.spin_axis, -cmd.spin_axis) == pytest.approx(
        _degrees(previous, -cmd.spin_axis) - 5.0, abs=1e-9
    )
    assert abs(float(limited.moment_center_dir @ limited.spin_axis)) < 1e-12
    assert abs(float(limited.moment_dir @ limited.spin_axis)) < 1e-12
    assert np.linalg.norm(limited.moment_dir) == pytest.approx(1.0)
    # Within the allowed angle the command passes unchanged (or merely reversed).
    near = limit_shaft_turn(cmd, cmd.spin_axis, math.radians(1.0))
    assert np.allclose(near.spin_axis, cmd.spin_axis) and near.motor_target == cmd.motor_target


@pytest.mark.parametrize("t_s", [0.05, 0.2])
def test_a_shaft_wanted_the_other_way_round_is_served_reversed_not_turned_over(
    t_s: float,
) -> None:
    from algorithms.actuation_force import limit_shaft_turn, reversed_shaft

    p_c = np.array([0.0, 0.0, 0.09])
    center = p_c + 0.15 * np.array([math.sin(0.5), 0.0, math.cos(0.5)])
    cmd = ActuationStrategy(kind="RRMA").command(t_s, p_c, X, None, center)
    w = cmd.spin_axis
    # The arm holds the shaft 10° from −ω̂: 170° from the wanted shaft, 10° from its reverse.
    side = np.cross(w, [0.3, 0.9, 0.1])
    side /= np.linalg.norm(side)
    previous = _turned(-w, side, math.radians(10.0))
    limited = limit_shaft_turn(cmd, previous, math.radians(5.0))
    # Half way along the great circle to −ω̂, not 5° on the way to turning the tool over.
    assert _degrees(limited.spin_axis, previous) == pytest.approx(5.0, abs=1e-9)
    assert _degrees(limited.spin_axis, -w) == pytest.approx(5.0, abs=1e-9)
    # About the reversed shaft the same moment is the opposite swing and motor angle.
    assert limited.swing_rad == -cmd.swing_rad
    assert limited.motor_target == -cmd.motor_target
    assert abs(float(limited.moment_dir @ limited.spin_axis)) < 1e-12
    assert np.linalg.norm(limited.moment_dir) == pytest.approx(1.0, abs=1e-12)
    # So the magnet points nearly where it was commanded: with e1 kept as near as the shaft
    # allows (|Δe1| ≲ |Δω̂|) and e2 = ω̂ × e1 (|Δe2| ≲ 2|Δω̂|), |Δm| ≤ √5 |Δω̂| to first order;
    # 2.5 covers the second order at 5°.
    shaft_gap = float(np.linalg.norm(limited.spin_axis - -w))
    assert float(np.linalg.norm(limited.moment_dir - cmd.moment_dir)) <= 2.5 * shaft_gap
    # Given room to reach it, the shaft is exactly the reversed one and the moment unchanged.
    reached = limit_shaft_turn(cmd, previous, math.radians(15.0))
    served = reversed_shaft(cmd)
    np.testing.assert_array_equal(reached.spin_axis, -w)
    assert (reached.swing_rad, reached.motor_target) == (served.swing_rad, served.motor_target)
    np.testing.assert_array_equal(reached.moment_dir, cmd.moment_dir)
