"""The sliding-window least-squares velocity: noise gain, bias, step response, gaps."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.localization.velocity import VelocityFilter

RATE_HZ = 100.0
SIGMA_M = 0.3e-3  # position noise per axis (ref §2.5)


def _run(filt: VelocityFilter, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.array([filt.update(float(tk), pk) for tk, pk in zip(t, p, strict=True)])


def test_noise_gain_matches_the_slope_variance_and_beats_differencing() -> None:
    rng = np.random.default_rng(1)
    n = 3000
    t = np.arange(n) / RATE_HZ
    p = rng.normal(scale=SIGMA_M, size=(n, 3))
    filt = VelocityFilter(window_s=0.4)
    v = _run(filt, t, p)[100:]  # past the first window
    # Window [t − 0.4, t] inclusive at 100 Hz: N = 41 samples; Σ(t − t̄)² = N (N² − 1) / (12 r²).
    n_win = 41
    assert filt.sample_count == n_win
    sxx = n_win * (n_win**2 - 1) / (12.0 * RATE_HZ**2)
    predicted = SIGMA_M / np.sqrt(sxx)  # 0.40 mm/s
    assert filt.noise_gain() == pytest.approx(1.0 / np.sqrt(sxx), rel=1e-9)
    # The large-N form sqrt(12) σ / (T^1.5 sqrt(r)) is the same to a few per cent.
    assert predicted == pytest.approx(
        np.sqrt(12.0) * SIGMA_M / (0.4**1.5 * np.sqrt(RATE_HZ)), rel=0.05
    )
    measured = float(v.std())
    # Overlapping windows correlate the estimates over ~41 samples: ~2900/41 × 3 axes ≈ 210
    # independent values, so the std is known to ~1/sqrt(2·210) ≈ 5 %; allow 4 of those.
    assert measured == pytest.approx(predicted, rel=0.2)
    assert measured < 3e-3
    # The naive difference: sqrt(2) σ r ≈ 42 mm/s (6000 values: ~1 % on the std).
    naive = np.diff(p, axis=0) * RATE_HZ
    assert float(naive.std()) == pytest.approx(np.sqrt(2.0) * SIGMA_M * RATE_HZ, rel=0.05)
    assert float(naive.std()) > 10.0 * measured


def test_constant_velocity_is_exact_with_irregular_times_gaps_and_large_t() -> None:
    rng = np.random.default_rng(2)
    # Jittered 100 Hz with random dropouts, starting far from t = 0 (a day-long session), so a
    # formula built on raw sums of t and t² would lose the digits.
    dt = rng.uniform(0.005, 0.015, size=400)
    dt[rng.choice(400, size=20, replace=False)] += 0.05
    t = 86_400.0 + np.cumsum(dt)
    v_true = np.array([2.5e-3, -1.0e-3, 0.4e-3])
    p0 = np.array([0.01, -0.02, 0.12])
    p = p0 + (t - t[0])[:, None] * v_true
    v = _run(VelocityFilter(0.4), t, p)
    np.testing.assert_allclose(v[1:], np.broadcast_to(v_true, v[1:].shape), atol=1e-9)


def test_constant_velocity_with_noise_is_unbiased() -> None:
    rng = np.random.default_rng(3)
    n = 3000
    t = np.arange(n) / RATE_HZ
    v_true = np.array([5e-3, 0.0, -2e-3])
    p = t[:, None] * v_true + rng.normal(scale=SIGMA_M, size=(n, 3))
    filt = VelocityFilter(0.4)
    v = _run(filt, t, p)[100:]
    # Mean of ~70 independent windows per axis: its std is 0.40/sqrt(70) ≈ 0.05 mm/s; 4 of those.
    per_window = SIGMA_M * filt.noise_gain()
    np.testing.assert_allclose(v.mean(axis=0), v_true, atol=4.0 * per_window / np.sqrt(70.0))


def test_a_step_in_velocity_is_followed_within_one_window() -> None:
    window = 0.4
    t = np.arange(300) / RATE_HZ
    t_step = 1.0
    v1, v2 = np.array([1e-3, 0.0, 0.0]), np.array([-4e-3, 2e-3, 0.0])
    p = np.where(
        (t < t_step)[:, None],
        t[:, None] * v1,
        t_step * v1 + (t - t_step)[:, None] * v2,
    )
    v = _run(VelocityFilter(window), t, p)
    before = t < t_step + 1e-9
    settled = (t > window) & before
    np.testing.assert_allclose(v[settled], np.broadcast_to(v1, (int(settled.sum()), 3)), atol=1e-12)
    after = t >= t_step + window - 1e-9
    np.testing.assert_allclose(v[after], np.broadcast_to(v2, (int(after.sum()), 3)), atol=1e-12)
    # Half a window after the step the estimate is on its way (strictly between, per axis x).
    mid = int(np.argmin(np.abs(t - (t_step + window / 2))))
    assert v2[0] < v[mid, 0] < v1[0]


def test_fewer_than_two_samples_give_zeros_and_a_gap_empties_the_window() -> None:
    filt = VelocityFilter(0.4)
    np.testing.assert_array_equal(filt.update(0.0, np.array([0.0, 0.0, 0.1])), np.zeros(3))
    assert filt.noise_gain() == np.inf
    v = filt.update(0.01, np.array([1e-5, 0.0, 0.1]))
    np.testing.assert_allclose(v, [1e-3, 0.0, 0.0], atol=1e-12)
    # A 1 s gap: the old sample is out of the window, so the velocity is unknown again.
    np.testing.assert_array_equal(filt.update(1.01, np.array([0.05, 0.0, 0.1])), np.zeros(3))
    assert filt.sample_count == 1
    v = filt.update(1.03, np.array([0.05, 4e-5, 0.1]))
    np.testing.assert_allclose(v, [0.0, 2e-3, 0.0], atol=1e-12)


def test_long_windows_grow_the_buffer_and_reset_forgets() -> None:
    t = np.arange(2000) / RATE_HZ
    v_true = np.array([0.0, 3e-3, 0.0])
    filt = VelocityFilter(window_s=5.0)  # 501 samples, beyond the initial buffer
    v = _run(filt, t, t[:, None] * v_true)
    assert filt.sample_count == 501
    np.testing.assert_allclose(v[1:], np.broadcast_to(v_true, v[1:].shape), atol=1e-12)
    filt.reset()
    assert filt.sample_count == 0
    # After a reset an earlier time is fine again.
    np.testing.assert_array_equal(filt.update(0.0, np.zeros(3)), np.zeros(3))


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="window_s"):
        VelocityFilter(0.0)
    filt = VelocityFilter()
    filt.update(1.0, np.zeros(3))
    with pytest.raises(ValueError, match="increase"):
        filt.update(1.0, np.zeros(3))
    with pytest.raises(ValueError, match="increase"):
        filt.update(0.5, np.zeros(3))
    with pytest.raises(ValueError, match="position_m"):
        filt.update(2.0, np.zeros(2))
    with pytest.raises(ValueError, match="position_m"):
        filt.update(2.0, np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="t_s"):
        filt.update(float("nan"), np.zeros(3))
