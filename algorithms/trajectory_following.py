"""Trajectory following (TF, the paper's Algorithm 3): take the capsule along the path to a goal.

Each control step, from the *estimated* capsule state:

1. **Truncate and reference.** The path between the capsule and the goal is the desired
   trajectory. A reference point s_ref runs along it toward the goal on the cruise-then-brake
   profile of :func:`algorithms.reference.horizon_reference`; the MPC's horizon starts at
   s_ref. s_ref is this follower's own state, advanced by the profile's speed each step, not
   re-projected from the capsule (measured: restarting the reference at the capsule each step
   makes the capsule lag at about 60 % of the cruise speed, because the reference's first
   stages then always start at zero error). It waits for the capsule: it never runs more than
   ``max_lead_m`` ahead of the capsule's projection on the path, so a capsule held back by a
   fold is not pulled by an ever-growing error [A].
2. **Robust MPC** (:class:`algorithms.mpc.RobustMPC`, built once, warm-started) gives the
   desired magnetic force, at the MPC's own rate (its Δt).
3. **Force → pose.** The actuator placement whose mean force over the strategy's cycle has
   the wanted *horizontal* part (:func:`place_actuator_for_force` with ``vertical_free``): the
   capsule rests on the lumen wall, which carries the vertical pull, so only the horizontal
   force moves it; the one free unknown is fixed by staying near the preferred distance, so
   small forces come from leaning the actuator and the distance changes only at the lean
   limit. The shaft axis rolls the capsule about its estimated axis (ref §3.1).
4. **Limits.** The actuator centre moves toward the placement at most at
   ``max_actuator_speed_m_s`` (the arm's speed cap, as in automatic propulsion).

The wall load in the MPC's friction is the capsule's weight less the vertical pull of the last
placement (the lift unloads the contact, ref §3.2); a pull stronger than the weight presses the
capsule on the lumen's roof with the difference. It is bounded below.

Arrival: once the reference has reached the goal, the follower is done when the estimated
capsule centre has stayed within ``settle_tolerance_m`` of the goal along the path for
``settle_time_s`` ("settled"), or ``settle_timeout_s`` after the reference arrived
("timeout"), whichever is first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation_force import (
    ActuationStrategy,
    ActuatorCommand,
    PlacementLimits,
    PlacementSolution,
    place_actuator_for_force,
)
from algorithms.constants import GRAVITY_M_S2
from algorithms.mpc import MPCConfig, RobustMPC
from algorithms.path import Path
from algorithms.reference import horizon_reference
from algorithms.settings_checks import check_fields, finite_vector3, is_real_number

FloatArray = NDArray[np.float64]

_UP = np.array([0.0, 0.0, 1.0])


def mpc_config_for(strategy: ActuationStrategy, **changes: object) -> MPCConfig:
    """The MPC configuration for an actuation strategy: its friction law and solver.

    The smoothing speed ε of the friction µN·v/√(v² + ε²) is the contact's slip speed from
    the capsule's roll (:mod:`algorithms.mpc`): under RRMA 25 mm/s (the ±90°, 1 Hz rocking);
    under CRMA the continuous roll at the spin rate, ε = 2π f R (50 mm/s at 1 Hz, R = 8 mm);
    under DMA there is no roll, so ε is a numerical smoothing of Coulomb friction: 5 mm/s,
    which the Gauss–Newton SQP solves. (At 1 mm/s only ipopt solved it, and not at all once
    the follower's friction estimate raised µN: 511 of 600 solves failed in the PVC tube.
    What the smoothing gets wrong near rest — it lets a capsule creep under any force — the
    friction estimate, :meth:`TrajectoryFollower._adapt_friction`, makes up.)

    Parameters
    ----------
    strategy : ActuationStrategy
    **changes
        Further :class:`MPCConfig` fields to set.
    """
    capsule_radius_m = 0.008  # [S] Ø16 mm capsule (DESIGN.md)
    if strategy.kind == "RRMA":
        epsilon = 0.025
        solver = "sqp-qrqp"
    elif strategy.kind == "CRMA":
        epsilon = 2.0 * math.pi * strategy.crma_frequency_hz * capsule_radius_m
        solver = "sqp-qrqp"
    else:
        epsilon = 0.005
        solver = "sqp-qrqp"
    settings: dict[str, object] = {
        "friction_smoothing_m_s": epsilon,
        "solver": solver,
        "friction_nominal": FRICTION_NOMINAL,
    }
    settings.update(changes)
    return MPCConfig(**settings)  # type: ignore[arg-type]


FRICTION_NOMINAL = 0.2
"""[A] µ_nom of TF's MPC: between dry PVC (0.2–0.4) and what the colon's folds and hoop load
amount to; the scenarios ×{0.5, 1, 2} then span 0.1–0.4 (ref §5)."""


@dataclass(frozen=True)
class FollowerSettings:
    """Trajectory-following parameters; all [A] unless marked."""

    cruise_speed_m_s: float = 0.008
    """Reference speed away from the goal: what the actuation does — automatic propulsion
    under RRMA made 7.9–8.7 mm/s in closed loop (BENCHMARKS.md, Table I); the path is known,
    so TF need not creep like an exploration (ref §8's 2–3 mm/s is the paper's setting)."""
    decel_m_s2: float = 0.002
    """Constant deceleration into the goal (16 mm of braking from 8 mm/s)."""
    max_lead_m: float = 0.005
    """Farthest the reference runs ahead of the capsule's projection on the path."""
    distance_m: float = 0.15
    """Preferred actuator–capsule distance (the AP's)."""
    max_actuator_speed_m_s: float = 0.02
    """Arm speed cap on the actuator centre."""
    settle_tolerance_m: float = 0.0015
    """Estimated distance to the goal *along the path* within which the capsule counts as
    there (across the path the lumen decides where it lies: a goal point on a path that cuts
    a bend's corner by a millimetre cannot be reached across it)."""
    settle_time_s: float = 1.0
    """How long it must stay there."""
    settle_timeout_s: float = 10.0
    """Give up settling this long after the reference reached the goal."""
    placement_evaluations: int = 40
    """Force evaluations allowed per placement solve (bounds its time, ~0.1 ms each; a
    warm-started solve takes 10–30)."""
    placement_samples: int = 16
    """Samples per rocking cycle in the placement's mean force: the rectangle rule is
    spectrally exact for the periodic integrand; 16 samples are within 0.2 µN of 144 (36 are
    within 2e-4 µN) for leans of 0–60°, far below the 0.1 mN that matters."""
    min_normal_load_N: float = 0.01
    """Lower bound of the MPC's wall load (the contact never fully unloads in the model)."""
    capsule_mass_kg: float = 0.010
    """[D] simulators.parameters.PhysicsParams.capsule_mass_g."""
    friction_adaptation_per_m: float = 87.0
    """Rate of the MPC's friction estimate: ln κ̂ grows by this much per metre the capsule
    falls behind the scheduled speed (and falls as much per metre it runs ahead). A capsule
    held still under the cruise speed doubles κ̂ in 1 s, ten MPC steps (ln 2 / 0.008)."""
    settle_deadband_m: float = 0.0005
    """Along-path distance to the goal within which settling leaves the MPC its nominal
    friction: a third of ``settle_tolerance_m``, about the estimate's noise, so the push is
    not raised for what may be noise (the capsule would hunt about the goal)."""
    settle_creep_m_s: float = 0.0005
    """While settling, a capsule moving toward the goal at least this fast is getting there:
    its push is not raised further (the localizer's speed noise is ~0.4 mm/s)."""
    settle_adaptation_per_m_s: float = 700.0
    """While settling, ln κ̂ grows by this much per second per metre that the capsule stands
    outside the dead band without approaching: held 1 mm from the goal (0.5 mm out of the
    band) κ̂ doubles in 2 s, held 2.5 mm from it in 0.5 s; held 0.7 mm or more from it, κ̂
    reaches its upper bound within the 10 s settle timeout."""
    max_step_gap_s: float = 0.25
    """Longest time between two steps counted as time in control (five 20 Hz control
    periods). Beyond it the follower was not stepped — a pause, a hold while localization was
    lost — and the rest is time out of control: the reference does not run on, the friction
    estimate does not integrate it (a minute's hold at the cruise speed's shortfall would
    otherwise take it to its bound, and the first push after it would lurch), the actuator's
    rate limit does not let it jump, and settling's clocks stop."""
    friction_scale_bounds: tuple[float, float] = (0.25, 4.0)
    """Range of κ̂, the estimated friction over the MPC's nominal: the scenarios' ×{0.5, 1, 2}
    widened by two each way (dry PVC under plain dragging holds at µ = 0.3–0.4 where the
    nominal is 0.2; a fold adds its own hold)."""
    limits: PlacementLimits = field(default_factory=PlacementLimits)

    def __post_init__(self) -> None:
        positive = (
            "cruise_speed_m_s",
            "decel_m_s2",
            "max_lead_m",
            "distance_m",
            "max_actuator_speed_m_s",
            "settle_tolerance_m",
            "settle_time_s",
            "settle_timeout_s",
            "min_normal_load_N",
            "capsule_mass_kg",
            "friction_adaptation_per_m",
            "settle_deadband_m",
            "settle_creep_m_s",
            "settle_adaptation_per_m_s",
            "max_step_gap_s",
        )
        # The rectangle rule of the mean force needs 4 samples a cycle (swing_angles).
        check_fields(
            self,
            positive=positive,
            integers={"placement_evaluations": 5, "placement_samples": 4},
        )
        bounds = self.friction_scale_bounds
        if not (
            len(bounds) == 2
            and all(isinstance(b, int | float) and math.isfinite(b) for b in bounds)
            and 0.0 < bounds[0] <= 1.0 <= bounds[1]
        ):
            raise ValueError(
                "FollowerSettings.friction_scale_bounds: expected (low, high) with "
                f"0 < low <= 1 <= high, got {bounds!r}"
            )


