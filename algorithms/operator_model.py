"""A simulated tele-operator, to evaluate tele-operated withdrawal (``--withdrawal teleop``).

The paper's operator "observe[s] the desired trajectory ... and manually send[s] motion
commands"; it was slow (0.5–0.74 mm/s) and repeated poorly (5.6–12.6 mm), blamed on "the low
accuracy of visual localization" and on having to "continuously observe the screen and click
the control panel" (Table III). This model has exactly those ingredients, all [A]:

* **Perception.** What the operator sees is the true capsule position plus a visual-estimate
  error: a slowly varying bias b(t) (an Ornstein–Uhlenbeck process, σ_b per axis, correlation
  time τ_b: where the on-screen marker and the operator's judgement of "on the goal" disagree
  for a while) plus white noise n (σ_n per axis, fresh at every look). Along the path the error
  has the same per-axis σ, so the belief ŝ = s + (b + n)·t̂.
* **Reaction delay.** A decision at time t uses what was on screen at t − delay.
* **Rate.** One look-and-click every U(interval_min, interval_max) seconds; each click is a
  fixed-speed, fixed-duration jog forward or backward along the path toward the goal.
* **Stopping.** No click while the goal looks within ``tolerance``; after ``confirm_looks``
  such looks in a row the operator is done. A click made on a stale look keeps going past the
  goal, and the next look brings a correction click back (the overshoot corrections).

Expected final error (used by the tests): at the confirming looks |e + b + n| ≤ tol, so
|e| ≤ tol + |b + n| and E|e| ≲ tol + σ_e √(2/π) with σ_e² = σ_b² + σ_n²; and since the bias is
nearly constant over the last looks and the remaining residual u is independent of it,
E|e| = E|u − b| ≥ E|b| = σ_b √(2/π) (Jensen on u). The mean error is thus of the order of σ.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from algorithms.settings_checks import check_fields
from algorithms.teleop import MAX_JOG_DURATION_S, MAX_JOG_SPEED_M_S, JogCommand

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OperatorParams:
    """The human model; all [A]."""

    perception_noise_m: float = 0.0015
    """[A] σ_n per axis of one look: the screen's capsule marker and the operator's reading of
    it against the drawn path, ~1.5 mm (a few pixels at the usual zoom)."""
    perception_bias_m: float = 0.002
    """[A] σ_b per axis of the slowly varying bias; with σ_n, σ_e = 2.5 mm, the 2–3 mm visual
    accuracy the paper's repeatability (5.6–12.6 mm between trials) suggests."""
    bias_correlation_s: float = 20.0
    """[A] τ_b: the bias drifts over tens of seconds (a goal approach takes 20–40 s)."""
    reaction_delay_s: float = 0.4
    """[A] 0.3–0.5 s: visual choice reaction time of a person watching a screen."""
    interval_min_s: float = 0.5
    """[A] fastest click rate: one click per 0.5 s."""
    interval_max_s: float = 1.0
    """[A] slowest: one per second (look, judge, click)."""
    jog_speed_m_s: float = 0.002
    """[A] 2 mm/s per click: with 0.5 s clicks every 0.5–1 s the capsule makes ~1.3 mm/s far
    from the goal and less near it, near the paper's 0.5–0.74 mm/s."""
    jog_duration_s: float = MAX_JOG_DURATION_S
    """[A] one click = one command of the longest allowed duration (1 mm at 2 mm/s, less than
    the 4 mm tolerance band, so a noise-free operator cannot jump over the band)."""
    tolerance_m: float = 0.002
    """[A] the operator stops when the goal looks within 2 mm."""
    confirm_looks: int = 3
    """[A] looks in a row within tolerance before the operator declares the goal reached."""

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=(
                "bias_correlation_s",
                "tolerance_m",
                "interval_min_s",
                "interval_max_s",
                "jog_speed_m_s",
                "jog_duration_s",
            ),
            non_negative=("perception_noise_m", "perception_bias_m", "reaction_delay_s"),
            integers={"confirm_looks": 1},
        )
        if self.interval_max_s < self.interval_min_s:
            raise ValueError("interval_max_s must be >= interval_min_s")
        if not 0.0 < self.jog_speed_m_s <= MAX_JOG_SPEED_M_S:
            raise ValueError(f"jog_speed_m_s must be in (0, {MAX_JOG_SPEED_M_S}]")
        if not 0.0 < self.jog_duration_s <= MAX_JOG_DURATION_S:
            raise ValueError(f"jog_duration_s must be in (0, {MAX_JOG_DURATION_S}]")


