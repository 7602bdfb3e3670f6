"""Shared fixtures of the daemon tests: a short tube, an accelerated station, clients."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import httpx
import uvicorn

from server.config import StationConfig
from server.daemon.app import create_app
from server.daemon.station import Station

PACE = 1.5
"""Simulated seconds per real second in the tests (the 2-core CI machine keeps up with the
loops, localization on most frames, at this pace)."""
BUS_ROTATOR: dict[str, Any] = {
    "implementation": "sim",
    "bus": "virtual",
    # Simulated time, like the safety watchdogs below: a host stall costs PACE times as much.
    "watchdog_ms": round(300 * PACE),
    "host_silence_s": 0.3 * PACE,
}
"""The simulated motor as an RMD-L on python-can's virtual bus, behind the real driver."""
OPERATOR = {"Authorization": "Bearer capnav-operator"}
OBSERVER = {"Authorization": "Bearer capnav-observer"}


def short_tube(directory: Path) -> Path:
    """A 50 mm straight PVC tube 90 mm above the array: an insertion of a few seconds."""
    path = directory / "short.json"
    path.write_text(
        json.dumps(
            {
                "name": "short",
                "material": "pvc",
                "centerline_mm": [[-30.0, 0.0, 90.0], [20.0, 0.0, 90.0]],
                "radius_mm": 11.0,
            }
        )
    )
    return path


def config(directory: Path, **sections: dict[str, Any]) -> StationConfig:
    """An accelerated simulated station storing in ``directory``.

    The watchdog times scale with the pace: they bound simulated time, and a stall of the
    host (real time) costs PACE times as much of it.
    """
    data: dict[str, Any] = {
        "simulation": {"scenario": str(short_tube(directory)), "pace": PACE, "seed": 1},
        "storage": {"directory": str(directory / "data"), "flush_s": 0.05},
        "server": {"max_loop_rate_hz": 150.0},
        "safety": {
            "frame_age_s": 0.4 * PACE,
            "device_stale_s": 0.4 * PACE,
            "localization_loss_s": 2.0 * PACE,
            "host_stall_s": 0.05 * PACE,
            "max_host_stall_s": 1.0 * PACE,
            # The control loop's deadline is 50 ms of simulated time, 25 ms of real time
            # here: a loaded test host misses a few in a row without anything being wrong.
            "max_missed_control": 40,
        },
    }
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return StationConfig.model_validate(data)


@contextlib.asynccontextmanager
async def running(cfg: StationConfig) -> AsyncIterator[tuple[httpx.AsyncClient, Station]]:
    """The app with its lifespan, and an HTTP client on it (ASGI, no network)."""
    app = create_app(lambda: Station(cfg))
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://capnav") as client:
            yield client, app.state.station


@contextlib.asynccontextmanager
async def served(cfg: StationConfig) -> AsyncIterator[tuple[str, Station]]:
    """The app under uvicorn on an ephemeral loopback port (for WebSocket clients)."""
    app = create_app(lambda: Station(cfg))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(app, log_level="warning", ws="websockets-sansio", lifespan="on")
    )
    task = asyncio.create_task(server.serve(sockets=[sock]))
    try:
        while not server.started:
            if task.done():
                task.result()
            await asyncio.sleep(0.005)
        yield f"127.0.0.1:{port}", app.state.station
    finally:
        server.should_exit = True
        await task
        sock.close()


async def until(
    predicate: Callable[[], bool], timeout_s: float, what: str, step_s: float = 0.01
) -> None:
    """Wait (real time) for ``predicate``; fail naming ``what``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(step_s)


async def act(
    client: httpx.AsyncClient, action: str, body: dict[str, Any] | None = None
) -> httpx.Response:
    return await client.post(f"/api/workflow/{action}", json=body, headers=OPERATOR)


@contextlib.asynccontextmanager
async def served_inserting(cfg: StationConfig) -> AsyncIterator[tuple[str, Station]]:
    """:func:`served`, with an insertion started (over REST) and commanding."""
    async with served(cfg) as (address, station):
        async with httpx.AsyncClient(base_url=f"http://{address}") as client:
            await start_inserting(client, station)
        yield address, station


async def start_inserting(client: httpx.AsyncClient, station: Station) -> int:
    """Lease, calibrate and start an insertion; wait for its first actuator command.
    Returns the examination id."""
    assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
    assert (await act(client, "calibrate")).status_code == 200
    reply = await act(client, "start_insertion")
    assert reply.status_code == 200, reply.text
    try:
        await until(
            lambda: station.arm_goal is not None or station.workflow.latch is not None,
            10.0,
            "the first command",
        )
    except AssertionError as error:
        raise AssertionError(f"{error} ({_why_no_command(station)})") from None
    assert station.workflow.latch is None, station.workflow.latch
    exam: int = reply.json()["examination_id"]
    return exam


def _why_no_command(station: Station) -> str:
    """What a station that commands nothing is doing, for a failure to say."""
    estimate = station.estimate
    step = station.last_step
    return (
        f"hold_reason={station.hold_reason!r}, tracker_ready={station.tracker_ready}, "
        f"estimate={None if estimate is None else estimate.status}, "
        f"localization ticks={station.localization_stats.ticks}, "
        f"last step mode={None if step is None else step.mode}, "
        f"loops={station.loop_stats()}"
    )


@contextlib.asynccontextmanager
async def loop_gaps(period_s: float = 0.01) -> AsyncIterator[list[float]]:
    """The gaps (real s) between the wake-ups of a task that sleeps ``period_s`` at a time,
    while the block runs: how long the event loop was held. The ticker has started before the
    block runs, and the gap still open when it ends is counted: a block that holds the loop
    from its first line to its last leaves one gap as long as itself, not none."""
    gaps: list[float] = []
    last = time.perf_counter()
    started = asyncio.Event()

    async def tick() -> None:
        nonlocal last
        last = time.perf_counter()
        started.set()
        while True:
            await asyncio.sleep(period_s)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    ticker = asyncio.create_task(tick())
    await started.wait()
    try:
        yield gaps
    finally:
        ticker.cancel()
        gaps.append(time.perf_counter() - last)
