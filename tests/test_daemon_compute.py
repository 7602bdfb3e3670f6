"""The compute worker (localization and the Navigator in their own process) and the jog
dead-man through the daemon.

- A tele-operated visit: jogs over the WebSocket and over POST /api/jog move the commanded
  actuator target; when the operator stops sending, the target stops within the dead-man
  time (plus the control step that notices it).
- The worker is another process; killing it is a fault with the reason, acknowledge starts
  a new one (the examination resumes from its path and goals); it dies with the daemon.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import json
import os
import signal
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect

from algorithms.navigator import SNAPSHOT_SCHEMA, NavigatorConfig
from algorithms.path import Path as NavPath
from server.config import StationConfig
from server.daemon.compute import ComputeWorker
from server.daemon.station import Station
from server.daemon.storage import Storage
from tests.daemon.harness import OPERATOR, act, config, running, served, until


def _seed_examination(cfg: StationConfig) -> int:
    """An examination the daemon stopped under, with a path along the short tube's axis and
    one goal: the daemon resumes it in state goals (no insertion needed for a withdrawal)."""
    knots = np.array([[-0.030, 0.0, 0.090], [-0.005, 0.0, 0.090], [0.020, 0.0, 0.090]])
    path = NavPath(knots)
    directory = cfg.storage.directory
    directory.mkdir(parents=True, exist_ok=True)
    storage = Storage(directory / "capnav.sqlite3")
    exam = storage.create_examination([1.0, 0.0, 0.0])
    point = [float(x) for x in path.point(0.5)]
    storage.save_snapshot(
        exam,
        {
            "schema": SNAPSHOT_SCHEMA,
            "phase": "goals",
            "path": path.to_dict(),
            "goals": [{"s": 0.5, "point_m": point, "name": "mid"}],
        },
    )
    storage.save_goals(exam, [{"id": 0, "s": 0.5, "point_m": point, "name": "mid"}])
    storage.close()
    return exam


def _goal_center(station: Station) -> np.ndarray | None:
    goal = station.arm_goal
    return None if goal is None else np.asarray(goal.center_m, float).copy()


Sample = tuple[float, str, np.ndarray | None]
"""(the time and mode of the Navigator step that made the arm goal, the goal's magnet centre)"""


async def _watch_goal(station: Station, samples: list[Sample], stop: asyncio.Event) -> None:
    while not stop.is_set():
        step = station.last_step
        if step is not None:
            samples.append((step.t_s, step.mode, _goal_center(station)))
        await asyncio.sleep(0.005)


_STEPS_AFTER = 10
"""Tele-operation steps watched after the dead-man time (0.5 s at the 20 Hz control rate)."""


def _in_force(
    sent: list[tuple[float, float]], duration_s: float, t_end_s: float
) -> list[tuple[float, float]]:
    """Simulated time windows, up to ``t_end_s``, in which a jog was surely in force.

    Jog k was stamped somewhere in ``sent[k]`` = (clock before the send, clock at its
    reply) and runs ``duration_s`` from its stamp, so it was in force over
    [reply, before + duration] at least. On a loaded host the resends come late and leave
    gaps: this is the jogging that actually happened, not the wall time the loop took.
    """
    windows = sorted((after, min(before + duration_s, t_end_s)) for before, after in sent)
    merged: list[tuple[float, float]] = []
    for start, end in windows:
        if merged and start <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], end))
        elif end > start:
            merged.append((start, end))
    return merged


def _carried_out_s(
    windows: list[tuple[float, float]], samples: list[Sample], catch_up_s: float
) -> float:
    """How much of the jogs' time the tele-operation steps seen carried out, s.

    The mapper integrates a jog from one of its steps to the next, but at most
    ``catch_up_s`` of it (``TeleopSettings.max_catch_up_s``): time in which no step ran (the
    Navigator holds while localization is lost; a stalled host) is not caught up. A step the
    watcher missed only makes this smaller than what the mapper did.
    """
    steps = sorted({t for t, mode, _ in samples if mode == "teleop"})
    total = 0.0
    for a, b in itertools.pairwise(steps):
        lo = max(a, b - catch_up_s)
        total += sum(max(0.0, min(b, end) - max(lo, start)) for start, end in windows)
    return total


