"""The UR arm through ur_rtde, every ur_rtde call in a supervised child process.

:class:`URArm` implements :class:`drivers.protocols.Arm`. It runs ``python -m
drivers.ur_worker HOST`` (:mod:`drivers.ur_worker`), talks line-delimited JSON with it, and
waits for each reply with ``asyncio.wait_for`` and a per-operation timeout. A timeout kills
the child (ur_rtde can hang holding the GIL, ``reference/stack.md`` §2b) and raises
:class:`DriverTimeoutError` naming the host and the operation; a child that dies makes the arm
FAULT with :class:`DriverConnectionError`. The event loop never blocks on ur_rtde.

Lifecycle
---------
``connect()`` is read-only: the child opens ``RTDEReceiveInterface`` (after a plain-socket
RTDE probe that reads the controller version with a timeout). ``enable()`` opens
``RTDEControlInterface`` (which uploads the control script) and arms the controller-side RTDE
watchdog (``setWatchdog(watchdog_hz)``: the controller stops the program when the PC falls
silent). ``servo_l()`` streams targets: each call writes one request and returns without
waiting for its reply (the replies are read by a task, an error faults the arm and is raised
by the next call); the child drops targets superseded by newer ones already waiting, calls
``servoL`` and ``kickWatchdog`` for each, and refuses while the robot is in a protective or
emergency stop, which servoL itself does not always report. ``read_state()`` turns a
protective stop, an emergency stop or another safety stop into FAULT with the reason, and a
lost or stale RTDE stream into FAULT with :class:`DriverConnectionError`. ``disable()`` stops
the motion and the control script; from FAULT it also re-opens the link when the child is
gone. ``reconnect()`` starts a fresh child. ``disconnect()`` never raises.

Poses are the robot's: the flange (TCP) in the base frame, ``getActualTCPPose`` as position
(3,) m and rotation (3, 3) (from the UR rotation vector).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import sys
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.clock import Clock, RealClock
from drivers.errors import (
    DeviceFaultError,
    DriverConnectionError,
    DriverError,
    DriverProtocolError,
    DriverStateError,
    DriverTimeoutError,
    DriverUnavailableError,
)
from drivers.poses import proper_rotation_floats
from drivers.protocols import ArmState, DeviceInfo, DeviceState
from drivers.ur_worker import SAFETY_MODES as _SAFETY_MODES

_log = logging.getLogger(__name__)

_ERRORS: dict[str, type[DriverError]] = {
    "connection": DriverConnectionError,
    "timeout": DriverTimeoutError,
    "protocol": DriverProtocolError,
    "fault": DeviceFaultError,
    "state": DriverStateError,
    "unavailable": DriverUnavailableError,
}
_STOPPING_SAFETY_MODES = frozenset({3, 5, 6, 7, 8, 9, 12, 13})
_ROBOT_MODES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
    8: "UPDATING_FIRMWARE",
}
_CB3_MAJOR = 3
"""|RᵀR − I| allowed in a servo target: far above float round-off of a composed rotation,
far below any orientation that matters to the magnet."""
_TREE_ROOT = str(Path(__file__).resolve().parent.parent)
"""The directory that holds the ``drivers`` package, put on the child's PYTHONPATH."""
_OVERDUE_YIELDS = 3
"""Event-loop turns given to the reply reader before an overdue servo reply counts: after a
stall of the caller's own loop the replies are waiting unread in the pipe."""