@dataclass(frozen=True)
class FollowerStep:
    """One step of the follower."""

    command: ActuatorCommand
    force_N: FloatArray
    """(3,) the MPC's desired force, N."""
    achieved_force_N: FloatArray
    """(3,) the mean force predicted at the placement aimed for, N."""
    reference_point_m: FloatArray
    """(3,) the reference's point now, m."""
    s_capsule: float
    """The capsule's projection on the path, [0, 1]."""
    s_reference: float
    path_distance_m: float
    """Distance of the estimated capsule centre to the path, m."""
    done: bool
    reason: str
    """"" while running; "settled" or "timeout" when done."""
    solved: bool
    """Whether the MPC ran this step (it runs at its own Δt)."""
    mpc_success: bool


class TrajectoryFollower:
    """Follows a path to one goal; a new follower (sharing the MPC) for each goal.

    Parameters
    ----------
    path : Path
        The whole path (s ∈ [0, 1]).
    s_goal : float
        The goal's path coordinate.
    strategy : ActuationStrategy
    mpc : RobustMPC
        Built once by the caller and shared by the followers (it is reset here).
    actuator_moment_Am2, capsule_moment_Am2 : float
        |m_a| and |m_c|, A·m².
    settings : FollowerSettings, optional
    """

    def __init__(
        self,
        path: Path,
        s_goal: float,
        strategy: ActuationStrategy,
        mpc: RobustMPC,
        actuator_moment_Am2: float,
        capsule_moment_Am2: float,
        settings: FollowerSettings | None = None,
    ) -> None:
        if not (is_real_number(s_goal) and math.isfinite(s_goal) and 0.0 <= s_goal <= 1.0):
            raise ValueError(f"s_goal: expected a path coordinate in [0, 1], got {s_goal!r}")
        self.path = path
        self.s_goal = float(s_goal)
        self.goal_point_m = np.asarray(path.point(self.s_goal), dtype=float)
        self.strategy = strategy
        self.mpc = mpc
        self.settings = settings or FollowerSettings()
        self._m_a = float(actuator_moment_Am2)
        self._m_c = float(capsule_moment_Am2)
        mpc.reset()
        self._s_ref: float | None = None
        self._sign = 1.0
        self._last_t: float | None = None
        self._next_solve_t = -math.inf
        self._force = np.zeros(3)
        self._placement: PlacementSolution | None = None
        self._center: FloatArray | None = None
        self._placement_capsule = np.zeros(3)
        """Capsule position the current placement was solved at."""
        self._moment_sign: int | None = None
        self._axis_sign = 1.0
        self._arrived_t: float | None = None
        self._inside_since: float | None = None
        self._last_success = True
        self._friction_scale = 1.0
        self._last_solve_t: float | None = None
        self._scheduled_speed_m_s = 0.0
        self._settling = False
        """Whether the reference has arrived (and the friction estimate was reset for it)."""

    @property
    def s_reference(self) -> float | None:
        return self._s_ref

    @property
    def friction_scale(self) -> float:
        """κ̂: the friction the MPC is told, over its nominal (1 at the start of a goal)."""
        return self._friction_scale

    def _adapt_friction(
        self, t_s: float, velocity_m_s: FloatArray, travel: FloatArray, s_c: float
    ) -> None:
        """Integral action for the MPC: adapt its friction to the capsule's shortfall.

        The MPC plans with the nominal friction; a contact that holds harder (a dry tube under
        plain dragging, a fold) leaves the capsule slower than the model says, and without
        integral action it stays so (measured: DMA in the straight PVC tube stopped 28 mm in,
        asking 5.8 mN where the contact held 7). The shortfall of the capsule's speed along
        the travel under the speed the reference is scheduled to move at, integrated in
        ln κ̂, scales the friction the model is given (µ and the load enter it only as µN, so
        κ̂ scales the load parameter), and the force grows until the capsule keeps up; running
        ahead gives it back. Friction, unlike an additive push, never moves a capsule at rest
        in the model, so a large κ̂ only asks for more force. (The reference itself cannot
        serve: it never falls behind the capsule, so a lag against it only ever grows κ̂.)

        Once the reference has arrived there is no schedule left; settling starts again from
        the nominal friction (one learnt through the bends, where the lag is partly their
        geometry, made the MPC push too hard for the last millimetres), and then κ̂ grows
        while the contact holds the capsule outside ``settle_deadband_m`` of the goal without
        it approaching (measured before: 7 of 65 Table III visits stopped 1.5–2.9 mm short,
        where the nominal model's push no longer moved them, and timed out). Inside the dead
        band the nominal friction is used again.
        """
        last, self._last_solve_t = self._last_solve_t, t_s
        if last is None:
            return
        cfg = self.settings
        low, high = cfg.friction_scale_bounds
        log_scale = math.log(self._friction_scale)
        if self._s_ref == self.s_goal:
            if not self._settling:
                self._settling = True
                self._friction_scale = 1.0
                return
            # Along the travel: > 0 short of the goal, < 0 past it.
            to_go = self._sign * (self.s_goal - s_c) * self.path.length_m
            excess = abs(to_go) - cfg.settle_deadband_m
            if excess <= 0.0:
                self._friction_scale = 1.0
                return
            approach = math.copysign(1.0, to_go) * float(velocity_m_s @ travel)
            if approach < cfg.settle_creep_m_s:
                log_scale += cfg.settle_adaptation_per_m_s * excess * (t_s - last)
        else:
            shortfall = self._scheduled_speed_m_s - float(velocity_m_s @ travel)
            log_scale += cfg.friction_adaptation_per_m * shortfall * (t_s - last)
        self._friction_scale = min(high, max(low, math.exp(log_scale)))

    def _skip_time(self, held_s: float) -> None:
        """Leave ``held_s`` of time out of control out of the follower's clocks
        (:attr:`FollowerSettings.max_step_gap_s`)."""
        if self._last_solve_t is not None:
            self._last_solve_t += held_s
        if self._arrived_t is not None:
            self._arrived_t += held_s
        if self._inside_since is not None:
            self._inside_since += held_s

    def _advance_reference(self, s_c: float, dt: float) -> None:
        cfg = self.settings
        length = self.path.length_m
        assert self._s_ref is not None
        to_go = max(0.0, self._sign * (self.s_goal - self._s_ref)) * length
        speed = min(cfg.cruise_speed_m_s, math.sqrt(2.0 * cfg.decel_m_s2 * to_go))
        self._scheduled_speed_m_s = speed
        s_ref = self._s_ref + self._sign * speed * dt / length
        # Never past the goal; never more than max_lead ahead of the capsule; never behind it.
        lead = self._sign * (s_ref - s_c) * length
        if lead > cfg.max_lead_m:
            s_ref = s_c + self._sign * cfg.max_lead_m / length
        s_ref = max(s_ref, s_c) if self._sign > 0 else min(s_ref, s_c)
        s_ref = min(s_ref, self.s_goal) if self._sign > 0 else max(s_ref, self.s_goal)
        # The reference only moves toward the goal.
        self._s_ref = max(s_ref, self._s_ref) if self._sign > 0 else min(s_ref, self._s_ref)

    def step(
        self,
        t_s: float,
        position_m: FloatArray,
        velocity_m_s: FloatArray,
        heading: FloatArray | None,
        moment_dir: FloatArray | None,
        actuator_center_m: FloatArray | None = None,
    ) -> FollowerStep:
        """One control step from the estimated capsule state.

        Parameters
        ----------
        t_s : float
            Time, s (non-decreasing).
        position_m, velocity_m_s : ndarray, shape (3,)
            Estimated capsule centre (m) and velocity (m/s).
        heading : ndarray, shape (3,), or None
            Estimated capsule axis (either sign); None: the path's tangent.
        moment_dir : ndarray, shape (3,), or None
            Estimated capsule moment direction (keeps the actuator moment's sign).
        actuator_center_m : ndarray, shape (3,), optional
            Where the actuator is now (the first step starts from it; default: straight
            above the capsule at the preferred distance).

        Raises
        ------
        ValueError
            A time that is not finite or goes backward, or a vector that is not 3 finite
            numbers; the follower is then as it was.
        """
        cfg = self.settings
        # Every input is checked before anything changes: a refused step leaves the
        # reference, the clocks and the warm starts as they were.
        if not (is_real_number(t_s) and math.isfinite(t_s)):
            raise ValueError(f"t_s: expected a finite time, got {t_s!r}")
        p = finite_vector3(position_m, "position_m")
        v = finite_vector3(velocity_m_s, "velocity_m_s")
        if heading is not None:
            finite_vector3(heading, "heading")
        if moment_dir is not None:
            finite_vector3(moment_dir, "moment_dir")
        if actuator_center_m is not None:
            finite_vector3(actuator_center_m, "actuator_center_m")
        if self._last_t is not None and t_s < self._last_t:
            raise ValueError(f"t_s: went backward ({t_s} < {self._last_t})")
        gap = 0.0 if self._last_t is None else t_s - self._last_t
        held = max(0.0, gap - cfg.max_step_gap_s)
        if held > 0.0:
            self._skip_time(held)
        dt = gap - held
        self._last_t = t_s
        s_c, path_distance = self.path.closest(p)
        if self._s_ref is None:
            self._s_ref = s_c
            self._sign = 1.0 if self.s_goal >= s_c else -1.0
            self._center = (
                np.asarray(actuator_center_m, dtype=float).copy()
                if actuator_center_m is not None
                else p + cfg.distance_m * _UP
            )
        self._advance_reference(s_c, dt)
        assert self._s_ref is not None and self._center is not None

        tangent = np.asarray(self.path.tangent(s_c), dtype=float)
        travel = self._sign * tangent / float(np.linalg.norm(tangent))
        axis = travel
        if heading is not None:
            h = np.asarray(heading, dtype=float)
            norm = float(np.linalg.norm(h))
            if norm > 0.0 and math.isfinite(norm):
                h = h / norm
                axis = h if h @ travel >= 0.0 else -h

        solved = False
        if t_s >= self._next_solve_t - 1e-9:
            solved = True
            mpc_dt = self.mpc.config.dt_s
            self._next_solve_t = t_s + mpc_dt
            self._adapt_friction(t_s, v, travel, s_c)
            refs, vrefs = horizon_reference(
                self.path,
                self._s_ref,
                self.s_goal,
                self.mpc.config.horizon,
                mpc_dt,
                cfg.cruise_speed_m_s,
                cfg.decel_m_s2,
            )
            lift = 0.0 if self._placement is None else float(self._placement.achieved_force_N[2])
            load = max(cfg.min_normal_load_N, abs(cfg.capsule_mass_kg * GRAVITY_M_S2 - lift))
            solution = self.mpc.solve(p, v, refs, vrefs, normal_load_N=load * self._friction_scale)
            self._force = solution.force_N
            self._last_success = solution.success
            self._placement = place_actuator_for_force(
                p,
                axis,
                self._force,
                self.strategy,
                self._m_a,
                self._m_c,
                limits=cfg.limits,
                initial=self._placement,
                t_s=t_s,
                capsule_moment_dir=moment_dir,
                moment_sign_hint=self._moment_sign,
                samples=cfg.placement_samples,
                vertical_free=True,
                preferred_distance_m=cfg.distance_m,
                max_evaluations=cfg.placement_evaluations,
            )
        assert self._placement is not None
        # The placement is relative to the capsule: it moves with it between solves.
        target = self._placement.command.center_m
        if not solved:
            target = target + (p - self._placement_capsule)
        else:
            self._placement_capsule = p.copy()
        step_max = cfg.max_actuator_speed_m_s * dt
        offset = target - self._center
        distance = float(np.linalg.norm(offset))
        if distance > step_max:
            offset *= step_max / distance
        self._center = self._center + offset
        command = self.strategy.command(
            t_s, p, axis, moment_dir, self._center, moment_sign_hint=self._moment_sign
        )
        self._moment_sign = command.moment_sign
        command = replace(command, achieved_force_N=self._placement.achieved_force_N)

        done, reason = self._arrival(t_s, s_c)
        return FollowerStep(
            command=command,
            force_N=self._force.copy(),
            achieved_force_N=self._placement.achieved_force_N.copy(),
            reference_point_m=np.asarray(self.path.point(self._s_ref), dtype=float),
            s_capsule=s_c,
            s_reference=self._s_ref,
            path_distance_m=path_distance,
            done=done,
            reason=reason,
            solved=solved,
            mpc_success=self._last_success,
        )

    def _arrival(self, t_s: float, s_c: float) -> tuple[bool, str]:
        cfg = self.settings
        if self._s_ref is None or abs(self._s_ref - self.s_goal) * self.path.length_m > 1e-6:
            return False, ""
        if self._arrived_t is None:
            self._arrived_t = t_s
        if abs(s_c - self.s_goal) * self.path.length_m <= cfg.settle_tolerance_m:
            if self._inside_since is None:
                self._inside_since = t_s
            if t_s - self._inside_since >= cfg.settle_time_s:
                return True, "settled"
        else:
            self._inside_since = None
        if t_s - self._arrived_t >= cfg.settle_timeout_s:
            return True, "timeout"
        return False, ""


__all__ = [
    "FRICTION_NOMINAL",
    "FollowerSettings",
    "FollowerStep",
    "TrajectoryFollower",
    "mpc_config_for",
]
