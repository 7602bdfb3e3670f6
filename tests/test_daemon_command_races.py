"""Commands that race the control step: an abort or a pause that comes while a step is being
computed stands (the step's command is dropped), and a command that waited for a step does
not go through once a fault has latched meanwhile."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect

from server.daemon.station import Station
from tests.daemon.harness import (
    act,
    config,
    loop_gaps,
    running,
    served_inserting,
    start_inserting,
    until,
)


@asynccontextmanager
async def inserting(
    tmp_path: Path, **sections: dict[str, Any]
) -> AsyncIterator[tuple[httpx.AsyncClient, Station]]:
    async with running(config(tmp_path, **sections)) as (client, station):
        await start_inserting(client, station)
        yield client, station


class HeldStep:
    """Holds the next control step inside its Navigator call until released."""

    def __init__(self, station: Station) -> None:
        nav = station.workflow.navigator
        assert nav is not None
        self.entered = asyncio.Event()
        self.release = asyncio.Event()
        original = nav.step_async

        async def held(*args: Any, **kwargs: Any) -> Any:
            step = await original(*args, **kwargs)  # a moving command, computed
            self.entered.set()
            await self.release.wait()
            return step

        nav.step_async = held  # type: ignore[method-assign]


def motor_commands(station: Station) -> list[str]:
    """Records the motor commands sent from now on."""
    rotator = station.devices.rotator
    sent: list[str] = []
    position, speed = rotator.command_position, rotator.command_speed

    async def command_position(*args: Any) -> None:
        sent.append("position")
        await position(*args)

    async def command_speed(*args: Any) -> None:
        sent.append("speed")
        await speed(*args)

    rotator.command_position = command_position  # type: ignore[method-assign,assignment]
    rotator.command_speed = command_speed  # type: ignore[method-assign,assignment]
    return sent


@pytest.mark.asyncio
@pytest.mark.parametrize("action", ["abort", "pause"])
async def test_a_stop_during_a_control_step_stands(tmp_path: Path, action: str) -> None:
    async with inserting(tmp_path) as (client, station):
        held = HeldStep(station)
        await asyncio.wait_for(held.entered.wait(), 5.0)
        sent = motor_commands(station)
        epoch = station.command_epoch
        request = asyncio.create_task(act(client, action))
        # The action has halted the commands (and then waits for the step's lock).
        await until(lambda: station.command_epoch > epoch, 5.0, f"the {action} to halt")
        held.release.set()
        reply = await asyncio.wait_for(request, 10.0)
        assert reply.status_code == 200, reply.text
        world = station.devices.sim.world  # type: ignore[union-attr]
        target = world.arm.target_position_base
        target = None if target is None else target.copy()
        await asyncio.sleep(0.3)  # several control, robot and motor periods
        # Before the fix, the held step's command re-armed both devices after the stop.
        assert station.stopped
        assert station.arm_goal is None and station.motor_pending is None
        assert sent == []
        assert world.motor.mode == "stopped"
        if action == "abort":
            assert world.arm.target_position_base is None  # the arm was stopped
        else:
            # Paused, the arm holds its last servo target (where it is): no new one came.
            now = world.arm.target_position_base
            assert target is not None and now is not None
            assert np.array_equal(now, target)


@pytest.mark.asyncio
@pytest.mark.parametrize("action", ["abort", "pause"])
async def test_a_stop_sent_over_the_websocket_stands_when_the_client_then_goes(
    tmp_path: Path, action: str
) -> None:
    # The line of a client's messages was cancelled on disconnect, the one running included:
    # an abort waiting for the control step's lock was cut off before the Navigator heard
    # it, and the next step set the insertion going again.
    async with served_inserting(config(tmp_path)) as (address, station):
        held = HeldStep(station)
        await asyncio.wait_for(held.entered.wait(), 5.0)
        epoch = station.command_epoch
        async with connect(f"ws://{address}/ws?token=capnav-operator") as ws:
            await ws.send(f'{{"type": "action", "action": "{action}", "id": 1}}')
            # The action has started (halted the commands) and waits for the lock: only now
            # is it one the disconnect must not cut off (a message still in line is dropped).
            await until(lambda: station.command_epoch > epoch, 5.0, f"the {action} to start")
        await asyncio.sleep(0.2)  # the client is gone
        held.release.set()
        nav = station.workflow.navigator
        assert nav is not None
        await until(
            lambda: station.workflow.state != "insertion" or nav.paused, 5.0, f"the {action}"
        )
        await asyncio.sleep(0.3)  # several control periods: nothing sets it going again
        assert station.stopped and station.arm_goal is None and station.motor_pending is None


@pytest.mark.asyncio
async def test_a_stop_still_in_line_when_the_client_goes_is_carried_out(tmp_path: Path) -> None:
    # A message still in the line was dropped with its client: an abort sent behind a pause
    # that waited for the control step was lost when the page closed, and the examination
    # stayed in its insertion (paused) instead of ending it.
    async with served_inserting(config(tmp_path)) as (address, station):
        held = HeldStep(station)
        await asyncio.wait_for(held.entered.wait(), 5.0)
        epoch = station.command_epoch
        async with connect(f"ws://{address}/ws?token=capnav-operator") as ws:
            await ws.send('{"type": "action", "action": "pause", "id": 1}')
            await until(lambda: station.command_epoch > epoch, 5.0, "the pause to start")
            await ws.send('{"type": "action", "action": "abort", "id": 2}')
            await asyncio.sleep(0.2)  # in the line behind the pause
        await asyncio.sleep(0.2)  # the client is gone
        held.release.set()
        await until(lambda: station.workflow.state != "insertion", 5.0, "the abort")
        await asyncio.sleep(0.3)  # several control periods: nothing sets it going again
        assert station.stopped and station.arm_goal is None and station.motor_pending is None


@pytest.mark.asyncio
async def test_a_resume_that_waited_for_a_step_is_refused_once_a_fault_latched(
    tmp_path: Path,
) -> None:
    async with inserting(tmp_path) as (client, station):
        assert (await act(client, "pause")).status_code == 200
        nav = station.workflow.navigator
        assert nav is not None and nav.paused
        held = HeldStep(station)
        await asyncio.wait_for(held.entered.wait(), 5.0)  # a (holding) step has the lock
        request = asyncio.create_task(act(client, "resume"))
        await asyncio.sleep(0.05)  # resume passed its check and waits for the step
        await station.safe_stop("fault", "test: a fault while resume waited")
        held.release.set()
        reply = await asyncio.wait_for(request, 10.0)
        assert reply.status_code == 409, reply.text
        assert nav.paused  # acknowledging the fault will not set the capsule going


@pytest.mark.asyncio
async def test_a_navigator_step_that_never_answers_is_a_fault(tmp_path: Path) -> None:
    # Localization stops with the worker too; its watchdog is put out of the way here.
    async with inserting(tmp_path, safety={"localization_loss_s": 30.0}) as (client, station):
        worker = station.compute.process
        assert worker is not None and worker.pid is not None
        # The worker stops answering (frozen), in the middle of the examination.
        os.kill(worker.pid, signal.SIGSTOP)
        # Before: no fault at all (the control loop counts a missed deadline only when a tick
        # ends), and pause and abort waiting for ever behind the step.
        async with loop_gaps() as gaps:
            await until(lambda: station.workflow.latch is not None, 6.0, "the fault")
        latch = station.workflow.latch
        assert latch is not None and "did not answer within 2 s" in latch.reason, latch
        assert station.stopped and station.arm_goal is None
        # The hung worker was given up, not waited for: the loop was never held for long
        # (the safe stop's snapshot had waited its 5 s timeout behind the step).
        assert max(gaps) < 1.0, max(gaps)
        assert not worker.is_alive()
        reply = await asyncio.wait_for(act(client, "abort"), 5.0)
        assert reply.status_code == 200, reply.text
        # Acknowledged, a new worker takes over.
        reply = await asyncio.wait_for(act(client, "acknowledge"), 20.0)
        assert reply.status_code == 200, reply.text
        assert station.compute.alive


@pytest.mark.asyncio
async def test_a_navigator_step_that_fails_is_a_fault(tmp_path: Path) -> None:
    async with inserting(tmp_path) as (_client, station):
        good = station._usable_estimate

        def broken_localizer() -> Any:
            # A pose claimed as tracked, but NaN: the Navigator refuses the step.
            estimate = good()
            if estimate is None:
                return None
            return dataclasses.replace(estimate, position_m=np.full(3, np.nan))

        station._usable_estimate = broken_localizer  # type: ignore[method-assign]
        # Before: the control loop logged the failure and tried again every period, the arm
        # holding its last goal and the motor rocking the magnet there, with no fault.
        await until(lambda: station.safe_stops_completed > 0, 5.0, "the safe stop")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault", latch
        assert "control step failed" in latch.reason and "estimate.position_m" in latch.reason
        assert station.stopped and station.arm_goal is None and station.motor_pending is None
        world = station.devices.sim.world  # type: ignore[union-attr]
        assert world.motor.mode == "stopped"
        assert world.arm.target_position_base is None
        nav = station.workflow.navigator
        assert nav is not None and nav.paused  # acknowledging will not set it going


@pytest.mark.asyncio
async def test_a_navigator_command_with_a_nan_is_a_fault(tmp_path: Path) -> None:
    async with inserting(tmp_path) as (_client, station):
        nav = station.workflow.navigator
        assert nav is not None
        original = nav.step_async

        async def nan_motor(*args: Any, **kwargs: Any) -> Any:
            step = await original(*args, **kwargs)
            if step.command is None:
                return step
            command = dataclasses.replace(step.command, motor_target=float("nan"))
            return dataclasses.replace(step, command=command)

        nav.step_async = nan_motor  # type: ignore[method-assign]
        # Before: the motor loop refused the NaN every tick (logged), the arm went on along
        # the Navigator's commands and the magnet stayed where it was, with no fault.
        await until(lambda: station.safe_stops_completed > 0, 5.0, "the safe stop")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault", latch
        assert "non-finite motor_target" in latch.reason
        world = station.devices.sim.world  # type: ignore[union-attr]
        assert world.motor.mode == "stopped" and world.arm.target_position_base is None


@pytest.mark.asyncio
async def test_a_motor_command_that_fails_is_a_fault(tmp_path: Path) -> None:
    async with inserting(tmp_path) as (_client, station):
        rotator = station.devices.rotator

        async def refused(*args: Any) -> None:
            raise RuntimeError("the driver could not encode the command")

        rotator.command_position = refused  # type: ignore[method-assign,assignment]
        rotator.command_speed = refused  # type: ignore[method-assign,assignment]
        await until(lambda: station.safe_stops_completed > 0, 5.0, "the safe stop")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault", latch
        assert latch.reason == (
            "motor: a command failed: RuntimeError: the driver could not encode the command"
        )
        world = station.devices.sim.world  # type: ignore[union-attr]
        assert world.arm.target_position_base is None


@pytest.mark.asyncio
@pytest.mark.parametrize("action", ["pause", "finish_insertion", "abort"])
async def test_no_step_starts_while_a_stop_is_being_sent(tmp_path: Path, action: str) -> None:
    async with inserting(tmp_path) as (client, station):
        sent = motor_commands(station)
        rotator, arm = station.devices.rotator, station.devices.arm
        rotator_stop, arm_stop = rotator.stop, arm.stop

        async def slow(stop: Any) -> None:
            await asyncio.sleep(0.12)  # a stop frame's round trip, a UR stopL's deceleration
            await stop()

        async def slow_rotator() -> None:
            await slow(rotator_stop)

        async def slow_arm() -> None:
            await slow(arm_stop)

        rotator.stop = slow_rotator  # type: ignore[method-assign]
        arm.stop = slow_arm  # type: ignore[method-assign]
        halt = station.halt_commands
        before_halt: list[int] = []

        def halt_commands() -> None:
            before_halt.append(len(sent))  # commands sent before the request's stop count not
            halt()

        station.halt_commands = halt_commands  # type: ignore[method-assign]
        ticks = station.loops["control"].stats.ticks
        reply = await asyncio.wait_for(act(client, action), 10.0)
        assert reply.status_code == 200, reply.text
        await asyncio.sleep(0.3)
        assert station.loops["control"].stats.ticks > ticks + 3  # the loop ran meanwhile
        # Before, a step that started during the stop's await re-armed the devices after it.
        assert station.stopped and station.arm_goal is None and station.motor_pending is None
        assert before_halt and sent[before_halt[0] :] == []
