"""The Station: the daemon's composition root and its loops.

Built from a validated :class:`~server.config.StationConfig`, it holds the devices (from the
registry), the actuator mapping, the localizer, the Navigator (inside the workflow), the
safety supervisor, storage, the recorder and the telemetry hub. :meth:`Station.start` and
:meth:`Station.stop` run in phases inside FastAPI's lifespan; on the way down the actuators
are disabled first.

Loops (all on the station's clock, each with deadline statistics, see :mod:`.loops`):

- ``sensor`` — the magnetometer frames at 100 Hz, recorded raw, handed to localization with
  the actuator's reported pose at each sensor's sample instant;
- ``localization`` — the Tracker runs on the newest frame in the compute worker process
  (:mod:`.compute`; single-slot mailbox: a frame it could not take in time is dropped and
  counted);
- ``control`` — the Navigator at ``control_rate_hz``, in the same worker process (an MPC
  solve must not hold the event loop's GIL); its command goes through the safety supervisor;
- ``robot`` — arm state and the servo stream at the arm's servo rate, the setpoint shaped to
  the speed and acceleration limits;
- ``motor`` — motor state and the hand-over of motor commands;
- ``safety`` — the watchdogs;
- ``telemetry`` — the WebSocket broadcast.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hashlib
import logging
import math
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from algorithms.actuation_force import ActuationStrategy, ActuatorCommand
from algorithms.calibration import ActuatorRegistration, BackgroundResult, capture_background
from algorithms.localization import ArrayModel, Estimate
from algorithms.localization.report_history import ActuatorReportHistory
from algorithms.magnetics import dipole_field
from algorithms.navigator import NavigatorConfig, NavigatorStep
from algorithms.teleop import JogCommand
from drivers.clock import Clock, RealClock, perf_seconds
from drivers.errors import DriverError
from drivers.protocols import ArmState, DeviceState, RotatorState
from drivers.types import MagFrame
from server.config import StationConfig
from server.daemon.actuator_reports import ActuatorReport, ActuatorReporter
from server.daemon.auth import ControlLease, TokenAuth
from server.daemon.compute import ComputeWorker, RemoteNavigator, WorkerError
from server.daemon.kinematics import (
    ActuatorGeometry,
    ActuatorMapping,
    ArmTarget,
    MotorTarget,
    RegisteredKinematics,
    nominal_kinematics,
    registration_of,
)
from server.daemon.loops import LoopStats, Mailbox, PeriodicLoop
from server.daemon.recorder import Recorder, log_message, pose_in_frame
from server.daemon.registration import (
    Registration,
    RegistrationAbortedError,
    RegistrationMotionError,
    RegistrationProgress,
    plan,
    rejection_reason,
    return_pose,
)
from server.daemon.safety import (
    AxisShaper,
    Limits,
    SafetySupervisor,
    SetpointShaper,
    WatchInputs,
)
from server.daemon.storage import Storage
from server.daemon.telemetry import Outgoing, TelemetryHub
from server.daemon.workflow import IllegalActionError, Latch, Workflow
from server.devices import StationDevices, build_devices
from simulators.actuator import MagnetPose
from simulators.environments import scenario_source
from simulators.parameters import ArmParams, MotorParams

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BACKGROUND_FRAMES = 50
"""Frames of a background capture (0.5 s at 100 Hz: the mean to σ/7)."""
MAX_PARKED_FIELD_T = 50e-6
"""The arm-held magnet's modelled field at the array, at most, for a background capture with
it parked: its model is trusted to 0.5 % of |m| (and, registered, to 0.2 mm and 0.1°), so the
background then carries at most ~0.3 µT of it, under the sensors' 0.5 µT noise [A]. Parked at
the UR5's reach, 0.85 m, the field is ~22 µT; at 0.5 m, 108 µT."""
_FRAME_RATE_HZ = 100.0
"""The magnetometer array's sweep rate."""
_RECORD_STATE_EVERY_S = 0.01
"""Arm and motor states are recorded at 100 Hz (the servo loop runs faster)."""
_ACK_WAITS_FOR_STOP_S = 5.0
"""How long an acknowledgement waits for a safe stop still stopping the devices (a UR's
stopL answers within seconds), real time."""
_REPORT_WAIT_PERIODS = 2.0
"""How long after a frame's last sensor instant it waits for the actuator reports to reach it,
in (motor + servo) periods: a report comes a motor period and a servo period after its
instant at most. Not reached by then (an arm or motor not reporting), the frame is not
localized: held at the last report, the magnet's pose would be as far off as it turned."""
_REPORT_POLL_S = 0.005
"""Real seconds between looks at the reports while waiting (an event wakes the wait first)."""
_LOG_EVERY_S = 5.0
"""A repeated warning is logged at most this often (real time)."""
_STEP_DEADLINE_S = 2.0
"""Longest a control step may wait for the Navigator (normally 1-20 ms: the MPC and the
placement; 40 control periods)."""
_INSERTION_SAVE_S = 2.0
"""How often a running insertion is stored (its recorded positions, in the snapshot)."""
_STOP_SNAPSHOT_S = 1.0
"""How long a save waits for the Navigator's snapshot (normally a few ms) before it gives
the worker up as hung."""
_LOCALIZATION_FAILURES_TO_FAULT = 20
"""Frames in a row the localizer may refuse (0.2 s at 100 Hz) before the station faults with
the localizer's own reason."""


