"""Storage and recording: SQLite in WAL mode survives a crash, and an interrupted examination
resumes from its path and goals; an MCAP file whose writer never finished is readable; the
loop scheduler's accounting; the bounded client queue."""

from __future__ import annotations

import ast
import asyncio
import json
import logging
import time
from pathlib import Path

import numpy as np
import pytest

from server.daemon.auth import Principal
from server.daemon.loops import LoopStats, Mailbox, PeriodicLoop
from server.daemon.recorder import Recorder, read_metadata, read_recording
from server.daemon.storage import Storage
from server.daemon.telemetry import ClientQueue, TelemetryHub
from simulators.clock import SimClock
from tests.daemon.harness import OPERATOR, act, config, running, start_inserting, until


@pytest.mark.asyncio
async def test_an_examination_interrupted_by_a_crash_resumes_from_path_and_goals(
    tmp_path: Path,
) -> None:
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        await act(client, "calibrate")
        exam = (await act(client, "start_insertion")).json()["examination_id"]
        t0 = station.clock.now()
        await until(lambda: station.clock.now() - t0 > 3.0, 20.0, "3 s of insertion")
        assert (await act(client, "finish_insertion")).status_code == 200
        response = await act(client, "generate_path")
        assert response.status_code == 200, response.text
        for s, name in ((0.3, "a"), (0.8, "b")):
            r = await client.post("/api/goals", json={"s": s, "name": name}, headers=OPERATOR)
            assert r.status_code == 200
        goals_before = (await client.get("/api/goals", headers=OPERATOR)).json()["goals"]
        path_before = (await client.get("/api/path", headers=OPERATOR)).json()
        recording = station.recorder.path if station.recorder else None
        assert recording is not None
        # The crash: a second daemon opens the same storage while the first never shut down
        # (its database connection still open, its recording never finished).
        async with running(cfg) as (client2, _station2):
            status = (await client2.get("/api/status", headers=OPERATOR)).json()
            assert status["state"] == "goals"
            assert status["examination_id"] == exam
            assert (await client2.get("/api/goals", headers=OPERATOR)).json()[
                "goals"
            ] == goals_before
            path_after = (await client2.get("/api/path", headers=OPERATOR)).json()
            assert np.allclose(path_after["points_m"], path_before["points_m"], atol=1e-12)
            # The unfinished recording of the first run reads up to its last flush.
            station.recorder.flush()  # type: ignore[union-attr]
            topics = {m.topic for m in read_recording(recording)}
            assert "/mag/raw" in topics and "/workflow/event" in topics
            # The resumed examination goes on: a withdrawal can start from its goals.
            await client2.post("/api/lease", headers=OPERATOR)
            r = await act(client2, "start_withdrawal", {"method": "teleop", "visits": [1]})
            assert r.status_code == 200, r.text
            listing = (await client2.get("/api/examinations", headers=OPERATOR)).json()
            assert [e["id"] for e in listing["examinations"]] == [exam]


def test_storage_is_wal_and_keeps_the_audit(tmp_path: Path) -> None:
    db = Storage(tmp_path / "x.sqlite3")
    assert db.journal_mode == "wal"
    exam = db.create_examination([1.0, 0.0, 0.0])
    db.audit("ada", "operator", "calibrate", {"frames": 50}, 200, "ok")
    db.save_goals(exam, [{"id": 3, "s": 0.5, "point_m": [0, 0, 0.09], "name": "p"}])
    db.close()
    again = Storage(tmp_path / "x.sqlite3")
    assert again.goals(exam) == [{"id": 3, "s": 0.5, "point_m": [0, 0, 0.09], "name": "p"}]
    assert again.audit_log()[0]["who"] == "ada"
    assert again.interrupted() is not None and again.interrupted()["id"] == exam  # type: ignore[index]
    again.close()


def test_a_recording_whose_writer_never_finished_is_readable(tmp_path: Path) -> None:
    clock = SimClock()
    recorder = Recorder(tmp_path / "r.mcap", clock, flush_s=0.05)
    for k in range(500):
        recorder.write("/mag/raw", {"t_s": k * 0.01, "B_T": np.ones((80, 3)) * k}, k * 0.01)
    assert recorder.flush()
    messages = list(read_recording(tmp_path / "r.mcap"))
    assert len(messages) == 500
    assert messages[-1].data["B_T"][0][0] == 499
    assert messages[0].schema == "capnav.MagFrame"
    recorder.close()
    assert len(list(read_recording(tmp_path / "r.mcap"))) == 500


