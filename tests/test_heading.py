"""Heading by normal-vector fitting of the moments, its sign, and the motion fallback."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from algorithms.localization.heading import (
    HeadingEstimator,
    HeadingResult,
    sweep_from_eigenvalues,
)
from algorithms.localization.velocity import VelocityFilter

RATE_HZ = 100.0
# Moment-direction noise per axis: a few times the noise-only LM orientation error of ref §2.2
# (0.06–0.6°), for model mismatch.
SIGMA_M_RAD = np.radians(1.5)
POSITION_SIGMA_M = 0.3e-3  # ref §2.5


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane ⟂ ``axis``."""
    e1 = np.cross(axis, [0.3, -0.5, 0.8])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def _moments(axis: np.ndarray, roll: np.ndarray) -> np.ndarray:
    e1, e2 = _basis(axis)
    return np.cos(roll)[:, None] * e1 + np.sin(roll)[:, None] * e2


def _noisy(m: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Unit moments with white noise of ``sigma`` (rad) on each axis ⟂ to them."""
    out = m + rng.normal(scale=sigma, size=m.shape)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def _checked(result: HeadingResult, moment: np.ndarray) -> np.ndarray:
    """The heading, after checking it is a unit vector ⟂ to the moment given."""
    assert result.heading is not None
    h = result.heading
    assert h.shape == (3,)
    assert np.linalg.norm(h) == pytest.approx(1.0, abs=1e-12)
    assert abs(h @ moment) / np.linalg.norm(moment) < 1e-12
    return h


def _predicted_rms_rad(true_window: np.ndarray, sigma: float, window_s: float = 1.0) -> float:
    """First-order rms heading error bound for the newest sample of ``true_window`` (K, 3), one
    sample per 1/RATE_HZ, weighted as the estimator documents (rising linearly over the
    window). Perturbing S = Σ w m mᵀ by noise n ⟂ m turns the normal toward each in-plane
    eigenvector e_j by Σ w (m·e_j)(n·h) / Σ w (m·e_j)², of variance
    σ² Σ w² (m·e_j)² / (Σ w (m·e_j)²)²; re-orthogonalising to the current noisy moment adds σ²."""
    k = true_window.shape[0]
    ages = (k - 1 - np.arange(k)) / RATE_HZ
    w = (window_s - ages) / window_s
    _, vec = np.linalg.eigh((true_window * w[:, None]).T @ true_window)
    var = sigma**2
    for j in (1, 2):
        c = true_window @ vec[:, j]
        var += sigma**2 * float(np.sum(w**2 * c**2)) / float(np.sum(w * c**2)) ** 2
    return float(np.sqrt(var))


@pytest.mark.parametrize(
    "roll_of_t",
    [
        pytest.param(lambda t: np.radians(90.0) * np.sin(2 * np.pi * t), id="rrma-90deg-1hz"),
        pytest.param(lambda t: 2 * np.pi * t, id="crma-1hz"),
    ],
)
def test_nvf_recovers_the_axis_from_noisy_rolling_moments(
    roll_of_t: Callable[[np.ndarray], np.ndarray],
) -> None:
    rng = np.random.default_rng(11)
    axis = np.array([0.8, 0.5, -0.2])
    axis /= np.linalg.norm(axis)
    t = np.arange(400) / RATE_HZ
    true_m = _moments(axis, roll_of_t(t))
    meas_m = _noisy(true_m, SIGMA_M_RAD, rng)
    v = 4e-3 * axis + rng.normal(scale=0.4e-3, size=(t.size, 3))
    est = HeadingEstimator()
    errors = []
    predicted = []
    for k in range(t.size):
        r = est.update(float(t[k]), meas_m[k], v[k])
        if t[k] >= est.window_s:
            assert r.source == "nvf"
            assert r.sweep_deg > 90.0  # far above the 30° threshold either way
            h = _checked(r, meas_m[k])
            errors.append(np.radians(_angle_deg(h, axis)))  # sign too: moving forward
            predicted.append(_predicted_rms_rad(true_m[max(0, k - 100) : k + 1], SIGMA_M_RAD))
    err, pred = np.array(errors), np.array(predicted)
    # The error is mostly the current moment's own noise, one-dimensional: a Gaussian exceeds
    # 5σ with probability 6e-7, so 300 samples stay under it but for 2e-4.
    assert np.all(err < 5.0 * pred)
    # That part is independent per sample (rms known to ~4 %); the fit's part is correlated
    # through the window. 25 % covers both.
    assert np.sqrt(np.mean(err**2)) < 1.25 * float(np.sqrt(np.mean(pred**2)))
    assert est.sign_known


def test_sweep_measure_of_known_arcs() -> None:
    # A uniformly swept arc α reads as α (the definition); the saturation is at 180°.
    for arc_deg in (10.0, 30.0, 90.0, 150.0):
        roll = np.linspace(-0.5, 0.5, 2001) * np.radians(arc_deg)
        m = _moments(np.array([0.0, 0.0, 1.0]), roll)
        assert sweep_from_eigenvalues(np.linalg.eigvalsh(m.T @ m)) == pytest.approx(
            arc_deg, abs=0.5
        )
    still = np.tile([0.0, 1.0, 0.0], (50, 1))
    assert sweep_from_eigenvalues(np.linalg.eigvalsh(still.T @ still)) == pytest.approx(0.0)
    # Moments scattered in all directions fit no plane: no sweep either.
    assert sweep_from_eigenvalues(np.array([1.0, 1.0, 1.0])) == pytest.approx(0.0)
    # Nor does such scatter around a still moment: moments spread uniformly over the sphere
    # add c·I to S (the mean of m mᵀ over the sphere is I/3), which moves λ3 and λ2 alike.
    assert sweep_from_eigenvalues(np.array([0.2, 0.2, 1.0])) == pytest.approx(0.0)
    # Added to a swept arc, it leaves the arc as it was: the measure is (λ2 − λ3)/(λ1 − λ3).
    roll = np.linspace(-0.5, 0.5, 2001) * np.radians(90.0)
    m = _moments(np.array([0.0, 0.0, 1.0]), roll)
    lam = np.linalg.eigvalsh(m.T @ m / roll.size)
    for c in (0.05, 0.2, 1.0):
        assert sweep_from_eigenvalues(lam + c) == pytest.approx(90.0, abs=0.5)
    with pytest.raises(ValueError, match="eigenvalues"):
        sweep_from_eigenvalues(np.zeros(3))


def test_sign_is_kept_through_rrma_reversals_backward_motion_and_a_bend() -> None:
    rng = np.random.default_rng(12)
    t = np.arange(600) / RATE_HZ
    # The axis turns at 10°/s about z (a bend), the moment rocks ±90° at 1 Hz about it, and
    # the capsule moves forward for 2 s, then is pulled backward (withdrawal) for 4 s.
    rate = np.radians(10.0)
    axes = np.stack([np.cos(rate * t), np.sin(rate * t), np.zeros_like(t)], axis=1)
    roll = np.radians(90.0) * np.sin(2 * np.pi * t)
    true_m = np.array([_moments(a, np.array([r]))[0] for a, r in zip(axes, roll, strict=True)])
    meas_m = _noisy(true_m, SIGMA_M_RAD, rng)
    speed = np.where(t < 2.0, 5e-3, -5e-3)
    v = speed[:, None] * axes + rng.normal(scale=0.4e-3, size=(t.size, 3))
    est = HeadingEstimator()
    # The fit over a 1 s window of a plane turning at ω lags by at most ω·T.
    lag_rad = rate * est.window_s
    worst = 0.0
    for k in range(t.size):
        r = est.update(float(t[k]), meas_m[k], v[k])
        if t[k] >= est.window_s:
            assert r.source == "nvf"
            h = _checked(r, meas_m[k])
            worst = max(worst, np.radians(_angle_deg(h, axes[k])))
    # 5σ over 500 samples, as in the test above.
    assert worst < lag_rad + 5.0 * _predicted_rms_rad(true_m[-101:], SIGMA_M_RAD)


def test_lag_in_a_bend_follows_the_recency_weights() -> None:
    # Noise-free: only the lag is left. The weights rise linearly over the window, so the
    # data's mean age is T/3 and the fitted normal lags the turning axis by ω·T/3 on average
    # (uniform weights: ω·T/2), and never by more than the whole window's turn ω·T.
    t = np.arange(600) / RATE_HZ
    rate = np.radians(10.0)
    axes = np.stack([np.cos(rate * t), np.sin(rate * t), np.zeros_like(t)], axis=1)
    roll = np.radians(90.0) * np.sin(2 * np.pi * t)
    true_m = np.array([_moments(a, np.array([r]))[0] for a, r in zip(axes, roll, strict=True)])
    est = HeadingEstimator()
    lags = []
    for k in range(t.size):
        r = est.update(float(t[k]), true_m[k], 5e-3 * axes[k])
        if t[k] >= est.window_s:
            lags.append(np.radians(_angle_deg(_checked(r, true_m[k]), axes[k])))
    assert np.mean(lags) < rate * est.window_s / 3.0
    assert np.max(lags) < rate * est.window_s


def test_the_first_sustained_motion_sets_the_sign_once() -> None:
    rng = np.random.default_rng(13)
    axis = np.array([0.0, 1.0, 0.0])
    t = np.arange(500) / RATE_HZ
    meas_m = _noisy(_moments(axis, np.radians(90.0) * np.sin(2 * np.pi * t)), SIGMA_M_RAD, rng)
    est = HeadingEstimator()
    signs = []
    for k in range(t.size):
        # No velocity for 1.5 s (provisional sign), then backward for good (the fit alone
        # cannot know; the convention takes the first sustained motion as forward), then
        # forward.
        if t[k] < 1.5:
            vel = None
        elif t[k] < 3.0:
            vel = -3e-3 * axis
        else:
            vel = 3e-3 * axis
        r = est.update(float(t[k]), meas_m[k], vel)
        if t[k] > 0.5:
            assert r.source == "nvf"
            signs.append(np.sign(_checked(r, meas_m[k]) @ axis))
        # The sign waits for velocities filling 90 % of the window (from 1.5 s to 2.4 s).
        if t[k] < 2.395:
            assert not est.sign_known
        if t[k] > 2.405:
            assert est.sign_known
    signs_arr = np.array(signs)
    t_signs = t[t > 0.5]
    # Provisional: one sign, kept; set by the first motion to −axis, then never flipped again,
    # though the capsule moves forward from 3 s on.
    assert len(set(signs_arr[t_signs < 2.395])) == 1
    assert np.all(signs_arr[t_signs > 2.405] == -1.0)


def test_velocity_noise_at_rest_does_not_set_the_sign() -> None:
    rng = np.random.default_rng(17)
    axis = np.array([0.6, 0.0, 0.8])
    t = np.arange(1500) / RATE_HZ
    meas_m = _noisy(_moments(axis, np.radians(90.0) * np.sin(2 * np.pi * t)), SIGMA_M_RAD, rng)
    # Rocking in place for 10 s, then moving forward at 3 mm/s.
    positions = np.maximum(t - 10.0, 0.0)[:, None] * 3e-3 * axis
    positions += rng.normal(scale=POSITION_SIGMA_M, size=positions.shape)
    vf, est = VelocityFilter(), HeadingEstimator()
    bursts = 0
    for k in range(t.size):
        v = vf.update(float(t[k]), positions[k])
        r = est.update(float(t[k]), meas_m[k], v)
        if t[k] < 10.0:
            # Single velocities exceed 1 mm/s along the axis now and then (2.5σ of the 0.4 mm/s
            # per-sample noise); the window's median (σ ≈ 0.1 mm/s) does not.
            bursts += int(abs(v @ axis) > est.min_speed_m_s)
            assert not est.sign_known
    assert bursts > 0
    assert est.sign_known and r.source == "nvf"
    assert _checked(r, meas_m[-1]) @ axis > 0.99


def test_dma_heading_from_the_motion_held_when_stopped() -> None:
    rng = np.random.default_rng(14)
    axis = np.array([1.0, 0.0, 0.0])
    m0 = np.array([0.0, 0.6, 0.8])  # no rolling: the moment stays put (⟂ axis)
    t = np.arange(1000) / RATE_HZ
    speed = 10e-3
    # Forward 3 s, pulled back 2 s, stopped 5 s.
    x = np.where(t < 3.0, speed * t, np.where(t < 5.0, speed * (6.0 - t), speed))
    positions = np.zeros((t.size, 3))
    positions[:, 0] = x
    positions[:, 2] = 0.1
    positions += rng.normal(scale=POSITION_SIGMA_M, size=positions.shape)
    vf, est = VelocityFilter(), HeadingEstimator()
    sources = []
    worst_moving = 0.0
    for k in range(t.size):
        v = vf.update(float(t[k]), positions[k])
        m = _noisy(m0[None, :], np.radians(0.5), rng)[0]
        r = est.update(float(t[k]), m, v)
        sources.append(r.source)
        assert r.sweep_deg < est.min_sweep_deg
        if r.heading is None:
            assert r.source == "none" and t[k] < 1.0
            continue
        h = _checked(r, m)
        if 1.0 <= t[k] < 2.9:
            assert r.source == "motion"
            worst_moving = max(worst_moving, _angle_deg(h, axis))
        # Forward, backward or stopped: the heading keeps pointing forward.
        assert h @ axis > 0.9
    # Per-sample direction noise: the velocity's σ_v/V ⟂ to the motion (σ_v from the filter's
    # gain) and the moment's 0.5° from the re-orthogonalisation; 5× their rms over ~200 samples.
    sigma_v = POSITION_SIGMA_M * vf.noise_gain()
    bound = 5.0 * np.degrees(np.hypot(sigma_v / speed, np.radians(0.5)))
    assert worst_moving < bound
    stopped = np.array(sources)[t >= 6.5]  # more than a window after the stop
    assert np.all(stopped == "held")
    held = _checked(est.update(10.0, m0, np.zeros(3)), m0)
    assert _angle_deg(held, axis) < bound
    assert est.sign_known
    # The capsule is turned while stopped: the held heading follows, re-orthogonalised to the
    # new moment (the nearest direction ⟂ to it). The estimator projects its last motion
    # heading, which was ⟂ to a noisy moment, so the two differ by up to that noise (4 × 0.5°).
    m1 = np.array([-0.3, 0.6, 0.74])
    m1 /= np.linalg.norm(m1)
    r = est.update(10.01, m1, np.zeros(3))
    h = _checked(r, m1)
    assert r.source == "held"
    expected = held - (held @ m1) * m1
    assert _angle_deg(h, expected / np.linalg.norm(expected)) < 2.0
    assert _angle_deg(h, held) > 10.0  # it did move: by asin(0.3) ≈ 17°


def test_velocity_noise_alone_does_not_move_a_held_heading() -> None:
    rng = np.random.default_rng(15)
    axis = np.array([1.0, 0.0, 0.0])
    m0 = np.array([0.0, 0.0, 1.0])
    est, vf = HeadingEstimator(), VelocityFilter()
    t = np.arange(3000) / RATE_HZ
    speed = 10e-3
    # 2 s forward establish the heading, then the capsule rests for 28 s.
    x = np.minimum(t, 2.0) * speed
    positions = np.stack([x, np.zeros_like(t), np.full_like(t, 0.1)], axis=1)
    positions += rng.normal(scale=POSITION_SIGMA_M, size=positions.shape)
    moving_noise = 0
    first_held: np.ndarray | None = None
    for k in range(t.size):
        v = vf.update(float(t[k]), positions[k])
        r = est.update(float(t[k]), m0, v)
        if t[k] <= 3.5:
            continue
        # At rest the filter's noise crosses the 1 mm/s threshold now and then (|v| of a 3-D
        # Gaussian of 0.4 mm/s per axis exceeds 2.5σ a few % of the time)...
        moving_noise += int(np.linalg.norm(v) > est.min_speed_m_s)
        # ... but a window (plus the filter's) after the motion ended the heading is held,
        # and stays exactly so.
        assert r.source == "held"
        h = _checked(r, m0)
        if first_held is None:
            first_held = h
            # As good as the motion's direction: 4 × σ_v/V per sample.
            assert _angle_deg(h, axis) < 4.0 * np.degrees(
                POSITION_SIGMA_M * vf.noise_gain() / speed
            )
        np.testing.assert_allclose(h, first_held, atol=1e-12)
    assert moving_noise > 0  # the test did exercise noise above the threshold


def test_a_held_heading_does_not_random_walk_with_the_moment_noise() -> None:
    """Held for 30 s with noisy moments (1.5° per axis, no rolling), the heading is the last
    good one made ⟂ to each new moment, never the last output re-projected again and again:
    so it is never further from the last good heading than the new moment is from the moment
    that heading was made ⟂ to (projecting a unit vector ⟂ m_ref onto the plane ⟂ m turns
    it by asin(|h·m|) ≤ the angle between m and m_ref)."""
    rng = np.random.default_rng(18)
    axis = np.array([1.0, 0.0, 0.0])
    m0 = np.array([0.0, 0.6, 0.8])
    t = np.arange(3200) / RATE_HZ
    est = HeadingEstimator()
    reference: np.ndarray | None = None
    m_reference = m0
    held = 0
    for k in range(t.size):
        m = _noisy(m0[None, :], SIGMA_M_RAD, rng)[0]
        moving = t[k] < 2.0  # 2 s forward at 10 mm/s set the heading, then it rests
        r = est.update(float(t[k]), m, 10e-3 * axis if moving else np.zeros(3))
        if r.heading is None:  # the first frames, before the motion is sustained
            assert reference is None
            continue
        h = _checked(r, m)
        if r.source != "held":
            reference, m_reference = h, m
            continue
        assert reference is not None
        held += 1
        assert _angle_deg(h, reference) <= _angle_deg(m, m_reference) + 1e-9
    assert held > 2900


def test_small_rocking_is_ill_conditioned_and_falls_back() -> None:
    rng = np.random.default_rng(16)
    axis = np.array([0.0, 0.6, 0.8])
    t = np.arange(300) / RATE_HZ
    # ±5° reads as ~12° (< 30°): the plane is not trusted. ±20° reads as ~49°: it is.
    small = _noisy(_moments(axis, np.radians(5.0) * np.sin(2 * np.pi * t)), SIGMA_M_RAD, rng)
    est = HeadingEstimator()
    for k in range(t.size):
        r = est.update(float(t[k]), small[k], None)
        assert r.source == "none" and r.heading is None
    assert 5.0 < r.sweep_deg < 20.0
    est = HeadingEstimator()
    for k in range(t.size):
        r = est.update(float(t[k]), small[k], 5e-3 * axis)
        if t[k] >= 1.0:
            assert r.source == "motion"
            # Exact velocity: only the moment's noise, 5σ over 200 samples.
            assert _angle_deg(_checked(r, small[k]), axis) < 5.0 * np.degrees(SIGMA_M_RAD)
    true_large = _moments(axis, np.radians(20.0) * np.sin(2 * np.pi * t))
    large = _noisy(true_large, SIGMA_M_RAD, rng)
    est = HeadingEstimator()
    for k in range(t.size):
        r = est.update(float(t[k]), large[k], None)
    assert r.source == "nvf" and r.sweep_deg > 40.0
    # Sign unknown (no velocity given): compare the axis line.
    error = np.arccos(min(1.0, abs(_checked(r, large[-1]) @ axis)))
    assert error < 4.0 * _predicted_rms_rad(true_large[-101:], SIGMA_M_RAD)
    # After a gap longer than the window, one moment is left: nothing to fit, the heading
    # is held.
    r = est.update(10.0, large[-1], None)
    assert r.source == "held" and r.sweep_deg == 0.0


def test_motion_along_the_moment_says_nothing_about_the_axis() -> None:
    """Motion within ~12° of the moment (its part ⟂ to it below 0.2) does not say where the
    axis is; 20° off it does: the heading is the motion made ⟂ to the moment."""
    m0 = np.array([0.0, 1.0, 0.0])
    across = np.array([0.0, 0.0, 1.0])
    for off_deg in (0.0, 5.0):
        est = HeadingEstimator()
        v = 5e-3 * (np.cos(np.radians(off_deg)) * m0 + np.sin(np.radians(off_deg)) * across)
        for k in range(200):
            r = est.update(k / RATE_HZ, m0, v)
        assert r.source == "none" and r.heading is None, off_deg
    est = HeadingEstimator()
    v = 5e-3 * (np.cos(np.radians(20.0)) * m0 + np.sin(np.radians(20.0)) * across)
    for k in range(200):
        r = est.update(k / RATE_HZ, m0, v)
    assert r.source == "motion"
    np.testing.assert_allclose(_checked(r, m0), across, atol=1e-12)


def test_reset_forgets_samples_heading_and_sign() -> None:
    est = HeadingEstimator()
    axis = np.array([0.0, 0.0, 1.0])
    t = np.arange(200) / RATE_HZ
    m = _moments(axis, np.radians(90.0) * np.sin(2 * np.pi * t))
    for k in range(t.size):
        r = est.update(float(t[k]), m[k], 3e-3 * axis)
    assert r.source == "nvf" and est.sign_known
    est.reset()
    assert not est.sign_known
    # Earlier times are fine again, and with a still moment and no velocity nothing is known.
    r = est.update(0.0, m[0], None)
    assert r.heading is None and r.source == "none"
    r = est.update(0.01, m[0], None)
    assert r.heading is None and r.source == "none"


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="window_s"):
        HeadingEstimator(window_s=0.0)
    with pytest.raises(ValueError, match="min_sweep_deg"):
        HeadingEstimator(min_sweep_deg=0.0)
    with pytest.raises(ValueError, match="min_speed_m_s"):
        HeadingEstimator(min_speed_m_s=-1.0)
    est = HeadingEstimator()
    with pytest.raises(ValueError, match="moment_dir"):
        est.update(0.0, np.zeros(3), None)
    with pytest.raises(ValueError, match="moment_dir"):
        est.update(0.0, np.array([1.0, np.nan, 0.0]), None)
    with pytest.raises(ValueError, match="moment_dir"):
        est.update(0.0, np.ones(2), None)
    with pytest.raises(ValueError, match="velocity_m_s"):
        est.update(0.0, np.ones(3), np.array([0.0, np.inf, 0.0]))
    est.update(1.0, np.ones(3), None)
    with pytest.raises(ValueError, match="increase"):
        est.update(1.0, np.ones(3), None)


def test_a_direction_hint_fixes_the_sign_before_any_motion() -> None:
    """Rocking in place (no motion): without a hint the sign stays provisional; with the
    lumen's direction as a hint it is known at once and points forward."""
    axis = np.array([0.0, 1.0, 0.0])
    results = {}
    for hinted in (False, True):
        estimator = HeadingEstimator()
        if hinted:
            estimator.set_direction_hint(np.array([0.2, 1.0, 0.1]))
        for k in range(100):
            angle = 0.5 * np.pi * np.sin(2 * np.pi * k / 100)
            moment = np.array([np.cos(angle), 0.0, np.sin(angle)])
            result = estimator.update(k * 0.01, moment, np.zeros(3))
        results[hinted] = (estimator.sign_known, result.heading)
    assert results[False][0] is False
    known, heading = results[True]
    assert known and heading is not None and heading @ axis > 0.99
    with pytest.raises(ValueError, match="zero"):
        HeadingEstimator().set_direction_hint(np.zeros(3))


@pytest.mark.parametrize(("off_deg", "used"), [(50.0, True), (70.0, False), (90.0, False)])
def test_a_direction_hint_far_from_the_axis_is_ignored(off_deg: float, used: bool) -> None:
    """A hint sets the sign only within 60° of the fitted axis: further off it says little
    about which way the axis points, and across it nothing."""
    axis = np.array([0.0, 1.0, 0.0])
    off = np.radians(off_deg)
    estimator = HeadingEstimator()
    estimator.set_direction_hint(np.array([np.sin(off), np.cos(off), 0.0]))
    for k in range(100):  # rocking in place about y, no motion
        angle = 0.5 * np.pi * np.sin(2 * np.pi * k / 100)
        moment = np.array([np.cos(angle), 0.0, np.sin(angle)])
        result = estimator.update(k * 0.01, moment, np.zeros(3))
    assert result.source == "nvf"
    assert estimator.sign_known is used
    if used:
        assert _checked(result, moment) @ axis > 0.99


def test_velocity_noise_across_the_lumen_does_not_turn_a_known_heading() -> None:
    """Once the axis is known from rolling, a slow capsule whose velocity estimate points 60°
    off (noise, high above the array) keeps its heading: the lumen does not turn like that."""
    estimator = HeadingEstimator()
    estimator.set_direction_hint(np.array([1.0, 0.0, 0.0]))
    t = 0.0
    for k in range(100):  # rocking about x: the axis is x
        angle = 0.5 * np.pi * np.sin(2 * np.pi * k / 100)
        estimator.update(t, np.array([0.0, np.cos(angle), np.sin(angle)]), np.zeros(3))
        t += 0.01
    off_axis = 0.004 * np.array([np.cos(np.radians(60)), np.sin(np.radians(60)), 0.0])
    for _ in range(200):  # no rolling, steady "motion" 60° off the axis
        result = estimator.update(t, np.array([0.0, 0.0, 1.0]), off_axis)
        t += 0.01
    assert result.heading is not None
    assert result.heading @ np.array([1.0, 0.0, 0.0]) > np.cos(np.radians(30))