class Station:
    """One station and everything the daemon runs on it.

    Parameters
    ----------
    config : StationConfig
    devices : StationDevices, optional
        Built from ``config`` through the registry when omitted (tests and the loop
        benchmark pass their own).
    """

    def __init__(self, config: StationConfig, devices: StationDevices | None = None) -> None:
        self.config = config
        self.devices = devices or build_devices(config)
        self.clock: Clock = self.devices.clock
        self.real_clock = RealClock()
        sim = self.devices.sim
        kinematics: ActuatorGeometry
        if sim is not None:
            kinematics = sim.world.kinematics
            arm_params = sim.world.arm_params
            motor_params = sim.world.motor_params
            capsule_moment = sim.scenario.physics.capsule_moment_Am2
            actuator_moment = sim.scenario.physics.actuator_moment_Am2
            self.start_direction = np.asarray(sim.scenario.tube.sample(0.0).tangent, float)
            tube = sim.scenario.tube
            top = max(
                float(sample.point[2]) + sample.radius_m
                for sample in (tube.sample(s) for s in np.linspace(0.0, tube.length_m, 50))
            )
            plane = top + 0.010
            self.noise_T = sim.scenario.sensors.noise_uT * 1e-6
        else:
            geometry = config.geometry
            kinematics = nominal_kinematics(geometry)
            arm_params = ArmParams()
            motor_params = MotorParams()
            capsule_moment = geometry.capsule_moment_Am2
            actuator_moment = geometry.actuator_moment_Am2
            self.start_direction = np.asarray(geometry.start_direction, float)
            plane = 0.10
            self.noise_T = geometry.sensor_noise_uT * 1e-6
        safety = config.safety
        self.limits = Limits(
            patient_plane_z_m=safety.patient_plane_z_m
            if safety.patient_plane_z_m is not None
            else plane,
            arm_reach_m=safety.arm_reach_m
            if safety.arm_reach_m is not None
            else arm_params.reach_m,
            arm_min_reach_m=safety.arm_min_reach_m
            if safety.arm_min_reach_m is not None
            else arm_params.min_reach_m,
            actuator_moment_Am2=actuator_moment,
            capsule_moment_Am2=capsule_moment,
        )
        self.capsule_moment_Am2 = capsule_moment
        self.navigator_config = NavigatorConfig(
            actuator_moment_Am2=actuator_moment,
            capsule_moment_Am2=capsule_moment,
            strategy=ActuationStrategy.named(config.navigation.actuation),
        )
        self.mapping = ActuatorMapping(kinematics, math.radians(motor_params.max_speed_dps))
        self.configured_geometry = registration_of(kinematics)
        """The geometry of the configuration (the [geometry] keys, or the simulated station's
        nominal one): what a registration may not move far from."""
        self._identity = self._setup_identity()
        self.auth = TokenAuth.from_config(config.auth, config.simulated)
        self.lease = ControlLease(config.auth.lease_s, self.real_clock)
        self.hub = TelemetryHub(config.server.client_queue)
        self.workflow = Workflow()
        self.storage: Storage | None = None
        self.recorder: Recorder | None = None
        self.watch = WatchInputs()
        self.tracker_ready = False
        """The worker has a Tracker (a background is known)."""
        self.background: BackgroundResult | None = None
        self.background_figures: dict[str, Any] | None = None
        """The background capture's figures (as_dict), from this run or from storage."""
        self.estimate: Estimate | None = None
        self.last_step: NavigatorStep | None = None
        self.hold_reason: str | None = None
        self.arm_state: ArmState | None = None
        self.motor_state: RotatorState | None = None
        self.arm_goal: ArmTarget | None = None
        self.motor_pending: MotorTarget | None = None
        self.motor_spin_rad_s = 0.0
        """The speed the motor was last told to turn at (CRMA's speed mode), rad/s; 0 after a
        position command."""
        self.stopped = True
        """No motion commands reach the devices (before the first command, after a stop)."""
        self.results_stored_before = 0
        """Results the examination stored before the Navigator's present list began (earlier
        withdrawals, or before the Navigator was restored, which keeps no results): they are
        kept, and the present list is stored after them."""
        self.loop: asyncio.AbstractEventLoop | None = None
        """The event loop the station runs on (from :meth:`start`): signal handlers hand
        their work over to it."""
        self.shutting_down = False
        self._saved_at = -math.inf
        """Station time of the last snapshot stored."""
        self._localize_task: asyncio.Task[None] | None = None
        """Set by a stop signal: the control loop commands nothing any more."""
        self.command_epoch = 0
        """Raised by every stop of motion (abort, pause, a safe stop): a control step that was
        computing when it happened must not apply its command afterwards."""
        self.reports = ActuatorReportHistory(capacity=1024)
        self._report_added = asyncio.Event()
        self.frames_without_reports = 0
        """Frames not localized: the actuator reports did not reach their last sensor."""
        self._warned_at: dict[str, float] = {}
        self.shaper = SetpointShaper(safety.max_speed_m_s, safety.max_accel_m_s2)
        self.axis_shaper = AxisShaper(safety.max_axis_rate_rad_s)
        self.frames: Mailbox[MagFrame] = Mailbox()
        self.nav_lock = asyncio.Lock()
        self.stop_timings: dict[str, float] = {}
        self.frames_read = 0
        self.frames_seen = 0
        """Frames the sensor loop took from the array (a tick may take several)."""
        self.frames_read_at_stop = 0
        """Frames recorded before the last safe stop's flush."""
        self.safe_stops_completed = 0
        """Safe stops carried through (devices stopped, Navigator paused, recording flushed).
        The latch comes first, so an observer can see the fault a moment before this."""
        self.safe_stops_running = 0
        """Safe stops still carrying out: an acknowledgement waits for them."""
        self._stops_done = asyncio.Event()
        self._stops_done.set()
        self.localization_stats = LoopStats("localization", 100.0)
        self._capture: tuple[list[MagFrame], asyncio.Future[list[MagFrame]], int] | None = None
        self.registration = RegistrationProgress()
        """The last actuator registration of this run (or the stored one in force)."""
        self._registration_task: asyncio.Task[None] | None = None
        self._registration_stop: asyncio.Task[None] | None = None
        """The safe stop after a registration that ended with an error (kept: a task nobody
        holds may be collected before it has run)."""
        self.compute = ComputeWorker(self.navigator_config, on_death=self._worker_died)
        self._model: ArrayModel | None = None
        self._last_snapshot: dict[str, Any] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._stop_tasks: set[asyncio.Task[None]] = set()
        self._exam_direction = np.asarray(self.start_direction, float)
        self._last_state_record = {"arm": -math.inf, "motor": -math.inf}
        self._recording_parts = 0
        self.loops = self._make_loops()
        # Across a gap in the arm's states longer than the watchdog's own limit (a lost
        # connection) no arm pose is interpolated.
        self.reporter = ActuatorReporter(self.mapping, self.reports, safety.device_stale_s)
        self.supervisor = SafetySupervisor(
            safety,
            self.limits,
            self.clock.now(),
            watch_period_s=self.loops["safety"].period_s,
            clock_pace=getattr(self.clock, "pace", None) or 1.0,
        )

    # ------------------------------------------------------------------ composition
    def _make_loops(self) -> dict[str, PeriodicLoop]:
        server = self.config.server
        pace = getattr(self.clock, "pace", None) or 1.0

        def period(rate_hz: float) -> float:
            # A loop never asks for more than max_loop_rate_hz ticks per REAL second.
            return max(1.0 / rate_hz, pace / server.max_loop_rate_hz)

        servo_rate = self.devices.arm.servo_rate_hz
        return {
            # Not capped: every frame is read (and recorded) whatever the pace.
            "sensor": PeriodicLoop("sensor", self.clock, 1.0 / _FRAME_RATE_HZ, self._sensor_step),
            "control": PeriodicLoop(
                "control", self.clock, period(server.control_rate_hz), self._control_step
            ),
            "robot": PeriodicLoop("robot", self.clock, period(servo_rate), self._robot_step),
            "motor": PeriodicLoop(
                "motor", self.clock, period(server.motor_rate_hz), self._motor_step
            ),
            "safety": PeriodicLoop("safety", self.clock, period(50.0), self._safety_step),
            "telemetry": PeriodicLoop(
                "telemetry", self.clock, period(server.telemetry_rate_hz), self._telemetry_step
            ),
        }

    async def start(self) -> None:
        """Phases: the compute worker, storage, devices (connect, enable), state, loops."""
        # Localization and the Navigator run in one worker process, off this process's GIL;
        # it builds trajectory following's MPC (~1 s) before it answers. First: the device
        # states read below must not be a second old when the loops (and watchdogs) start.
        self.loop = asyncio.get_running_loop()
        await self.compute.start()
        if self.devices.sim is not None:
            # The simulated world's clock ran while the worker started: its frames and
            # physics up to now are computed here, before any watchdog runs, not in a burst
            # inside the first loop ticks (which read as a stall of the sensors).
            self.devices.sim.advance(self.clock.now())
        directory = self.config.storage.directory
        self.storage = Storage(directory / "capnav.sqlite3")
        for peer in self.devices.peers:
            await peer.start()  # a simulated drive answers on its bus before anyone asks
        for name, device in self._device_items():
            try:
                await device.connect()
                await device.enable()
            except DriverError as error:
                self._latch("fault", f"{name}: {error}")
        await self._read_devices_once()
        self._restore()
        loop = asyncio.get_running_loop()
        for name, periodic in self.loops.items():
            self._tasks.append(loop.create_task(periodic.run(), name=f"capnav-{name}"))
        self._start_localization()
        log.info("station started")

    def halt_commands(self) -> None:
        """No further motion commands: the pending ones dropped, and a control step in flight
        (its Navigator call awaits the worker) will not apply the one it is computing."""
        self.command_epoch += 1
        self.stopped = True
        self.arm_goal = None
        self.motor_pending = None

    async def stop_motion(self, reason: str) -> None:
        """Stop the motor and the arm for good (the daemon is shutting down): no control step
        commands them again. The devices stay enabled until :meth:`stop`."""
        self.shutting_down = True
        self.halt_commands()
        self.event("shutdown", f"motion stopped: {reason}", level=3)
        await self.stop_devices()

    async def stop(self) -> None:
        """Actuators disabled first, then the loops, the sensors, the recorder and storage."""
        self.shutting_down = True
        self.halt_commands()
        registering = self._registration_task
        if registering is not None and not registering.done():
            registering.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await registering
        for name, device in (("rotator", self.devices.rotator), ("arm", self.devices.arm)):
            with contextlib.suppress(DriverError):
                if device.state is not DeviceState.DISCONNECTED:
                    await device.disable()
            log.info("%s disabled", name)
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            # Re-cancelled until done: a cancellation swallowed inside a step (see
            # PeriodicLoop.run) must not hang the shutdown.
            while not task.done():
                await asyncio.wait({task}, timeout=0.2)
                if not task.done():
                    task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                task.result()
        self._tasks.clear()
        for pending in list(self._stop_tasks):
            with contextlib.suppress(asyncio.CancelledError):
                await pending
        # The Navigator in the worker holds what was recorded since the last periodic save
        # (2 s of an insertion): stored before the worker goes, or a restart resumes a
        # shorter insertion and makes its path from that.
        await self._save_async()
        await self.compute.close()
        for _, device in self._device_items():
            await device.disconnect()
        for peer in self.devices.peers:
            await peer.close()
        if self.devices.sim is not None:
            await self.devices.sim.stop()
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
        if self.storage is not None:
            self.storage.close()
            self.storage = None

    def _device_items(self) -> list[tuple[str, Any]]:
        d = self.devices
        return [("magnetometers", d.magnetometers), ("arm", d.arm), ("rotator", d.rotator)]

    async def _read_devices_once(self) -> None:
        try:
            self.arm_state = await self.devices.arm.read_state()
            self.watch.arm_state_t_s = self.arm_state.t_s
        except DriverError as error:
            self.watch.arm_error = str(error)
        try:
            self.motor_state = await self.devices.rotator.read_state()
            self.watch.motor_state_t_s = self.motor_state.t_s
        except DriverError as error:
            self.watch.motor_error = str(error)
        self.supervisor.start_t_s = self.clock.now()

    def _restore(self) -> None:
        """A stored registration and background, and an examination the daemon stopped
        under."""
        assert self.storage is not None
        self._restore_registration()
        stored = self.storage.latest_calibration("background")
        if stored is not None:
            self._use_background(
                np.asarray(stored["background_T"], float), float(stored["noise_T"])
            )
            self.background_figures = stored.get("figures") or {
                "background_uT": (np.asarray(stored["background_T"]) * 1e6).round(4).tolist()
            }
        interrupted = self.storage.interrupted()
        if interrupted is None:
            return
        snapshot = interrupted["snapshot"]
        if snapshot is None:
            # Nothing to resume from: the daemon stopped before the examination's first save.
            self.storage.end_examination(interrupted["id"], "interrupted")
            return
        snapshot = {**snapshot, "insertion": self.storage.insertion(interrupted["id"])}
        try:
            navigator = RemoteNavigator.restore(
                self.compute, snapshot, interrupted["start_direction"], self.navigator_config
            )
        except ValueError as error:
            log.warning("examination %s cannot be resumed: %s", interrupted["id"], error)
            self.storage.end_examination(interrupted["id"], "interrupted")
            return
        self.workflow.navigator = navigator
        self._exam_direction = np.asarray(interrupted["start_direction"], float)
        self._last_snapshot = snapshot
        self.workflow.examination_id = interrupted["id"]
        self.results_stored_before = self.storage.result_count(interrupted["id"])
        self.workflow.load_goals(self.storage.goals(interrupted["id"]))
        self.workflow._push_goals()
        self._open_recorder(interrupted["id"])
        self.event(
            "resumed", f"examination {interrupted['id']} resumes {_resumed_from(self.workflow)}"
        )

    # ------------------------------------------------------------------ recording
    def _open_recorder(self, examination_id: int) -> None:
        if not self.config.storage.record or self.storage is None:
            return
        if self.recorder is not None:
            self.recorder.close()
            # Closed: nothing may queue on it any more (a failed open below would have left
            # a closed recorder taking messages without bound, its failure never seen).
            self.recorder = None
        existing = self.storage.recording_path(examination_id)
        parts = existing.split(",") if existing else []
        name = f"exam-{examination_id:04d}" + (f".{len(parts)}" if parts else "") + ".mcap"
        path = self.config.storage.directory / "recordings" / name
        sensors = self.devices.magnetometers.sensor_positions_m
        # The localizer's own background and noise (also when they were restored from storage
        # at start-up, where no capture ran): what `capnav replay` needs to localize the same.
        model = self._model
        self.recorder = Recorder(
            path,
            self.clock,
            self.config.storage.flush_s,
            metadata={
                "examination_id": str(examination_id),
                "sensor_positions_m": str(np.asarray(sensors).tolist()),
                "background_T": str(None if model is None else model.background_T.tolist()),
                "noise_T": str(self.noise_T if model is None else model.noise_T),
                "capsule_moment_Am2": str(self.capsule_moment_Am2),
                "start_direction": str(self.start_direction.tolist()),
            },
        )
        self.storage.set_recording(examination_id, ",".join([*parts, str(path)]))

    def record(self, topic: str, data: Any, t_s: float | None = None) -> None:
        if self.recorder is not None:
            self.recorder.write(topic, data, t_s)

    def event(self, name: str, message: str, level: int = 2, **extra: Any) -> None:
        """A workflow event: recorded, broadcast, logged."""
        t = self.clock.now()
        self.record("/workflow/event", log_message(t, f"{name}: {message}", level), t)
        self.hub.broadcast({"type": "event", "event": name, "message": message, "t_s": t, **extra})
        log.info("%s: %s", name, message)

    # ------------------------------------------------------------------ loops
    async def _sensor_step(self, t_s: float) -> None:
        array = self.devices.magnetometers
        try:
            frame = await array.read_frame()
            self._sensor_frame(frame)
            # Behind (after a stall)? Take the frames already queued now, all recorded, so
            # the localizer gets the newest and the loop does not stay a backlog behind: one
            # read per tick keeps any backlog for good (measured: estimates 30 ms old, the
            # frames 22 ms after their sweep ended). Queued frames come without waiting, so
            # the step does not wait for a frame that is not there yet. At most a queue's
            # worth: the array keeps producing meanwhile.
            for _ in range(array.frames_queued()):
                self._sensor_frame(await array.read_frame())
        except DriverError as error:
            self.watch.sensor_error = str(error)
            raise
        self.watch.sensor_error = None

    def _sensor_frame(self, frame: MagFrame) -> None:
        self.watch.last_frame_t_s = frame.t_s
        self.frames_seen += 1
        if self.recorder is not None:
            self.frames_read += 1
        self.record(
            "/mag/raw",
            {
                "t_s": frame.t_s,
                "sample_t_s": frame.sample_t_s,
                "B_T": frame.B_T,
                "flags": frame.flags,
            },
            frame.t_s,
        )
        if self._capture is not None:
            collected, future, wanted = self._capture
            # A tick may bring several frames: the capture takes the first ``wanted``.
            if len(collected) < wanted:
                collected.append(frame)
            if len(collected) >= wanted and not future.done():
                future.set_result(collected)
        if self.tracker_ready and self.workflow.busy != "register":
            # While the actuator is registered the capsule is away: nothing to localize (a
            # search for it would only fit the actuator's residual field).
            self.frames.post(frame)

    async def _localization_task(self) -> None:
        stats = self.localization_stats
        failing = 0
        while True:
            frame = await self.frames.take()
            if not self.tracker_ready or not self.compute.alive:
                continue
            if not await self._reports_through(float(frame.sample_t_s.max())):
                self.frames_without_reports += 1
                self._warn_now_and_then(
                    "reports",
                    "localization: a frame without actuator reports to its last sensor (the "
                    f"newest at t={self.reporter.newest_t_s:.3f} s); not localized "
                    f"({self.frames_without_reports} so far)",
                )
                continue
            centers, moments = self.reports.at(frame.sample_t_s)
            started = perf_seconds()
            try:
                estimate = await self.compute.localize(
                    "update", frame.t_s, frame.B_T, frame.usable, centers, moments
                )
            except WorkerError:
                continue  # the worker's death is a fault of its own (see _worker_died)
            except Exception as error:  # noqa: BLE001 - any refusal: the frame is lost
                stats.errors += 1
                failing += 1
                reason = f"{type(error).__name__}: {error}"
                self._warn_now_and_then("localize", f"localization: {reason}")
                if failing >= _LOCALIZATION_FAILURES_TO_FAULT and self.workflow.latch is None:
                    # Said as it is, not left to be found as "localization lost" later.
                    await self.safe_stop(
                        "fault", f"localization failed on {failing} frames in a row: {reason}"
                    )
                continue
            failing = 0
            if self.workflow.busy == "register" or not self.tracker_ready:
                # Begun before a registration took the capsule away (or the track was reset):
                # an estimate of a capsule no longer there.
                continue
            now = self.clock.now()
            stats.record(now, max(0.0, now - frame.t_s))
            stats.missed = self.frames.dropped
            if perf_seconds() - started > 0.01:
                stats.overruns += 1
            self.estimate = estimate
            if estimate.status.has_estimate and estimate.quality >= self.config.safety.min_quality:
                self.watch.last_good_estimate_t_s = estimate.t_s
            self.record("/capsule/estimate", _estimate_dict(estimate), estimate.t_s)
            if estimate.status.has_estimate:
                self.record(
                    "/capsule/pose",
                    pose_in_frame(estimate.t_s, estimate.position_m, estimate.heading),
                    estimate.t_s,
                )

    def _start_localization(self) -> None:
        task = asyncio.get_running_loop().create_task(
            self._localization_task(), name="capnav-localize"
        )
        task.add_done_callback(self._localization_ended)
        if self._localize_task is not None and self._localize_task in self._tasks:
            self._tasks.remove(self._localize_task)
        self._localize_task = task
        self._tasks.append(task)

    def _localization_ended(self, task: asyncio.Task[None]) -> None:
        """The localization task ends only with the station; anything else is a fault."""
        if task.cancelled() or self.shutting_down:
            return
        error = task.exception()
        reason = f"the localization task ended: {type(error).__name__}: {error}"
        log.error("%s", reason, exc_info=error)
        stop = asyncio.get_running_loop().create_task(self.safe_stop("fault", reason))
        self._stop_tasks.add(stop)
        stop.add_done_callback(self._stop_tasks.discard)

    async def _reports_through(self, t_s: float) -> bool:
        """Wait for the actuator reports to reach ``t_s`` (a frame's last sensor instant),
        until :data:`_REPORT_WAIT_PERIODS` after it; whether they did."""
        periods = self.loops["motor"].period_s + self.loops["robot"].period_s
        deadline = t_s + _REPORT_WAIT_PERIODS * periods
        while self.reporter.newest_t_s < t_s and self.clock.now() < deadline:
            self._report_added.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(_REPORT_POLL_S):
                    await self._report_added.wait()
        return self.reporter.newest_t_s >= t_s

    def _warn_now_and_then(self, key: str, message: str) -> None:
        now = self.real_clock.now()
        if now - self._warned_at.get(key, -math.inf) >= _LOG_EVERY_S:
            self._warned_at[key] = now
            log.warning("%s", message)

    def _add_reports(self, reports: list[ActuatorReport]) -> None:
        for report in reports:
            self.record(
                "/actuator/report",
                {"t_s": report.t_s, "center_m": report.center_m, "moment_Am2": report.moment_Am2},
                report.t_s,
            )
        if reports:
            self._report_added.set()

    def _usable_estimate(self) -> Estimate | None:
        est = self.estimate
        if est is None or not est.status.has_estimate:
            return None
        if est.quality < self.config.safety.min_quality:
            return None
        return est

    async def _control_step(self, t_s: float) -> None:
        nav = self.workflow.navigator
        if nav is None or self.workflow.latch is not None or self.shutting_down:
            return
        estimate = self._usable_estimate()
        if self.hold_reason is not None and self.hold_reason.startswith("watchdog"):
            estimate = None
        present = self.actuator_pose_now()
        center = None if present is None else present.center_m
        now = self.clock.now()
        async with self.nav_lock:
            if self.workflow.latch is not None or self.workflow.navigator is not nav:
                return
            epoch = self.command_epoch
            refused: str | None = None
            try:
                async with asyncio.timeout(_STEP_DEADLINE_S):
                    step = await nav.step_async(now, estimate, center)
            except WorkerError:
                return  # the worker's death is a fault of its own (see _worker_died)
            except TimeoutError:
                # Nothing else would notice: the loop's deadline is counted when a tick ends,
                # and this one does not; pause and abort wait for this lock meanwhile.
                hung = True
            except Exception as error:  # noqa: BLE001 - whatever it is, the step is gone
                # Logged and retried by the loop, a failing step would leave the arm at its
                # last goal and the motor rocking the magnet there, pulling the capsule on.
                hung = False
                refused = f"{type(error).__name__}: {error}"
            else:
                hung = False
        if refused is not None:
            await self.safe_stop("fault", f"navigator: a control step failed: {refused}")
            return
        if hung:
            # The worker is killed and reported dead: _worker_died safe-stops with the reason.
            self.compute.abandon(
                f"navigator: a step did not answer within {_STEP_DEADLINE_S:.0f} s"
            )
            return
        self.last_step = step
        for name in step.events:
            await self._navigator_event(name)
        command = step.command
        if (
            self.workflow.phase_state == "insertion"
            and now - self._saved_at >= _INSERTION_SAVE_S
            and self.workflow.latch is None
        ):
            # The insertion so far is what a path is made from: stored as it goes, a crash
            # or a dead worker leaves an examination that can still have its path.
            await self._save_async()
        if self.workflow.latch is not None or self.command_epoch != epoch:
            # An abort, pause or stop came while this step was computing: it stands.
            return
        if command is None:
            self._hold_motor()
            return
        broken = _non_finite_part(command)
        if broken is not None:
            # A broken peer, not a pose to refuse and hold at: a hold leaves the motor on its
            # last command, and the motor's own check would only refuse it, tick after tick.
            await self.safe_stop("fault", f"navigator: a command with a non-finite {broken}")
            return
        reference = self.arm_state.tcp_rotation_base if self.arm_state is not None else None
        command = self.mapping.served(command, reference)
        try:
            target = self.mapping.arm_target(command.center_m, command.spin_axis, reference)
        except ValueError as error:
            self._reject(step, f"no flange pose for the command: {error}")
            return
        capsule = estimate.position_m if estimate is not None else None
        reason = self.supervisor.check_target(target.center_m, target.position_base_m, capsule)
        if reason is not None:
            self._reject(step, reason)
            return
        if self.hold_reason is not None and self.hold_reason.startswith("safety"):
            self.hold_reason = None
        encoder = self.motor_state.angle_rad if self.motor_state is not None else 0.0
        try:
            motor = self.mapping.motor_target(command, target.rotation_base, encoder)
        except ValueError as error:
            self._reject(step, f"no motor angle for the command: {error}")
            return
        self.arm_goal = target
        self.motor_pending = motor
        self.stopped = False
        self.record(
            "/actuator/command",
            {
                "t_s": now,
                "mode": step.mode,
                "center_m": command.center_m,
                "spin_axis": command.spin_axis,
                "motor_mode": motor.mode,
                "motor_target": motor.value,
                "rejected": None,
            },
            now,
        )

    def _hold_motor(self) -> None:
        """A hold keeps the arm where it is and the motor on its last set-point: an angle
        (RRMA, DMA) holds still, but a speed (CRMA) would spin the magnet on and roll the
        capsule forward with nothing watching it. That one becomes a speed of 0."""
        if self.motor_spin_rad_s != 0.0:
            self.motor_pending = MotorTarget("speed", 0.0, self.mapping.max_motor_speed_rad_s)

    def _reject(self, step: NavigatorStep, reason: str) -> None:
        self.hold_reason = f"safety: {reason}"
        self._hold_motor()
        command = step.command
        self.record(
            "/actuator/command",
            {
                "t_s": step.t_s,
                "mode": step.mode,
                "center_m": None if command is None else command.center_m,
                "spin_axis": None if command is None else command.spin_axis,
                "motor_mode": None,
                "motor_target": None,
                "rejected": reason,
            },
            step.t_s,
        )

    async def _navigator_event(self, name: str) -> None:
        # "goal-reached:<visit>" names its visit, which has ended by now (no current visit).
        _, _, visit = name.partition(":")
        self.event("navigator", name, visit=int(visit) if visit.isdigit() else self.last_visit())
        self._save()
        if name == "withdrawal-complete":
            self.arm_goal = None
            self.mark_examination_running()

    def mark_examination_running(self) -> None:
        """Store that the examination goes on (a daemon that stops now resumes it); a
        database that refuses is logged, as a refused save is (:meth:`_save`)."""
        if self.storage is None or self.workflow.examination_id is None:
            return
        try:
            self.storage.mark_running(self.workflow.examination_id)
        except sqlite3.Error as error:
            log.error("storage: the examination was not marked running: %s", error)

    def last_visit(self) -> int | None:
        nav = self.workflow.navigator
        return None if nav is None else nav.current_visit

    async def _robot_step(self, t_s: float) -> None:
        arm = self.devices.arm
        if self.devices.sim is not None:
            # The simulated devices stamp their state with the clock's now, but their world
            # advances in 10 ms steps: bring it to now first, so the reported pose is the
            # pose at its time stamp (a real arm's state is).
            self.devices.sim.advance(self.clock.now())
        try:
            state = await arm.read_state()
        except DriverError as error:
            self.watch.arm_error = str(error)
            raise
        self.arm_state = state
        self.watch.arm_state_t_s = state.t_s
        self.watch.arm_protective_stop = state.protective_stop
        if arm.state is DeviceState.FAULT:
            self.watch.arm_error = arm.fault_reason or "arm in FAULT"
        if state.t_s - self._last_state_record["arm"] >= _RECORD_STATE_EVERY_S:
            self._last_state_record["arm"] = state.t_s
            self.record(
                "/arm/state",
                {
                    "t_s": state.t_s,
                    "tcp_position_base_m": state.tcp_position_base_m,
                    "tcp_rotation_base": state.tcp_rotation_base,
                    "protective_stop": state.protective_stop,
                    "robot_mode": state.robot_mode,
                    "safety_mode": state.safety_mode,
                },
                state.t_s,
            )
        self._add_reports(
            self.reporter.arm(state.t_s, state.tcp_position_base_m, state.tcp_rotation_base)
        )
        motor = self.motor_state
        goal = self.arm_goal
        halted = self.stopped or self.workflow.latch is not None
        if halted or goal is None or arm.state is not DeviceState.ENABLED:
            if motor is not None:
                pose = self.mapping.pose(
                    state.tcp_position_base_m, state.tcp_rotation_base, motor.angle_rad
                )
                self.shaper.reset(pose.center_m)
                self.axis_shaper.reset(pose.spin_axis)
            return
        # The speed and acceleration limits act on the magnet centre (what moves over the
        # patient), the turn rate on the shaft; the flange pose follows from both.
        dt = self.loops["robot"].period_s
        center = self.shaper.step(goal.center_m, dt)
        axis = self.axis_shaper.step(goal.spin_axis, dt)
        flange = self.mapping.arm_target(center, axis, state.tcp_rotation_base)
        # Every target was checked when it was commanded; the setpoints on the way are
        # checked again (the patient plane and the arm's envelope), as streamed: the reach
        # shell is not convex, and nothing reaches the arm that was not checked.
        reason = self.supervisor.check_target(flange.center_m, flange.position_base_m, None)
        if reason is not None:
            await self.safe_stop("fault", f"streamed setpoint refused: {reason}")
            return
        await arm.servo_l(flange.position_base_m, flange.rotation_base)

    async def _motor_step(self, t_s: float) -> None:
        rotator = self.devices.rotator
        try:
            state = await rotator.read_state()
        except DriverError as error:
            self.watch.motor_error = str(error)
            raise
        self.motor_state = state
        self._add_reports(self.reporter.motor(state.t_s, state.angle_rad))
        self.watch.motor_state_t_s = state.t_s
        self.watch.motor_errors = tuple(state.errors)
        if rotator.state is DeviceState.FAULT:
            self.watch.motor_error = rotator.fault_reason or "motor in FAULT"
        if state.t_s - self._last_state_record["motor"] >= _RECORD_STATE_EVERY_S:
            self._last_state_record["motor"] = state.t_s
            self.record(
                "/motor/state",
                {
                    "t_s": state.t_s,
                    "angle_rad": state.angle_rad,
                    "speed_rad_s": state.speed_rad_s,
                    "temperature_c": state.temperature_c,
                    "error_flags": state.error_flags,
                    "errors": list(state.errors),
                },
                state.t_s,
            )
        pending = self.motor_pending
        if pending is None or self.stopped or self.workflow.latch is not None:
            return
        self.motor_pending = None
        try:
            if pending.mode == "speed":
                await rotator.command_speed(pending.value)
            else:
                await rotator.command_position(pending.value, pending.max_speed_rad_s)
            self.motor_spin_rad_s = pending.value if pending.mode == "speed" else 0.0
        except DriverError as error:
            self.watch.motor_error = str(error)  # the supervisor's stop: the motor is lost
            raise
        except Exception as error:  # noqa: BLE001 - the magnet no longer follows the arm
            # Logged and retried by the loop, the arm went on along the Navigator's commands
            # while the motor stayed on its last one.
            await self.safe_stop(
                "fault", f"motor: a command failed: {type(error).__name__}: {error}"
            )

    async def _safety_step(self, t_s: float) -> None:
        now = self.clock.now()
        self.supervisor.note_tick(now)
        self.watch.control_consecutive_missed = self.loops["control"].stats.consecutive_missed
        if self.workflow.latch is not None:
            return
        if self.recorder is not None and self.recorder.failed is not None:
            # Nothing is being recorded: no motion without a record of it.
            await self.safe_stop(
                "fault",
                f"recording failed ({self.recorder.path.name}): {self.recorder.failed}",
            )
            return
        moving = self.workflow.moving
        if moving and self.watch.moving_since_t_s is None:
            self.watch.moving_since_t_s = now
        elif not moving:
            self.watch.moving_since_t_s = None
        # A registration moves the arm with the capsule away: watched as motion (the stall
        # limit), with nothing to localize.
        registering = self.workflow.busy == "register"
        verdict = self.supervisor.watch(now, self.watch, moving or registering, localized=moving)
        if verdict.level == "stop":
            await self.safe_stop("fault", verdict.reason)
            self.supervisor.note_own_work(self.clock.now())
        elif verdict.level == "hold":
            self.hold_reason = f"watchdog: {verdict.reason}"
        elif self.hold_reason is not None and self.hold_reason.startswith("watchdog"):
            self.hold_reason = None

    async def _telemetry_step(self, t_s: float) -> None:
        due = self.hub.due(self.real_clock.now())
        if not due:
            return
        message = Outgoing({"type": "telemetry", **self.telemetry()})
        for client in due:
            client.offer(message)

    # ------------------------------------------------------------------ safety actions
    async def safe_stop(self, kind: str, reason: str) -> None:
        """Stop the motor and the arm now, latch ``kind`` ("fault"/"estop") with ``reason``."""
        t0 = perf_seconds()
        self.halt_commands()
        # The same stop again (the page sends its STOP both ways, over the WebSocket and
        # over REST): carried out again, but announced once.
        latch = self.workflow.latch
        repeated = latch is not None and (latch.kind, latch.reason) == (kind, reason)
        self._latch(kind, reason)
        self.safe_stops_running += 1
        self._stops_done.clear()
        try:
            await self._carry_out_stop(kind, reason, t0, announce=not repeated)
        finally:
            self.safe_stops_running -= 1
            if not self.safe_stops_running:
                self._stops_done.set()
        self.safe_stops_completed += 1

    async def _carry_out_stop(
        self, kind: str, reason: str, t0: float, announce: bool = True
    ) -> None:
        """The safe stop after its latch: the devices' stops, the Navigator's pause, the
        event (unless the same latch was announced already), the snapshot and the recording
        flushed."""
        motor_t, arm_t = await self.stop_devices()
        self.stop_timings = {"motor_stop_s": motor_t - t0, "arm_stop_s": arm_t - t0}
        self.mapping.forget_turn()
        nav = self.workflow.navigator
        if nav is not None and nav.phase.value in ("insertion", "withdrawal") and not nav.paused:
            try:
                nav.post("pause", self.clock.now())
            except (WorkerError, ValueError) as error:
                log.warning("safe stop: the Navigator did not pause: %s", error)
        if announce:
            self.event(kind, reason, level=4)
        await self._save_async()
        self.frames_read_at_stop = self.frames_read
        if self.recorder is not None:
            # Everything up to the stop is on the disk before anyone looks.
            await asyncio.get_running_loop().run_in_executor(None, self.recorder.flush)

    def _worker_died(self, reason: str) -> None:
        """The compute worker crashed: no localization, no Navigator; safe stop."""
        self.tracker_ready = False
        self.estimate = None
        task = asyncio.get_running_loop().create_task(self.safe_stop("fault", reason))
        self._stop_tasks.add(task)
        task.add_done_callback(self._stop_tasks.discard)

    async def _restart_worker(self) -> None:
        """A new compute worker after a crash: the Tracker from the background, and the
        examination from its last snapshot (its path and goals, as after a daemon crash)."""
        await self.compute.close()
        self.compute = ComputeWorker(self.navigator_config, on_death=self._worker_died)
        await self.compute.start()
        if self._model is not None:
            self._build_tracker(self._model)
        wf = self.workflow
        snapshot = self._last_snapshot
        if wf.navigator is None:
            return
        wf.navigator = None
        if snapshot is not None and self.storage is not None and wf.examination_id is not None:
            snapshot = {**snapshot, "insertion": self.storage.insertion(wf.examination_id)}
            try:
                wf.navigator = RemoteNavigator.restore(
                    self.compute, snapshot, self._exam_direction, self.navigator_config
                )
            except ValueError as error:
                log.warning("examination cannot be resumed after the worker's crash: %s", error)
            else:
                self.note_new_results_list()
                wf._push_goals()
                self.event("resumed", f"the examination resumes {_resumed_from(wf)}")
                return
        if self.storage is not None and wf.examination_id is not None:
            self.storage.end_examination(wf.examination_id, "interrupted")
        wf.examination_id = None
        await self._close_recorder()  # no examination: no recording

    async def stop_devices(self) -> tuple[float, float]:
        """Stop the motor and the arm together, each tried even if the other fails; when
        each stop returned (perf seconds)."""
        motor_t, arm_t = await asyncio.gather(
            self._stop_device("rotator", self.devices.rotator.stop),
            self._stop_device("arm", self.devices.arm.stop),
        )
        return motor_t, arm_t

    async def _close_recorder(self) -> None:
        """Detach the recorder and finish its file (off the loop: it waits for the writer)."""
        recorder, self.recorder = self.recorder, None
        if recorder is not None:
            await asyncio.to_thread(recorder.close)

    async def _stop_device(self, name: str, stop: Any) -> float:
        try:
            await stop()
        except DriverError as error:
            log.warning("%s stop failed: %s", name, error)
        return perf_seconds()

    def _latch(self, kind: str, reason: str) -> None:
        current = self.workflow.latch
        if current is not None and not (kind == "estop" and current.kind == "fault"):
            return
        self.workflow.latch = Latch(kind, reason, self.clock.now())

    async def acknowledge(self) -> None:
        """Clear a latch once every device is healthy again (re-enabling them), with a new
        compute worker if the last one died."""
        if self.safe_stops_running:
            # The latch is set before the devices are told to stop; clearing it before they
            # have answered would let the station command an arm that is still stopping.
            try:
                await asyncio.wait_for(self._stops_done.wait(), _ACK_WAITS_FOR_STOP_S)
            except TimeoutError:
                raise IllegalActionError(
                    "cannot acknowledge: the safe stop is still in progress"
                ) from None
        if self._localize_task is not None and self._localize_task.done():
            self._start_localization()  # it ended with the fault being acknowledged
        if not self.compute.alive:
            try:
                await self._restart_worker()
            except (WorkerError, OSError, TimeoutError) as error:
                raise IllegalActionError(f"cannot acknowledge: compute worker: {error}") from error
        problems = []
        for name, device in self._device_items():
            try:
                if device.state is DeviceState.DISCONNECTED:
                    await device.connect()
                if device.state is not DeviceState.ENABLED:
                    await device.disable()
                    await device.enable()
            except DriverError as error:
                problems.append(f"{name}: {error}")
        if problems:
            raise IllegalActionError("cannot acknowledge: " + "; ".join(problems))
        self.watch = WatchInputs(
            last_frame_t_s=self.watch.last_frame_t_s,
            last_good_estimate_t_s=self.watch.last_good_estimate_t_s,
        )
        await self._read_devices_once()
        frame_age = self.clock.now() - (self.watch.last_frame_t_s or -math.inf)
        for name, device in self._device_items():
            if device.state is DeviceState.FAULT:
                problems.append(f"{name}: {device.fault_reason}")
        if self.watch.arm_error or self.watch.motor_error:
            problems.append(str(self.watch.arm_error or self.watch.motor_error))
        if self.arm_state is not None and self.arm_state.protective_stop:
            problems.append("the arm is still in protective stop")
        if self.motor_state is not None and self.motor_state.errors:
            problems.append(f"the motor reports {', '.join(self.motor_state.errors)}")
        if frame_age > self.config.safety.frame_age_s:
            problems.append(f"magnetometers: no frame for {frame_age:.2f} s")
        exam = self.workflow.examination_id
        if self.recorder is not None and self.recorder.failed is not None and exam is not None:
            try:
                self._open_recorder(exam)  # a new part; the failed one keeps what it wrote
            except OSError as error:
                problems.append(f"recording: {error}")
        if problems:
            raise IllegalActionError("cannot acknowledge: " + "; ".join(problems))
        self.supervisor.start_t_s = self.clock.now()
        self.watch.last_good_estimate_t_s = self.clock.now()
        self.workflow.latch = None
        self.hold_reason = None
        self.event("acknowledged", "fault cleared; the station holds until commanded")

    # ------------------------------------------------------------------ calibration
    async def calibrate(
        self,
        frames: int = BACKGROUND_FRAMES,
        actuator: str = "parked",
        live: bool | None = None,
    ) -> dict[str, Any]:
        """Capture the background and build the localizer.

        On the hardware (or with ``live``) the live frames are used, with the capsule away.
        The arm-held magnet cannot leave the array's neighbourhood: ``actuator="parked"``
        subtracts its modelled field at its reported pose per sensor instant, and refuses if
        that field exceeds :data:`MAX_PARKED_FIELD_T` (park the arm farther, or take the magnet
        off and say ``"removed"``). The simulated station's own capture (not ``live``) is the
        one with both magnets out of the world.

        Raises
        ------
        ValueError
            The magnet too near, or no actuator reports to subtract it with.
        """
        sim = self.devices.sim
        if live is None:
            live = sim is None
        known: FloatArray | None = None
        if not live:
            assert sim is not None
            sensors = sim.world.sensors
            n = sensors.n_sensors
            swept = [
                sensors.measure(0.0, np.zeros(n), None, None, None, None, None)
                for _ in range(frames)
            ]
        else:
            swept = await self.capture_frames(frames)
            if actuator == "parked":
                known = await self._parked_actuator_fields(swept)
        B = np.stack([f.B_T for f in swept])
        usable = np.stack([f.usable for f in swept])
        result = capture_background(B, usable, known_T=known)
        noise = result.residual_T if math.isfinite(result.residual_T) else self.noise_T
        self._use_background(result.background_T, noise)
        self.background = result
        if self.storage is not None:
            self.storage.save_calibration(
                "background",
                {
                    "background_T": result.background_T,
                    "noise_T": noise,
                    "figures": result.as_dict(),
                },
            )
        self.background_figures = result.as_dict()
        return {
            "healthy": int(result.healthy.sum()),
            "sensors": int(result.healthy.size),
            "noise_T": noise,
            "dead": np.flatnonzero(result.dead).tolist(),
            "actuator_field_T": 0.0 if known is None else _largest_field(known),
        }

    async def _parked_actuator_fields(self, frames: list[MagFrame]) -> FloatArray:
        """The parked magnet's modelled field at each sensor's sample instant, (F, S, 3), T."""
        positions = np.asarray(self.devices.magnetometers.sensor_positions_m, float)
        fields = []
        for frame in frames:
            if not await self._reports_through(float(frame.sample_t_s.max())):
                raise ValueError(
                    "calibrate: the arm's and the motor's reports do not reach the frames, so "
                    "the parked magnet's field cannot be subtracted"
                )
            centers, moments = self.reports.at(frame.sample_t_s)
            fields.append(dipole_field(positions - centers, moments))
        known = np.stack(fields)
        peak = _largest_field(known)
        if peak > MAX_PARKED_FIELD_T:
            raise ValueError(
                f"calibrate: the actuator's magnet is too near the array: its field reaches "
                f"{peak * 1e6:.0f} µT at the sensors (limit {MAX_PARKED_FIELD_T * 1e6:.0f} µT); "
                "park the arm farther away, or take the magnet off and calibrate with "
                'actuator "removed"'
            )
        return known

    async def capture_frames(self, count: int) -> list[MagFrame]:
        """The next ``count`` frames of the sensor loop (at most 10 s plus their own time)."""
        if self._capture is not None:
            raise RuntimeError("a frame capture is already running")
        loop = asyncio.get_running_loop()
        future: asyncio.Future[list[MagFrame]] = loop.create_future()
        self._capture = ([], future, count)
        try:
            return await asyncio.wait_for(future, timeout=10.0 + count / 100.0)
        finally:
            self._capture = None

    @property
    def model(self) -> ArrayModel | None:
        """The array model in force (None before a background is known)."""
        return self._model

    # ------------------------------------------------------------------ registration
    def start_registration(
        self, frames_per_pose: int, heights_m: tuple[float, ...]
    ) -> dict[str, Any]:
        """Plan the registration's poses and start it in the background (module
        :mod:`server.daemon.registration`); the workflow is busy until it ends.

        Raises
        ------
        ValueError
            If a pose is not allowed or too few are reachable (nothing has moved).
        """
        poses = plan(self, heights_m)
        try:
            return_pose(self)
        except RegistrationAbortedError as refused:
            raise ValueError(str(refused)) from None
        self.registration = RegistrationProgress(state="running", poses=len(poses))
        self.workflow.busy = "register"
        self.estimate = None
        if self.devices.sim is not None:
            # What the operator does on the real station (_register puts it back).
            self.devices.sim.world.capsule_removed = True
        run = Registration(self, poses, frames_per_pose, self.registration)
        self._registration_task = asyncio.get_running_loop().create_task(
            self._register(run), name="capnav-registration"
        )
        self._registration_task.add_done_callback(self._registration_ended)
        self.event(
            "registration",
            f"started: {len(poses)} poses, {frames_per_pose} frames each",
        )
        return {"poses": len(poses), "frames_per_pose": frames_per_pose}

    def actuator_pose_now(self) -> MagnetPose | None:
        """The actuator's dipole from the newest arm and motor states (None before both)."""
        if self.arm_state is None or self.motor_state is None:
            return None
        return self.mapping.pose(
            self.arm_state.tcp_position_base_m,
            self.arm_state.tcp_rotation_base,
            self.motor_state.angle_rad,
        )

    async def _register(self, run: Registration) -> None:
        progress = self.registration
        sim = self.devices.sim
        fault: str | None = None
        # The outcome is shown (progress.state) only once everything below is done, together
        # with the workflow freed: "applied" or "aborted" means the procedure has ended.
        state, message = "failed", "failed: ended unexpectedly"
        try:
            try:
                result = await run.run()
                progress.figures = result.as_dict()
                assert self._model is not None  # the fit needed it
                reason = rejection_reason(result, self._model, self.configured_geometry)
                if reason is not None:
                    state, message = "rejected", f"not applied: {reason}"
                else:
                    self.use_registration(result.registration, progress.figures, save=True)
                    state = "applied"
                    message = "applied: " + result.summary().splitlines()[0]
            except RegistrationAbortedError as why:
                state, message = "aborted", f"aborted: {why}"
            except asyncio.CancelledError:
                state, message = "aborted", "aborted: the daemon stopped"
                raise
            except RegistrationMotionError as error:
                state, message = "failed", f"failed: {error}"
                fault = f"registration: {error}"
            except Exception as error:  # the fit, or storing its result
                log.exception("registration failed")
                state, message = "failed", f"failed: {error}"
            finally:
                # What must hold whatever fails below: the capsule back in the simulated
                # world, no motion commanded.
                if sim is not None:
                    sim.world.capsule_removed = False
                self.halt_commands()
            if self.shutting_down:
                return
            if fault is not None:
                # A device that did not follow (an obstruction?): stopped, latched, said.
                await self.safe_stop("fault", fault)
            else:
                await self.stop_devices()
            if state != "applied":
                # The capsule is back, wherever it was put: a fresh track.
                self._rebuild_tracker()
            self.event("registration", message, level=2 if state == "applied" else 3)
        finally:
            # Only now may another action start (its motion must not meet this one's stop).
            progress.state, progress.message, progress.phase = state, message, ""
            self.workflow.busy = None

    def _registration_ended(self, task: asyncio.Task[None]) -> None:
        """A procedure that failed after its own handling (its stop, the fresh track, its
        event) would end unheard, as a task exception nobody retrieves: a fault, said."""
        error = None if task.cancelled() else task.exception()
        if error is None or self.shutting_down:
            return
        log.error("registration ended with an error", exc_info=error)
        reason = f"registration ended with an error: {type(error).__name__}: {error}"
        self._registration_stop = asyncio.get_running_loop().create_task(
            self.safe_stop("fault", reason), name="capnav-registration-stop"
        )

    def _rebuild_tracker(self) -> None:
        if self._model is None or not self.compute.alive:
            return
        try:
            self._build_tracker(self._model)
        except WorkerError as error:
            # The worker's death is a fault of its own (_worker_died).
            log.warning("no new tracker: %s", error)

    def use_registration(
        self,
        registration: ActuatorRegistration,
        figures: dict[str, Any] | None,
        save: bool,
    ) -> None:
        """Store a registration (``save``), then put it in force: the actuator mapping (both
        ways), the force limit (the larger of the configured and the measured |m|), and a new
        tracker, whose carried actuator prior belonged to the old geometry. The Navigator's
        force model takes the measured |m| from the next examination on (one already running
        keeps the |m| it started with: a registration runs only while none does)."""
        if save and self.storage is not None:
            self.storage.save_calibration(
                "registration",
                {
                    "station": self._identity,
                    "registration": registration.as_dict(),
                    "figures": figures,
                },
            )
        self.mapping.use(RegisteredKinematics(registration))
        self.navigator_config = dataclasses.replace(
            self.navigator_config, actuator_moment_Am2=registration.moment_Am2
        )
        moment = max(self.limits.actuator_moment_Am2, registration.moment_Am2)
        self.limits = dataclasses.replace(self.limits, actuator_moment_Am2=moment)
        self.supervisor.limits = self.limits
        self._rebuild_tracker()

    def _setup_identity(self) -> dict[str, Any]:
        """What a stored registration belongs to: the array's sensor layout and the geometry
        keys it started from, or the simulated world (its scenario's text, seed and capsule).
        A change to any of them is another set-up, to be registered anew; a base re-bolted or
        a magnet remounted without a config change cannot be seen here (deploy/daemon.md)."""
        if self.devices.sim is not None:
            sim = self.config.simulation
            text, _ = scenario_source(sim.scenario)
            return {
                "simulated": hashlib.sha256(text.encode("utf-8")).hexdigest(),
                "seed": sim.seed,
                "actuation": self.config.simulated_capsule,
            }
        g = self.config.geometry
        layout = np.round(np.asarray(self.devices.magnetometers.sensor_positions_m), 6)
        return {
            "sensor_layout": hashlib.sha256(layout.tobytes()).hexdigest(),
            "geometry": {
                "base_position_m": list(g.base_position_m),
                "base_yaw_deg": g.base_yaw_deg,
                "magnet_offset_m": g.magnet_offset_m,
                "actuator_moment_Am2": g.actuator_moment_Am2,
            },
        }

    def _restore_registration(self) -> None:
        assert self.storage is not None
        stored = self.storage.latest_calibration("registration")
        if stored is None:
            return
        if stored.get("station") != self._identity:
            self.event(
                "registration",
                "the stored registration is of another set-up ([geometry] keys or simulated "
                "world changed): not used; register the actuator again",
                level=3,
            )
            return
        registration = ActuatorRegistration.from_dict(stored["registration"])
        self.use_registration(registration, stored.get("figures"), save=False)
        self.registration = RegistrationProgress(
            state="applied", message="stored registration in force", figures=stored.get("figures")
        )

    def _use_background(self, background_T: FloatArray, noise_T: float) -> None:
        model = ArrayModel(
            sensor_positions_m=self.devices.magnetometers.sensor_positions_m,
            background_T=background_T,
            noise_T=noise_T,
            capsule_moment_Am2=self.capsule_moment_Am2,
        )
        self._model = model
        self._build_tracker(model)
        self.workflow.calibrated = True

    def _build_tracker(self, model: ArrayModel) -> None:
        """A new Tracker in the worker (frames in flight are answered first, the frames
        posted from now on go to the new one)."""
        self.compute.post_localize("tracker", model, self.start_direction)
        self.tracker_ready = True

    # ------------------------------------------------------------------ workflow glue
    def new_examination(self, start_direction: FloatArray) -> RemoteNavigator:
        assert self.storage is not None
        navigator = RemoteNavigator.new(self.compute, start_direction, self.navigator_config)
        self._exam_direction = np.asarray(start_direction, float)
        self._last_snapshot = None
        exam_id = self.storage.create_examination([float(x) for x in start_direction])
        self.workflow.navigator = navigator
        self.workflow.examination_id = exam_id
        self.results_stored_before = 0
        self.workflow.goal_entries = []
        self.workflow.visit_goal_ids = []
        try:
            self._open_recorder(exam_id)
        except (OSError, sqlite3.Error):
            # No examination without its recording: undone, and refused with the reason.
            self.storage.end_examination(exam_id, "interrupted")
            self.workflow.navigator = None
            self.workflow.examination_id = None
            raise
        if self.tracker_ready:
            self.compute.post_localize("hint", start_direction)
        return navigator

    def submit_jog(self, direction: str, speed_m_s: float, duration_s: float) -> bool:
        nav = self.workflow.navigator
        if nav is None:
            raise IllegalActionError("jog: no examination")
        cmd = JogCommand(
            direction,
            speed_m_s,
            min(duration_s, self.config.safety.jog_deadman_s),
            self.clock.now(),
        )
        return nav.submit_jog(cmd)

    async def end_examination(self) -> None:
        """Close the examination (its path, goals and results saved, its recording finished,
        marked "ended" so that no restart resumes it); the station is ready for the next."""
        wf = self.workflow
        exam = wf.examination_id
        self.halt_commands()
        self._save()
        if self.storage is not None and exam is not None:
            self.storage.end_examination(exam, "ended")
        await self._close_recorder()
        wf.navigator = None
        wf.examination_id = None
        wf.goal_entries = []
        wf.visit_goal_ids = []
        self.results_stored_before = 0
        self._last_snapshot = None
        self.last_step = None

    def note_new_results_list(self) -> None:
        """The Navigator's results list starts again (a new withdrawal, a restored Navigator):
        what the examination has stored so far stays, and the new list goes after it."""
        exam = self.workflow.examination_id
        if self.storage is not None and exam is not None:
            self.results_stored_before = self.storage.result_count(exam)

    def _save(self) -> None:
        """Persist the Navigator's snapshot, path, goals and results; a database that refuses
        (locked by another process, a full disk) is logged, and what it refused is in the
        recording and saved again by the next save."""
        try:
            self._save_now()
        except sqlite3.Error as error:
            log.error("storage: the examination was not saved: %s", error)

    async def _save_async(self) -> None:
        """:meth:`_save` with the snapshot awaited, briefly, instead of held for on the event
        loop: for a safe stop, whose cause may be a worker that no longer answers (a hung
        worker held the loop for the synchronous call's 5 s timeout), and for the periodic
        saves of an insertion."""
        nav = self.workflow.navigator
        if nav is None or self.workflow.examination_id is None or self.storage is None:
            return
        snapshot: dict[str, Any] | None = None
        insertion = None
        try:
            async with asyncio.timeout(_STOP_SNAPSHOT_S):
                snapshot = await nav.call_async("snapshot")
                if self._insertion_may_grow():
                    insertion = await nav.recorded_insertion_async()
        except TimeoutError:
            self.compute.abandon(
                f"navigator: no snapshot within {_STOP_SNAPSHOT_S:.0f} s of a save"
            )
        except WorkerError as error:
            log.warning("examination %s: no snapshot: %s", self.workflow.examination_id, error)
        try:
            self._save_now(snapshot, fetch=False, insertion=insertion)
        except sqlite3.Error as error:
            log.error("storage: the examination was not saved: %s", error)

    def _insertion_may_grow(self) -> bool:
        """Whether the recorded insertion may have samples not stored yet."""
        return self.workflow.phase_state in ("insertion", "path")

    def _save_now(
        self,
        snapshot: dict[str, Any] | None = None,
        fetch: bool = True,
        insertion: tuple[FloatArray, FloatArray, FloatArray] | None = None,
    ) -> None:
        nav = self.workflow.navigator
        exam = self.workflow.examination_id
        if nav is None or exam is None or self.storage is None:
            return
        if fetch:
            try:
                snapshot = nav.snapshot()
                if self._insertion_may_grow():
                    insertion = nav.recorded_insertion()
            except WorkerError as error:
                log.warning("examination %s: no snapshot: %s", exam, error)
        if insertion is not None:
            # Only the samples not stored yet are written (a 15-minute insertion is 9000).
            self.storage.append_insertion(exam, *insertion)
        if snapshot is not None:
            self._last_snapshot = snapshot
            self.storage.save_snapshot(exam, snapshot)
            self._saved_at = self.clock.now()
        if nav.path is not None:
            self.storage.save_path(exam, nav.path.to_dict(), nav.path.length_m)
        self.storage.save_goals(exam, self.workflow.goals_view())
        self.storage.save_results(exam, self.workflow.results_view(), self.results_stored_before)

    # ------------------------------------------------------------------ views
    def loop_stats(self) -> dict[str, dict[str, float | int]]:
        out = {name: periodic.stats.as_dict() for name, periodic in self.loops.items()}
        out["localization"] = self.localization_stats.as_dict()
        return out

    def devices_view(self) -> dict[str, dict[str, str]]:
        out = {}
        for name, device in self._device_items():
            out[name] = {"state": device.state.value, "detail": device.fault_reason or ""}
        return out

    def actuator_view(self) -> dict[str, Any] | None:
        pose = self.actuator_pose_now()
        if pose is None or self.motor_state is None:
            return None
        moment = pose.moment_Am2 / max(float(np.linalg.norm(pose.moment_Am2)), 1e-12)
        return {
            "position_m": _listed(pose.center_m),
            "spin_axis": _listed(pose.spin_axis),
            "moment_dir": _listed(moment),
            "motor_angle_rad": self.motor_state.angle_rad,
            "motor_speed_rad_s": self.motor_state.speed_rad_s,
        }

    def status(self) -> dict[str, Any]:
        wf = self.workflow
        nav = wf.navigator
        latch = wf.latch
        return {
            "state": wf.state,
            "phase": wf.phase_state,
            "paused": wf.paused,
            "actions": wf.actions(),
            "fault": None
            if latch is None
            else {"kind": latch.kind, "reason": latch.reason, "since_t_s": latch.since_t_s},
            "hold_reason": self.hold_reason,
            "t_s": self.clock.now(),
            "examination_id": wf.examination_id,
            "calibrated": wf.calibrated,
            "busy": wf.busy,
            "registration": self.registration.as_dict(figures=False),
            "actuation": self.navigator_config.strategy.kind.lower(),
            "method": None if nav is None or nav.method is None else nav.method.value,
            "visit": None if nav is None else nav.current_visit,
            "visit_method": None
            if nav is None or nav.visit_method is None
            else nav.visit_method.value,
            "visits": [] if nav is None else list(wf.visit_goal_ids or nav.visits),
            "mode": None if self.last_step is None else self.last_step.mode,
            "estimate": None if self.estimate is None else _estimate_dict(self.estimate),
            "actuator": self.actuator_view(),
            "devices": self.devices_view(),
            "loops": self.loop_stats(),
            "lease": self.lease.view(),
            "recording": None if self.recorder is None else self.recorder.path.name,
            "clock_pace": getattr(self.clock, "pace", None),
        }

    def telemetry(self) -> dict[str, Any]:
        step = self.last_step
        wf = self.workflow
        latch = wf.latch
        return {
            "t_s": self.clock.now(),
            "state": wf.state,
            "paused": wf.paused,
            "estimate": None if self.estimate is None else _estimate_dict(self.estimate),
            "actuator": self.actuator_view(),
            "force_N": None
            if step is None or step.desired_force_N is None
            else _listed(step.desired_force_N),
            "reference_point_m": None
            if step is None or step.reference_point_m is None
            else _listed(step.reference_point_m),
            "mode": None if step is None else step.mode,
            "loops": self.loop_stats(),
            "devices": self.devices_view(),
            "lease": self.lease.view(),
            "fault": None
            if latch is None
            else {"kind": latch.kind, "reason": latch.reason, "since_t_s": latch.since_t_s},
            "hold_reason": self.hold_reason,
            "visit": None if wf.navigator is None else wf.navigator.current_visit,
        }

    def recording_file(self, examination_id: int, part: int | None) -> Path | None:
        if self.storage is None:
            return None
        stored = self.storage.recording_path(examination_id)
        if not stored:
            return None
        parts = stored.split(",")
        index = len(parts) - 1 if part is None else part
        if not 0 <= index < len(parts):
            return None
        return Path(parts[index])