def _teleop_steps_after(samples: list[Sample], t_s: float) -> int:
    """Distinct tele-operation steps at or after ``t_s`` (localization may hold some)."""
    return len({t for t, mode, _ in samples if t >= t_s and mode == "teleop"})


def _check_deadman(
    samples: list[Sample],
    start_m: np.ndarray,
    t_jogs_started: float,
    t_last_issue: float,
    carried_s: float,
    deadman_s: float,
) -> None:
    """The commanded target moved while jogs came, and not once after the dead-man time.

    ``t_last_issue`` is at or after the daemon stamped the last jog, so a tele-operation
    step at or after ``t_last_issue + deadman_s`` is past that jog's end: its target is the
    held one, and so is every later step's. (Only a tele-operation step updates the jog
    mapper: while localization is lost the Navigator holds, and the first step after it
    catches up the motion the jog had left before its end.)
    """
    moving = [c for t, _, c in samples if t_jogs_started <= t <= t_last_issue and c is not None]
    assert moving, "no commanded target while jogging"
    first = next(
        (
            k
            for k, (t, mode, _) in enumerate(samples)
            if t >= t_last_issue + deadman_s and mode == "teleop"
        ),
        None,
    )
    assert first is not None, "no tele-operation step after the dead-man time"
    after = [c for _, _, c in samples[first:] if c is not None]
    assert _teleop_steps_after(samples, t_last_issue + deadman_s) >= _STEPS_AFTER
    assert after, "no commanded target after the dead-man time"
    travelled = float(np.linalg.norm(after[0] - start_m))
    # That the jogs moved it at all (a tenth of speed x the jog time the steps carried out:
    # far above the held target's zero motion); how far a jog goes is the teleop mapper's
    # business (tests/test_teleop).
    assert travelled > 0.1 * 0.003 * carried_s, (
        f"the jogs moved the target only {travelled * 1e3:.2f} mm in {carried_s:.2f} s of jogs"
    )
    drift = max(float(np.linalg.norm(c - after[0])) for c in after)
    # The held target is the same point every step (no estimate enters it).
    assert drift < 1e-9, f"the target moved {drift * 1e3:.4f} mm after the dead-man time"


