"""What an examination leaves in storage. Per-goal results, once stored, stay stored: a second
withdrawal and a resumed examination (the daemon restarted, the compute worker replaced) add
to them. An ended examination is closed for good and the next one can start."""

from __future__ import annotations

import os
import signal
import sqlite3
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.daemon.recorder import read_recording
from server.daemon.station import Station
from tests.daemon.harness import OPERATOR, act, config, running, until


async def _insert_and_plan(client: httpx.AsyncClient, station: Station) -> None:
    await client.post("/api/lease", headers=OPERATOR)
    assert (await act(client, "calibrate")).status_code == 200
    assert (await act(client, "start_insertion")).status_code == 200
    nav = station.workflow.navigator
    assert nav is not None
    await until(lambda: len(nav.insertion_samples()[0]) >= 20, 20.0, "2 s of insertion")
    for action in ("finish_insertion", "generate_path"):
        reply = await act(client, action)
        assert reply.status_code == 200, reply.text
    for s in (0.5, 0.3):
        assert (await client.post("/api/goals", json={"s": s}, headers=OPERATOR)).status_code == 200


async def _visit_by_teleop(client: httpx.AsyncClient, station: Station) -> None:
    """The operator declares the running tele-operated visit reached (a result is stored)."""
    nav = station.workflow.navigator
    assert nav is not None
    await until(lambda: nav.current_visit is not None, 10.0, "a visit")
    await until(
        lambda: station.last_step is not None and station.last_step.mode == "teleop",
        10.0,
        "a tele-operation step",
    )
    assert (await act(client, "confirm_goal")).status_code == 200


async def _stored(client: httpx.AsyncClient, exam: int) -> list[dict[str, Any]]:
    reply = await client.get(f"/api/examinations/{exam}", headers=OPERATOR)
    assert reply.status_code == 200
    results: list[dict[str, Any]] = reply.json()["result_list"]
    return results


@pytest.mark.asyncio
async def test_a_second_withdrawal_adds_to_the_first_ones_results(tmp_path: Path) -> None:
    async with running(config(tmp_path)) as (client, station):
        await _insert_and_plan(client, station)
        exam = station.workflow.examination_id
        assert exam is not None
        reply = await act(client, "start_withdrawal", {"method": "teleop", "visits": []})
        assert reply.status_code == 422 and "visits" in reply.text  # a body error, not a state
        reply = await act(client, "start_withdrawal", {"method": "teleop", "visits": [0]})
        assert reply.status_code == 200, reply.text
        await _visit_by_teleop(client, station)
        await until(lambda: station.workflow.state == "complete", 10.0, "complete")
        first = await _stored(client, exam)
        assert [(r["visit"], r["reason"]) for r in first] == [(0, "operator-done")]
        # Go again, to the other goal: the first withdrawal's result stays.
        reply = await act(client, "start_withdrawal", {"method": "teleop", "visits": [1]})
        assert reply.status_code == 200, reply.text
        assert await _stored(client, exam) == first
        await _visit_by_teleop(client, station)
        await until(lambda: station.workflow.state == "complete", 10.0, "complete")
        both = await _stored(client, exam)
        assert [(r["visit"], r["goal_id"]) for r in both] == [(0, 0), (1, 1)]
        assert both[0] == first[0]


@pytest.mark.asyncio
async def test_a_database_that_refuses_to_mark_the_examination_running_is_no_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The mark was not caught like a refused save: start_withdrawal answered 500 with the
    # withdrawal running, and at its end the control step raised out to the loop.
    async with running(config(tmp_path)) as (client, station):
        await _insert_and_plan(client, station)
        exam = station.workflow.examination_id
        assert exam is not None and station.storage is not None
        refused: list[int] = []

        def locked(examination_id: int) -> None:
            refused.append(examination_id)
            raise sqlite3.OperationalError("database is locked")

        monkeypatch.setattr(station.storage, "mark_running", locked)
        reply = await act(client, "start_withdrawal", {"method": "teleop", "visits": [0]})
        assert reply.status_code == 200, reply.text
        await _visit_by_teleop(client, station)
        await until(lambda: station.workflow.state == "complete", 10.0, "complete")
        ticks = station.loops["control"].stats.ticks
        await until(lambda: station.loops["control"].stats.ticks > ticks + 5, 5.0, "ticks")
        assert refused == [exam, exam]  # tried at the start and at the end
        assert station.loops["control"].stats.errors == 0
        assert station.workflow.latch is None
        monkeypatch.undo()
        assert [r["visit"] for r in await _stored(client, exam)] == [0]


