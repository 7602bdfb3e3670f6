"""``capnav bench mpc``: the robust MPC's solve time on a closed loop, and what it runs on.

The loop is the MPC's own test bench: a capsule obeying the MPC's translational model, but
with a "true" friction between the scenarios (1.4 × µ_nom) and integrated finely (implicit
Euler at 1 ms, 100 sub-steps per control step), is driven to a goal 50 mm along an arc
(radius 40 mm), from 2.8 mm off the path, by :class:`algorithms.mpc.RobustMPC` tracking
:func:`algorithms.reference.horizon_reference`. The arc turns the reference a little every
step, so no two solves are the same problem translated (on a straight line, after the first
metre of cruise, they are, and the warm start is then already optimal). Only the solve is
timed. The plant, the paths and the loop are public so the tests run the same loop.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from algorithms.mpc import MPCConfig, MPCSolution, RobustMPC
from algorithms.reference import horizon_reference
from drivers.clock import perf_seconds

FloatArray = NDArray[np.float64]


class StraightPath:
    """A straight path of ``length_m`` from ``start`` along ``direction`` (s ∈ [0, 1])."""

    def __init__(self, start: FloatArray, direction: FloatArray, length_m: float) -> None:
        self._start = np.asarray(start, dtype=float)
        d = np.asarray(direction, dtype=float)
        self._dir = d / np.linalg.norm(d)
        self._length = float(length_m)

    @property
    def length_m(self) -> float:
        return self._length

    def point(self, s: float) -> FloatArray:
        return self._start + (s * self._length) * self._dir

    def tangent(self, s: float) -> FloatArray:
        return self._dir.copy()

    def project(self, position: FloatArray) -> float:
        """The s of the path point nearest ``position``."""
        along = float(np.dot(np.asarray(position) - self._start, self._dir))
        return min(max(along / self._length, 0.0), 1.0)


class ArcPath:
    """A horizontal circular arc: centre, radius, from angle 0 through ``angle_rad``."""

    def __init__(self, centre: FloatArray, radius_m: float, angle_rad: float) -> None:
        self._c = np.asarray(centre, dtype=float)
        self._r = float(radius_m)
        self._a = float(angle_rad)

    @property
    def length_m(self) -> float:
        return self._r * self._a

    def point(self, s: float) -> FloatArray:
        th = s * self._a
        return self._c + self._r * np.array([math.cos(th), math.sin(th), 0.0])

    def tangent(self, s: float) -> FloatArray:
        th = s * self._a
        return np.array([-math.sin(th), math.cos(th), 0.0])

    def project(self, position: FloatArray) -> float:
        """The s of the path point nearest ``position`` (for points near the arc)."""
        d = np.asarray(position) - self._c
        th = math.atan2(d[1], d[0])
        return min(max(th / self._a, 0.0), 1.0)


def plant_step(
    position_m: FloatArray,
    velocity_m_s: FloatArray,
    force_N: FloatArray,
    friction_coefficient: float,
    config: MPCConfig,
    duration_s: float,
    step_s: float = 1e-3,
    push_N: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Integrate the capsule's translation under a constant force for ``duration_s``.

    m v̇ = F + push − µN v/√(|v|² + ε²) − c v, by implicit Euler at ``step_s``: the new
    velocity is parallel to b = (m/h) v + F + push, and its magnitude σ solves the scalar
    monotone equation (m/h + c) σ + µN σ/√(σ² + ε²) = |b|, by Newton from below the root
    (the left side is concave in σ, so the iterates rise monotonically to it).
    """
    m, eps, c = config.mass_kg, config.friction_smoothing_m_s, config.damping_Ns_per_m
    mu_n = friction_coefficient * config.normal_load_N
    a = m / step_s + c
    p = np.array(position_m, dtype=float)
    v = np.array(velocity_m_s, dtype=float)
    load = np.array(force_N, dtype=float) + (0.0 if push_N is None else np.asarray(push_N))
    for _ in range(max(1, round(duration_s / step_s))):
        b = (m / step_s) * v + load
        nb = math.sqrt(float(b @ b))
        if nb > 0.0:
            # Both are lower bounds of the root: friction at most µN, and at most µN σ/ε.
            sigma = max((nb - mu_n) / a, nb / (a + mu_n / eps), 0.0)
            for _it in range(100):
                root = math.sqrt(sigma * sigma + eps * eps)
                residual = a * sigma + mu_n * sigma / root - nb
                delta = residual / (a + mu_n * eps * eps / (root * root * root))
                sigma -= delta
                if abs(delta) <= 1e-12 * max(sigma, eps):
                    break
            v = (sigma / nb) * b
        else:
            v = np.zeros(3)
        p = p + step_s * v
    return p, v


