"""The localization benchmark's run: frames scored against the truth, both trackers timed."""

from __future__ import annotations

import numpy as np
import pytest

from server.commands.bench_localization import SETTLE_S, _longest_gap_s, _run, _scenario
from simulators.parameters import SensorParams


def test_one_run_scores_every_frame_after_the_settling_time() -> None:
    run = _run(_scenario(0.10, (0.0, 0.0), SensorParams()), 0.2, seed=3, seconds=SETTLE_S + 0.5)
    frames = len(run["t_s"])
    assert frames >= 140
    assert len(run["subarray_ms"]) == len(run["full_ms"]) == frames
    scored = sum(1 for t in run["t_s"] if t >= SETTLE_S)
    assert len(run["position_mm"]) == scored
    # A real localizer on the simulated station: millimetres, not centimetres.
    assert np.sqrt(np.mean(np.square(run["position_mm"]))) < 5.0


def test_longest_gap() -> None:
    assert _longest_gap_s([0.0, 0.01, 0.02, 0.03, 0.04], [0, 1, 1, 0, 1]) == pytest.approx(0.02)