class SimulatedOperator:
    """A seeded, deterministic model of a person driving the capsule with jog clicks.

    Call :meth:`step` every screen refresh (any rate ≥ a few Hz) with the true capsule
    position; it returns a :class:`JogCommand` when the operator clicks, else None. "forward"
    means toward increasing path coordinate: the caller must give the jog mapper a heading
    that points that way.
    """

    def __init__(self, params: OperatorParams | None = None, seed: int = 0) -> None:
        self.params = params or OperatorParams()
        self._rng = np.random.default_rng(seed)
        self._history: deque[tuple[float, FloatArray]] = deque()
        self._bias = self._rng.normal(0.0, self.params.perception_bias_m, 3)
        self._bias_t_s: float | None = None
        self._next_look_t_s: float | None = None
        self._in_band = 0
        self.done = False
        """True once the operator believes the capsule is on the goal."""
        self.clicks: list[JogCommand] = []
        """Every command issued, in order."""
        self.last_belief_s: float | None = None
        """Path coordinate of the capsule as the operator last judged it."""

    def step(
        self,
        t_s: float,
        true_capsule_position: FloatArray,
        path_s_of: Callable[[FloatArray], float] | float,
        goal_s: float,
        path_length_m: float = 1.0,
    ) -> JogCommand | None:
        """Let the operator look (if due) and perhaps click.

        Parameters
        ----------
        t_s : float
            Clock time, s (non-decreasing).
        true_capsule_position : ndarray, shape (3,)
            True capsule centre now, m: what the screen will show (with the perception error)
            after the reaction delay.
        path_s_of : callable or float
            Map from a seen point (3,) to its path coordinate; or, when a float, the true path
            coordinate of the capsule now, to which the along-path error is added.
        goal_s : float
            Goal path coordinate.
        path_length_m : float
            Metres per unit of path coordinate (the path's length for s in [0, 1]; 1 when s is
            already in metres).

        Returns
        -------
        JogCommand or None
            The click, if the operator clicks now.
        """
        p = self.params
        position = np.asarray(true_capsule_position, dtype=float)
        if position.shape != (3,):
            raise ValueError(f"true_capsule_position must have shape (3,), got {position.shape}")
        if not path_length_m > 0.0:
            raise ValueError("path_length_m must be > 0")
        if self._history and t_s < self._history[-1][0]:
            raise ValueError("t_s went backward")
        true_s = None if callable(path_s_of) else float(path_s_of)
        self._history.append((t_s, position.copy() if true_s is None else np.array([true_s])))
        if self._next_look_t_s is None:
            self._next_look_t_s = t_s + self._interval()
        if self.done or t_s < self._next_look_t_s:
            return None
        self._next_look_t_s = t_s + self._interval()

        # What was on screen a reaction delay ago.
        seen_t = t_s - p.reaction_delay_s
        while len(self._history) > 1 and self._history[1][0] <= seen_t:
            self._history.popleft()
        seen = self._history[0][1]
        error = self._update_bias(t_s) + self._rng.normal(0.0, p.perception_noise_m, 3)
        if callable(path_s_of):
            belief_s = float(path_s_of(seen + error))
        else:
            # Along a path the error has the per-axis σ: use one component.
            belief_s = float(seen[0]) + float(error[0]) / path_length_m
        self.last_belief_s = belief_s

        to_go_m = (goal_s - belief_s) * path_length_m
        if abs(to_go_m) <= p.tolerance_m:
            self._in_band += 1
            self.done = self._in_band >= p.confirm_looks
            return None
        self._in_band = 0
        cmd = JogCommand(
            "forward" if to_go_m > 0.0 else "backward", p.jog_speed_m_s, p.jog_duration_s, t_s
        )
        self.clicks.append(cmd)
        return cmd

    def _interval(self) -> float:
        return float(self._rng.uniform(self.params.interval_min_s, self.params.interval_max_s))

    def _update_bias(self, t_s: float) -> FloatArray:
        """Advance the Ornstein–Uhlenbeck bias to ``t_s`` (exact discretisation)."""
        p = self.params
        if self._bias_t_s is not None:
            decay = math.exp(-(t_s - self._bias_t_s) / p.bias_correlation_s)
            kick = p.perception_bias_m * math.sqrt(max(1.0 - decay * decay, 0.0))
            self._bias = decay * self._bias + self._rng.normal(0.0, kick, 3)
        self._bias_t_s = t_s
        return np.asarray(self._bias, dtype=float)