class URArm:
    """A Universal Robots arm (CB3 or e-Series) through ur_rtde in a child process.

    Parameters
    ----------
    host : str
        The controller's address. ur_rtde fixes the ports (RTDE 30004, script 30003,
        dashboard 29999), so there is no port option.
    frequency_hz : float, optional
        RTDE frequency; None lets ur_rtde choose (500 Hz e-Series, 125 Hz CB3).
    watchdog_hz : float
        Minimum command rate the controller-side watchdog demands once enabled; below it the
        controller stops the program. The default 10 Hz is ur_rtde's.
    lookahead_s, gain : float
        servoL look-ahead time (0.03–0.2 s) and gain (100–2000), ur_rtde's ranges. The
        defaults 0.1 s and 300 are ur_rtde's servo example's.
    stop_deceleration_m_s2 : float
        Deceleration of :meth:`stop` (servoStop, stopL). [A] 4 m/s² halts the 0.25 m/s tool
        speed cap within 8 mm and 63 ms.
    connect_timeout_s, enable_timeout_s, request_timeout_s, stop_timeout_s : float
        Longest wait for: the child and the read-only connection; the control interface
        (script upload, up to 5 s in ur_rtde); a state read or a kick; a stop.
    servo_timeout_s : float
        A servo reply older than this means the child is stuck: it is killed, the arm faults.
    stale_after_s : float
        RTDE data whose controller timestamp has not advanced for this long is a lost link.
    fake_control : bool
        Run the child with ``--fake-control`` (a recording stand-in for the control
        interface; tests).
    probe : bool
        Probe the RTDE handshake with a plain socket before ur_rtde's constructor (gives the
        controller version and a clean timeout). False only to test the supervision of a
        hanging constructor.
    clock : Clock, optional
        Stamps :class:`ArmState` (host time line). The supervision timeouts are real time.
    python : str
        The interpreter that runs the child (this one by default).
    """

    role = "arm"

    def __init__(
        self,
        host: str,
        *,
        frequency_hz: float | None = None,
        watchdog_hz: float = 10.0,
        lookahead_s: float = 0.1,
        gain: float = 300.0,
        stop_deceleration_m_s2: float = 4.0,
        connect_timeout_s: float = 5.0,
        enable_timeout_s: float = 10.0,
        request_timeout_s: float = 1.0,
        stop_timeout_s: float = 3.0,
        servo_timeout_s: float = 0.25,
        stale_after_s: float = 0.25,
        fake_control: bool = False,
        probe: bool = True,
        clock: Clock | None = None,
        python: str = sys.executable,
    ) -> None:
        if not isinstance(host, str) or not host.strip():
            raise ValueError(f"host: expected a host name or address, got {host!r}")
        if frequency_hz is not None and not (math.isfinite(frequency_hz) and frequency_hz > 0):
            raise ValueError(
                f"frequency_hz: expected a positive rate or None, got {frequency_hz!r}"
            )
        if not 0.03 <= lookahead_s <= 0.2:
            raise ValueError(f"lookahead_s: ur_rtde allows 0.03..0.2 s, got {lookahead_s!r}")
        if not 100.0 <= gain <= 2000.0:
            raise ValueError(f"gain: ur_rtde allows 100..2000, got {gain!r}")
        for name, value in (
            ("watchdog_hz", watchdog_hz),
            ("stop_deceleration_m_s2", stop_deceleration_m_s2),
            ("connect_timeout_s", connect_timeout_s),
            ("enable_timeout_s", enable_timeout_s),
            ("request_timeout_s", request_timeout_s),
            ("stop_timeout_s", stop_timeout_s),
            ("servo_timeout_s", servo_timeout_s),
            ("stale_after_s", stale_after_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        self.host = host
        self._frequency = frequency_hz
        self._watchdog_hz = watchdog_hz
        self._lookahead = lookahead_s
        self._gain = gain
        self._deceleration = stop_deceleration_m_s2
        self._connect_timeout = connect_timeout_s
        self._enable_timeout = enable_timeout_s
        self._request_timeout = request_timeout_s
        self._stop_timeout = stop_timeout_s
        self._servo_timeout = servo_timeout_s
        self._stale_after = stale_after_s
        self._fake_control = fake_control
        self._probe = probe
        self._clock: Clock = clock or RealClock()
        self._python = python

        self._state = DeviceState.DISCONNECTED
        self._fault_reason: str | None = None
        self._servo_rate = 125.0 if frequency_hz is None else float(frequency_hz)
        self._proc: asyncio.subprocess.Process | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._servo_sent: dict[int, float] = {}
        self._next_id = 1
        self._hello: asyncio.Future[dict[str, Any]] | None = None
        self._stderr_tail: deque[str] = deque(maxlen=20)
        self._closing = False
        self._worker_pid: int | None = None

    # --- Device ---------------------------------------------------------------------------------

    @property
    def state(self) -> DeviceState:
        return self._state

    @property
    def fault_reason(self) -> str | None:
        return self._fault_reason

    @property
    def servo_rate_hz(self) -> float:
        """The controller's servo rate: 500 Hz e-Series, 125 Hz CB3 (known after connect;
        before, or without the probe, the configured frequency or 125 Hz)."""
        return self._servo_rate

    @property
    def worker_pid(self) -> int | None:
        """The child's process id while it runs (for tests and logs)."""
        return self._worker_pid if self._proc is not None else None

    async def connect(self) -> DeviceInfo:
        if self._state is not DeviceState.DISCONNECTED:
            raise DriverStateError(
                f"connect needs DISCONNECTED, is {self._state.value.upper()}", device=self.role
            )
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self._connect_timeout
        try:
            hello = await self._spawn(deadline)
            remaining = max(deadline - loop.time(), 0.0)
            result = await self._request(
                "connect",
                remaining,
                frequency=-1.0 if self._frequency is None else self._frequency,
                probe_timeout=0.5 * remaining,
            )
        except DriverError:
            await self._teardown()
            self._state = DeviceState.DISCONNECTED
            raise
        version = result.get("controller_version")
        if version:
            self._servo_rate = 125.0 if int(version[0]) <= _CB3_MAJOR else 500.0
        self._state = DeviceState.CONNECTED
        self._fault_reason = None
        version_text = ".".join(str(v) for v in version) if version else "unknown"
        generation = "unknown"
        if version:
            generation = "CB3" if int(version[0]) <= _CB3_MAJOR else "e-Series"
        details = {
            "host": self.host,
            "controller_version": version_text,
            "generation": generation,
            "servo_rate_hz": f"{self._servo_rate:g}",
            "robot_mode": _ROBOT_MODES.get(result["robot_mode"], str(result["robot_mode"])),
            "safety_mode": _SAFETY_MODES.get(result["safety_mode"], str(result["safety_mode"])),
            "ur_rtde": str(hello.get("ur_rtde", "unknown")),
            "worker_pid": str(self._worker_pid),
            "control": "fake" if self._fake_control else "read-only until enabled",
        }
        return DeviceInfo(
            role=self.role,
            implementation="ur",
            description=(
                f"Universal Robots {generation} controller {version_text} at {self.host} "
                f"(RTDE through ur_rtde {details['ur_rtde']} in a child process)"
            ),
            details=details,
        )

    async def enable(self) -> None:
        if self._state is DeviceState.ENABLED:
            return
        self._require(DeviceState.CONNECTED)
        await self.read_state()  # a safety stop or a bad link faults here
        if self._state is DeviceState.FAULT:
            raise DeviceFaultError(f"cannot enable: {self._fault_reason}", device=self.role)
        await self._request(
            "enable",
            self._enable_timeout,
            watchdog_hz=self._watchdog_hz,
            stale_after=self._stale_after,
            frequency=-1.0 if self._frequency is None else self._frequency,
        )
        self._servo_sent.clear()
        self._state = DeviceState.ENABLED

    async def disable(self) -> None:
        """Stop the motion and the control script, and return to CONNECTED. From FAULT this
        acknowledges the fault; when the link itself failed (a dead, killed or disconnected
        child, stale data) it re-opens it with a new child."""
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        if self._alive():
            try:
                await self._request(
                    "disable",
                    self._stop_timeout + self._request_timeout,
                    deceleration=self._deceleration,
                )
                s = await self._request("state", self._request_timeout)
                healthy = bool(s["connected"]) and s["data_age_s"] <= self._stale_after
            except DriverError as error:
                _log.warning("%s: disable: %s; re-opening the link", self.host, error)
                healthy = False
            if healthy:
                self._servo_sent.clear()
                self._state = DeviceState.CONNECTED
                self._fault_reason = None
                return
        await self._teardown()
        self._state = DeviceState.DISCONNECTED
        try:
            await self.connect()
        except DriverError as error:
            self._state = DeviceState.FAULT
            self._fault_reason = f"disable could not re-open the link: {error}"
            raise

    async def disconnect(self) -> None:
        """Stop the script and the child, whatever happens; never raises."""
        try:
            if self._alive():
                with contextlib.suppress(DriverError):
                    await self._request(
                        "disconnect",
                        self._stop_timeout + self._request_timeout,
                        deceleration=self._deceleration,
                    )
        except Exception:  # noqa: BLE001 - a disconnect must not fail; the child is killed below
            _log.exception("%s: error while disconnecting", self.host)
        finally:
            try:
                await self._teardown()
            except Exception:  # noqa: BLE001 - never raises, by contract
                _log.exception("%s: error while stopping the ur_rtde worker", self.host)
            self._state = DeviceState.DISCONNECTED
            self._fault_reason = None

    async def reconnect(self) -> DeviceInfo:
        """Drop the child and the link, and connect again (read-only, like :meth:`connect`)."""
        await self.disconnect()
        return await self.connect()

    # --- Arm ------------------------------------------------------------------------------------

    async def read_state(self) -> ArmState:
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        self._require_link()
        s = await self._request("state", self._request_timeout)
        if not s["connected"]:
            self._fault(f"RTDE connection to {self.host} lost")
            raise DriverConnectionError(self._fault_reason or "", device=self.role)
        if s["data_age_s"] > self._stale_after:
            self._fault(
                f"no fresh RTDE data from {self.host} for {s['data_age_s']:.2f} s "
                f"(controller timestamp stuck at {s['timestamp']:.3f} s)"
            )
            raise DriverConnectionError(self._fault_reason or "", device=self.role)
        pose = s["pose"]
        mode = int(s["safety_mode"])
        safety = _SAFETY_MODES.get(mode, str(mode))
        if s["protective_stop"] or s["emergency_stop"] or mode in _STOPPING_SAFETY_MODES:
            kind = "emergency stop" if s["emergency_stop"] else "protective stop"
            if not (s["protective_stop"] or s["emergency_stop"]):
                kind = "safety stop"
            self._fault(
                f"{kind} reported by the controller at {self.host} (safety mode {safety}, "
                f"status bits {int(s['safety_status_bits']):#x})"
            )
        return ArmState(
            t_s=self._clock.now(),
            tcp_position_base_m=np.array(pose[:3], dtype=float),
            tcp_rotation_base=rotvec_to_matrix(pose[3:]),
            protective_stop=bool(s["protective_stop"]),
            emergency_stop=bool(s["emergency_stop"]),
            robot_mode=_ROBOT_MODES.get(int(s["robot_mode"]), str(s["robot_mode"])),
            safety_mode=safety,
        )

    async def servo_l(
        self, position_base_m: NDArray[np.float64], rotation_base: NDArray[np.float64]
    ) -> None:
        """Send one servo target without waiting for the controller; see the module notes."""
        self._require(DeviceState.ENABLED)
        pose = _as_pose(position_base_m, rotation_base)
        if self._servo_sent:
            loop = asyncio.get_running_loop()
            oldest = next(iter(self._servo_sent.values()))
            for _ in range(_OVERDUE_YIELDS):
                if loop.time() - oldest <= self._servo_timeout:
                    break
                await asyncio.sleep(0)
                if not self._servo_sent:
                    break
                oldest = next(iter(self._servo_sent.values()))
            else:
                age = loop.time() - oldest
                await self._kill(f"servo_l unanswered for {age:.3f} s")
                raise DriverTimeoutError(
                    f"{self.host}: servo_l unanswered for {age:.3f} s (limit "
                    f"{self._servo_timeout:g} s); the ur_rtde worker was killed",
                    device=self.role,
                )
            self._require(DeviceState.ENABLED)  # a reply read meanwhile may have faulted us
        rid = self._next_id
        self._next_id += 1
        self._servo_sent[rid] = asyncio.get_running_loop().time()
        self._write(
            {
                "id": rid,
                "op": "servo_l",
                "pose": pose,
                "time": 1.0 / self._servo_rate,
                "lookahead": self._lookahead,
                "gain": self._gain,
            }
        )

    async def stop(self) -> None:
        """servoStop and stopL at ``stop_deceleration_m_s2``; without an enabled control
        interface nothing of ours moves, and nothing is sent."""
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        if not self._alive():
            raise DriverConnectionError(
                f"cannot send stop to {self.host}: the link is down (the controller's "
                f"{self._watchdog_hz:g} Hz watchdog stops a program left without commands)",
                device=self.role,
            )
        await self._request("stop", self._stop_timeout, deceleration=self._deceleration)

    async def kick_watchdog(self) -> None:
        """Feed the controller watchdog without moving (servo_l already does, each call)."""
        self._require(DeviceState.ENABLED)
        await self._request("kick", self._request_timeout)

    async def fake_control_log(self) -> list[tuple[float, str, list[Any]]]:
        """The calls the ``--fake-control`` stand-in received (empty without it)."""
        self._require_link()
        calls = (await self._request("fake_log", self._request_timeout))["calls"]
        return [(float(t), str(name), list(args)) for t, name, args in calls or []]

    # --- the child ------------------------------------------------------------------------------

    def _require(self, *states: DeviceState) -> None:
        if self._state in states:
            return
        if self._state is DeviceState.FAULT:
            raise DeviceFaultError(f"in FAULT: {self._fault_reason}", device=self.role)
        wanted = " or ".join(s.value.upper() for s in states)
        raise DriverStateError(f"needs {wanted}, is {self._state.value.upper()}", device=self.role)

    def _require_link(self) -> None:
        if not self._alive():
            raise DriverConnectionError(
                f"no link to {self.host}: {self._fault_reason or 'the ur_rtde worker is gone'}",
                device=self.role,
            )

    def _fault(self, reason: str) -> None:
        if self._state is DeviceState.DISCONNECTED:
            return
        if self._state is not DeviceState.FAULT or self._fault_reason is None:
            _log.warning("%s: FAULT: %s", self.host, reason)
            self._fault_reason = reason
        self._state = DeviceState.FAULT

    def _alive(self) -> bool:
        return self._proc is not None and self._proc.returncode is None and not self._closing

    async def _spawn(self, deadline: float) -> dict[str, Any]:
        args = [self._python, "-m", "drivers.ur_worker", self.host]
        if self._fake_control:
            args.append("--fake-control")
        if not self._probe:
            args.append("--no-probe")
        loop = asyncio.get_running_loop()
        # The child imports drivers.ur_worker from this very tree, wherever it is started.
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_TREE_ROOT, env.get("PYTHONPATH")) if p)
        try:
            self._proc = await asyncio.create_subprocess_exec(
                *args,
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                env=env,
            )
        except OSError as error:
            raise DriverUnavailableError(
                f"cannot start the ur_rtde worker ({args[0]}): {error}", device=self.role
            ) from error
        self._closing = False
        self._worker_pid = self._proc.pid
        self._stderr_tail.clear()
        self._hello = loop.create_future()
        self._tasks = [
            loop.create_task(self._read_replies(self._proc)),
            loop.create_task(self._read_stderr(self._proc)),
        ]
        try:
            hello = await asyncio.wait_for(
                asyncio.shield(self._hello), max(deadline - loop.time(), 0.0)
            )
        except TimeoutError:
            await self._kill("no hello")
            raise DriverTimeoutError(
                f"{self.host}: the ur_rtde worker did not start within "
                f"{self._connect_timeout:g} s; killed",
                device=self.role,
            ) from None
        return hello

    async def _request(self, op: str, wait_s: float, **fields: Any) -> dict[str, Any]:
        """Send one request and wait for its reply; kill the child when the wait times out."""
        self._require_link()
        loop = asyncio.get_running_loop()
        rid = self._next_id
        self._next_id += 1
        future: asyncio.Future[dict[str, Any]] = loop.create_future()
        self._pending[rid] = future
        try:
            self._write({"id": rid, "op": op, **fields})
            reply = await asyncio.wait_for(asyncio.shield(future), wait_s)
        except TimeoutError:
            pid = self._worker_pid
            await self._kill(f"no answer to {op} within {wait_s:g} s")
            raise DriverTimeoutError(
                f"{self.host}: no answer to {op!r} within {wait_s:g} s; the ur_rtde worker "
                f"(pid {pid}) was killed",
                device=self.role,
            ) from None
        finally:
            self._pending.pop(rid, None)
        if reply.get("ok"):
            return dict(reply.get("result") or {})
        raise self._error(op, reply)

    def _message(self, op: str, reply: dict[str, Any]) -> str:
        text = str(reply.get("error", "failed"))
        return f"{op}: {text}" if self.host in text else f"{op} ({self.host}): {text}"

    def _error(self, op: str, reply: dict[str, Any]) -> DriverError:
        error_class = _ERRORS.get(str(reply.get("kind", "protocol")), DriverProtocolError)
        return error_class(self._message(op, reply), device=self.role)

    def _write(self, message: dict[str, Any]) -> None:
        proc = self._proc
        if proc is None or proc.stdin is None or proc.returncode is not None:
            raise DriverConnectionError(f"no link to {self.host}", device=self.role)
        try:
            proc.stdin.write(json.dumps(message, separators=(",", ":")).encode() + b"\n")
        except (BrokenPipeError, ConnectionResetError, RuntimeError) as error:
            self._fault(f"ur_rtde worker for {self.host} is gone: {error}")
            raise DriverConnectionError(self._fault_reason or "", device=self.role) from error

    async def _read_replies(self, proc: asyncio.subprocess.Process) -> None:
        assert proc.stdout is not None
        try:
            while True:
                line = await proc.stdout.readline()
                if not line:
                    break
                try:
                    reply = json.loads(line)
                    rid = int(reply["id"])
                except (ValueError, KeyError, TypeError):
                    _log.warning("%s: bad line from the ur_rtde worker: %r", self.host, line[:200])
                    continue
                self._dispatch(rid, reply)
        finally:
            await self._on_exit(proc)

    def _dispatch(self, rid: int, reply: dict[str, Any]) -> None:
        if rid == 0:
            if self._hello is not None and not self._hello.done():
                if reply.get("ok"):
                    self._hello.set_result(dict(reply.get("result") or {}))
                else:
                    self._hello.set_exception(self._error("start", reply))
            return
        if self._servo_sent.pop(rid, None) is not None:
            if not reply.get("ok"):
                self._fault(self._message("servo_l", reply))
            return
        future = self._pending.get(rid)
        if future is not None and not future.done():
            future.set_result(reply)

    async def _read_stderr(self, proc: asyncio.subprocess.Process) -> None:
        assert proc.stderr is not None
        while True:
            line = await proc.stderr.readline()
            if not line:
                return
            text = line.decode(errors="replace").rstrip()
            self._stderr_tail.append(text)
            _log.debug("%s worker: %s", self.host, text)

    async def _on_exit(self, proc: asyncio.subprocess.Process) -> None:
        """The child's stdout closed: it exited or was killed."""
        status = await proc.wait()
        if proc is not self._proc:
            return
        tail = " | ".join(list(self._stderr_tail)[-3:])
        reason = f"ur_rtde worker for {self.host} exited (status {status})"
        if tail:
            reason += f"; its last words: {tail}"
        error = DriverConnectionError(reason, device=self.role)
        if self._hello is not None and not self._hello.done():
            self._hello.set_exception(error)
        for future in self._pending.values():
            if not future.done():
                future.set_exception(error)
        self._servo_sent.clear()
        if not self._closing:
            self._fault(reason)

    async def _kill(self, why: str) -> None:
        """Kill the child now (it may be hung inside ur_rtde); the arm faults."""
        proc = self._proc
        if proc is None:
            return
        if not self._closing:
            self._fault(f"ur_rtde worker for {self.host} killed: {why}")
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
        await proc.wait()

    async def _teardown(self) -> None:
        """End the child (gracefully if it already is leaving, else killed) and its tasks."""
        proc, tasks = self._proc, self._tasks
        self._closing = True
        if proc is not None:
            if proc.stdin is not None:
                with contextlib.suppress(Exception):
                    proc.stdin.close()
            try:
                await asyncio.wait_for(proc.wait(), 1.0)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                await proc.wait()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(task, 1.0)
        for task in tasks:
            task.cancel()
        self._proc = None
        self._tasks = []
        self._pending.clear()
        self._servo_sent.clear()
        self._hello = None
        self._closing = False


