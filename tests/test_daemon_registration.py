"""The actuator registration on the live (simulated) station: the arm visits the poses, the
array measures the actuator alone, and the fitted geometry replaces one that is millimetres and
a degree off, judged against the simulated world's true geometry."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import threading
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from algorithms.localization import ArrayModel
from algorithms.magnetics import dipole_field
from algorithms.navigator import NavigatorConfig
from server.config import StationConfig
from server.daemon import registration as registration_module
from server.daemon.compute import RemoteNavigator, WorkerError
from server.daemon.kinematics import RegisteredKinematics
from server.daemon.registration import Registration, rejection_reason
from server.daemon.station import Station
from simulators.actuator import ActuatorKinematics
from simulators.world import World
from tests.daemon.harness import OPERATOR, act, config, running, until

HEIGHTS_M = [0.20, 0.27]
"""Two layers of the pose grid (18 poses): the test's time; the default has three."""


def _askew_station(directory: Path, **sections: dict[str, Any]) -> StationConfig:
    """A simulated station whose arm is registered as badly as a tape measure does it: the
    base 3 mm off on each axis, the magnet turned 1° on its shaft mount, |m| 2 % off."""
    cfg = config(
        directory,
        safety={"max_speed_m_s": 0.15, "max_accel_m_s2": 1.0, "max_axis_rate_rad_s": 1.0},
        **sections,
    )
    scenario = Path(cfg.simulation.scenario)
    data = json.loads(scenario.read_text())
    data["sensors"] = {
        "arm_position_error_mm": 3.0,
        "arm_rotation_error_deg": 1.0,
        "actuator_moment_error_pct": 2.0,
    }
    scenario.write_text(json.dumps(data))
    return cfg


def _array_model(station: Station) -> ArrayModel:
    """The array model a background capture would give (the capture needs frames)."""
    positions = np.asarray(station.devices.magnetometers.sensor_positions_m, float)
    return ArrayModel(
        sensor_positions_m=positions,
        background_T=np.zeros_like(positions),
        noise_T=0.5e-6,
        capsule_moment_Am2=station.capsule_moment_Am2,
    )


def _geometry_error(station: Station) -> tuple[float, float, float]:
    """How far the station's belief is from the world's truth, over a spread of flange poses:
    the largest magnet-centre error (m), spin-axis error (rad), and relative moment error."""
    sim = station.devices.sim
    assert sim is not None
    truth: ActuatorKinematics = sim.world.kinematics
    rng = np.random.default_rng(0)
    worst = [0.0, 0.0, 0.0]
    for _ in range(20):
        center = np.array([0.0, 0.0, 0.2]) + rng.uniform(-0.1, 0.1, 3)
        axis = np.array([0.0, 0.0, -1.0]) + rng.normal(0.0, 0.4, 3)
        position, rotation = truth.flange_for(center, axis)
        psi = float(rng.uniform(-math.pi, math.pi))
        believed = station.mapping.pose(position, rotation, psi)
        real = truth.true_pose(position, rotation, psi)
        worst[0] = max(worst[0], float(np.linalg.norm(believed.center_m - real.center_m)))
        cosine = float(believed.spin_axis @ real.spin_axis)
        worst[1] = max(worst[1], math.acos(min(1.0, cosine)))
        worst[2] = max(
            worst[2],
            float(np.linalg.norm(believed.moment_Am2 - real.moment_Am2))
            / float(np.linalg.norm(real.moment_Am2)),
        )
    return worst[0], worst[1], worst[2]


