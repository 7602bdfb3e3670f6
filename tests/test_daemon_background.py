"""The background capture from live frames, as on the hardware: the arm-held magnet cannot leave
the array's neighbourhood, so its modelled field at its reported pose is subtracted, and a
magnet parked too near is refused. Judged against the simulated station's own capture, which
has no magnet in the world at all."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.daemon.station import MAX_PARKED_FIELD_T
from tests.daemon.harness import config, running, until

FAR_CENTRE_M = np.array([0.0, 0.48, 0.72])
"""Straight above the arm's base, as high as it comfortably reaches: 0.87 m from the array's
centre, where the magnet's field at the sensors is ~20 µT."""


@pytest.mark.asyncio
async def test_a_parked_magnets_field_is_subtracted_and_a_near_one_refused(
    tmp_path: Path,
) -> None:
    cfg = config(
        tmp_path, safety={"max_speed_m_s": 0.15, "max_accel_m_s2": 1.0, "max_axis_rate_rad_s": 1.0}
    )
    async with running(cfg) as (_client, station):
        sim = station.devices.sim
        assert sim is not None
        sim.world.capsule_removed = True  # the operator takes the capsule out first
        # Where the station starts, 15 cm above the capsule, the magnet is far too near.
        with pytest.raises(ValueError, match="too near the array: its field reaches"):
            await station.calibrate(20, live=True)
        assert station.model is None
        # Parked far: the arm carries it there through the station's own streaming.
        arm = station.arm_state
        assert arm is not None
        station.arm_goal = station.mapping.arm_target(
            FAR_CENTRE_M, np.array([0.0, 0.0, -1.0]), arm.tcp_rotation_base
        )
        station.stopped = False

        def parked() -> bool:
            pose = station.actuator_pose_now()
            return pose is not None and float(np.linalg.norm(pose.center_m - FAR_CENTRE_M)) < 1e-3

        await until(parked, 30.0, "the magnet parked")
        station.halt_commands()
        result = await station.calibrate(50, live=True)
        # Its field there is well above the noise: leaving it in would spoil the background.
        assert 10e-6 < result["actuator_field_T"] < MAX_PARKED_FIELD_T
        live = station.model
        assert live is not None
        # The reference: the simulated station's capture with no magnet in the world.
        await station.calibrate(50)
        exact = station.model
        assert exact is not None
        error = np.linalg.norm(live.background_T - exact.background_T, axis=1)
        # What remains: the sensors' own errors on the magnet's field (gain 0.5 %, alignment
        # 0.5°: ~1 % σ), the arm's pose and moment errors (~0.5 %), within 3 % of the field,
        # and two means of 50 noisy frames (0.1 µT σ per axis between them, 5 σ).
        field = result["actuator_field_T"]
        assert error.max() < 0.03 * field + 5 * 0.1e-6 * np.sqrt(3), (error.max(), field)