@dataclass
class LoopRun:
    """The record of one closed-loop run (SI units; one row per control step)."""

    positions_m: FloatArray
    velocities_m_s: FloatArray
    forces_N: FloatArray
    solutions: list[MPCSolution] = field(repr=False)
    solve_s: FloatArray = field(repr=False)


def run_closed_loop(
    mpc: RobustMPC,
    path: StraightPath | ArcPath,
    s_goal: float,
    steps: int,
    friction_scale: float = 1.4,
    start_m: FloatArray | None = None,
    cruise_speed_m_s: float = 0.003,
) -> LoopRun:
    """Drive the plant (true µ = ``friction_scale`` × µ_nom) to ``s_goal`` for ``steps``."""
    cfg = mpc.config
    mu_true = friction_scale * cfg.friction_nominal
    p = path.point(0.0) if start_m is None else np.asarray(start_m, dtype=float)
    v = np.zeros(3)
    mpc.reset()
    positions, velocities, forces, solutions, times = [p], [v], [], [], []
    for _ in range(steps):
        s_now = path.project(p)
        pref, vref = horizon_reference(
            path, s_now, s_goal, cfg.horizon, cfg.dt_s, cruise_speed_m_s=cruise_speed_m_s
        )
        t0 = perf_seconds()
        sol = mpc.solve(p, v, pref, vref)
        times.append(perf_seconds() - t0)
        p, v = plant_step(p, v, sol.force_N, mu_true, cfg, cfg.dt_s)
        positions.append(p)
        velocities.append(v)
        forces.append(sol.force_N)
        solutions.append(sol)
    return LoopRun(
        positions_m=np.array(positions),
        velocities_m_s=np.array(velocities),
        forces_N=np.array(forces),
        solutions=solutions,
        solve_s=np.array(times),
    )


def bench_mpc(n_solves: int = 300, solver: str | None = None) -> dict[str, Any]:
    """Solve-time figures of the robust MPC on the closed loop (module docstring).

    Parameters
    ----------
    n_solves : int
        Control steps (solves) to time; at the defaults 300 steps (30 s) take the capsule
        to the goal 50 mm along the arc (it arrives after about 28 s).
    solver : str, optional
        One of :data:`algorithms.mpc.SOLVERS`; ``None``: the default.

    Returns
    -------
    dict
        ``solver``, ``scenarios``, ``horizon``, ``solve_ms_median``, ``solve_ms_p99``,
        ``solve_ms_max``, ``solve_ms_first`` (the cold start), ``failures``,
        ``iterations_median``, ``rescues`` (solves the rescue solver finished), ``build_s``
        (building the NLP and its solvers), ``final_error_mm`` (to the goal, at the end).
    """
    if not isinstance(n_solves, int) or n_solves < 2:
        raise ValueError(f"n_solves: expected an integer >= 2, got {n_solves!r}")
    config = MPCConfig() if solver is None else MPCConfig(solver=solver)
    t0 = perf_seconds()
    mpc = RobustMPC(config)
    build_s = perf_seconds() - t0
    path = ArcPath(np.array([0.0, 0.0, 0.1]), 0.04, 1.25)
    start = path.point(0.0) + np.array([0.002, 0.0, 0.002])
    run = run_closed_loop(mpc, path, 1.0, n_solves, start_m=start)
    ms = np.sort(run.solve_s * 1e3)
    return {
        "schema": "capnav.bench.mpc/1",
        "solver": config.solver,
        "scenarios": mpc.scenario_count,
        "horizon": config.horizon,
        "solve_ms_median": float(np.median(ms)),
        "solve_ms_p99": float(np.percentile(ms, 99)),
        "solve_ms_max": float(ms[-1]),
        "solve_ms_first": float(run.solve_s[0] * 1e3),
        "failures": sum(not s.success for s in run.solutions),
        "rescues": sum(s.success and s.solver != config.solver for s in run.solutions),
        "iterations_median": float(statistics.median(s.iterations for s in run.solutions)),
        "build_s": build_s,
        "final_error_mm": float(np.linalg.norm(run.positions_m[-1] - path.point(1.0)) * 1e3),
    }
