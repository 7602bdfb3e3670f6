"""``capnav bench loops --json OUT``: the daemon's loops under load.

Starts the daemon in-process (uvicorn on a loopback port, the simulated station at real
time), and, from a separate load process (so that the load generator does not share the
daemon's event loop and GIL), connects 20 WebSocket clients subscribed at 30 Hz and sends
100 REST requests per second (GET /api/status), for ``--seconds``; then reads the sensor
loop's rate, missed deadlines and lateness, and presses the e-stop ``--estops`` times
(acknowledging in between) to time request → motor stop and arm stop issued.
"""

from __future__ import annotations

import asyncio
import json
import socket
import tempfile
from pathlib import Path
from typing import Any

from drivers.clock import perf_seconds


def register(commands: Any) -> None:
    """Adds ``loops`` to ``capnav bench``'s targets (its parser lives in bench.py)."""
    bench = commands.choices["bench"]
    for action in bench._actions:
        if action.dest == "target" and action.choices is not None:
            action.choices = [*action.choices, "loops"]
    bench.add_argument("--clients", type=int, default=20, help="for loops: WebSocket clients")
    bench.add_argument("--rest-hz", type=float, default=100.0, help="for loops: REST req/s")
    bench.add_argument("--estops", type=int, default=50, help="for loops: e-stops to time")
    previous = bench.get_default("run")

    def run(args: Any) -> int:
        if args.target != "loops":
            return int(previous(args))
        figures = asyncio.run(
            bench_loops(args.clients, args.rest_hz, min(args.seconds, 600.0), args.estops)
        )
        text = json.dumps(figures, indent=2)
        print(text)
        if args.json is not None:
            args.json.write_text(text + "\n", encoding="utf-8")
        return 0

    bench.set_defaults(run=run)


def _load_average() -> list[float] | None:
    """The host's 1/5/15-minute load averages (other work competes for the cores)."""
    import os

    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] if ordered else 0.0


async def _load(port: int, clients: int, rest_hz: float, seconds: float) -> dict[str, Any]:
    """The clients: ``clients`` WebSocket subscribers at 30 Hz and GET /api/status at
    ``rest_hz``, for ``seconds``; what they received."""
    import httpx
    from websockets.asyncio.client import connect

    headers = {"Authorization": "Bearer capnav-operator"}
    received = [0] * clients
    stop = asyncio.Event()

    async def client(k: int) -> None:
        async with connect(f"ws://127.0.0.1:{port}/ws?token=capnav-observer") as ws:
            await ws.send(json.dumps({"type": "subscribe", "rate_hz": 30}))
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                received[k] += 1

    latencies: list[float] = []

    async def rest(http: httpx.AsyncClient) -> None:
        period = 1.0 / rest_hz
        next_t = perf_seconds()
        while not stop.is_set():
            t0 = perf_seconds()
            await http.get("/api/status", headers=headers)
            latencies.append(perf_seconds() - t0)
            next_t += period
            await asyncio.sleep(max(0.0, next_t - perf_seconds()))

    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}") as http:
        tasks = [asyncio.create_task(client(k)) for k in range(clients)]
        tasks.append(asyncio.create_task(rest(http)))
        t_start = perf_seconds()
        await asyncio.sleep(seconds)
        elapsed = perf_seconds() - t_start
        stop.set()
        await asyncio.gather(*tasks)
    return {
        "elapsed_s": elapsed,
        "ws_messages_per_client_per_s": sum(received) / max(1, clients) / elapsed,
        "rest_requests_per_s": len(latencies) / elapsed,
        "rest_latency_ms_p99": _p99(latencies) * 1e3,
    }


def _load_process(port: int, clients: int, rest_hz: float, seconds: float, out: Any) -> None:
    """The load process's entry point: runs :func:`_load`, sends its figures on ``out``."""
    out.send(asyncio.run(_load(port, clients, rest_hz, seconds)))
    out.close()


