"""A ground-truth propulsion controller, to judge the physics before localization exists.

It knows the true capsule pose and the tube (which no real controller does), and applies the
textbook actuation geometry (ref §3): the actuator sits ``distance`` from the capsule, leaning
forward by ``lead angle`` along the lumen's direction a little ahead of the capsule; its spin
axis is chosen so that the field at the capsule turns about the capsule's axis; the motor then
holds (DMA), spins (CRMA) or rocks (RRMA) the magnet. Whether the capsule gets through is then
up to the physics alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from algorithms.actuation import actuator_spin_axis, nearest_turn
from simulators.world import Actuation, World


@dataclass(frozen=True)
class OracleSettings:
    """Actuation settings of the oracle; all [A], after the reference's defaults (ref §3–6)."""

    distance_m: float = 0.15
    """[A] actuator-capsule centre distance (ref §3.2: 12–20 cm)."""
    max_lead_angle_deg: float = 45.0
    """[A] the largest forward lean the actuator may take ahead of a lagging capsule (ref §6)."""
    speed_mm_s: float = 10.0
    """[A] the speed at which the actuator leads the way: the AP speed cap next to a patient
    (ref §6: "if v_h > v_max, lower β")."""
    rrma_amplitude_deg: float = 90.0
    """[A] RRMA rocking amplitude ψ(t) = A sin 2πft (ref §4)."""
    rrma_frequency_hz: float = 1.0
    """[A] RRMA rocking frequency (ref §4: 0.5–2 Hz)."""
    crma_frequency_hz: float = 1.0
    """[A] CRMA spin rate."""
    control_rate_hz: float = 25.0
    """Rate of new arm targets and motor commands: above the daemon's 10 Hz control floor,
    and often enough that the motor drive treats the rocking set-points as one stream."""


class OracleController:
    """Drives ``world``'s arm and motor from the true capsule pose.

    The actuator stays ``distance`` from the capsule, leaning toward a lead point on the lumen
    (p_a = p_c + d·[sin β ĥ + cos β ẑ], ref §3.2). The lead point advances at ``speed`` but
    never further ahead than the maximum lean allows, nor behind the capsule. A free capsule is
    thus drawn along at the set speed; one that the lumen holds back makes the actuator lean
    further forward (more pull) and wait for it, as a careful operator would.
    """

    def __init__(
        self, world: World, actuation: Actuation, settings: OracleSettings | None = None
    ) -> None:
        self.world = world
        self.actuation = actuation
        self.settings = settings or OracleSettings()
        self.period_s = 1.0 / self.settings.control_rate_hz
        self.max_lead_m = self.settings.distance_m * math.tan(
            math.radians(self.settings.max_lead_angle_deg)
        )
        self.lead_s_m = world.capsule.s_m

    def update(self) -> None:
        """Compute and send one set of arm and motor commands for the world's current time."""
        world, cfg = self.world, self.settings
        t = world.t_s
        capsule = world.capsule.state()
        tube = world.scenario.tube
        self.lead_s_m = min(
            self.lead_s_m + 1e-3 * cfg.speed_mm_s * self.period_s,
            capsule.s_m + self.max_lead_m,
        )
        self.lead_s_m = max(self.lead_s_m, capsule.s_m)
        # Past the far end the lead point continues straight along the last tangent, so the
        # pull does not fade on the final approach.
        end = tube.sample(min(self.lead_s_m, tube.length_m))
        lead_point = end.point + max(self.lead_s_m - tube.length_m, 0.0) * end.tangent
        aim = lead_point + np.array([0.0, 0.0, cfg.distance_m])
        center = capsule.position + cfg.distance_m * (aim - capsule.position) / np.linalg.norm(
            aim - capsule.position
        )
        r_hat = (capsule.position - center) / np.linalg.norm(capsule.position - center)
        # Roll the capsule about its own axis: the field at it must turn about the axis.
        spin_axis = actuator_spin_axis(r_hat, capsule.axis)
        flange_position, flange_rotation = world.kinematics.flange_for(
            center, spin_axis, world.arm.rotation_base
        )
        world.arm.servo_l(flange_position, flange_rotation)

        # The swing is centred on the actuator moment along the line to the capsule, where the
        # attraction is strongest; of its two signs, the one whose field at the capsule agrees
        # with the capsule's moment, so the capsule stays aligned (attracted), never flipped.
        toward = r_hat - (r_hat @ spin_axis) * spin_axis
        field_dir = 3.0 * (toward @ r_hat) * r_hat - toward
        if field_dir @ capsule.moment_dir < 0.0:
            toward = -toward
        psi0 = world.kinematics.motor_angle_for(flange_rotation, toward)
        psi0 = nearest_turn(psi0, world.motor.angle_rad)
        max_speed = math.radians(world.motor_params.max_speed_dps)
        if self.actuation is Actuation.DMA:
            world.motor.command_position(psi0, max_speed)
        elif self.actuation is Actuation.RRMA:
            amplitude = math.radians(cfg.rrma_amplitude_deg)
            target = psi0 + amplitude * math.sin(2.0 * math.pi * cfg.rrma_frequency_hz * t)
            world.motor.command_position(target, max_speed)
        else:
            world.motor.command_speed(2.0 * math.pi * cfg.crma_frequency_hz)


