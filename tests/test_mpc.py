"""The robust multi-stage MPC: its constraints, its model, and what it does in a closed loop.

The closed loops drive a plant that obeys the MPC's translational model but with a "true"
friction between the scenarios, integrated finely (implicit Euler at 1 ms,
server.commands.bench_mpc.plant_step), to goals 50 mm along a line and an arc.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from algorithms.mpc import SOLVERS, MPCConfig, RobustMPC
from algorithms.reference import horizon_reference
from server.commands.bench_mpc import ArcPath, StraightPath, plant_step, run_closed_loop

CRUISE_M_S = 0.003
ACCURACY_M = 1e-3
"""The brief's goal accuracy (the paper's TF figures are about 2 mm)."""


RESCUE_WALL_TIME_S = 2.0
"""The rescue solver's wall-time cap in these tests. The default (50 ms) is a real-time
safeguard of the control loop; these tests check the optimisation, and a loaded test host
must not turn a converging rescue into a failure."""


def _config(**changes: Any) -> MPCConfig:
    return MPCConfig(rescue_time_limit_s=RESCUE_WALL_TIME_S, **changes)


@pytest.fixture(scope="module")
def mpc() -> RobustMPC:
    return RobustMPC(_config())


def _line(length_m: float = 0.05) -> StraightPath:
    return StraightPath(np.array([0.0, 0.0, 0.1]), np.array([1.0, 0.5, 0.0]), length_m)


def _arc() -> ArcPath:
    return ArcPath(np.array([0.0, 0.0, 0.1]), 0.04, 1.25)  # 50 mm of a 40 mm radius


def _slews(forces: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """|u_k − u_{k−1}| per scenario and stage, u_{−1} = previous."""
    start = np.broadcast_to(previous, (forces.shape[0], 1, 3))
    return np.linalg.norm(np.diff(np.concatenate([start, forces], axis=1), axis=1), axis=2)


def test_default_meets_the_size_targets(mpc: RobustMPC) -> None:
    assert mpc.scenario_count >= 3
    assert mpc.config.horizon >= 10
    assert mpc.config.solver == SOLVERS[0]


@pytest.mark.parametrize("solver", ["sqp-qrqp", "ipopt", "fatrop"])
def test_first_force_is_shared_by_all_scenarios(solver: str) -> None:
    """Non-anticipativity, read off the returned plans. The later forces must differ (the
    scenarios do plan differently), or the check would be empty."""
    cfg = _config(solver=solver, rescue_solver=None)
    controller = RobustMPC(cfg)
    path = _line()
    pref, vref = horizon_reference(path, 0.0, 1.0, cfg.horizon, cfg.dt_s)
    start = path.point(0.0) + np.array([0.0, 0.0, 0.002])
    sol = controller.solve(start, np.zeros(3), pref, vref, previous_force_N=np.zeros(3))
    assert sol.success, sol.status
    assert sol.forces_N.shape == (3, cfg.horizon, 3)
    # The compact layout shares one variable; fatrop's meets an equality to its tolerance.
    atol = 0.0 if solver != "fatrop" else 10 * cfg.tolerance * 1e-3
    np.testing.assert_allclose(sol.forces_N[:, 0], np.broadcast_to(sol.force_N, (3, 3)), atol=atol)
    later = sol.forces_N[:, 1:]
    assert np.max(np.ptp(later, axis=0)) > 0.1 * np.max(np.abs(later))


def test_force_and_slew_limits_hold_when_the_bound_is_active(mpc: RobustMPC) -> None:
    """The reference 30 mm away and a 0.3 N wall load (the high-friction scenario then meets
    60 mN of friction, more than u_max): the bound must be reached, and never exceeded, in
    every scenario and stage, over a run of solves."""
    cfg = mpc.config
    path = StraightPath(np.array([0.03, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 0.05)
    p, v, previous = np.zeros(3), np.zeros(3), np.zeros(3)
    mpc.reset()
    largest = 0.0
    # Tolerances: the solver's, 1e-6 in mN² on |u|² − bound², far below 1e-6 relative.
    for _ in range(12):
        pref, vref = horizon_reference(path, path.project(p), 1.0, cfg.horizon, cfg.dt_s)
        sol = mpc.solve(p, v, pref, vref, normal_load_N=0.3)
        assert sol.success, sol.status
        norms = np.linalg.norm(sol.forces_N, axis=2)
        assert norms.max() <= cfg.u_max_N * (1 + 1e-6)
        assert _slews(sol.forces_N, previous).max() <= cfg.du_max_N * (1 + 1e-6)
        largest = max(largest, float(norms.max()))
        previous = sol.force_N
        p, v = plant_step(p, v, sol.force_N, 1.4 * cfg.friction_nominal, cfg, cfg.dt_s)
    assert largest >= cfg.u_max_N * (1 - 1e-4)  # the bound was active


def test_predictions_match_the_finely_integrated_physics(mpc: RobustMPC) -> None:
    """Each scenario's predicted path against the same forces integrated at 0.1 ms with that
    scenario's friction. Backward Euler at Δt misses each step's velocity transient, at most
    τ·|Δv| with τ = m/(µN·min slope of the friction law) the relaxation time."""
    cfg = mpc.config
    path = _arc()
    pref, vref = horizon_reference(path, 0.0, 1.0, cfg.horizon, cfg.dt_s)
    p0 = path.point(0.0) + np.array([0.002, 0.0, 0.001])
    v0 = np.array([0.001, 0.002, 0.0])
    mpc.reset()
    sol = mpc.solve(p0, v0, pref, vref, previous_force_N=np.array([0.003, 0.0, 0.0]))
    assert sol.success, sol.status
    eps = cfg.friction_smoothing_m_s
    for j, (scale, _push) in enumerate(cfg.scenarios):
        mu = scale * cfg.friction_nominal
        p, v = p0, v0
        errors = []
        for k in range(cfg.horizon):
            p, v = plant_step(p, v, sol.forces_N[j, k], mu, cfg, cfg.dt_s, step_s=1e-4)
            errors.append(np.linalg.norm(p - sol.predicted_positions_m[j, k + 1]))
        velocities = sol.predicted_velocities_m_s[j]
        top = float(np.linalg.norm(velocities, axis=1).max())
        tau = cfg.mass_kg / (mu * cfg.normal_load_N * eps**2 / (top**2 + eps**2) ** 1.5)
        bound = np.cumsum(tau * np.linalg.norm(np.diff(velocities, axis=0), axis=1))
        assert np.all(np.array(errors) <= bound + 1e-7)


@pytest.mark.parametrize("path", [_line(), _arc()], ids=["line", "arc"])
def test_closed_loop_reaches_the_goal_and_stops(mpc: RobustMPC, path: StraightPath) -> None:
    """True friction 1.4 µ_nom, start 2 mm off the path, goal 50 mm along it."""
    start = path.point(0.0) + np.array([0.0, 0.0, 0.002])
    run = run_closed_loop(mpc, path, 1.0, 400, friction_scale=1.4, start_m=start)
    assert all(s.success for s in run.solutions)
    goal = path.point(1.0)
    assert np.linalg.norm(run.positions_m[-1] - goal) < ACCURACY_M
    # Stopped, no sustained oscillation: over the last 2 s the speed stays under 1 % of the
    # cruise speed and the capsule moves less than 5 % of the accuracy target.
    assert np.linalg.norm(run.velocities_m_s[-20:], axis=1).max() < 0.01 * CRUISE_M_S
    assert np.ptp(run.positions_m[-20:], axis=0).max() < 0.05 * ACCURACY_M
    # It follows the path on the way: once off the start, within the 2 mm it started off.
    lateral = [np.linalg.norm(p - path.point(path.project(p))) for p in run.positions_m[20:]]
    assert max(lateral) < 0.002


def _overshoot(config: MPCConfig, friction_scale: float) -> tuple[float, float]:
    """Greatest distance past a goal 10 mm along a line, and the spread over the last 1.5 s."""
    path = StraightPath(np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.01)
    run = run_closed_loop(RobustMPC(config), path, 1.0, 60, friction_scale=friction_scale)
    along = run.positions_m[:, 0] - 0.01
    return float(along.max()), float(np.ptp(along[-15:]))


def test_robust_overshoots_less_than_nominal_at_low_friction() -> None:
    """Near-Coulomb friction (ε = 1 mm/s, plain dragging) and the true friction at the low
    end (0.5 µ_nom): the nominal MPC pushes as if µ_nom held, the capsule lurches past the
    goal and keeps oscillating; the robust one plans for the low scenario and arrives."""
    nominal, nominal_spread = _overshoot(
        _config(friction_smoothing_m_s=0.001, solver="ipopt", friction_scales=(1.0,)), 0.5
    )
    robust, robust_spread = _overshoot(_config(friction_smoothing_m_s=0.001, solver="ipopt"), 0.5)
    assert nominal > ACCURACY_M and nominal_spread > ACCURACY_M
    assert robust < 0.1 * ACCURACY_M and robust_spread < 0.1 * ACCURACY_M


def test_rolling_friction_leaves_no_overshoot_to_remove() -> None:
    """The honest counterpart: at the default (RRMA, ε = 25 mm/s) the friction is
    viscous-like and neither controller overshoots by more than a tenth of the target."""
    nominal, _ = _overshoot(_config(friction_scales=(1.0,)), 0.5)
    robust, _ = _overshoot(_config(), 0.5)
    assert nominal < 0.1 * ACCURACY_M
    assert robust < 0.1 * ACCURACY_M


def test_warm_start_reduces_iterations() -> None:
    """The same 30 states of a closed loop, solved warm (in sequence) and cold (each after a
    reset, with the same previous force), by ipopt. (The default Gauss–Newton SQP converges
    in about 2 iterations either way, from a start that satisfies the dynamics; warm, its QPs
    start from the last active set instead: see the module docstring.)"""
    mpc = RobustMPC(_config(solver="ipopt"))
    cfg = mpc.config
    path = _arc()
    start = path.point(0.0) + np.array([0.0, 0.0, 0.002])
    run = run_closed_loop(mpc, path, 1.0, 30, start_m=start)
    warm = sum(s.iterations for s in run.solutions[1:])
    cold = 0
    for k in range(1, 30):
        p, v = run.positions_m[k], run.velocities_m_s[k]
        pref, vref = horizon_reference(path, path.project(p), 1.0, cfg.horizon, cfg.dt_s)
        mpc.reset()
        sol = mpc.solve(p, v, pref, vref, previous_force_N=run.forces_N[k - 1])
        assert sol.success
        cold += sol.iterations
    assert warm < cold


def test_solver_failure_returns_a_flagged_fallback(
    mpc: RobustMPC, capfd: pytest.CaptureFixture[str]
) -> None:
    """A previous force of 200 mN cannot be brought within u_max by one slew step: every
    solver fails, quietly, and the fallback lowers the force by Δu_max (capped at u_max)."""
    cfg = mpc.config
    path = _line()
    pref, vref = horizon_reference(path, 0.0, 1.0, cfg.horizon, cfg.dt_s)
    previous = np.array([0.2, 0.0, 0.0])
    mpc.reset()
    sol = mpc.solve(path.point(0.0), np.zeros(3), pref, vref, previous_force_N=previous)
    assert not sol.success
    assert sol.status.startswith("fallback")
    assert np.isnan(sol.cost)
    # The whole plan ramps down: u_max now (200 mN less Δu_max, capped), then Δu_max less
    # every stage, to zero and no further, along the previous force. (Floating point: the
    # stages are built by repeated subtraction of 10 mN.)
    stages = np.arange(cfg.horizon)
    ramp = np.maximum(min(0.2 - cfg.du_max_N, cfg.u_max_N) - stages * cfg.du_max_N, 0.0)
    assert ramp[-1] == 0.0  # the horizon is long enough to reach zero
    expected = ramp[:, None] * np.array([1.0, 0.0, 0.0])
    for plan in sol.forces_N:
        np.testing.assert_allclose(plan, expected, rtol=0.0, atol=1e-15)
    np.testing.assert_allclose(sol.force_N, expected[0], rtol=0.0, atol=1e-15)
    assert capfd.readouterr().out == ""
    # The next, feasible, solve starts afresh and succeeds.
    sol = mpc.solve(path.point(0.0), np.zeros(3), pref, vref, previous_force_N=np.zeros(3))
    assert sol.success


class _FailingSolver:
    """Stands in for a casadi solver that never converges (returns its start, unsuccessful)."""

    def __call__(self, **kwargs: Any) -> dict[str, Any]:
        x0 = np.asarray(kwargs["x0"], dtype=float)
        return {"x": x0, "lam_x": np.zeros_like(x0), "lam_g": kwargs["lam_g0"], "f": 0.0}

    def stats(self) -> dict[str, Any]:
        return {"success": False, "return_status": "Maximum_Iterations_Exceeded", "iter_count": 1}


def test_a_solver_that_keeps_failing_brings_the_force_to_rest(
    mpc: RobustMPC, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Solve after solve failing, each fallback starts from the last one's force: the force on
    the capsule falls by Δu_max per solve to zero and stays there (it must not hold a push
    with no solver deciding it)."""
    cfg = mpc.config
    monkeypatch.setattr(mpc, "_solver", _FailingSolver())
    monkeypatch.setattr(mpc, "_rescue", _FailingSolver())
    path = _line()
    pref, vref = horizon_reference(path, 0.0, 1.0, cfg.horizon, cfg.dt_s)
    mpc.reset()
    start = np.array([0.0, 0.03, -0.04])  # 50 mN, at u_max
    sol = mpc.solve(path.point(0.0), np.zeros(3), pref, vref, previous_force_N=start)
    magnitudes = [float(np.linalg.norm(sol.force_N))]
    for _ in range(9):
        sol = mpc.solve(path.point(0.0), np.zeros(3), pref, vref)  # its own last force
        assert not sol.success
        magnitudes.append(float(np.linalg.norm(sol.force_N)))
    # 40, 30, 20, 10 mN, then zero (floating point: repeated subtraction of 10 mN).
    expected = np.maximum(cfg.u_max_N - cfg.du_max_N * np.arange(1, 11), 0.0)
    np.testing.assert_allclose(magnitudes, expected, rtol=0.0, atol=1e-15)
    np.testing.assert_array_equal(sol.force_N, np.zeros(3))