def test_a_flush_after_the_writer_failed_waits_for_it_to_finish_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The safe stop flushes "so that everything up to the stop is on the disk before anyone
    # looks": with the writer failed, flush returned at once while the dying thread was
    # still writing the file's index.
    recorder = Recorder(tmp_path / "r.mcap", SimClock(), flush_s=0.05)
    for k in range(50):
        recorder.write("/mag/raw", {"t_s": k * 0.01, "B_T": np.ones((80, 3)) * k}, k * 0.01)
    assert recorder.flush()
    finish = recorder._writer.finish

    def slow_finish() -> None:
        time.sleep(0.3)
        finish()

    monkeypatch.setattr(recorder._writer, "finish", slow_finish)
    recorder.write("/workflow/event", {"unencodable": {1, 2}})
    deadline = time.monotonic() + 5.0
    while recorder.failed is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert recorder.failed is not None and "TypeError" in recorder.failed
    assert recorder.flush() is False  # nothing more will be written
    assert not recorder._thread.is_alive()
    assert len(list(read_recording(tmp_path / "r.mcap"))) == 50


@pytest.mark.asyncio
async def test_loop_counts_missed_deadlines_and_skips_ahead() -> None:
    clock = SimClock()  # free-running: a step "takes" the clock time it advances
    durations = iter([0.0, 0.0, 0.035, 0.0, 0.0] + [0.0] * 100)
    seen: list[float] = []

    async def step(t: float) -> None:
        seen.append(t)
        clock.advance_to(clock.now() + next(durations))

    loop = PeriodicLoop("test", clock, 0.01, step)
    task = asyncio.create_task(loop.run())
    for _ in range(10_000):  # the loop yields once per tick on a free-running clock
        if len(seen) >= 6:
            break
        await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    # Tick 2 ran 35 ms: it ended past its deadline and two more; the schedule skips them.
    assert loop.stats.missed == 3
    assert seen[3] == pytest.approx(seen[2] + 0.04)


def test_loop_stats_hand_a_benchmark_every_tick_once() -> None:
    stats = LoopStats("sensor", 100.0)
    for k in range(5):
        stats.record(0.01 * k, 0.001 * k)
    first = stats.lateness_since(0)
    for k in range(5, 8):
        stats.record(0.01 * k, 0.001 * k)
    second = stats.lateness_since(5)
    assert first + second == pytest.approx([0.001 * k for k in range(8)])
    assert stats.lateness_since(8) == []


def test_a_broadcast_is_encoded_once_for_every_client() -> None:
    hub = TelemetryHub(capacity=4)
    clients = [hub.connect(Principal(f"c{k}", "observer")) for k in range(3)]
    hub.broadcast({"type": "event", "value": np.float64(1.5)})
    items = [client._items[0] for client in clients]
    assert items[0] is items[1] is items[2]
    assert json.loads(items[0].text) == {"type": "event", "value": 1.5}


@pytest.mark.asyncio
async def test_mailbox_and_client_queue_drop_the_oldest() -> None:
    box: Mailbox[int] = Mailbox()
    for k in range(5):
        box.post(k)
    assert await box.take() == 4 and box.dropped == 4
    queue = ClientQueue(Principal("o", "observer"), capacity=3)
    for k in range(10):
        queue.offer({"k": k})
    assert queue.dropped == 7
    assert [(await queue.get())["k"] for _ in range(3)] == [7, 8, 9]


def test_the_dropped_count_never_goes_down_when_a_client_leaves() -> None:
    hub = TelemetryHub(capacity=2)
    slow = [hub.connect(Principal(f"c{k}", "observer")) for k in range(2)]
    for k in range(5):
        hub.broadcast({"type": "event", "k": k})
    assert hub.dropped == 6  # 3 each
    hub.disconnect(slow[0])
    hub.disconnect(slow[0])  # twice is once
    assert hub.dropped == 6  # a Prometheus counter: it fell to 3 when a client left
    hub.broadcast({"type": "event", "k": 5})
    assert hub.dropped == 7


@pytest.mark.asyncio
async def test_after_a_restart_the_stored_background_is_shown_and_recorded(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        shown = (await client.get("/api/calibration", headers=OPERATOR)).json()
        assert station._model is not None
        background = station._model.background_T.copy()
    async with running(cfg) as (client, station):
        after = (await client.get("/api/calibration", headers=OPERATOR)).json()
        assert after == shown  # was {"calibrated": true, "background": null}
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "start_insertion")).status_code == 200
        recorder = station.recorder
        assert recorder is not None
        recorder.flush()
        meta = read_metadata(recorder.path)["capnav"]
        # Was "None": capnav replay then localized against a zero background.
        np.testing.assert_allclose(np.asarray(ast.literal_eval(meta["background_T"])), background)