async def bench_loops(clients: int, rest_hz: float, seconds: float, estops: int) -> dict[str, Any]:
    import multiprocessing

    import httpx
    import uvicorn

    from server.commands.bench import machine
    from server.config import StationConfig
    from server.daemon.app import create_app
    from server.daemon.station import Station

    directory = Path(tempfile.mkdtemp(prefix="capnav-bench-"))
    config = StationConfig.model_validate({"storage": {"directory": str(directory)}})
    app = create_app(lambda: Station(config))
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio"))
    serving = asyncio.create_task(server.serve(sockets=[sock]))
    for _ in range(1000):  # uvicorn exposes a flag, not an event
        if server.started:
            break
        await asyncio.sleep(0.01)
    station: Station = app.state.station
    headers = {"Authorization": "Bearer capnav-operator"}

    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}") as http:
        for path in ("/api/lease", "/api/workflow/calibrate", "/api/workflow/start_insertion"):
            reply = await http.post(path, headers=headers)
            if reply.status_code != 200:
                raise RuntimeError(f"bench loops: POST {path}: {reply.status_code} {reply.text}")
        sensor = station.loops["sensor"].stats
        ctx = multiprocessing.get_context("spawn")
        receiver, sender = ctx.Pipe(duplex=False)
        load = ctx.Process(
            target=_load_process,
            args=(port, clients, rest_hz, seconds, sender),
            name="capnav-bench-load",
            daemon=True,
        )
        load.start()
        sender.close()
        loop = asyncio.get_running_loop()
        # The load process takes a while to import and connect: measure once it runs.
        await asyncio.sleep(1.0)
        base_ticks, base_missed = sensor.ticks, sensor.missed
        base_frames = station.frames_seen
        t_start = perf_seconds()
        lateness: list[float] = []
        while perf_seconds() - t_start < seconds - 1.0 and load.is_alive():
            await asyncio.sleep(1.0)
            lateness.append(sensor.lateness_percentile_s(0.99))
        elapsed = perf_seconds() - t_start
        ticks, missed = sensor.ticks - base_ticks, sensor.missed - base_missed
        frames = station.frames_seen - base_frames
        loops = station.loop_stats()
        try:
            figures: dict[str, Any] = await loop.run_in_executor(None, receiver.recv)
        except EOFError as error:
            raise RuntimeError(f"the load process died (exit code {load.exitcode})") from error
        await loop.run_in_executor(None, load.join, 10.0)
        motor_stop: list[float] = []
        arm_stop: list[float] = []
        for _ in range(estops):
            r = await http.post("/api/estop", headers=headers)
            data = r.json()
            motor_stop.append(float(data["motor_stop_s"]))
            arm_stop.append(float(data["arm_stop_s"]))
            await http.post("/api/workflow/acknowledge", headers=headers)
    server.should_exit = True
    await serving
    sock.close()
    return {
        "schema": "capnav.bench.loops/1",
        "seconds": round(elapsed, 2),
        "ws_clients": clients,
        "ws_rate_hz_requested": 30,
        "ws_messages_per_client_per_s": round(figures["ws_messages_per_client_per_s"], 2),
        "rest_requests_per_s": round(figures["rest_requests_per_s"], 1),
        "rest_latency_ms_p99": round(figures["rest_latency_ms_p99"], 3),
        "sensor_rate_hz": round(ticks / elapsed, 2),
        "sensor_frames_per_s": round(frames / elapsed, 2),
        "sensor_missed_deadlines_pct": round(100.0 * missed / max(1, ticks + missed), 4),
        "sensor_lateness_ms_p99": round(max(lateness or [0.0]) * 1e3, 3),
        "estop_to_motor_stop_ms_p99": round(_p99(motor_stop) * 1e3, 3),
        "estop_to_arm_stop_ms_p99": round(_p99(arm_stop) * 1e3, 3),
        "estops": estops,
        "loops": loops,
        "note": "e-stop times: from the request's handling to the motor's and the arm's stop "
        "command returning (simulated devices; on the bus for the RMD driver). The clients "
        "run in their own process; localization and the Navigator in the daemon's compute "
        "worker process; the simulator (physics, sensor frames) in the daemon's event loop.",
        "load_average": _load_average(),
        "machine": machine(),
    }