@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_the_jog_deadman_stops_the_target_over_websocket_and_rest(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    _seed_examination(cfg)
    deadman = cfg.safety.jog_deadman_s
    async with (
        served(cfg) as (address, station),
        httpx.AsyncClient(base_url=f"http://{address}", headers=OPERATOR) as http,
        connect(f"ws://{address}/ws?token=capnav-operator") as ws,
    ):
        assert (await http.post("/api/lease")).status_code == 200
        r = await http.post("/api/workflow/calibrate")
        assert r.status_code == 200, r.text
        assert (await http.get("/api/status")).json()["state"] == "goals"
        await until(lambda: station._usable_estimate() is not None, 20.0, "a usable estimate")
        r = await http.post("/api/workflow/start_withdrawal", json={"method": "teleop"})
        assert r.status_code == 200, r.text
        await until(
            lambda: (
                station.workflow.navigator is not None
                and station.workflow.navigator.current_visit == 0
            ),
            10.0,
            "the tele-operated visit to start",
        )
        inbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue()

        async def read() -> None:
            # Every message is read (telemetry too): a client that stops reading fills its
            # queue and then cannot see the server's close frame (a 10 s close timeout).
            async for text in ws:
                inbox.put_nowait(json.loads(text))

        reader = asyncio.create_task(read())
        samples: list[Sample] = []
        stop = asyncio.Event()
        watcher = asyncio.create_task(_watch_goal(station, samples, stop))

        async def jog_ws(k: int) -> None:
            message = {
                "type": "jog",
                "id": k,
                "direction": "up",
                "speed_m_s": 0.003,
                "duration_s": 0.5,
            }
            await ws.send(json.dumps(message))
            while True:
                reply = await asyncio.wait_for(inbox.get(), 5.0)
                if reply["type"] == "result" and reply["id"] == k:
                    assert reply["ok"], reply["detail"]
                    return

        async def jog_rest(k: int) -> None:
            body = {"direction": "up", "speed_m_s": 0.003, "duration_s": 0.5}
            r = await http.post("/api/jog", json=body)
            assert r.status_code == 200, r.text
            assert r.json()["accepted"] is True

        for send in (jog_ws, jog_rest):
            view = station.actuator_view()
            assert view is not None
            start = np.asarray(view["position_m"], float)
            t_started = station.clock.now()
            sent: list[tuple[float, float]] = []
            for k in range(6):  # resent every 0.1 s of real time (0.15 s simulated)
                t_before = station.clock.now()
                await send(k + 1)
                # The reply comes after the daemon stamped the jog: an upper bound.
                t_last = station.clock.now()
                sent.append((t_before, t_last))
                await asyncio.sleep(0.1)
            t_end = t_last + deadman
            # The daemon caps a jog's duration at the dead-man time.
            windows = _in_force(sent, min(0.5, deadman), t_end)

            def quiet(t: float = t_end) -> bool:
                return _teleop_steps_after(samples, t) >= _STEPS_AFTER

            await until(quiet, 20.0, f"{_STEPS_AFTER} tele-operation steps after the dead-man")
            catch_up = station.navigator_config.teleop.max_catch_up_s
            carried = _carried_out_s(windows, samples, catch_up)
            # At least a control period of jogging, or the motion check says little.
            period = 1.0 / cfg.server.control_rate_hz
            assert carried >= period, f"the steps carried out only {carried:.3f} s of jogs"
            _check_deadman(samples, start, t_started, t_last, carried, deadman)
            assert station.workflow.latch is None, station.workflow.latch
        stop.set()
        await watcher
        await ws.close()
        await reader


def _worker_pid(station: Station) -> int:
    process = station.compute.process
    assert process is not None and process.pid is not None
    return int(process.pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_a_dead_compute_worker_is_a_fault_and_the_worker_dies_with_the_daemon(
    tmp_path: Path,
) -> None:
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        pid = _worker_pid(station)
        assert pid != os.getpid(), "localization and the Navigator run in another process"
        await client.post("/api/lease", headers=OPERATOR)
        await act(client, "calibrate")
        assert (await act(client, "start_insertion")).status_code == 200
        await until(lambda: station.estimate is not None, 20.0, "an estimate from the worker")
        os.kill(pid, signal.SIGKILL)
        await until(lambda: station.workflow.latch is not None, 5.0, "the fault")
        status: dict[str, Any] = (await client.get("/api/status", headers=OPERATOR)).json()
        assert status["state"] == "fault"
        assert "compute worker died" in status["fault"]["reason"]
        assert station.arm_goal is None and station.stopped
        # Acknowledge: a new worker; the insertion had no path, so the station is ready.
        r = await act(client, "acknowledge")
        assert r.status_code == 200, r.text
        new_pid = _worker_pid(station)
        assert new_pid != pid and _alive(new_pid)
        assert (await client.get("/api/status", headers=OPERATOR)).json()["state"] == "ready"
        t_ack = station.clock.now()
        await until(
            lambda: station.estimate is not None and station.estimate.t_s > t_ack,
            20.0,
            "localization from the new worker",
        )
        assert (await act(client, "start_insertion")).status_code == 200
    await until(lambda: not _alive(new_pid), 5.0, "the worker to end with the daemon")


@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_a_terminal_interrupt_is_the_daemons_to_handle_not_the_workers(
    tmp_path: Path,
) -> None:
    # Ctrl-C in a terminal sends SIGINT to the whole process group, the worker included
    # (a service manager's stop sends SIGTERM to all of it): the worker must not die of it
    # (the daemon, shutting down in order, took its death for a fault), and it still ends
    # with the daemon.
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        pid = _worker_pid(station)
        await client.post("/api/lease", headers=OPERATOR)
        await act(client, "calibrate")
        os.kill(pid, signal.SIGINT)
        os.kill(pid, signal.SIGTERM)
        t_signal = station.clock.now()
        await until(
            lambda: station.estimate is not None and station.estimate.t_s > t_signal + 0.5,
            20.0,
            "localization from the worker after the signals",
        )
        assert _alive(pid) and station.workflow.latch is None
    await until(lambda: not _alive(pid), 5.0, "the worker to end with the daemon")


def test_large_replies_cross_the_worker_pipes_on_uvloop_too() -> None:
    """uvloop's add_reader made the daemon's pipe ends non-blocking: a synchronous call whose
    reply outgrew the pipe buffer (a long insertion's snapshot) read half of it, got EAGAIN
    and took the worker for dead. Here a 200 kB refusal comes back as what it is."""
    uvloop = pytest.importorskip("uvloop")

    async def main() -> None:
        worker = ComputeWorker(NavigatorConfig(), on_death=lambda reason: None)
        await worker.start()
        try:
            for channel in (worker._loc, worker._nav):
                assert channel is not None and os.get_blocking(channel.conn.fileno())
            big = "x" * 200_000
            with pytest.raises(ValueError, match="unknown navigator request") as info:
                worker.navigate_sync(big)
            assert len(str(info.value)) > 200_000
            assert worker.alive
        finally:
            await worker.close()

    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        runner.run(main())


@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_jogs_wait_for_a_tele_operated_visit_not_for_the_method_of_the_next(
    tmp_path: Path,
) -> None:
    # set_method teleop during a TF visit applies to the visits still to start: TF drives
    # this one to its end. The daemon used to offer jog and confirm_goal then (the status's
    # method said teleop), and the page enabled its jog pad while every jog was refused.
    cfg = config(tmp_path)
    _seed_examination(cfg)
    async with (
        served(cfg) as (address, station),
        httpx.AsyncClient(base_url=f"http://{address}", headers=OPERATOR) as http,
    ):
        assert (await http.post("/api/lease")).status_code == 200
        assert (await http.post("/api/workflow/calibrate")).status_code == 200
        await until(lambda: station._usable_estimate() is not None, 20.0, "a usable estimate")
        r = await http.post("/api/workflow/start_withdrawal", json={"method": "tf"})
        assert r.status_code == 200, r.text
        nav = station.workflow.navigator
        await until(
            lambda: nav is not None and nav.current_visit == 0, 10.0, "the TF visit to start"
        )
        r = await http.post("/api/jog", json={"direction": "left"})
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert "the running visit is driven by tf" in detail and "next visit" not in detail
        r = await http.post("/api/workflow/set_method", json={"method": "teleop"})
        assert r.status_code == 200, r.text
        status = (await http.get("/api/status")).json()
        assert (status["method"], status["visit_method"]) == ("teleop", "tf")
        r = await http.post("/api/jog", json={"direction": "left"})
        assert r.status_code == 409, r.text
        assert "driven by tf; tele-operation starts with the next visit" in r.json()["detail"]
        r = await http.post("/api/workflow/confirm_goal")
        assert r.status_code == 409, r.text
        assert "only a tele-operated visit" in r.json()["detail"]
        [confirm] = [a for a in status["actions"] if a["action"] == "confirm_goal"]
        assert confirm["allowed"] is False


def test_a_new_navigator_in_the_worker_takes_the_stations_configuration_of_the_day() -> None:
    """The worker starts with the configured actuator; a registration measures its |m| later,
    and the next examination's Navigator must use that (its TF force model), with the MPC
    built at the worker's start kept for the same actuation."""
    from algorithms.actuation_force import ActuationStrategy
    from server.daemon.compute import _WorkerState

    state = _WorkerState(NavigatorConfig())
    built = state.mpc
    measured = NavigatorConfig(actuator_moment_Am2=0.97 * NavigatorConfig().actuator_moment_Am2)
    state.navigate("new", (np.array([1.0, 0.0, 0.0]), measured))
    assert state.navigator.config.actuator_moment_Am2 == measured.actuator_moment_Am2
    assert state.mpc is built
    # Another actuation needs its own MPC, and so does another cap on its rescue solve.
    dma = NavigatorConfig(strategy=ActuationStrategy(kind="DMA"))
    state.navigate("new", (np.array([1.0, 0.0, 0.0]), dma))
    assert state.navigator.config.strategy == dma.strategy and state.mpc is not built
    assert state.mpc.config == dma.mpc_config()
    uncapped = dataclasses.replace(dma, mpc_rescue_time_limit_s=2.0)
    state.navigate("new", (np.array([1.0, 0.0, 0.0]), uncapped))
    assert state.mpc.config.rescue_time_limit_s == 2.0
