"""A whole examination through the HTTP and WebSocket API, on the simulated station (a 50 mm
tube, the clock at PACE x real time): calibrate, insertion, path, goals, a tele-operated
withdrawal with revisit, complete; then the recording and the stored results."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import ClientConnection, connect

from server.daemon.recorder import read_recording
from tests.daemon.harness import BUS_ROTATOR, OPERATOR, config, served, until

EVENTS: list[dict[str, Any]] = []
"""The event frames the tests' WebSocket has seen (while waiting for results)."""


async def _result(ws: ClientConnection, ident: int) -> dict[str, Any]:
    while True:
        message = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
        if message["type"] == "event":
            EVENTS.append(message)
        if message["type"] == "result" and message["id"] == ident:
            return message


@pytest.mark.asyncio
@pytest.mark.timeout(60)
@pytest.mark.parametrize("motor", ["called", "on the virtual bus"])
async def test_a_whole_examination_over_http_and_websocket(tmp_path: Path, motor: str) -> None:
    # "on the virtual bus": the motor is an RMD-L behind the real driver, frame by frame.
    cfg = config(tmp_path, rotator=BUS_ROTATOR) if motor != "called" else config(tmp_path)
    EVENTS.clear()
    async with served(cfg) as (address, station):
        base = f"http://{address}"
        async with (
            httpx.AsyncClient(base_url=base, headers=OPERATOR) as http,
            connect(f"ws://{address}/ws?token=capnav-operator") as ws,
        ):
            assert (await http.post("/api/lease")).status_code == 200
            await ws.send(json.dumps({"type": "subscribe", "rate_hz": 30}))
            ident = 0

            async def action(name: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
                nonlocal ident
                ident += 1
                await ws.send(
                    json.dumps({"type": "action", "id": ident, "action": name, "params": params})
                )
                reply = await _result(ws, ident)
                assert reply["ok"], reply["detail"]
                return dict(reply["data"])

            calibration = await action("calibrate")
            assert calibration["healthy"] == 80
            assert (await http.get("/api/insertion")).status_code == 404  # no examination yet
            exam = (await action("start_insertion"))["examination_id"]
            tube = station.devices.sim.scenario.tube if station.devices.sim else None
            assert tube is not None
            start_x = float(tube.sample(0.0).point[0])

            # The physician ends the insertion when the capsule is well into the tube: here,
            # when the ESTIMATE has come 30 mm: one the station navigates by (tracked, of the
            # quality it needs), as the insertion records only those. A frame below that
            # quality is shown but neither steered by nor recorded, and once it alone
            # crossed the mark the recording's end was checked against a pose it never held.
            t_start = station.clock.now()

            def advanced() -> bool:
                est = station._usable_estimate()
                long_enough = station.clock.now() - t_start > 3.0  # path samples at 20 Hz
                return long_enough and est is not None and est.position_m[0] > start_x + 0.03

            await until(advanced, 40.0, "the insertion to cover 30 mm")
            true_x = float(station.devices.sim.world.capsule.state().position[0])  # type: ignore[union-attr]
            est_x = float(station.estimate.position_m[0])  # type: ignore[union-attr]
            assert true_x > start_x + 0.015, (
                f"the capsule itself moved forward: true x {true_x * 1e3:.2f} mm, "
                f"estimate {est_x * 1e3:.2f} mm, start {start_x * 1e3:.2f} mm"
            )
            # The positions recorded so far, for a page that opens now (the UI draws its trail
            # from them): in time order, ending near the capsule.
            recorded = (await http.get("/api/insertion")).json()
            times, points = np.asarray(recorded["t_s"]), np.asarray(recorded["points_m"])
            assert len(times) > 20 and points.shape == (len(times), 3)
            assert np.all(np.diff(times) > 0.0)
            assert points[-1, 0] > start_x + 0.02, (
                f"the recording ends at x {points[-1, 0] * 1e3:.2f} mm (t {times[-1]:.2f} s), "
                f"the estimate crossed at {est_x * 1e3:.2f} mm, the truth {true_x * 1e3:.2f} mm, "
                f"start {start_x * 1e3:.2f} mm, clock {station.clock.now():.2f} s"
            )
            await action("finish_insertion")
            await action("generate_path")
            path = (await http.get("/api/path")).json()
            assert len(path["points_m"]) >= 200
            assert path["insertion_m"][: len(points)] == points.tolist()
            assert path["length_m"] > 0.015

            near = await http.post("/api/goals", json={"s": 0.2, "name": "near"})
            assert near.status_code == 200, near.text
            clicked = np.asarray(path["points_m"][150]) + np.array([0.0, 0.004, 0.0])
            far = await http.post("/api/goals", json={"point_m": clicked.tolist(), "name": "far"})
            assert far.status_code == 200, far.text
            # Snapped: no sampled path point is closer to the click than the goal's point.
            samples = np.asarray(path["points_m"])
            nearest = float(np.min(np.linalg.norm(samples - clicked, axis=1)))
            snapped = float(np.linalg.norm(np.asarray(far.json()["point_m"]) - clicked))
            assert snapped <= nearest + 1e-6

            visits = (await action("start_withdrawal", {"method": "teleop"}))["visits"]
            assert visits == [near.json()["id"], far.json()["id"], near.json()["id"]]
            for visit in range(3):

                def started(v: int = visit) -> bool:
                    nav = station.workflow.navigator
                    return nav is not None and nav.current_visit == v

                await until(started, 10.0, f"visit {visit} to start")
                for _ in range(3):
                    await ws.send(
                        json.dumps(
                            {
                                "type": "jog",
                                "id": 100 + visit,
                                "direction": "backward",
                                "speed_m_s": 0.003,
                                "duration_s": 0.2,
                            }
                        )
                    )
                    reply = await _result(ws, 100 + visit)
                    assert reply["ok"], reply["detail"]
                await action("confirm_goal")
            status = (await http.get("/api/status")).json()
            assert status["state"] == "complete"
            results = (await http.get("/api/results")).json()["results"]
            assert [r["goal_id"] for r in results] == visits
            assert all(r["reason"] == "operator-done" for r in results)
            # Each visit's end was broadcast with its visit (it had been null).
            ended = [e for e in EVENTS if e["event"] == "navigator" and ":" in e["message"]]
            assert [e["visit"] for e in ended] == [int(e["message"].split(":")[1]) for e in ended]
            assert {e["visit"] for e in ended} >= {0, 1}

            telemetry = 0
            while telemetry < 3:
                message = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
                telemetry += message["type"] == "telemetry"
            assert message["state"] == "complete"

            stored = (await http.get(f"/api/examinations/{exam}")).json()
            assert [r["goal_id"] for r in stored["result_list"]] == visits
            download = await http.get(f"/api/examinations/{exam}/recording")
            assert download.status_code == 200
            mcap = tmp_path / "download.mcap"
            mcap.write_bytes(download.content)
            topics = {m.topic for m in read_recording(mcap)}
            assert {
                "/mag/raw",
                "/arm/state",
                "/motor/state",
                "/capsule/estimate",
                "/actuator/command",
                "/workflow/event",
            } <= topics
