"""The REST API's rules: auth and roles, the control lease, every illegal workflow action
(409 with the reason), malformed requests (422 with a reason, never 500), the e-stop."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import can
import httpx
import pytest
from websockets.asyncio.client import ClientConnection, connect

import server.daemon.ws as ws_module
from drivers.errors import DriverError
from server.daemon.recorder import read_recording
from server.daemon.workflow import ACTIONS
from tests.daemon.harness import (
    BUS_ROTATOR,
    OBSERVER,
    OPERATOR,
    act,
    config,
    loop_gaps,
    running,
    served,
    served_inserting,
    until,
)

# What each state allows, written out from the issue (an independent statement of the
# state machine: the daemon's own list must agree with it).
ALLOWED = {
    "idle": {"calibrate", "abort"},
    "ready": {"calibrate", "register", "start_insertion", "abort"},
    "insertion": {"pause", "finish_insertion", "abort"},
    "insertion-paused": {"resume", "finish_insertion", "abort"},
    "estop": {"abort", "acknowledge"},
}


async def _check_state(client: httpx.AsyncClient, name: str) -> None:
    status = (await client.get("/api/status", headers=OPERATOR)).json()
    allowed = {a["action"] for a in status["actions"] if a["allowed"]}
    assert allowed == ALLOWED[name], name
    for entry in status["actions"]:
        if entry["action"] in allowed:
            continue
        response = await act(client, entry["action"])
        assert response.status_code == 409, (name, entry["action"], response.text)
        assert response.json()["detail"] == entry["reason"] != ""


@pytest.mark.asyncio
async def test_every_illegal_action_is_refused_with_its_reason(tmp_path: Path) -> None:
    async with running(config(tmp_path)) as (client, _station):
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        await _check_state(client, "idle")
        assert (await act(client, "calibrate")).status_code == 200
        await _check_state(client, "ready")
        assert (await act(client, "start_insertion")).status_code == 200
        await _check_state(client, "insertion")
        assert (await act(client, "pause")).status_code == 200
        assert (await client.get("/api/status", headers=OPERATOR)).json()["paused"] is True
        await _check_state(client, "insertion-paused")
        response = await client.post("/api/estop", headers=OPERATOR)
        assert response.status_code == 200 and response.json()["state"] == "estop"
        await _check_state(client, "estop")
        assert (await act(client, "acknowledge")).status_code == 200
        status = (await client.get("/api/status", headers=OPERATOR)).json()
        assert status["state"] == "insertion" and status["paused"] is True
        assert (await act(client, "abort")).status_code == 200
        assert {a["action"] for a in ACTIONS_OF(status)} == set(ACTIONS)


def ACTIONS_OF(status: dict[str, object]) -> list[dict[str, object]]:
    actions = status["actions"]
    assert isinstance(actions, list)
    return actions


@pytest.mark.asyncio
async def test_auth_roles_and_the_control_lease(tmp_path: Path) -> None:
    tokens = {
        "tokens": [
            {"name": "ada", "role": "operator", "token": "ada-secret-1"},
            {"name": "bob", "role": "operator", "token": "bob-secret-2"},
            {"name": "eve", "role": "observer", "token": "eve-secret-3"},
        ]
    }
    ada = {"Authorization": "Bearer ada-secret-1"}
    bob = {"Authorization": "Bearer bob-secret-2"}
    eve = {"Authorization": "Bearer eve-secret-3"}
    async with running(config(tmp_path, auth=tokens)) as (client, _station):
        assert (await client.get("/api/health")).json() == {"ok": True}
        assert (await client.get("/api/status")).status_code == 401
        bad = {"Authorization": "Bearer capnav-operator"}  # dev tokens are off with [auth]
        assert (await client.get("/api/status", headers=bad)).status_code == 401
        assert (await client.get("/api/whoami", headers=eve)).json() == {
            "name": "eve",
            "role": "observer",
        }
        # Observers watch, never command; they may press the e-stop.
        assert (await client.post("/api/lease", headers=eve)).status_code == 403
        r = await client.post("/api/workflow/calibrate", headers=eve)
        assert r.status_code == 403 and "observer" in r.json()["detail"]
        # Commands need the lease; one operator holds it, the other sees who.
        r = await client.post("/api/workflow/calibrate", headers=ada)
        assert r.status_code == 409 and "lease" in r.json()["detail"]
        assert (await client.post("/api/lease", headers=ada)).json()["holder"] == "ada"
        r = await client.post("/api/lease", headers=bob)
        assert r.status_code == 409 and "ada" in r.json()["detail"]
        assert (await client.get("/api/status", headers=bob)).json()["lease"]["holder"] == "ada"
        r = await client.post("/api/workflow/calibrate", headers=bob)
        assert r.status_code == 409 and "held by ada" in r.json()["detail"]
        assert (await client.post("/api/workflow/calibrate", headers=ada)).status_code == 200
        assert (await client.post("/api/estop", headers=eve)).json()["state"] == "estop"
        assert (await client.delete("/api/lease", headers=ada)).status_code == 200
        assert (await client.post("/api/lease", headers=bob)).json()["holder"] == "bob"
        assert (await client.get("/api/config", headers=eve)).json()["auth"]["tokens"][0][
            "token"
        ] == "***"
        # Every command was audited: who, what, the outcome.
        audit = (await client.get("/api/audit", headers=eve)).json()["audit"]
        seen = {(e["who"], e["what"], e["status"]) for e in audit}
        assert ("eve", "calibrate", 403) in seen
        assert ("bob", "calibrate", 409) in seen
        assert ("ada", "calibrate", 200) in seen
        assert ("eve", "estop", 200) in seen


@pytest.mark.asyncio
async def test_malformed_requests_get_422_with_a_reason(tmp_path: Path) -> None:
    async with running(config(tmp_path)) as (client, _station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        # State "ready": calibrate and start_insertion are allowed, so their bodies are judged.
        cases = [
            ("POST", "/api/workflow/calibrate", b"{not json", "json"),
            ("POST", "/api/workflow/calibrate", b"[1, 2]", "json object"),
            ("POST", "/api/workflow/calibrate", b'{"frames": "many"}', "frames"),
            ("POST", "/api/workflow/calibrate", b'{"frames": 3}', "frames"),
            ("POST", "/api/workflow/calibrate", b'{"colour": "red"}', "colour"),
            ("POST", "/api/workflow/start_insertion", b'{"start_direction": [0, 0, 0]}', "dir"),
            ("POST", "/api/workflow/start_insertion", b'{"start_direction": [1, 2]}', "dir"),
            ("PATCH", "/api/goals/abc", b'{"name": "x"}', "goal_id"),
            ("GET", "/api/audit?limit=0", b"", "limit"),
            ("GET", "/api/examinations/x", b"", "examination_id"),
            ("GET", "/api/examinations/9223372036854775808", b"", "examination_id"),
            ("GET", "/api/examinations/0/recording", b"", "examination_id"),
            # Straight up: no forward lead exists to place the actuator with.
            ("POST", "/api/workflow/start_insertion", b'{"start_direction": [0, 0.05, -1]}', "dir"),
        ]
        for method, url, body, word in cases:
            r = await client.request(
                method, url, content=body, headers={**OPERATOR, "content-type": "application/json"}
            )
            assert r.status_code == 422, (url, body, r.text)
            detail = r.json()["detail"]
            assert isinstance(detail, str) and detail, (url, body)
            if word == "dir":
                assert "start_direction" in detail
            else:
                assert word in detail.lower() or word == "json", (url, body, detail)
        r = await client.post("/api/workflow/teleport", headers=OPERATOR)
        assert r.status_code == 404 and "known" in r.json()["detail"]


@pytest.mark.asyncio
async def test_estop_stops_the_motor_and_the_arm_at_once(tmp_path: Path) -> None:
    async with running(config(tmp_path)) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        await act(client, "calibrate")
        await act(client, "start_insertion")
        sim = station.devices.sim
        assert sim is not None
        await until(
            lambda: station.arm_goal is not None or station.workflow.latch is not None,
            10.0,
            "a first actuator command",
        )
        assert station.workflow.latch is None, station.workflow.latch
        # The arm is tracking (the robot loop has streamed a setpoint): without this, an
        # e-stop before the first servoL found no target to drop, stopL or not.
        await until(lambda: sim.world.arm.target_position_base is not None, 5.0, "arm tracking")
        r = await client.post("/api/estop", headers=OBSERVER)
        assert r.status_code == 200 and r.json()["state"] == "estop"
        # The motor got its stop (RMD 0x81: decelerate and hold), the arm its stopL
        # (target dropped), before the request returned.
        assert sim.world.motor.mode == "stopped"
        assert sim.world.arm.target_position_base is None
        assert station.stopped and station.arm_goal is None and station.motor_pending is None
        # Latched: nothing moves until acknowledged, whatever the loops do meanwhile.
        ticks = station.loops["control"].stats.ticks
        await until(lambda: station.loops["control"].stats.ticks > ticks + 5, 5.0, "ticks")
        assert station.workflow.state == "estop"
        assert sim.world.arm.target_position_base is None
        assert sim.world.motor.mode == "stopped"


@pytest.mark.asyncio
@pytest.mark.parametrize("params", [{"force": True}, "now"])
async def test_an_estop_with_parameters_it_does_not_take_still_stops(
    tmp_path: Path, params: Any
) -> None:
    # Over the WebSocket the e-stop's parameters were checked like every operation's: a
    # stray key got a 422 and the magnet went on.
    async with served_inserting(config(tmp_path)) as (address, station):
        async with connect(f"ws://{address}/ws?token=capnav-observer") as ws:
            message = {"type": "action", "id": 1, "action": "estop", "params": params}
            await ws.send(json.dumps(message))
            stopped = await _result_of(ws)
        assert stopped["ok"] is True, stopped
        assert "takes no parameters" in stopped["data"]["ignored"]
        assert station.workflow.state == "estop"
        world = station.devices.sim.world  # type: ignore[union-attr]
        assert world.motor.mode == "stopped" and world.arm.target_position_base is None


@pytest.mark.asyncio
async def test_estop_puts_the_motor_stop_frame_on_the_bus(tmp_path: Path) -> None:
    # The simulated motor as an RMD-L on python-can's virtual bus, behind the real driver: the
    # e-stop must leave the daemon as a 0x81 frame to 0x141, seen by an independent listener.
    cfg = config(tmp_path, rotator=BUS_ROTATOR)
    async with running(cfg) as (client, station):
        sim = station.devices.sim
        assert sim is not None and sim.motor_drive is not None
        drive = sim.motor_drive
        await client.post("/api/lease", headers=OPERATOR)
        await act(client, "calibrate")
        await act(client, "start_insertion")
        await until(
            lambda: station.arm_goal is not None or station.workflow.latch is not None,
            10.0,
            "a first actuator command",
        )
        assert station.workflow.latch is None, station.workflow.latch
        # The daemon drives the world's motor through the bus: motion commands arrived.
        await until(
            lambda: any(data[0] in (0xA2, 0xA4) for _, data in drive.requests), 5.0, "motion"
        )
        listener = can.Bus(interface="virtual", channel=drive.channel)
        try:
            r = await client.post("/api/estop", headers=OBSERVER)
            assert r.status_code == 200 and r.json()["state"] == "estop"
            frames = []
            while (message := listener.recv(0.0)) is not None:
                frames.append(message)
        finally:
            listener.shutdown()
        # One 0x81 in turn; one more ahead of it when another request held the bus's turn.
        stops = [m for m in frames if m.arbitration_id == 0x141 and m.data[0] == 0x81]
        assert 1 <= len(stops) <= 2, [(hex(m.arbitration_id), m.data.hex()) for m in frames]
        assert sim.world.motor.mode == "stopped"
        assert station.stopped and station.arm_goal is None


async def _result_of(ws: ClientConnection) -> dict[str, Any]:
    while True:
        message = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
        if message.get("type") == "result":
            return dict(message)


@pytest.mark.asyncio
async def test_a_failing_operation_answers_and_leaves_the_websocket_open(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with (
        served(config(tmp_path)) as (address, station),
        httpx.AsyncClient(base_url=f"http://{address}", headers=OPERATOR) as http,
    ):
        assert (await http.post("/api/lease")).status_code == 200

        async def device_fails(frames: int = 0, actuator: str = "parked") -> None:
            raise DriverError("the array did not answer", device="magnetometers")

        monkeypatch.setattr(station, "calibrate", device_fails)
        reply = await http.post("/api/workflow/calibrate")
        assert reply.status_code == 503, reply.text
        assert "calibrate: " in reply.json()["detail"]
        assert "did not answer" in reply.json()["detail"]

        async def capture_times_out(frames: int = 0, actuator: str = "parked") -> None:
            raise TimeoutError  # the hardware capture's deadline

        monkeypatch.setattr(station, "calibrate", capture_times_out)
        reply = await http.post("/api/workflow/calibrate")
        assert reply.status_code == 503 and "calibrate: timed out" in reply.text, reply.text

        real_execute = ws_module.execute

        async def execute(*args: Any, **kwargs: Any) -> Any:
            if args[2] == "calibrate":
                raise RuntimeError("a bug in the operation")
            return await real_execute(*args, **kwargs)

        monkeypatch.setattr(ws_module, "execute", execute)
        async with connect(f"ws://{address}/ws?token=capnav-operator") as ws:
            await ws.send(json.dumps({"type": "action", "id": 1, "action": "calibrate"}))
            failed = await _result_of(ws)
            assert failed["ok"] is False and failed["status"] == 500, failed
            assert "a bug in the operation" in failed["detail"]
            # The connection is still there for the next message (the e-stop among them);
            # it used to be closed without a close frame.
            await ws.send(json.dumps({"type": "estop"}))
            stopped = await _result_of(ws)
            assert stopped["ok"] is True, stopped


@pytest.mark.asyncio
async def test_downloading_the_live_recording_does_not_hold_the_event_loop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with running(config(tmp_path)) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        exam = (await act(client, "start_insertion")).json()["examination_id"]
        recorder = station.recorder
        assert recorder is not None
        flush = recorder.flush

        def slow_flush(timeout_s: float = 2.0) -> bool:
            time.sleep(1.0)  # a writer behind a slow disk
            return flush(timeout_s)

        monkeypatch.setattr(recorder, "flush", slow_flush)
        async with loop_gaps() as gaps:
            reply = await client.get(f"/api/examinations/{exam}/recording", headers=OPERATOR)
        assert reply.status_code == 200
        assert int(reply.headers["content-length"]) == len(reply.content) > 0
        # The flush and the read ran beside the loop, not on it (1 s and more, before): a
        # gap of half the flush is a held loop, not a busy machine's scheduling.
        assert gaps and max(gaps) < 0.5, gaps  # no tick at all: the loop was held
        part = tmp_path / "part.mcap"
        part.write_bytes(reply.content)
        topics = {m.topic for m in read_recording(part)}
        assert "/workflow/event" in topics


@pytest.mark.asyncio
async def test_websocket_frames_it_cannot_take_are_answered_not_dropped(tmp_path: Path) -> None:
    async with (
        served(config(tmp_path)) as (address, _station),
        connect(f"ws://{address}/ws?token=capnav-operator") as ws,
    ):
        await ws.send(b"\x00binary")  # was a KeyError and a cut connection
        reply = await _result_of(ws)
        assert reply["status"] == 422 and "binary" in reply["detail"]
        await ws.send(json.dumps({"type": "subscribe", "rate_hz": True}))  # was 1 Hz
        reply = await _result_of(ws)
        assert reply["status"] == 422 and "rate_hz" in reply["detail"]
        await ws.send(json.dumps({"type": "estop"}))
        assert (await _result_of(ws))["ok"] is True


@pytest.mark.asyncio
async def test_an_examination_whose_recording_cannot_be_created_is_not_started(
    tmp_path: Path,
) -> None:
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        # A first examination, aborted at once (too short for a path: back to ready), leaves
        # its recorder attached.
        assert (await act(client, "start_insertion")).status_code == 200
        assert (await act(client, "abort")).status_code == 200
        assert station.workflow.state == "ready" and station.recorder is not None
        recordings = cfg.storage.directory / "recordings"
        for part in recordings.iterdir():
            part.unlink()
        recordings.rmdir()
        recordings.write_text("not a directory", encoding="utf-8")
        reply = await act(client, "start_insertion")
        # Was a 500, with the examination left running (a restart would resume it).
        assert reply.status_code == 503, reply.text
        assert "start_insertion: storage: " in reply.json()["detail"]
        assert station.workflow.state == "ready" and station.workflow.examination_id is None
        # No closed recorder left taking messages (its queue grew without bound, unseen).
        assert station.recorder is None
        listed = (await client.get("/api/examinations", headers=OPERATOR)).json()["examinations"]
        assert [e["state"] for e in listed][-1] == "interrupted"


@pytest.mark.asyncio
async def test_an_estop_on_the_websocket_does_not_wait_behind_a_slow_command(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with (
        served(config(tmp_path)) as (address, station),
        connect(f"ws://{address}/ws?token=capnav-operator") as ws,
    ):
        await ws.send(json.dumps({"type": "action", "id": 1, "action": "lease_acquire"}))
        assert (await _result_of(ws))["ok"]
        release = asyncio.Event()

        async def slow_calibration(frames: int = 0, actuator: str = "parked") -> dict[str, Any]:
            await release.wait()  # the frames of a hardware capture take their time
            return {}

        monkeypatch.setattr(station, "calibrate", slow_calibration)
        await ws.send(json.dumps({"type": "action", "id": 2, "action": "calibrate"}))
        # In its handler, not still in line (an e-stop first would make it a quick 409).
        await until(lambda: station.workflow.busy == "calibrate", 5.0, "the calibration")
        started = time.perf_counter()
        await ws.send(json.dumps({"type": "estop", "id": 3}))
        try:
            first = await asyncio.wait_for(_result_of(ws), 2.0)
        finally:
            release.set()
        # Before, the e-stop waited in line until the calibration had finished.
        assert first["id"] == 3 and first["ok"], first
        assert time.perf_counter() - started < 1.0
        assert station.workflow.state == "estop"
        assert (await _result_of(ws))["id"] == 2  # the rest still answered, in order


@pytest.mark.asyncio
async def test_a_bad_body_is_judged_after_the_role_and_the_lease_and_audited(
    tmp_path: Path,
) -> None:
    async with running(config(tmp_path)) as (client, _station):
        json_header = {"content-type": "application/json"}
        for body in (b"{not json", b"[1]"):
            # Not JSON, or not an object: the observer is still told it may not command
            # (it got a 422 from FastAPI before), the operator without the lease that it
            # needs the lease.
            reply = await client.post(
                "/api/workflow/calibrate", content=body, headers={**OBSERVER, **json_header}
            )
            assert reply.status_code == 403, reply.text
            reply = await client.post(
                "/api/workflow/calibrate", content=body, headers={**OPERATOR, **json_header}
            )
            assert reply.status_code == 409 and "lease" in reply.text, reply.text
        await client.post("/api/lease", headers=OPERATOR)
        reply = await client.post(
            "/api/workflow/calibrate", content=b"{not json", headers={**OPERATOR, **json_header}
        )
        assert reply.status_code == 422 and "body: not JSON" in reply.text, reply.text
        audit = (await client.get("/api/audit?limit=10", headers=OPERATOR)).json()["audit"]
        assert any(a["status"] == 422 and a["what"] == "calibrate" for a in audit), audit
