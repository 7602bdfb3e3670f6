"""Robust multi-stage MPC for trajectory following: the desired magnetic force on the capsule.

The controller (ref §8) predicts the capsule's translation over ``N`` steps of ``Δt`` for a
small tree of scenarios of the uncertain friction (and, optionally, a push along the path),
and picks the force that tracks a reference best on the weighted average of the scenarios.
The first force is shared by all scenarios (non-anticipativity: it is applied before we
learn which scenario is true); the later ones may differ per scenario (robust horizon 1).
The problem is built once in CasADi, with the state, the reference and the previous force as
parameters, and every solve is warm-started from the previous solution.

Model [A/D]
-----------
Translation in 3-D, with the desired magnetic force ``u`` (3-D) as the input::

    m (v_{k+1} − v_k)/Δt = u_k − µ_j N v_{k+1}/√(|v_{k+1}|² + ε²) − c v_{k+1} + d_j t̂
    p_{k+1} = p_k + Δt v_{k+1}

- **3-D rather than along-path (s, e)** [A]: the force the actuator must make is 3-D, the
  path bends, and the caller's reference is in the world frame; the (s, e) model would need
  the path's moving frame inside the NLP. The lateral error is tracked by the same position
  cost. (Not measured against the (s, e) form; with the implicit step below the 3-D form
  solves in 1–2 SQP iterations; its one hard regime, near-Coulomb friction, comes from the
  friction law, not from the coordinates.)
- **Implicit (backward) Euler in the velocity** [D]: the capsule's velocity relaxes to the
  force balance in m/(µN/ε) = 25 ms at the defaults (1 ms with ε = 1 mm/s), far shorter
  than Δt = 0.1 s, so explicit Euler is unstable (Δt·µN/(mε) = 4–100 ≫ 2). The implicit
  step is exact in the quasi-static limit the capsule lives in (ref §5: "inertia is
  negligible") yet keeps the inertia of a lurch past the friction threshold. It costs
  nothing: in multiple shooting v_{k+1} is a decision variable anyway. The position uses
  the new velocity, which is exact once the velocity has relaxed (a few ms into the step).
- **Friction ε = 25 mm/s by default** [D]: under RRMA the contact slips tangentially at
  ωR as the capsule rocks, so the axial Coulomb friction becomes µN·v/√(v² + (ωR)²) (ref §4).
  Averaged over a ±90°, 1 Hz rocking of the R = 8 mm capsule, its fraction of µN is
  0.026, 0.056, 0.098, 0.167 at 0.5, 1.25, 2.5, 5 mm/s (the 0.10 of ref §4 at 2.5 mm/s),
  which is µN·v/√(v² + ε²) with ε = 19, 22, 25, 30 mm/s: we take 25 mm/s. ``friction_nominal``
  is therefore the Coulomb coefficient of the contact (dry PVC 0.2–0.4, wet tissue ≤ 0.05;
  default 0.1 between them), not an already "cut" one. For plain dragging (DMA) or tissue
  that co-rotates, ε is a numerical smoothing of Coulomb friction: below ~5 mm/s only ipopt
  solves it, and not once µN grows (trajectory following uses 5 mm/s and lets its friction
  estimate make up for the creep the smoothing allows near rest). In the
  viscous-like regime v ≪ ε the uncertainty of µ and of ε are the same uncertainty (of
  µN/ε), so the friction scenarios cover both.
- **Mass, load, drag** [A]: m = 10 g (simulators.parameters: the ring plus the shell);
  N = 0.1 N, the capsule's weight, overridable per solve (the actuator's attraction adds to
  it); no tissue drag (c = 0) in the dry tube. The wall's normal reaction and gravity are
  not modelled: the reference runs along the lumen, and the lateral error is a tracking
  cost, not a constraint (the lumen-radius bound of ref §8 is left out: it would only bind
  where the tracking has already failed, and a hard state bound can make the problem
  infeasible after a disturbance).

Scenario tree [A]
-----------------
Scenarios are the product ``friction_scales × disturbance_N`` (scenario index
``i_friction·len(disturbance_N) + i_disturbance``): µ_j = scale·µ_nom (ref §5: ×{0.5, 1, 2})
and a push d_j along t̂, the reference's direction of travel (peristalsis, ref §5). Weights
are uniform unless given. Robust horizon 1: ``u_0`` is one shared variable in the NLP, so
non-anticipativity holds by construction (fatrop's stagewise layout has one ``u_0`` per
scenario and equality constraints instead).

Cost and constraints [A]
------------------------
Σ_j w_j { Σ_{k=1..N} q_p,k |p_k − p_ref,k|² + q_v,k |v_k − v_ref,k|²
+ Σ_{k=0..N−1} r |u_k|² + r_Δ |u_k − u_{k−1}|² }, with the stage weights multiplied by
``terminal_factor`` at k = N. Internally positions are in mm, velocities in mm/s and forces
in mN (all O(1)); the weights are per mm², per (mm/s)² and per mN². |u_k| ≤ u_max and
|u_k − u_{k−1}| ≤ Δu_max are smooth norm constraints (|·|² ≤ bound², convex), plus a box
±2 u_max on each component (never active; it keeps every QP subproblem bounded, and being
looser than the norm it never coincides with it, which would make active-set QPs cycle);
u_{−1} is the previous force. The reference's row 0 is not tracked (the state is given).

Warm start [D, measured]
------------------------
The last solution's forces and multipliers start the next solve, and the states are
re-simulated from the measured state with the NLP's own implicit step, so the start
satisfies the dynamics exactly. That matters: after a push changed the velocity, the last
plan's states violate the dynamics and the Gauss–Newton SQP then failed or took seconds.
The forces are *held* (``warm_start="hold"``), not shifted a stage (``"shift"``, also
available). On the bench below the reference restarts at the capsule's projection every
solve, so the last plan, translated with the capsule, is closer to the new optimum than the
plan one stage on: hold 2.0 ms median / 2 iterations, shift 2.6 ms / 3 (ipopt: 3.6 vs
4.1 ms). The follower's reference runs on by its own profile instead
(:mod:`algorithms.trajectory_following`); there the choice was not measured apart.
A cold start (after :meth:`RobustMPC.reset` or a failure) holds the previous force, its
states simulated the same way. Against it, on the same 300 states of the bench: the SQP
needs 2 iterations either way, but its QPs start from the last active set, 2.0 ms warm vs
3.95 ms cold (median); ipopt needs 3 iterations warm vs 4 cold (3.9 vs 4.0 ms).

Solvers [D, measured]
---------------------
``capnav bench mpc`` (:func:`server.commands.bench_mpc.bench_mpc`): 300 closed-loop solves
on a 50 mm arc (radius 40 mm), starting 2.8 mm off the path, true friction 1.4 µ_nom,
S = 3, N = 15, the default config otherwise; median over 3 runs of each figure; one core of
the 2-vCPU development VM, Python 3.11, casadi 3.8.2. "Rescue" is ``rescue_solver``.

==================  ======  ========  ======  ======  =======  ==========  ==========
solver              rescue  median    p99     max     cold     iterations  failures
==================  ======  ========  ======  ======  =======  ==========  ==========
``sqp-qrqp``        ipopt   1.99 ms   3.3 ms  24 ms   5.1 ms   2           0
``sqp-qrqp``        —       1.96 ms   3.3 ms  19 ms   5.0 ms   2           0
``sqp-osqp``        —       2.61 ms   6.9 ms  28 ms   6.6 ms   2           0
``ipopt``           —       3.62 ms   9.4 ms  49 ms   4.6 ms   3           0
``fatrop``          —       6.19 ms   16 ms   33 ms   8.3 ms   4           0
==================  ======  ========  ======  ======  =======  ==========  ==========

Reliability, on 12 closed loops of 25 s (straight and curved paths, N = 0.05–0.3 N, true
µ = 0.5–2 µ_nom, a 5–30 mN push of 3 s in either direction; 3000 solves): ``sqp-qrqp`` with
the ipopt rescue 0 failures, median 1.9 ms, p99 7.9 ms, max 102 ms; ``sqp-qrqp`` alone
3 failures; ``ipopt`` alone 4 failures (at 50 iterations), median 3.7 ms, p99 10.9 ms;
``sqp-osqp`` 0 failures but p99 48 ms. Hence the default: ``sqp-qrqp``, rescued by ipopt.

- ``sqp-qrqp`` (default): casadi's ``sqpmethod`` with its active-set ``qrqp`` and a
  Gauss–Newton Hessian (the cost's, plus the curvature of the convex force bounds; the
  friction's curvature is left out, so every QP is convex without regularisation; with the
  exact Hessian and ``convexify_strategy=regularize`` it converged far less often).
  qrqp takes every nonzero multiplier it is given as active: ipopt's tiny interior-point
  multipliers (after a rescue) made it iterate for seconds, hence ``min_lam`` 1e-6.
- ``sqp-osqp``: the same SQP with OSQP (ADMM, warm-started primal and dual).
- ``ipopt``: interior point, exact Hessian, ``warm_start_init_point`` with µ_init 1e-4;
  the rescue runs with a wall-time cap (``rescue_time_limit_s``).
- ``fatrop``: the structure-exploiting interior point, on a stagewise layout (states
  p, v, u_{k−1} of every scenario; controls u and the new velocity w of every scenario;
  ``structure_detection="auto"``). Slower here than the general solvers.
- qpOASES is not offered (it prints a licence banner and is 10× slower, reference/stack.md);
  casadi's ``daqp`` took 90 ms and ``proxqp`` failed inside this SQP.
A solver's failure is not an exception: the solve returns the previous force, reduced by
Δu_max toward zero, flagged ``success=False``, and the next solve starts cold.

Near-Coulomb friction (ε ≈ 1 mm/s, plain dragging) [measured; a limitation]
--------------------------------------------------------------------------
With ε = 1 mm/s the friction is nearly a step in v and the NLP is much harder: on the same
bench the Gauss–Newton SQP fails every solve (the rescue makes it 4.5 ms median, 20 ms p99;
use ``solver="ipopt"`` there: 4.5 ms, 8.9 ms), cold solves of random states often fail, and
fatrop fails. The control is also slow: the force that is safe in the low-friction scenario
(the capsule would lurch several mm in one step above 0.5 µ_nom N) barely moves a capsule
whose friction is 1.4 µ_nom, which then creeps at ~0.4 mm/s. A robust controller for that
regime would need an online friction estimate to narrow the scenarios.

Nominal vs robust [measured]
----------------------------
With the true friction at the low end (0.5 µ_nom): at the default ε = 25 mm/s the nominal
(one-scenario) MPC overshoots a goal by 0.005 mm and the robust one by 0.001 mm — both
negligible, because the rolling friction is viscous-like and the closed loop overdamped.
At ε = 1 mm/s the nominal MPC lurches and keeps oscillating ±4 mm about the goal, while the
robust one arrives with 0.02 mm of overshoot (tests/test_mpc.py checks this case).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

SOLVERS: tuple[str, ...] = ("sqp-qrqp", "sqp-osqp", "ipopt", "fatrop")
"""Solver names :class:`MPCConfig` accepts; the first is the default."""

_SQP_ITERATIONS = 10
"""Default iteration cap of the SQP solvers."""
_IP_ITERATIONS = 50
"""Default iteration cap of the interior-point solvers."""
_RESCUE_ITERATIONS = 100
"""Iteration cap of the rescue solver."""
_QRQP_ITERATIONS = 60
"""Iteration cap of one qrqp QP."""
_QRQP_MIN_LAMBDA = 1e-6
"""Multipliers below this (in the NLP's cost units, O(1) and up) count as inactive."""

_BOX_FACTOR = 2.0
"""The box on each force component, × u_max: loose enough never to be active together with
the norm bound (coinciding active constraints make active-set QP solvers cycle), tight enough
to keep every QP subproblem bounded."""

_MM = 1e3
"""Metres → millimetres (and m/s → mm/s); N → mN uses the same factor."""


@dataclass(frozen=True)
class MPCConfig:
    """Everything the robust MPC is built from; immutable once built.

    Physical values are SI (kg, s, N, m/s). The cost weights are per mm², per (mm/s)² and
    per mN², because the NLP works in those units.
    """

    horizon: int = 15
    """Prediction steps N [A: ref §8 suggests 10–20]."""
    dt_s: float = 0.1
    """Step Δt [A: ref §8, the 10 Hz loop]."""
    mass_kg: float = 0.010
    """[D] capsule mass (simulators.parameters.PhysicsParams.capsule_mass_g)."""
    normal_load_N: float = 0.1
    """[A] wall load N: the capsule's weight 0.098 N; overridable per solve."""
    friction_nominal: float = 0.1
    """[A] nominal Coulomb coefficient µ_nom of the contact (PVC 0.2–0.4, tissue ≤ 0.05)."""
    friction_smoothing_m_s: float = 0.025
    """[D] ε of the friction law µN·v/√(|v|² + ε²): the roll's slip speed under RRMA (see the
    module docstring); 0.5–2 mm/s for plain dragging."""
    damping_Ns_per_m: float = 0.0
    """[A] viscous tissue drag c (zero in the dry tube)."""
    friction_scales: tuple[float, ...] = (0.5, 1.0, 2.0)
    """[A] µ_j/µ_nom of the friction scenarios (ref §5)."""
    scenario_weights: tuple[float, ...] | None = None
    """Weights w_j of the scenarios (normalised); ``None``: uniform."""
    disturbance_N: tuple[float, ...] = (0.0,)
    """[A] pushes along the reference's direction of travel, one scenario branch each."""
    u_max_N: float = 0.05
    """[A] most force the actuator can make at the capsule (ref §8: 40–60 mN at ~15 cm)."""
    du_max_N: float = 0.01
    """[A] most change of force per step (the arm moves the actuator a few mm per step)."""
    q_position: float = 1.0
    """[A] position tracking weight, per mm²."""
    q_velocity: float = 0.1
    """[A] velocity tracking weight, per (mm/s)²."""
    r_force: float = 1e-4
    """[A] force weight, per mN² (small: the force that overcomes friction is needed, and a
    large weight would make the capsule lag)."""
    r_slew: float = 1e-2
    """[A] force-change weight, per mN² (smooths the actuator's motion)."""
    terminal_factor: float = 10.0
    """[A] multiplier of the tracking weights at the last step."""
    solver: str = "sqp-qrqp"
    """One of :data:`SOLVERS`."""
    warm_start: str = "hold"
    """How the last solution starts the next solve: ``"hold"`` its forces as they were, or
    ``"shift"`` them a stage earlier (module docstring: hold converges faster here)."""
    max_iterations: int | None = None
    """Iteration cap of the solver; ``None``: 10 for the SQP solvers (which take 1–5 when
    they converge; failing fast leaves time for the rescue), 50 for the interior-point ones."""
    rescue_solver: str | None = "ipopt"
    """Solver tried, from the same start, when ``solver`` fails; ``None`` (or ``solver``
    itself): none."""
    rescue_time_limit_s: float = 0.05
    """Wall-time cap of the rescue solve (ipopt only)."""
    tolerance: float = 1e-6
    """Primal/dual tolerance, in the NLP's units (mm, mm/s, mN)."""
    scenarios: tuple[tuple[float, float], ...] = field(init=False, repr=False)
    """(friction scale, disturbance N) of each scenario, in scenario order."""
    weights: tuple[float, ...] = field(init=False, repr=False)
    """Normalised scenario weights, in scenario order."""

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"MPCConfig.{name}: expected a positive number, got {value!r}")

        def non_negative(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"MPCConfig.{name}: expected a number >= 0, got {value!r}")

        if not isinstance(self.horizon, int) or self.horizon < 2:
            raise ValueError(f"MPCConfig.horizon: expected an integer >= 2, got {self.horizon!r}")
        for name in ("dt_s", "mass_kg", "normal_load_N", "friction_nominal",
                     "friction_smoothing_m_s", "u_max_N", "du_max_N", "q_position",
                     "terminal_factor", "tolerance", "rescue_time_limit_s"):  # fmt: skip
            positive(name)
        for name in ("damping_Ns_per_m", "q_velocity", "r_force", "r_slew"):
            non_negative(name)
        if not self.friction_scales or any(
            not (math.isfinite(s) and s > 0) for s in self.friction_scales
        ):
            raise ValueError(
                f"MPCConfig.friction_scales: expected positive numbers, got {self.friction_scales}"
            )
        if not self.disturbance_N or any(not math.isfinite(d) for d in self.disturbance_N):
            raise ValueError(
                f"MPCConfig.disturbance_N: expected finite numbers, got {self.disturbance_N}"
            )
        scenarios = tuple(
            (float(s), float(d))
            for s, d in itertools.product(self.friction_scales, self.disturbance_N)
        )
        if self.scenario_weights is None:
            weights = tuple(1.0 / len(scenarios) for _ in scenarios)
        else:
            if len(self.scenario_weights) != len(scenarios) or any(
                not (math.isfinite(w) and w > 0) for w in self.scenario_weights
            ):
                raise ValueError(
                    f"MPCConfig.scenario_weights: expected {len(scenarios)} positive numbers "
                    f"(friction_scales × disturbance_N), got {self.scenario_weights}"
                )
            total = float(sum(self.scenario_weights))
            weights = tuple(float(w) / total for w in self.scenario_weights)
        if self.solver not in SOLVERS:
            raise ValueError(f"MPCConfig.solver: expected one of {SOLVERS}, got {self.solver!r}")
        if self.rescue_solver is not None and self.rescue_solver not in SOLVERS:
            raise ValueError(
                f"MPCConfig.rescue_solver: expected one of {SOLVERS} or None, "
                f"got {self.rescue_solver!r}"
            )
        if self.warm_start not in ("hold", "shift"):
            raise ValueError(
                f"MPCConfig.warm_start: expected 'hold' or 'shift', got {self.warm_start!r}"
            )
        if self.max_iterations is not None and (
            not isinstance(self.max_iterations, int) or self.max_iterations < 1
        ):
            raise ValueError(
                f"MPCConfig.max_iterations: expected an integer >= 1, got {self.max_iterations!r}"
            )
        object.__setattr__(self, "scenarios", scenarios)
        object.__setattr__(self, "weights", weights)