@dataclass(frozen=True)
class OracleRun:
    """What one oracle-controlled insertion did."""

    scenario: str
    actuation: str
    seed: int
    reached_end: bool
    stalled: bool
    time_s: float
    distance_m: float
    length_m: float
    max_twist_rad: float
    final_twist_rad: float
    t_s: np.ndarray
    """(K,) trace times, s."""
    s_m: np.ndarray
    """(K,) arc length of the capsule, m."""
    positions_m: np.ndarray
    """(K, 3) capsule centre, m."""
    actuator_m: np.ndarray
    """(K, 3) actuator centre, m."""

    @property
    def speed_mm_s(self) -> float:
        """Average speed: path length covered over the time taken (the paper's definition)."""
        return 1e3 * self.distance_m / self.time_s if self.time_s > 0 else 0.0


END_TOLERANCE_M = 0.002
"""The capsule has reached the end when its centre is this close to the far end."""
STALL_WINDOW_S = 60.0
"""[A] An insertion that gains less than :data:`STALL_PROGRESS_M` in this long has stalled."""
STALL_PROGRESS_M = 0.002


class InsertionReferee:
    """Decides when an insertion is over: the far end reached, or a stall.

    Shared by the oracle run and the closed-loop evaluation, so both end a run by one rule.
    It reads the true arc length: it scores, it never controls.
    """

    def __init__(self, length_m: float, s_start_m: float, t_start_s: float) -> None:
        self.length_m = length_m
        self.reached = False
        self.stalled = False
        self._best_s = s_start_m
        self._best_t = t_start_s

    def over(self, s_m: float, t_s: float) -> bool:
        """Record the capsule at ``s_m`` at ``t_s``; whether the run has ended."""
        if s_m >= self.length_m - END_TOLERANCE_M:
            self.reached = True
        elif s_m > self._best_s + STALL_PROGRESS_M:
            self._best_s, self._best_t = s_m, t_s
        elif t_s - self._best_t > STALL_WINDOW_S:
            self.stalled = True
        return self.reached or self.stalled


def time_limit_for(length_m: float) -> float:
    """Time allowed for an insertion: a minute plus the length at 0.5 mm/s [A]."""
    return 60.0 + length_m / 0.5e-3


def run_oracle(
    world: World,
    actuation: Actuation,
    settings: OracleSettings | None = None,
    time_limit_s: float | None = None,
    frames: bool = False,
    on_tick: Callable[[World], None] | None = None,
) -> OracleRun:
    """Run an oracle insertion in ``world`` until the end, a stall or the time limit.

    Parameters
    ----------
    world : World
        A fresh world (the capsule at the start of its tube).
    actuation : Actuation
        The method.
    settings : OracleSettings, optional
        Actuation settings.
    time_limit_s : float, optional
        Defaults to :func:`time_limit_for` the tube's length.
    frames : bool
        Whether to produce magnetometer frames on the way (they cost time and are unused by
        the oracle; the benchmark turns them on).
    on_tick : callable, optional
        Called with the world after every control tick (progress display, pacing).
    """
    controller = OracleController(world, actuation, settings)
    tube = world.scenario.tube
    limit = time_limit_s if time_limit_s is not None else time_limit_for(tube.length_m)
    s_start = world.capsule.s_m
    trace_t, trace_s, trace_p, trace_a = [], [], [], []
    referee = InsertionReferee(tube.length_m, s_start, world.t_s)
    t_next = world.t_s
    trace_every = max(1, round(0.1 / controller.period_s))
    tick = 0
    while world.t_s < limit:
        controller.update()
        t_next += controller.period_s
        world.advance_to(t_next, frames=frames)
        s = world.capsule.s_m
        if tick % trace_every == 0:
            trace_t.append(world.t_s)
            trace_s.append(s)
            trace_p.append(world.capsule.state().position)
            trace_a.append(world.actuator_pose().center_m)
        tick += 1
        if on_tick is not None:
            on_tick(world)
        if referee.over(s, world.t_s):
            break
    return OracleRun(
        scenario=world.scenario.name,
        actuation=actuation.value,
        seed=world.seed,
        reached_end=referee.reached,
        stalled=referee.stalled,
        time_s=world.t_s,
        distance_m=world.capsule.s_m - s_start,
        length_m=tube.length_m,
        max_twist_rad=world.capsule.max_abs_twist_rad,
        final_twist_rad=world.capsule.twist_rad,
        t_s=np.array(trace_t),
        s_m=np.array(trace_s),
        positions_m=np.array(trace_p).reshape(-1, 3),
        actuator_m=np.array(trace_a).reshape(-1, 3),
    )
