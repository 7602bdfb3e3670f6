"""The daemon's sensor loop: a loop that fell behind reads what is queued and is current."""

from __future__ import annotations

import asyncio
import statistics
import time
from pathlib import Path
from typing import Any

import pytest

from tests.daemon.harness import OPERATOR, PACE, act, config, running, start_inserting, until


@pytest.mark.asyncio
async def test_after_a_stall_the_sensor_loop_leaves_no_backlog(tmp_path: Path) -> None:
    # One read per tick would keep a backlog for good: the array goes on producing at the
    # rate the loop reads. The frames behind are then as old as the backlog is long, and so
    # is every estimate made from them.
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        sim = station.devices.sim
        assert sim is not None
        sensor = station.loops["sensor"]
        await until(lambda: sensor.stats.ticks > 10, 5.0 * PACE, "the sensor loop")
        period_real_s = sensor.period_s / PACE
        for _ in range(3):
            time.sleep(5 * period_real_s)  # noqa: ASYNC251 - the event loop is away
            await asyncio.sleep(0.05)
            backlog = []
            for _ in range(30):
                backlog.append(len(sim.frames))
                await asyncio.sleep(period_real_s / 3)
            # Between the array's sweeps and the loop's reads a frame may be waiting.
            assert statistics.median(backlog) <= 1, backlog
        assert station.workflow.latch is None


@pytest.mark.asyncio
async def test_frames_past_the_actuator_reports_are_not_localized(tmp_path: Path) -> None:
    # The arm stops reporting: the reports end at its last state. A frame after that would be
    # localized against a magnet pose held still while the magnet turns.
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        await until(lambda: station.estimate is not None, 5.0 * PACE, "estimates")
        assert station.frames_without_reports == 0
        sim = station.devices.sim
        assert sim is not None
        sim.inject("arm_disconnect")
        await until(
            lambda: station.frames_without_reports >= 10, 5.0 * PACE, "frames left unlocalized"
        )
        estimate = station.estimate
        assert estimate is not None
        metrics = (await client.get("/metrics", headers=OPERATOR)).text
        (line,) = [x for x in metrics.splitlines() if x.startswith("capnav_frames_without")]
        assert int(line.split()[1]) >= 10, line
        # No estimate from a frame whose last sensor came after the last report.
        assert estimate.t_s <= station.reporter.newest_t_s, (
            estimate.t_s,
            station.reporter.newest_t_s,
        )


@pytest.mark.asyncio
async def test_a_localizer_that_keeps_failing_is_a_fault_with_its_own_reason(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with running(config(tmp_path)) as (client, station):
        await start_inserting(client, station)

        async def localize(*args: Any) -> Any:
            raise RuntimeError("singular normal equations")

        monkeypatch.setattr(station.compute, "localize", localize)
        await until(lambda: station.workflow.latch is not None, 5.0, "the fault")
        latch = station.workflow.latch
        assert latch is not None
        # Not "localization lost" a while later: the localizer's own words, at once.
        assert "localization failed on 20 frames in a row" in latch.reason
        assert "RuntimeError: singular normal equations" in latch.reason
        assert station.stopped and station.arm_goal is None
        # The task lives on for after the fault: looked at once its safe stop has returned
        # (the latch comes at the stop's start, with the task still inside it).
        await until(lambda: station.safe_stops_completed > 0, 5.0, "the safe stop")
        await asyncio.sleep(0.05)  # a few localization ticks after it
        assert not station._tasks[-1].done()


@pytest.mark.asyncio
async def test_a_localization_task_that_ends_is_a_fault(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with running(config(tmp_path)) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200

        async def broken(t_s: float) -> bool:
            raise RuntimeError("a bug outside the localizer")

        monkeypatch.setattr(station, "_reports_through", broken)
        await until(lambda: station.workflow.latch is not None, 5.0, "the fault")
        latch = station.workflow.latch
        assert latch is not None
        assert "the localization task ended: RuntimeError: a bug outside" in latch.reason
        # Acknowledged (the bug gone), localization runs again: before, acknowledge left the
        # station un-latched with no localization at all.
        monkeypatch.undo()
        assert (await act(client, "acknowledge")).status_code == 200
        ticks = station.localization_stats.ticks
        await until(lambda: station.localization_stats.ticks > ticks + 20, 5.0, "estimates")