@dataclass(frozen=True)
class MPCSolution:
    """One solve's result (SI units).

    Attributes
    ----------
    force_N : ndarray, shape (3,)
        The force to apply now: the first input, shared by all scenarios.
    forces_N : ndarray, shape (S, N, 3)
        The planned forces of every scenario (``forces_N[:, 0]`` all equal ``force_N``).
    predicted_positions_m : ndarray, shape (S, N+1, 3)
        Each scenario's predicted capsule positions, from the current one. On a fallback
        this is the current position held, not a prediction.
    predicted_velocities_m_s : ndarray, shape (S, N+1, 3)
        Each scenario's predicted velocities (held on a fallback, as above).
    success : bool
        The solver converged; ``False`` means ``force_N`` is the fallback.
    iterations : int
        Solver iterations.
    cost : float
        Optimal cost (NaN on a fallback).
    status : str
        The return status of each solver tried (``"sqp-qrqp: Solve_Succeeded"``, or the
        primary's failure then the rescue's), prefixed ``"fallback: "`` on a fallback.
    solver : str
        The solver whose solution this is (the rescue's name when it took over); empty on
        a fallback.
    """

    force_N: FloatArray
    forces_N: FloatArray
    predicted_positions_m: FloatArray
    predicted_velocities_m_s: FloatArray
    success: bool
    iterations: int
    cost: float
    status: str
    solver: str = ""


