"""The simulated tele-operator on a 1-D toy plant.

The plant: the capsule moves along x (the path coordinate, in metres) with a first-order
velocity lag τ behind the jog in force (speed toward the click's direction while the click
lasts, zero otherwise). It is a stand-in for "the capsule follows the actuator with a lag".
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from algorithms.operator_model import OperatorParams, SimulatedOperator
from algorithms.teleop import JogCommand

GOAL_M = 0.025
TAU_S = 0.2
DT_S = 0.02


@dataclasses.dataclass
class Trial:
    error_m: float
    time_s: float
    clicks: list[JogCommand]
    done: bool


def _trial(params: OperatorParams, seed: int, t_max: float = 200.0, float_s: bool = False) -> Trial:
    op = SimulatedOperator(params, seed)
    x, v, t = 0.0, 0.0, 0.0
    cmd: JogCommand | None = None
    while t < t_max and not op.done:
        position = np.array([x, 0.0, 0.0])
        s_of = x if float_s else (lambda p: float(p[0]))
        click = op.step(t, position, s_of, GOAL_M)
        if click is not None:
            cmd = click
        v_cmd = 0.0
        if cmd is not None and cmd.issued_t_s <= t < cmd.end_t_s:
            v_cmd = cmd.speed_m_s if cmd.direction == "forward" else -cmd.speed_m_s
        v += (v_cmd - v) * DT_S / TAU_S
        x += v * DT_S
        t += DT_S
    return Trial(x - GOAL_M, t, op.clicks, op.done)


NOISE_FREE = OperatorParams(perception_noise_m=0.0, perception_bias_m=0.0)


def test_a_noise_free_operator_stops_within_its_tolerance() -> None:
    # Belief = truth at every look, and the confirming looks come ≥ 3 × 0.5 s after the last
    # click, when the lagging plant (τ = 0.2 s) has long stopped: so |e| ≤ tolerance.
    for seed in range(20):
        trial = _trial(NOISE_FREE, seed)
        assert trial.done
        assert abs(trial.error_m) <= NOISE_FREE.tolerance_m


def test_final_error_is_of_the_order_of_the_perception_noise() -> None:
    p = OperatorParams()
    trials = [_trial(p, seed) for seed in range(300)]
    assert all(t.done for t in trials)
    errors = np.abs([t.error_m for t in trials])
    mean = float(np.mean(errors))
    standard_error = float(np.std(errors)) / np.sqrt(len(errors))
    # Derived in algorithms.operator_model: σ_b √(2/π) ≤ E|e| ≤ tol + σ_e √(2/π),
    # σ_e² = σ_b² + σ_n²; 3 standard errors of Monte-Carlo margin either side.
    k = np.sqrt(2.0 / np.pi)
    sigma_e = np.hypot(p.perception_bias_m, p.perception_noise_m)
    assert mean >= k * p.perception_bias_m - 3.0 * standard_error
    assert mean <= p.tolerance_m + k * sigma_e + 3.0 * standard_error
    # And noise makes it worse than the noise-free operator can be (≤ tol, uniform-ish in it).
    assert mean > float(np.mean(np.abs([_trial(NOISE_FREE, s).error_m for s in range(50)])))


def test_a_longer_reaction_delay_takes_longer() -> None:
    # Noise-free and with the same seed the looks fall at the same instants, so the only
    # difference is the stale view: the operator sees arrival later and clicks on past it.
    fast = dataclasses.replace(NOISE_FREE, reaction_delay_s=0.3)
    slow = dataclasses.replace(NOISE_FREE, reaction_delay_s=1.2)
    for seed in range(30):
        assert _trial(slow, seed).time_s > _trial(fast, seed).time_s


def test_deterministic_per_seed() -> None:
    p = OperatorParams()
    a, b, c = _trial(p, 5), _trial(p, 5), _trial(p, 6)

    def key(trial: Trial) -> list[tuple[str, float]]:
        return [(str(k.direction), k.issued_t_s) for k in trial.clicks]

    assert key(a) == key(b) and a.error_m == b.error_m
    assert key(a) != key(c)


def test_clicks_no_faster_than_its_rate_and_of_fixed_size() -> None:
    p = OperatorParams()
    for seed in range(10):
        clicks = _trial(p, seed).clicks
        gaps = np.diff([k.issued_t_s for k in clicks])
        # The plant steps by DT_S, so a look can land up to one step late, never early.
        assert np.all(gaps >= p.interval_min_s - 1e-9)
        assert all(
            k.speed_m_s == p.jog_speed_m_s and k.duration_s == p.jog_duration_s for k in clicks
        )


def test_overshoot_is_corrected_by_backward_clicks() -> None:
    trials = [_trial(OperatorParams(), seed) for seed in range(30)]
    backward = sum(any(k.direction == "backward" for k in t.clicks) for t in trials)
    assert backward > 0  # the noisy, delayed operator sometimes passes the goal and comes back


def test_the_path_coordinate_may_be_given_directly() -> None:
    trial = _trial(NOISE_FREE, 1, float_s=True)
    assert trial.done and abs(trial.error_m) <= NOISE_FREE.tolerance_m


@pytest.mark.parametrize(
    ("name", "value"),
    [("perception_noise_m", -1.0), ("tolerance_m", 0.0), ("jog_speed_m_s", 1.0)],
)
def test_bad_parameters_are_named(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=name):
        kwargs: dict[str, Any] = {name: value}
        OperatorParams(**kwargs)
