"""The daemon's Navigator uses the configured actuation method (``[navigation] actuation``),
and the simulated capsule is the one that method is made for unless ``[simulation]
actuation`` names another. Before, the Navigator always ran RRMA: CRMA's threaded capsule
in the simulation was rocked, not spun, and the motor's speed mode was never used."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest

from server.config import ConfigError, parse_config
from server.daemon.station import Station
from simulators.world import Actuation
from tests.daemon.harness import OPERATOR, act, config, running, start_inserting, until


async def _watch_motor(station: Station, duration_s: float) -> tuple[list[str], list[float]]:
    """The simulated motor's mode and angle (rad), every 20 ms of real time for
    ``duration_s`` of simulated time."""
    world = station.devices.sim.world  # type: ignore[union-attr]
    modes: list[str] = []
    angles: list[float] = []
    t0 = station.clock.now()
    while station.clock.now() - t0 < duration_s:
        modes.append(world.motor.mode)
        angles.append(world.motor.angle_rad)
        await asyncio.sleep(0.02)
    return modes, angles


@pytest.mark.asyncio
@pytest.mark.parametrize("method", ["dma", "crma", "rrma"])
async def test_the_configured_method_drives_the_insertion(tmp_path: Path, method: str) -> None:
    async with running(config(tmp_path, navigation={"actuation": method})) as (client, station):
        world = station.devices.sim.world  # type: ignore[union-attr]
        assert world.actuation is Actuation(method)  # the capsule the method is made for
        assert station.navigator_config.strategy.kind == method.upper()
        status = (await client.get("/api/status", headers=OPERATOR)).json()
        assert status["actuation"] == method
        await start_inserting(client, station)
        await asyncio.sleep(0.3)  # the first motor commands in
        s0 = world.capsule.s_m
        # 6 s: a dragging magnet leads the capsule by some 4 cm before it pulls it free.
        modes, angles = await _watch_motor(station, 6.0)
        advanced = world.capsule.s_m - s0
        turned = max(angles) - min(angles)
        assert advanced > 0.005, f"{method}: the capsule advanced {advanced * 1e3:.1f} mm"
        if method == "crma":
            # Spun on at 1 Hz: six turns in 6 s, in the motor's speed mode throughout.
            assert set(modes) == {"speed"}, set(modes)
            assert turned > 4.0 * 2.0 * math.pi, turned
        elif method == "rrma":
            # Rocked ±90° about a centre that follows the capsule.
            assert set(modes) == {"position"}, set(modes)
            assert 0.8 * math.pi < turned < 2.0 * math.pi, turned
        else:
            # Dragged: the magnet keeps its attitude (a straight tube needs no turn).
            assert set(modes) == {"position"}, set(modes)
            assert turned < math.radians(20.0), math.degrees(turned)


@pytest.mark.asyncio
async def test_a_paused_crma_insertion_stops_the_spinning_magnet(tmp_path: Path) -> None:
    # A speed command runs on in the drive until another replaces it: the pause must stop it.
    async with running(config(tmp_path, navigation={"actuation": "crma"})) as (client, station):
        await start_inserting(client, station)
        world = station.devices.sim.world  # type: ignore[union-attr]
        await until(lambda: world.motor.mode == "speed", 5.0, "the magnet spinning")
        assert (await act(client, "pause")).status_code == 200
        await asyncio.sleep(0.2)  # the drive decelerates to its stop
        modes, angles = await _watch_motor(station, 1.0)
        assert "speed" not in modes, modes
        assert max(angles) - min(angles) < math.radians(5.0)
        s = world.capsule.s_m
        await asyncio.sleep(0.5)
        assert abs(world.capsule.s_m - s) < 0.5e-3


@pytest.mark.asyncio
@pytest.mark.parametrize("hold", ["no estimate", "a refused target"])
async def test_a_crma_hold_stops_the_spinning_magnet(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, hold: str
) -> None:
    # A hold sends nothing and leaves the motor on its set-point: for CRMA a speed, so the
    # magnet spun on and the capsule rolled forward with nothing watching where it went.
    async with running(config(tmp_path, navigation={"actuation": "crma"})) as (client, station):
        await start_inserting(client, station)
        world = station.devices.sim.world  # type: ignore[union-attr]
        await until(lambda: world.motor.mode == "speed", 5.0, "the magnet spinning")
        await until(lambda: abs(world.motor.speed_rad_s) > 5.0, 5.0, "the magnet at speed")
        if hold == "no estimate":
            monkeypatch.setattr(station, "_usable_estimate", lambda: None)
        else:
            check = station.supervisor.check_target

            def refused(center: object, flange: object, capsule: object) -> str | None:
                # The Navigator's targets (checked with the capsule) only, not the setpoints
                # streamed on the way to the last accepted one.
                if capsule is None:
                    return check(center, flange, capsule)  # type: ignore[arg-type]
                return "outside the test's box"

            monkeypatch.setattr(station.supervisor, "check_target", refused)
        await until(lambda: abs(world.motor.speed_rad_s) < 0.01, 2.0, "the magnet at rest")
        _, angles = await _watch_motor(station, 1.0)
        assert max(angles) - min(angles) < math.radians(2.0)
        assert station.workflow.state == "insertion" and station.workflow.latch is None
        if hold == "a refused target":
            assert (station.hold_reason or "").startswith("safety: outside the test's box")
        monkeypatch.undo()
        # The hold over, the magnet spins again.
        await until(lambda: abs(world.motor.speed_rad_s) > 5.0, 5.0, "the magnet spinning again")


@pytest.mark.asyncio
async def test_a_simulated_capsule_set_apart_from_the_method_is_kept(tmp_path: Path) -> None:
    cfg = config(tmp_path, navigation={"actuation": "crma"}, simulation={"actuation": "rrma"})
    async with running(cfg) as (_, station):
        world = station.devices.sim.world  # type: ignore[union-attr]
        assert world.actuation is Actuation.RRMA
        assert station.navigator_config.strategy.kind == "CRMA"


def test_an_unknown_method_is_refused_by_name() -> None:
    with pytest.raises(ConfigError, match=r"station.toml: navigation.actuation: Input should be"):
        parse_config({"navigation": {"actuation": "magic"}}, "station.toml")