class _Builder:
    """Collects decision variables and constraints, each tagged (stage, key).

    The tags give the warm-start shift: the variable (or constraint) of stage k and key K
    starts the next solve from the previous solution's (k+1, K), where it exists.
    """

    def __init__(self) -> None:
        self.vars: list[ca.SX] = []
        self.var_tags: list[tuple[int, tuple[Any, ...]]] = []
        self.cons: list[ca.SX] = []
        self.con_tags: list[tuple[int, tuple[Any, ...]]] = []
        self.lbg: list[float] = []
        self.ubg: list[float] = []
        self.convex_rows: list[bool] = []
        self._nv = 0

    def var(self, stage: int, key: tuple[Any, ...], size: int) -> tuple[ca.SX, range]:
        sym = ca.SX.sym("z", size)
        self.vars.append(sym)
        self.var_tags += [(stage, (*key, i)) for i in range(size)]
        rows = range(self._nv, self._nv + size)
        self._nv += size
        return sym, rows

    def con(
        self,
        stage: int,
        key: tuple[Any, ...],
        expr: ca.SX,
        lb: float,
        ub: float,
        convex: bool = False,
    ) -> None:
        n = int(expr.shape[0])
        self.cons.append(expr)
        self.con_tags += [(stage, (*key, i)) for i in range(n)]
        self.lbg += [lb] * n
        self.ubg += [ub] * n
        self.convex_rows += [convex] * n


