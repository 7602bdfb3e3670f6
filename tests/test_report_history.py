"""Interpolation of the actuator's reports at each sensor's sample instant."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.localization.report_history import ActuatorReportHistory


def test_a_rotating_moment_is_interpolated_on_the_circle() -> None:
    history = ActuatorReportHistory()
    for k in range(5):
        angle = 0.1 * k
        history.add(
            0.004 * k,
            [0.0, 0.0, 0.25 + 0.001 * k],
            67.7 * np.array([np.cos(angle), np.sin(angle), 0.0]),
        )
    centers, moments = history.at(np.array([0.002, 0.006, 0.02]))
    np.testing.assert_allclose(centers[:, 2], [0.2505, 0.2515, 0.254])  # the last is held
    np.testing.assert_allclose(np.linalg.norm(moments, axis=1), 67.7, rtol=1e-12)
    # Halfway between 0 and 0.1 rad the chord's direction is exactly 0.05 rad.
    assert np.arctan2(moments[0, 1], moments[0, 0]) == pytest.approx(0.05, abs=1e-12)


def test_reports_must_come_in_order_and_exist() -> None:
    history = ActuatorReportHistory(capacity=3)
    with pytest.raises(ValueError, match="no actuator report"):
        history.at([0.0])
    history.add(1.0, np.zeros(3), [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="increasing time"):
        history.add(1.0, np.zeros(3), [1.0, 0.0, 0.0])
    for t in (2.0, 3.0, 4.0):
        history.add(t, [t, 0.0, 0.0], [1.0, 0.0, 0.0])
    # The oldest report was forgotten: before 2 s the first kept one is held.
    centers, _ = history.at([0.0])
    assert centers[0, 0] == 2.0