def test_push_scenarios_branch_the_tree() -> None:
    """Friction × push: 3 × 3 scenarios; under one shared first force, a push along the
    direction of travel is predicted to carry the capsule further, one against it less."""
    cfg = _config(friction_scales=(0.5, 1.0, 2.0), disturbance_N=(-0.005, 0.0, 0.005))
    controller = RobustMPC(cfg)
    assert controller.scenario_count == 9
    path = _line()
    pref, vref = horizon_reference(path, 0.0, 1.0, cfg.horizon, cfg.dt_s)
    sol = controller.solve(path.point(0.0), np.zeros(3), pref, vref)
    assert sol.success, sol.status
    direction = (pref[-1] - pref[0]) / np.linalg.norm(pref[-1] - pref[0])
    after_one_step = (sol.predicted_positions_m[:, 1] - pref[0]) @ direction
    for i in range(3):  # within each friction, ordered by the push
        against, none, along = after_one_step[3 * i : 3 * i + 3]
        assert against < none < along


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 1),
        ("dt_s", 0.0),
        ("solver", "qpoases"),
        ("rescue_solver", "snopt"),
        ("friction_scales", ()),
        ("scenario_weights", (1.0, 1.0)),
        ("u_max_N", -0.05),
        ("warm_start", "sideways"),
    ],
)
def test_config_rejects_bad_values(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        MPCConfig(**{field: value})  # type: ignore[arg-type]


def test_solve_rejects_bad_input(mpc: RobustMPC) -> None:
    n = mpc.config.horizon
    good = np.zeros((n + 1, 3))
    with pytest.raises(ValueError, match="reference_positions_m"):
        mpc.solve(np.zeros(3), np.zeros(3), np.zeros((n, 3)), good)
    with pytest.raises(ValueError, match="position_m"):
        mpc.solve(np.array([np.nan, 0.0, 0.0]), np.zeros(3), good, good)
    with pytest.raises(ValueError, match="normal_load_N"):
        mpc.solve(np.zeros(3), np.zeros(3), good, good, normal_load_N=-1.0)