def test_the_recorded_insertion_is_stored_as_it_grows(tmp_path: Path) -> None:
    storage = Storage(tmp_path / "capnav.sqlite3")
    exam = storage.create_examination([1.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    t, p, v = np.arange(30) * 0.1, rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    assert storage.append_insertion(exam, t[:10], p[:10], v[:10]) == 10
    assert storage.append_insertion(exam, t[:10], p[:10], v[:10]) == 10  # nothing new
    assert storage.append_insertion(exam, t, p, v) == 30  # only the 20 new ones written
    stored = storage.insertion(exam)
    np.testing.assert_array_equal(stored["t_s"], t)
    np.testing.assert_array_equal(stored["position_m"], p)
    np.testing.assert_array_equal(stored["velocity_m_s"], v)
    assert storage.insertion(exam + 1) == {"t_s": [], "position_m": [], "velocity_m_s": []}


@pytest.mark.asyncio
async def test_a_step_failing_every_tick_is_logged_once_then_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # A station whose devices cannot be reached failed ~325 steps a second, each a log line.
    clock = SimClock()
    calls = 0

    async def step(t: float) -> None:
        nonlocal calls
        calls += 1
        if calls <= 300:
            raise RuntimeError("bus down")
        if calls <= 310:
            raise RuntimeError("arm unreachable")  # another failure: its own first line

    loop = PeriodicLoop("robot", clock, 0.01, step)
    task = asyncio.create_task(loop.run())
    with caplog.at_level(logging.WARNING, logger="server.daemon.loops"):
        for _ in range(100_000):
            if calls >= 320:
                break
            await asyncio.sleep(0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    lines = [r.getMessage() for r in caplog.records if r.name == "server.daemon.loops"]
    assert loop.stats.errors == 310
    assert lines == [
        "robot loop: step failed: bus down",
        "robot loop: step failed: arm unreachable (299 more failures since the last line)",
        "robot loop: steps succeed again (9 unlogged failures)",
    ], lines


@pytest.mark.asyncio
async def test_a_graceful_stop_mid_insertion_keeps_the_whole_recorded_insertion(
    tmp_path: Path,
) -> None:
    # The insertion is stored every 2 s as it grows; the stop (SIGTERM, the lifespan's end)
    # closed the worker without storing the rest, and the restart resumed a shorter one.
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await start_inserting(client, station)
        nav = station.workflow.navigator
        assert nav is not None
        await until(lambda: len(nav.insertion_samples()[0]) >= 30, 20.0, "3 s of insertion")
        saved = station._saved_at
        await until(lambda: station._saved_at != saved, 5.0, "a periodic save")
        t0 = station.clock.now()
        await until(lambda: station.clock.now() - t0 > 1.0, 5.0, "a second unsaved")
        recorded = len(nav.insertion_samples()[0])
    async with running(cfg) as (client, station):
        reply = await client.get("/api/insertion", headers=OPERATOR)
        assert reply.status_code == 200, reply.text
        assert len(reply.json()["t_s"]) >= recorded


@pytest.mark.asyncio
async def test_a_recorder_that_dies_on_any_error_stops_the_station(tmp_path: Path) -> None:
    # The writer caught only OSError and ValueError: anything else (here a message the
    # encoder cannot write) ended its thread with `failed` unset, and the station went on
    # moving with nothing recorded.
    async with running(config(tmp_path)) as (client, station):
        await start_inserting(client, station)
        recorder = station.recorder
        assert recorder is not None
        station.record("/workflow/event", {"unencodable": {1, 2}})
        await until(lambda: station.workflow.latch is not None, 5.0, "the safe stop")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault"
        assert latch.reason.startswith("recording failed") and "TypeError" in latch.reason
        assert recorder.failed is not None
        # The latch comes first and the devices' stops after it: wait for them. The stop
        # ends with the recording flushed: for a failed writer, once it has finished the
        # file (it sets `failed` before it does).
        await until(lambda: station.safe_stops_completed > 0, 5.0, "the safe stop to end")
        assert not recorder._thread.is_alive()
        world = station.devices.sim.world  # type: ignore[union-attr]
        assert world.motor.mode == "stopped" and world.arm.target_position_base is None
        # What was written before stays readable.
        assert len(list(read_recording(recorder.path))) > 0