@pytest.mark.asyncio
async def test_a_resumed_examination_keeps_the_results_stored_before(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await _insert_and_plan(client, station)
        exam = station.workflow.examination_id
        assert exam is not None
        reply = await act(client, "start_withdrawal", {"method": "teleop"})
        assert reply.status_code == 200, reply.text
        await _visit_by_teleop(client, station)
        await until(lambda: len(station.workflow.results_view()) == 1, 5.0, "the first result")
        before = await _stored(client, exam)
        assert len(before) == 1
    # The daemon stops in mid-withdrawal and starts again: the examination resumes.
    async with running(cfg) as (client, station):
        assert station.workflow.examination_id == exam
        await client.post("/api/lease", headers=OPERATOR)
        # Any save (here a goal renamed) used to replace the stored results with the
        # restored Navigator's empty list.
        assert (
            await client.patch("/api/goals/0", json={"name": "polyp"}, headers=OPERATOR)
        ).status_code == 200
        assert await _stored(client, exam) == before
        reply = await act(client, "start_withdrawal", {"method": "teleop", "visits": [1]})
        assert reply.status_code == 200, reply.text
        await _visit_by_teleop(client, station)
        await until(lambda: station.workflow.state == "complete", 10.0, "complete")
        after = await _stored(client, exam)
        assert after[0] == before[0] and [r["visit"] for r in after] == [0, 1]


@pytest.mark.asyncio
async def test_an_ended_examination_stays_ended_and_the_next_one_starts(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await _insert_and_plan(client, station)
        exam = station.workflow.examination_id
        assert exam is not None
        recording = station.recorder.path if station.recorder is not None else None
        # Nothing else could leave goals for a new examination: abort there changed nothing.
        assert (await act(client, "start_insertion")).status_code == 409
        reply = await act(client, "end_examination")
        assert reply.status_code == 200, reply.text
        assert reply.json() == {"examination_id": exam, "state": "ready"}
        stored = (await client.get(f"/api/examinations/{exam}", headers=OPERATOR)).json()
        assert stored["state"] == "ended" and stored["ended"] is not None
        assert stored["path_length_m"] is not None and len(stored["goal_list"]) == 2
        assert recording is not None and list(read_recording(recording))  # finished, readable
        assert (await client.get("/api/insertion", headers=OPERATOR)).status_code == 404
    async with running(cfg) as (client, station):
        # Restarted: the ended examination is not resumed; the next one starts.
        assert station.workflow.examination_id is None
        assert station.workflow.state == "ready"  # the stored background
        await client.post("/api/lease", headers=OPERATOR)
        reply = await act(client, "start_insertion")
        assert reply.status_code == 200, reply.text
        assert reply.json()["examination_id"] != exam


@pytest.mark.asyncio
async def test_an_insertion_cut_short_by_a_crash_can_still_have_its_path(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    async with running(cfg) as (client, station):
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        assert (await act(client, "start_insertion")).status_code == 200
        nav = station.workflow.navigator
        assert nav is not None
        await until(lambda: len(nav.insertion_samples()[0]) >= 40, 20.0, "4 s of insertion")
        recorded = len(nav.insertion_samples()[0])
        exam = station.workflow.examination_id
        # The compute worker dies in the middle of the insertion (the daemon goes on).
        assert station.compute.process is not None and station.compute.process.pid is not None
        os.kill(station.compute.process.pid, signal.SIGKILL)
        await until(lambda: station.workflow.latch is not None, 5.0, "the fault")
        reply = await act(client, "acknowledge")
        assert reply.status_code == 200, reply.text
        # Before: the examination was closed as interrupted, the insertion lost with it.
        assert station.workflow.examination_id == exam
        assert station.workflow.state == "path"
        again = station.workflow.navigator
        assert again is not None
        # Stored every 2 s: at most that much of it is missing.
        assert len(again.insertion_samples()[0]) >= recorded - 25
        reply = await act(client, "generate_path")
        assert reply.status_code == 200, reply.text
        stop_x = float(again.insertion_samples()[1][-1][0])
    async with running(cfg) as (client, station):
        # And a daemon that stops resumes it with its path (and its recorded insertion).
        assert station.workflow.examination_id == exam and station.workflow.state == "goals"
        recorded_after = (await client.get("/api/insertion", headers=OPERATOR)).json()
        assert recorded_after["points_m"][-1][0] == pytest.approx(stop_x)