# --- poses ----------------------------------------------------------------------------------


def rotvec_to_matrix(rotvec: Any) -> NDArray[np.float64]:
    """Rodrigues: the rotation matrix (3, 3) of a UR rotation vector [rx, ry, rz] (rad)."""
    wx, wy, wz = (float(v) for v in rotvec)
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-12:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    return np.array(
        [
            [1.0 - b * (wy * wy + wz * wz), b * wx * wy - a * wz, b * wx * wz + a * wy],
            [b * wx * wy + a * wz, 1.0 - b * (wx * wx + wz * wz), b * wy * wz - a * wx],
            [b * wx * wz - a * wy, b * wy * wz + a * wx, 1.0 - b * (wx * wx + wy * wy)],
        ]
    )


def matrix_to_rotvec(rotation: Any) -> list[float]:
    """The UR rotation vector [rx, ry, rz] (angle in [0, π]) of a proper rotation matrix.

    Raises ValueError for anything that is not a finite proper rotation (3, 3).
    """
    a, b, c, d, e, f, g, h, i = proper_rotation_floats(rotation, "rotation_base")
    r = np.array(((a, b, c), (d, e, f), (g, h, i)))
    vx, vy, vz = 0.5 * (h - f), 0.5 * (c - g), 0.5 * (d - b)
    cos_t = max(-1.0, min(1.0, 0.5 * (a + e + i - 1.0)))
    sin_t = math.sqrt(vx * vx + vy * vy + vz * vz)
    theta = math.atan2(sin_t, cos_t)
    if cos_t > -0.9:
        k = 1.0 + theta * theta / 6.0 if sin_t < 1e-8 else theta / sin_t
        return [vx * k, vy * k, vz * k]
    # Near π the skew part loses the axis: take it from the symmetric part
    # S = cos θ I + (1 − cos θ) n nᵀ, the sign from the skew part (sin θ · n).
    one_c = 1.0 - cos_t
    diag = (a - cos_t, e - cos_t, i - cos_t)
    j = max(range(3), key=lambda k: diag[k])
    sym = 0.5 * (r + r.T) - cos_t * np.eye(3)
    n = sym[j] / math.sqrt(max(diag[j], 0.0) * one_c)
    if n[0] * vx + n[1] * vy + n[2] * vz < 0.0:
        n = -n
    n = n / float(np.linalg.norm(n))
    return [float(n[0]) * theta, float(n[1]) * theta, float(n[2]) * theta]


def _as_pose(position: Any, rotation: Any) -> list[float]:
    p = np.asarray(position, dtype=float)
    if p.shape != (3,):
        raise ValueError(f"position_base_m: expected 3 coordinates in m, got shape {p.shape}")
    x, y, z = p.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"position_base_m: expected finite coordinates, got {position!r}")
    return [x, y, z, *matrix_to_rotvec(rotation)]