@pytest.mark.asyncio
async def test_a_registration_replaces_a_tape_measured_geometry_and_is_kept(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _askew_station(tmp_path)
    navigator_configs: list[NavigatorConfig] = []
    new_navigator = RemoteNavigator.new

    def spy(worker: Any, start_direction: Any, config: NavigatorConfig) -> RemoteNavigator:
        navigator_configs.append(config)
        return new_navigator(worker, start_direction, config)

    monkeypatch.setattr(RemoteNavigator, "new", spy)
    async with running(cfg) as (client, station):
        before = _geometry_error(station)
        # The tape-measured geometry is millimetres and a degree off: far outside the
        # localizer's prior on the actuator (0.2 mm, 0.1°).
        assert before[0] > 2e-3 and before[1] > math.radians(0.5)
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        assert (await act(client, "calibrate")).status_code == 200
        start = station.arm_state
        assert start is not None
        reply = await act(
            client,
            "register",
            {"patient_and_capsule_away": True, "heights_m": HEIGHTS_M, "frames_per_pose": 5},
        )
        assert reply.status_code == 200, reply.text
        assert reply.json()["poses"] == 18
        status = (await client.get("/api/status", headers=OPERATOR)).json()
        assert status["busy"] == "register" and status["registration"]["state"] == "running"
        # Nothing else runs meanwhile.
        refused = await act(client, "start_insertion")
        assert refused.status_code == 409 and "register is in progress" in refused.text
        sim = station.devices.sim
        assert sim is not None and sim.world.capsule_removed
        await until(lambda: station.registration.state != "running", 120.0, "the registration")
        assert station.registration.state == "applied", station.registration.message
        after = _geometry_error(station)
        assert after[0] < 0.6e-3 and after[1] < math.radians(0.15) and after[2] < 0.005
        assert isinstance(station.mapping.kinematics, RegisteredKinematics)
        # The safety supervisor's force bound takes the larger of the two |m|.
        fitted_moment = station.mapping.kinematics.registration.moment_Am2
        configured = station.configured_geometry.moment_Am2
        assert station.supervisor.limits.actuator_moment_Am2 == max(fitted_moment, configured)
        # The capsule is back, the arm where it started, the workflow free again.
        assert not sim.world.capsule_removed and station.workflow.busy is None
        assert station.stopped and station.arm_goal is None
        back = station.arm_state
        assert back is not None
        assert np.linalg.norm(back.tcp_position_base_m - start.tcp_position_base_m) < 1e-3
        calibration = (await client.get("/api/calibration", headers=OPERATOR)).json()
        assert calibration["registration"]["figures"]["n_poses"] == 18
        fitted = calibration["actuator_geometry"]
        assert fitted == station.mapping.kinematics.registration.as_dict()
        # The next examination's Navigator models the force with the measured |m| (the
        # world's magnet is 2 % off the configured one).
        assert (await act(client, "start_insertion")).status_code == 200
        assert [c.actuator_moment_Am2 for c in navigator_configs] == [fitted_moment]
        assert (await act(client, "abort")).status_code == 200
    # A restart of the same set-up uses the stored registration.
    async with running(cfg) as (client, station):
        assert station.registration.state == "applied"
        assert isinstance(station.mapping.kinematics, RegisteredKinematics)
        assert station.mapping.kinematics.registration.as_dict() == fitted
        assert _geometry_error(station) == pytest.approx(after)
    # Another simulated world is another set-up: here the same scenario name and seed, but the
    # file edited back to an arm without the errors. Its stored registration is not used.
    other = config(tmp_path)
    with caplog.at_level(logging.INFO, logger="server.daemon.station"):
        async with running(other) as (client, station):
            assert station.registration.state == "none"
            assert not isinstance(station.mapping.kinematics, RegisteredKinematics)
    assert any("registration is of another set-up" in r.getMessage() for r in caplog.records)


@pytest.mark.asyncio
async def test_a_registration_needs_a_background_and_the_operators_confirmation(
    tmp_path: Path,
) -> None:
    async with running(config(tmp_path)) as (client, station):
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        body = {"patient_and_capsule_away": True}
        refused = await act(client, "register", body)
        assert refused.status_code == 409 and "register needs state ready" in refused.text
        assert (await act(client, "calibrate")).status_code == 200
        refused = await act(client, "register", {"patient_and_capsule_away": False})
        assert refused.status_code == 409 and "patient_and_capsule_away: true" in refused.text
        for loose in (1, "yes", "true"):  # pydantic's lax bool took these for a confirmation
            vague = await act(client, "register", {"patient_and_capsule_away": loose})
            assert vague.status_code == 422 and "patient_and_capsule_away" in vague.text
        bad = await act(client, "register", {**body, "heights_m": [0.2, -0.1]})
        assert bad.status_code == 422 and "heights_m" in bad.text
        too_low = await act(client, "register", {**body, "heights_m": [0.10]})
        assert too_low.status_code == 409 and "below the patient-plane limit" in too_low.text
        assert station.registration.state == "none" and station.workflow.busy is None
        assert station.arm_goal is None and station.stopped
        # A registration that measures a stronger magnet raises the force bound with it.
        configured = station.configured_geometry
        stronger = dataclasses.replace(configured, moment_Am2=1.1 * configured.moment_Am2)
        station.use_registration(stronger, None, save=False)
        assert station.supervisor.limits.actuator_moment_Am2 == 1.1 * configured.moment_Am2
        assert station.storage is not None
        assert station.storage.latest_calibration("registration") is None  # not saved


async def _register_in_background(client: httpx.AsyncClient, heights_m: list[float]) -> None:
    assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
    assert (await act(client, "calibrate")).status_code == 200
    reply = await act(
        client,
        "register",
        {"patient_and_capsule_away": True, "heights_m": heights_m, "frames_per_pose": 5},
    )
    assert reply.status_code == 200, reply.text


@pytest.mark.asyncio
async def test_a_stop_while_the_fit_runs_drops_its_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fitting = threading.Event()
    release = threading.Event()
    fit = Registration._fit

    def held_fit(self: Registration, measured: list[Any]) -> Any:
        fitting.set()
        release.wait(30.0)
        return fit(self, measured)

    monkeypatch.setattr(Registration, "_fit", held_fit)
    async with running(_askew_station(tmp_path)) as (client, station):
        nominal = station.mapping.kinematics
        await _register_in_background(client, [0.22])
        await until(fitting.is_set, 60.0, "the fit")
        assert (await client.post("/api/estop", headers=OPERATOR)).status_code == 200
        release.set()
        await until(lambda: station.registration.state != "running", 30.0, "the end")
        assert station.registration.state == "aborted", station.registration.message
        assert station.mapping.kinematics is nominal
        assert station.storage is not None
        assert station.storage.latest_calibration("registration") is None


@pytest.mark.asyncio
async def test_an_arm_that_does_not_arrive_is_a_fault(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(registration_module, "POSE_TIMEOUT_S", 0.2)
    async with running(_askew_station(tmp_path)) as (client, station):
        await _register_in_background(client, HEIGHTS_M)
        await until(lambda: station.registration.state != "running", 30.0, "the end")
        assert station.registration.state == "failed"
        assert "pose 1: the actuator did not arrive" in station.registration.message
        await until(lambda: station.workflow.latch is not None, 5.0, "the fault")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault"
        assert "registration: pose 1: the actuator did not arrive" in latch.reason
        assert station.arm_goal is None and station.workflow.busy is None


@pytest.mark.asyncio
async def test_no_frames_from_the_array_is_a_fault(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def silent(self: Station, count: int) -> list[Any]:
        raise TimeoutError

    monkeypatch.setattr(Station, "capture_frames", silent)
    async with running(_askew_station(tmp_path)) as (client, station):
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        station.workflow.calibrated = True  # the background capture reads frames too
        station._model = station._model or _array_model(station)
        reply = await act(
            client, "register", {"patient_and_capsule_away": True, "heights_m": [0.22]}
        )
        assert reply.status_code == 200, reply.text
        await until(lambda: station.registration.state != "running", 30.0, "the end")
        assert station.registration.state == "failed"
        await until(lambda: station.workflow.latch is not None, 5.0, "the fault")
        latch = station.workflow.latch
        assert latch is not None and "pose 1: no frames from the array" in latch.reason


@pytest.mark.asyncio
async def test_a_registration_that_could_not_return_where_it_started_does_not_start(
    tmp_path: Path,
) -> None:
    """The actuator rests 15 cm above the capsule (z = 0.24 m); with the patient plane at
    0.23 m that is below the floor, though the poses at 0.30 m are allowed."""
    cfg = config(tmp_path, safety={"patient_plane_z_m": 0.23})
    async with running(cfg) as (client, station):
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        assert (await act(client, "calibrate")).status_code == 200
        reply = await act(
            client, "register", {"patient_and_capsule_away": True, "heights_m": [0.30]}
        )
        assert reply.status_code == 409 and "the pose to return to" in reply.text, reply.text
        assert station.registration.state == "none" and station.workflow.busy is None
        assert station.arm_goal is None and station.stopped


@pytest.mark.asyncio
async def test_a_frame_localized_as_a_registration_starts_leaves_no_estimate(
    tmp_path: Path,
) -> None:
    # The localization task set the estimate it had awaited without looking again: a frame
    # in the worker when the registration cleared the estimate (the capsule taken away)
    # put a capsule back for the whole registration.
    async with running(config(tmp_path)) as (client, station):
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        assert (await act(client, "calibrate")).status_code == 200
        await until(lambda: station.estimate is not None, 10.0, "an estimate")
        localize = station.compute.localize
        entered, release, returned = asyncio.Event(), asyncio.Event(), asyncio.Event()

        async def held(op: str, *args: Any) -> Any:
            result = await localize(op, *args)
            if op == "update" and not returned.is_set():
                entered.set()
                await release.wait()
                returned.set()
            return result

        station.compute.localize = held  # type: ignore[method-assign]
        await asyncio.wait_for(entered.wait(), 5.0)
        reply = await act(
            client, "register", {"patient_and_capsule_away": True, "heights_m": HEIGHTS_M}
        )
        assert reply.status_code == 200, reply.text
        assert station.estimate is None
        release.set()
        await asyncio.wait_for(returned.wait(), 5.0)
        await asyncio.sleep(0.1)  # the task has handled what it got
        assert station.estimate is None
        assert (await client.post("/api/estop", headers=OPERATOR)).status_code == 200


@pytest.mark.asyncio
async def test_a_stop_during_a_registration_applies_nothing(tmp_path: Path) -> None:
    async with running(_askew_station(tmp_path)) as (client, station):
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        assert (await act(client, "calibrate")).status_code == 200
        nominal = station.mapping.kinematics
        reply = await act(
            client,
            "register",
            {"patient_and_capsule_away": True, "heights_m": HEIGHTS_M, "frames_per_pose": 5},
        )
        assert reply.status_code == 200, reply.text
        await until(lambda: station.registration.pose >= 3, 60.0, "the third pose")
        # The capsule is away: nothing is localized (no phantom capsule in the actuator's
        # residual field).
        assert station.estimate is None

        # Something fails after the procedure's stop (here the fresh track): the workflow is
        # freed all the same. (_rebuild_tracker itself takes a dead worker in its stride:
        # failing inside it tested nothing.)
        def no_tracker() -> None:
            raise WorkerError("worker gone")

        station._rebuild_tracker = no_tracker  # type: ignore[method-assign]
        stop = await client.post("/api/estop", headers=OPERATOR)
        assert stop.status_code == 200
        await until(lambda: station.registration.state != "running", 10.0, "the procedure's end")
        assert station.registration.state == "aborted"
        assert "estop" in station.registration.message
        assert station.mapping.kinematics is nominal
        sim = station.devices.sim
        assert sim is not None and not sim.world.capsule_removed
        assert station.workflow.busy is None and station.arm_goal is None
        assert "in progress" not in (station.workflow.why_not("calibrate") or "")


@pytest.mark.asyncio
async def test_a_fit_with_the_capsule_left_in_is_rejected_and_the_geometry_in_force_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The operator confirmed the capsule away, but it stayed in the tube: the world ignores
    # the station taking it out, so the array sees the capsule in every frame.
    capsule_stays = property(lambda w: False, lambda w, v: None)
    monkeypatch.setattr(World, "capsule_removed", capsule_stays, raising=False)
    async with running(_askew_station(tmp_path)) as (client, station):
        nominal = station.mapping.kinematics
        before = _geometry_error(station)
        await _register_in_background(client, HEIGHTS_M)
        await until(lambda: station.registration.state != "running", 120.0, "the registration")
        progress = station.registration
        assert progress.state == "rejected", progress.message
        assert (
            progress.message.startswith("not applied: ") and "capsule left in" in progress.message
        )
        figures = progress.figures
        assert figures is not None
        assert figures["residual_uT"] * 1e-6 > registration_module.MAX_RESIDUAL_T
        # Nothing of the fit is in force or stored: the tape-measured geometry still is.
        assert station.mapping.kinematics is nominal
        assert _geometry_error(station) == before
        assert station.storage is not None
        assert station.storage.latest_calibration("registration") is None
        assert station.workflow.busy is None and station.stopped


def test_a_registration_is_refused_when_the_capsule_was_left_in_or_the_poses_are_too_few() -> None:
    """The gate on the fit, on magpylib's fields of the actuator (tests/test_calibration)."""
    from tests.test_calibration import (
        SENSORS,
        SIGMA_T,
        _nominal,
        _register,
        _registration_data,
        _truth,
    )

    model = ArrayModel(
        sensor_positions_m=SENSORS,
        background_T=np.zeros_like(SENSORS),
        noise_T=SIGMA_T,
        capsule_moment_Am2=0.96,
    )
    poses, readings = _registration_data(_truth(), 3, 7)
    usable = np.ones(readings.shape[:3], dtype=bool)
    start = _nominal()  # 26 mm and 3° from the truth: an installer's guess
    fitted = _register(poses, readings, usable)
    assert rejection_reason(fitted, model, start) is None
    # The same fit from a guess 8 cm away has found something else than the guess's station.
    far = dataclasses.replace(
        start, base_translation_m=start.base_translation_m + np.array([0.08, 0.0, 0.0])
    )
    reason = rejection_reason(fitted, model, far)
    assert reason is not None and "moves the geometry" in reason
    # The capsule forgotten in a tube 9 cm above the array: its field is in every frame.
    capsule = dipole_field(SENSORS - np.array([0.02, 0.01, 0.09]), np.array([0.0, 0.96, 0.0]))
    reason = rejection_reason(_register(poses, readings + capsule, usable), model, start)
    assert reason is not None and "capsule left in" in reason
    # Three poses straight down: the flange-frame unknowns and the base's are not separated.
    few = [0, 5, 10]
    sparse = type(poses)(
        flange_positions_base=poses.flange_positions_base[few],
        flange_rotations_base=poses.flange_rotations_base[few],
        motor_angles_rad=poses.motor_angles_rad[few],
        magnet_centers_m=poses.magnet_centers_m[few],
        shaft_directions=poses.shaft_directions[few],
    )
    reason = rejection_reason(_register(sparse, readings[few], usable[few]), model, start)
    assert reason is not None and ("condition" in reason or "known to" in reason), reason


@pytest.mark.asyncio
async def test_a_registration_that_fails_after_its_stop_is_a_fault_said(tmp_path: Path) -> None:
    # An error past the procedure's own handling (here the fresh track after an abort)
    # ended the task unheard: a "Task exception was never retrieved" in the log, no latch.
    async with running(_askew_station(tmp_path)) as (client, station):
        assert (await client.post("/api/lease", headers=OPERATOR)).status_code == 200
        assert (await act(client, "calibrate")).status_code == 200
        reply = await act(
            client,
            "register",
            {"patient_and_capsule_away": True, "heights_m": HEIGHTS_M, "frames_per_pose": 5},
        )
        assert reply.status_code == 200, reply.text
        await until(lambda: station.registration.pose >= 2, 60.0, "the second pose")

        def broken_tracker() -> None:
            raise RuntimeError("no tracker for this model")

        station._rebuild_tracker = broken_tracker  # type: ignore[method-assign]
        assert (await act(client, "abort")).status_code == 200
        await until(lambda: station.safe_stops_completed > 0, 10.0, "the safe stop")
        latch = station.workflow.latch
        assert latch is not None and latch.kind == "fault", latch
        assert latch.reason == (
            "registration ended with an error: RuntimeError: no tracker for this model"
        )
        assert station.registration.state == "aborted"
        assert station.workflow.busy is None and station.stopped and station.arm_goal is None
        sim = station.devices.sim
        assert sim is not None and sim.world.arm.target_position_base is None