def _shift_map(tags: list[tuple[int, tuple[Any, ...]]]) -> NDArray[np.intp]:
    """For each entry, the index of the same key one stage later (or itself)."""
    where = {tag: i for i, tag in enumerate(tags)}
    return np.array(
        [where.get((stage + 1, key), i) for i, (stage, key) in enumerate(tags)], dtype=np.intp
    )


class RobustMPC:
    """The scenario-tree MPC, built once; :meth:`solve` once per control step.

    Parameters
    ----------
    config : MPCConfig, optional
        The problem and the solver; defaults to :class:`MPCConfig`.

    Notes
    -----
    Building takes about 0.1 s (symbolic derivatives, both solvers); a solve about 2 ms with
    the default solver (module docstring). Not thread-safe: one instance per control loop.
    """

    def __init__(self, config: MPCConfig | None = None) -> None:
        self._cfg = config if config is not None else MPCConfig()
        cfg = self._cfg
        self._S = len(cfg.scenarios)
        self._N = cfg.horizon
        self._nominal = int(np.argmax(cfg.weights))
        self._build()
        self.reset()

    # ----------------------------------------------------------------------------- public

    @property
    def config(self) -> MPCConfig:
        """The configuration it was built with."""
        return self._cfg

    @property
    def scenario_count(self) -> int:
        """Number of scenarios S."""
        return self._S

    def reset(self) -> None:
        """Forget the warm start and the previous force (the next solve starts cold from 0)."""
        self._warm: dict[str, FloatArray] | None = None
        self._last_force = np.zeros(3)
        self._last_direction = np.zeros(3)

    def solve(
        self,
        position_m: FloatArray,
        velocity_m_s: FloatArray,
        reference_positions_m: FloatArray,
        reference_velocities_m_s: FloatArray,
        previous_force_N: FloatArray | None = None,
        normal_load_N: float | None = None,
    ) -> MPCSolution:
        """The force to apply now, and the plan behind it.

        Parameters
        ----------
        position_m, velocity_m_s : ndarray, shape (3,)
            The capsule's estimated position (m) and velocity (m/s), world frame.
        reference_positions_m, reference_velocities_m_s : ndarray, shape (N+1, 3)
            The reference at t, t+Δt, ..., t+NΔt (row 0 is now; it is not tracked, the
            current state being given). See :func:`algorithms.reference.horizon_reference`.
        previous_force_N : ndarray, shape (3,), optional
            The force applied over the last step (for the slew limit and cost). ``None``:
            the force this controller returned last (zero after :meth:`reset`).
        normal_load_N : float, optional
            The wall load for this solve; ``None``: ``config.normal_load_N``.

        Returns
        -------
        MPCSolution
            When the solver (and the rescue) fail, a fallback flagged ``success=False``: the
            previous force reduced by Δu_max toward zero and capped at u_max.
        """
        N = self._N
        p0 = _vector(position_m, (3,), "position_m")
        v0 = _vector(velocity_m_s, (3,), "velocity_m_s")
        pref = _vector(reference_positions_m, (N + 1, 3), "reference_positions_m")
        vref = _vector(reference_velocities_m_s, (N + 1, 3), "reference_velocities_m_s")
        u_prev = (
            self._last_force.copy()
            if previous_force_N is None
            else _vector(previous_force_N, (3,), "previous_force_N")
        )
        load = self._cfg.normal_load_N if normal_load_N is None else float(normal_load_N)
        if not (math.isfinite(load) and load >= 0):
            raise ValueError(f"normal_load_N: expected a number >= 0, got {normal_load_N!r}")

        direction = pref[-1] - pref[0]
        norm = float(np.linalg.norm(direction))
        if norm > 1e-9:
            self._last_direction = direction / norm

        params = np.concatenate(
            [
                p0 * _MM,
                v0 * _MM,
                (pref * _MM).ravel(),
                (vref * _MM).ravel(),
                u_prev * _MM,
                [load],
                self._last_direction,
            ]
        )
        x0, lam_x0, lam_g0 = self._initial_guess(p0 * _MM, v0 * _MM, u_prev * _MM, load)
        solvers = [(self._cfg.solver, self._solver)]
        if self._rescue is not None:
            solvers.append((str(self._cfg.rescue_solver), self._rescue))
        iterations, statuses = 0, []
        for name, solver in solvers:
            result = solver(
                x0=x0,
                p=params,
                lbx=self._lbx,
                ubx=self._ubx,
                lbg=self._lbg,
                ubg=self._ubg,
                lam_x0=lam_x0,
                lam_g0=lam_g0,
            )
            stats = solver.stats()
            iterations += int(stats.get("iter_count", 0))
            statuses.append(f"{name}: {stats.get('return_status', 'unknown')}")
            z = np.asarray(result["x"], dtype=float).ravel()
            if stats.get("success", False) and np.all(np.isfinite(z)):
                break
        else:
            return self._fallback(p0, v0, u_prev, iterations, "; ".join(statuses))
        status = "; ".join(statuses)

        self._warm = {
            "x": z,
            "lam_x": np.asarray(result["lam_x"], dtype=float).ravel(),
            "lam_g": np.asarray(result["lam_g"], dtype=float).ravel(),
        }
        forces = z[self._idx_u] / _MM
        positions = np.empty((self._S, N + 1, 3))
        velocities = np.empty((self._S, N + 1, 3))
        positions[:, 0] = p0
        velocities[:, 0] = v0
        positions[:, 1:] = z[self._idx_p] / _MM
        velocities[:, 1:] = z[self._idx_v] / _MM
        force = forces[self._nominal, 0].copy()
        self._last_force = force
        return MPCSolution(
            force_N=force,
            forces_N=forces,
            predicted_positions_m=positions,
            predicted_velocities_m_s=velocities,
            success=True,
            iterations=iterations,
            cost=float(result["f"]),
            status=status,
            solver=name,
        )

    # ---------------------------------------------------------------------------- private

    def _fallback(
        self, p0: FloatArray, v0: FloatArray, u_prev: FloatArray, iterations: int, status: str
    ) -> MPCSolution:
        """The previous force reduced by Δu_max per step toward zero (and within u_max)."""
        cfg = self._cfg
        forces = np.empty((self._N, 3))
        u = u_prev.copy()
        for k in range(self._N):
            magnitude = float(np.linalg.norm(u))
            if magnitude > 0.0:
                u = u * (min(max(magnitude - cfg.du_max_N, 0.0), cfg.u_max_N) / magnitude)
            forces[k] = u
        self._warm = None  # a failed iterate is a poor start; the next solve starts cold
        self._last_force = forces[0].copy()
        return MPCSolution(
            force_N=forces[0].copy(),
            forces_N=np.broadcast_to(forces, (self._S, self._N, 3)).copy(),
            predicted_positions_m=np.broadcast_to(p0, (self._S, self._N + 1, 3)).copy(),
            predicted_velocities_m_s=np.broadcast_to(v0, (self._S, self._N + 1, 3)).copy(),
            success=False,
            iterations=iterations,
            cost=math.nan,
            status=f"fallback: {status}",
        )

    def _initial_guess(
        self, p0_mm: FloatArray, v0_mm: FloatArray, u_prev_mN: FloatArray, load: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """A dynamically consistent start: a plan's forces, and the states they give.

        Warm: the last solution's forces (held, or shifted a stage) and multipliers; cold:
        the previous force held, zero multipliers. Either way the states are simulated
        from the measured state with the NLP's own step, so the start satisfies the
        dynamics exactly (a start that does not, e.g. after a push changed the velocity,
        costs the SQP its fast convergence and sometimes the solve).
        """
        if self._warm is not None:
            x = self._warm["x"][self._shift_x]
            lam_x = self._warm["lam_x"][self._shift_x]
            lam_g = self._warm["lam_g"][self._shift_g]
        else:
            x = np.zeros(self._nz)
            x[self._idx_u] = u_prev_mN
            lam_x = np.zeros(self._nz)
            lam_g = np.zeros(self._ng)
        forces = x[self._idx_u]
        positions, velocities = self._rollout(p0_mm, v0_mm, forces, load)
        x[self._idx_p] = positions
        x[self._idx_v] = velocities
        if self._idx_x0.size:  # fatrop's stagewise layout carries more copies of the same
            x[self._idx_x0] = np.tile(np.concatenate([p0_mm, v0_mm, u_prev_mN]), self._S)
            x[self._idx_w] = velocities
            x[self._idx_up] = forces
        return x, lam_x, lam_g

    def _rollout(
        self, p0: FloatArray, v0: FloatArray, forces: FloatArray, load: float
    ) -> tuple[FloatArray, FloatArray]:
        """Each scenario's states under ``forces`` (S, N, 3), by the NLP's implicit step.

        In the NLP's units (mm, mm/s, mN). The new velocity is parallel to
        b = (m/Δt) v + u + d t̂; its magnitude σ solves a σ + µN σ/√(σ² + ε²) = |b|, a = m/Δt + c,
        whose left side is concave and increasing: Newton from a point left of the root
        (the larger of the Coulomb and the linear-friction estimates, both lower bounds)
        rises monotonically to it.
        """
        cfg = self._cfg
        m_dt = cfg.mass_kg / cfg.dt_s
        a = m_dt + cfg.damping_Ns_per_m
        eps = cfg.friction_smoothing_m_s * _MM
        dt = cfg.dt_s
        S, N = self._S, self._N
        positions = np.empty((S, N, 3))
        velocities = np.empty((S, N, 3))
        tx, ty, tz = (float(c) for c in self._last_direction)
        u_all = forces.tolist()
        for j, (scale, push) in enumerate(cfg.scenarios):
            mu_n = scale * cfg.friction_nominal * load * _MM
            dx, dy, dz = push * _MM * tx, push * _MM * ty, push * _MM * tz
            px, py, pz = (float(c) for c in p0)
            vx, vy, vz = (float(c) for c in v0)
            for k in range(N):
                ux, uy, uz = u_all[j][k]
                bx, by, bz = m_dt * vx + ux + dx, m_dt * vy + uy + dy, m_dt * vz + uz + dz
                nb = math.sqrt(bx * bx + by * by + bz * bz)
                if nb > 0.0:
                    sigma = max((nb - mu_n) / a, nb / (a + mu_n / eps), 0.0)
                    for _ in range(50):
                        root = math.sqrt(sigma * sigma + eps * eps)
                        residual = a * sigma + mu_n * sigma / root - nb
                        step = residual / (a + mu_n * eps * eps / (root * root * root))
                        sigma -= step
                        if abs(step) <= 1e-10 * (sigma + eps):
                            break
                    ratio = sigma / nb
                    vx, vy, vz = ratio * bx, ratio * by, ratio * bz
                else:
                    vx = vy = vz = 0.0
                px, py, pz = px + dt * vx, py + dt * vy, pz + dt * vz
                positions[j, k] = (px, py, pz)
                velocities[j, k] = (vx, vy, vz)
        return positions, velocities

    def _build(self) -> None:
        cfg = self._cfg
        S, N = self._S, self._N
        P = ca.SX.sym("P", 6 + 6 * (N + 1) + 3 + 1 + 3)
        p0, v0 = P[0:3], P[3:6]
        pref = ca.reshape(P[6 : 6 + 3 * (N + 1)], 3, N + 1)
        vref = ca.reshape(P[6 + 3 * (N + 1) : 6 + 6 * (N + 1)], 3, N + 1)
        at = 6 + 6 * (N + 1)
        u_prev, load, t_hat = P[at : at + 3], P[at + 3], P[at + 4 : at + 7]

        m_dt = cfg.mass_kg / cfg.dt_s  # N/(m/s) = mN/(mm/s): the same in the NLP's units
        eps = cfg.friction_smoothing_m_s * _MM
        u_max, du_max = cfg.u_max_N * _MM, cfg.du_max_N * _MM

        def residual(j: int, v_old: ca.SX, v_new: ca.SX, u: ca.SX) -> ca.SX:
            scale, push = cfg.scenarios[j]
            mu_n = scale * cfg.friction_nominal * load * _MM  # mN
            friction = mu_n * v_new / ca.sqrt(ca.sumsqr(v_new) + eps * eps)
            return (
                m_dt * (v_new - v_old)
                - u
                + friction
                + cfg.damping_Ns_per_m * v_new
                - push * _MM * t_hat
            )

        def tracking(k: int, p: ca.SX, v: ca.SX) -> ca.SX:
            factor = cfg.terminal_factor if k == N else 1.0
            return factor * (
                cfg.q_position * ca.sumsqr(p - pref[:, k])
                + cfg.q_velocity * ca.sumsqr(v - vref[:, k])
            )

        def effort(u: ca.SX, u_last: ca.SX) -> ca.SX:
            return cfg.r_force * ca.sumsqr(u) + cfg.r_slew * ca.sumsqr(u - u_last)

        b = _Builder()
        f: ca.SX = ca.SX(0)
        idx_u = np.empty((S, N, 3), dtype=np.intp)
        idx_p = np.empty((S, N, 3), dtype=np.intp)
        idx_v = np.empty((S, N, 3), dtype=np.intp)
        idx_x0: list[int] = []
        idx_w = np.empty((S, N, 3), dtype=np.intp)
        idx_up = np.empty((S, N, 3), dtype=np.intp)
        w = cfg.weights

        if cfg.solver != "fatrop":
            # Compact multiple shooting: one shared u_0, then u_k, v_{k+1}, p_{k+1} per scenario.
            u0, rows = b.var(0, ("u", self._nominal), 3)
            idx_u[:, 0] = np.array(rows)
            b.con(0, ("umax", self._nominal), ca.sumsqr(u0) - u_max**2, -ca.inf, 0.0, True)
            b.con(0, ("slew", self._nominal), ca.sumsqr(u0 - u_prev) - du_max**2, -ca.inf, 0.0,
                  True)  # fmt: skip
            f += effort(u0, u_prev)  # the weights sum to 1
            u_k = dict.fromkeys(range(S), u0)
            v_k = dict.fromkeys(range(S), v0)
            p_k = dict.fromkeys(range(S), p0)
            for k in range(N):
                for j in range(S):
                    if k > 0:
                        u_new, rows = b.var(k, ("u", j), 3)
                        idx_u[j, k] = np.array(rows)
                        b.con(k, ("umax", j), ca.sumsqr(u_new) - u_max**2, -ca.inf, 0.0, True)
                        b.con(k, ("slew", j), ca.sumsqr(u_new - u_k[j]) - du_max**2, -ca.inf,
                              0.0, True)  # fmt: skip
                        f += w[j] * effort(u_new, u_k[j])
                        u_k[j] = u_new
                    v_new, rows = b.var(k + 1, ("v", j), 3)
                    idx_v[j, k] = np.array(rows)
                    p_new, rows = b.var(k + 1, ("p", j), 3)
                    idx_p[j, k] = np.array(rows)
                    b.con(k, ("dv", j), residual(j, v_k[j], v_new, u_k[j]), 0.0, 0.0)
                    b.con(k, ("dp", j), p_new - p_k[j] - cfg.dt_s * v_new, 0.0, 0.0)
                    f += w[j] * tracking(k + 1, p_new, v_new)
                    v_k[j], p_k[j] = v_new, p_new
        else:
            # Stagewise layout for fatrop: X_k = [p, v, u_{k-1}] and U_k = [u, w] per scenario,
            # variables X_0, U_0, X_1, ..., X_N, and per stage the dynamics X_{k+1} = F(X_k, U_k)
            # before the stage's path constraints.
            X = []
            U = []
            for k in range(N + 1):
                xs = []
                for j in range(S):
                    pj, rp = b.var(k, ("p", j), 3)
                    vj, rv = b.var(k, ("v", j), 3)
                    uj, ru = b.var(k, ("up", j), 3)
                    xs.append((pj, vj, uj))
                    if k == 0:
                        idx_x0 += [*rp, *rv, *ru]
                    else:
                        idx_p[j, k - 1] = np.array(rp)
                        idx_v[j, k - 1] = np.array(rv)
                        idx_up[j, k - 1] = np.array(ru)
                X.append(xs)
                if k == N:
                    break
                us = []
                for j in range(S):
                    uj, ru = b.var(k, ("u", j), 3)
                    wj, rw = b.var(k, ("w", j), 3)
                    idx_u[j, k] = np.array(ru)
                    idx_w[j, k] = np.array(rw)
                    us.append((uj, wj))
                U.append(us)
            for k in range(N):
                nxt = []
                for j in range(S):
                    p, _, _ = X[k][j]
                    u, wv = U[k][j]
                    nxt += [p + cfg.dt_s * wv, wv, u]
                flat_next = ca.vertcat(*[ca.vertcat(*X[k + 1][j]) for j in range(S)])
                b.con(k, ("dyn",), flat_next - ca.vertcat(*nxt), 0.0, 0.0)
                if k == 0:
                    flat0 = ca.vertcat(*[ca.vertcat(*X[0][j]) for j in range(S)])
                    start = ca.vertcat(*[ca.vertcat(p0, v0, u_prev) for _ in range(S)])
                    b.con(0, ("x0",), flat0 - start, 0.0, 0.0)
                for j in range(S):
                    p, v, up = X[k][j]
                    u, wv = U[k][j]
                    b.con(k, ("dv", j), residual(j, v, wv, u), 0.0, 0.0)
                    b.con(k, ("umax", j), ca.sumsqr(u) - u_max**2, -ca.inf, 0.0, True)
                    b.con(k, ("slew", j), ca.sumsqr(u - up) - du_max**2, -ca.inf, 0.0, True)
                    if k == 0 and j != self._nominal:
                        b.con(0, ("nonant", j), u - U[0][self._nominal][0], 0.0, 0.0)
                    f += w[j] * effort(u, up)
                    if k > 0:
                        f += w[j] * tracking(k, p, v)
            for j in range(S):
                p, v, _ = X[N][j]
                f += w[j] * tracking(N, p, v)

        z = ca.vertcat(*b.vars)
        g = ca.vertcat(*b.cons)
        self._nz, self._ng = int(z.shape[0]), int(g.shape[0])
        self._lbg, self._ubg = np.array(b.lbg), np.array(b.ubg)
        self._lbx = np.full(self._nz, -np.inf)
        self._ubx = np.full(self._nz, np.inf)
        self._lbx[idx_u.ravel()] = -_BOX_FACTOR * u_max
        self._ubx[idx_u.ravel()] = _BOX_FACTOR * u_max
        self._idx_u, self._idx_p, self._idx_v = idx_u, idx_p, idx_v
        self._idx_x0 = np.array(idx_x0, dtype=np.intp)
        self._idx_w, self._idx_up = idx_w, idx_up
        if cfg.warm_start == "shift":
            self._shift_x = _shift_map(b.var_tags)
            self._shift_g = _shift_map(b.con_tags)
        else:
            self._shift_x = np.arange(self._nz, dtype=np.intp)
            self._shift_g = np.arange(self._ng, dtype=np.intp)
        nlp = {"x": z, "p": P, "f": f, "g": g}
        convex, equality = np.array(b.convex_rows), self._lbg == self._ubg
        cap = cfg.max_iterations
        if cap is None:
            cap = _SQP_ITERATIONS if cfg.solver.startswith("sqp-") else _IP_ITERATIONS
        self._solver = _make_solver(cfg.solver, cfg, nlp, convex, equality, cap)
        self._rescue: ca.Function | None = None
        if cfg.rescue_solver not in (None, cfg.solver):
            self._rescue = _make_solver(
                cfg.rescue_solver, cfg, nlp, convex, equality, _RESCUE_ITERATIONS,
                cfg.rescue_time_limit_s,
            )  # fmt: skip


def _make_solver(
    name: str,
    cfg: MPCConfig,
    nlp: dict[str, ca.SX],
    convex_rows: NDArray[np.bool_],
    equality: NDArray[np.bool_],
    max_iterations: int,
    time_limit_s: float | None = None,
) -> ca.Function:
    """The named solver on the NLP (see the module docstring for each)."""
    common: dict[str, Any] = {"error_on_fail": False, "print_time": False}
    tol = cfg.tolerance
    if name.startswith("sqp-"):
        z, P, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        # Gauss–Newton Hessian: the cost's, plus the (PSD) curvature of the convex force
        # bounds weighted by their non-negative multipliers; the friction's is left out.
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", g.shape[0])
        mask = ca.DM(convex_rows.astype(float))
        lagrangian = lam_f * f + ca.dot(ca.fmax(lam_g, 0) * mask, g)
        hessian = ca.Function(
            "nlp_hess_l",
            [z, P, lam_f, lam_g],
            [ca.hessian(lagrangian, z)[0]],
            ["x", "p", "lam_f", "lam_g"],
            ["hess_gamma_x_x"],
        )
        qp = name[4:]
        qp_options: dict[str, Any] = {"error_on_fail": False}
        if qp == "qrqp":
            # qrqp starts from the active set of the multipliers it is given: treating every
            # nonzero one as active, it takes an interior-point solution's tiny multipliers
            # (ipopt's, after a rescue) for a fully active set and then needs thousands of
            # iterations (seconds) to drop them. The cap bounds any other degenerate QP.
            qp_options.update(
                {
                    "print_iter": False,
                    "print_header": False,
                    "print_info": False,
                    "min_lam": _QRQP_MIN_LAMBDA,
                    "max_iter": _QRQP_ITERATIONS,
                }
            )
        else:
            qp_options.update(
                {
                    "osqp": {"verbose": False, "eps_abs": tol, "eps_rel": tol, "polish": True},
                    "warm_start_primal": True,
                    "warm_start_dual": True,
                }
            )
        options = {
            **common,
            "qpsol": qp,
            "qpsol_options": qp_options,
            "hess_lag": hessian,
            "max_iter": max_iterations,
            "tol_pr": tol,
            "tol_du": tol,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
        }
        return ca.nlpsol("mpc", "sqpmethod", nlp, options)
    if name == "ipopt":
        options = {
            **common,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.max_iter": max_iterations,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-4,
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
        }
        if time_limit_s is not None:
            options["ipopt.max_wall_time"] = time_limit_s
        return ca.nlpsol("mpc", "ipopt", nlp, options)
    options = {
        **common,
        "structure_detection": "auto",
        "equality": [bool(e) for e in equality],
        "fatrop.print_level": 0,
        "fatrop.tol": tol,
        "fatrop.max_iter": max_iterations,
        "fatrop.mu_init": 1e-4,
    }
    return ca.nlpsol("mpc", "fatrop", nlp, options)


def _vector(value: Any, shape: tuple[int, ...], name: str) -> FloatArray:
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: contains non-finite values")
    return array