def _resumed_from(workflow: Workflow) -> str:
    if workflow.phase_state == "path":
        return "from its recorded insertion (generate the path)"
    return "from its path and goals"


def _listed(v: Any) -> list[float] | None:
    a = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(a)):
        return None
    return [float(x) for x in a]


def _largest_field(fields: FloatArray) -> float:
    """The largest |B| among (..., 3) fields, T."""
    return float(np.sqrt((fields * fields).sum(axis=-1)).max())


def _estimate_dict(est: Estimate) -> dict[str, Any]:
    return {
        "t_s": est.t_s,
        "position_m": _listed(est.position_m),
        "heading": None if est.heading is None else _listed(est.heading),
        "moment_dir": _listed(est.moment_dir),
        "velocity_m_s": _listed(est.velocity_m_s),
        "residual_T": float(est.residual_T) if math.isfinite(est.residual_T) else None,
        "quality": float(est.quality),
        "status": str(est.status),
        "sensors_used": est.sensors_used,
        "failure": est.failure,
    }


def _non_finite_part(command: ActuatorCommand) -> str | None:
    """The name of the first part of ``command`` that is not finite, or None."""
    parts = {
        "center_m": command.center_m,
        "spin_axis": command.spin_axis,
        "moment_center_dir": command.moment_center_dir,
        "motor_target": command.motor_target,
    }
    for name, value in parts.items():
        if not np.all(np.isfinite(np.asarray(value, dtype=float))):
            return name
    return None
