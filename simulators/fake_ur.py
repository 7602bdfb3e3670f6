"""A fake UR controller on loopback, for driving ur_rtde's real clients without a robot.

What it serves
--------------
- **RTDE** (port 30004), the wire format of ``reference/peers_protocols.md`` §2b: header
  ``>HB`` (size including the header, type); ``V`` protocol version (2 accepted), ``v``
  controller version (4 × uint32), ``O`` output setup (double frequency + comma-separated
  names → recipe id + comma-separated types), ``I`` input setup (names → recipe id + types),
  ``S`` start, ``P`` pause, and ``U`` data packages both ways: streamed to the client at the
  recipe frequency, decoded from the client into the controller's input registers.
  ur_rtde decodes each field by the *type string of the ``O`` reply* (a wrong type shifts
  every later field), and its constructor raises ``RuntimeError("The following variables was
  not found by the controller: [...]")`` for a ``NOT_FOUND``; unknown names get NOT_FOUND here.
- **Dashboard** (29999), the few text commands ``RTDEControlInterface`` sends
  (``PolyscopeVersion``, ``get serial number``, ``is in remote control``, ``stop``...).
- **Script port** (30003): it accepts the uploaded ``rtde_control.script`` text and records it.
  The script itself cannot run here. Instead a small emulation of its *register handshake*
  stands in (``output_int_register_0`` = 1 ready / 2 done; the command in
  ``input_int_register_0``; real-time commands such as servoL answered "ready" at once), which
  is enough for the real ``RTDEControlInterface`` to connect and to send servoL, servoStop,
  stopL, setWatchdog, kickWatchdog and stopScript. It is our reading of the script's protocol,
  not the script: what the controller does with the commands is modelled by
  :class:`simulators.arm.SimArm` (servoL → its target; the stops → its stop).

Switches for tests: :meth:`FakeURController.set_mode` (``"normal"``, ``"hang"``: accept TCP
and never answer, ``"refuse"``: not listening), :meth:`trigger_protective_stop`,
:meth:`set_emergency_stop`, :meth:`set_streaming` (stale data), :meth:`drop_connections`
(link loss). The server runs its own asyncio loop in a background thread, so it keeps serving
whatever the test's event loop (or a hung client) does, and it can outlive one test's loop.

Safety values on the wire (UR RTDE guide): ``safety_mode`` 1 NORMAL, 3 PROTECTIVE_STOP,
6 SYSTEM_EMERGENCY_STOP, 7 ROBOT_EMERGENCY_STOP; ``safety_status_bits`` bit 0 normal, 2
protective stop, 6 robot e-stop, 7 e-stop, 10 stopped due to safety; ``robot_status_bits``
bit 0 power on, bit 1 program running; ``runtime_state`` 1 STOPPED, 2 PLAYING, 4 PAUSED;
``robot_mode`` 7 RUNNING.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from drivers.clock import Clock, RealClock
from simulators.arm import SimArm, rotation_to_rotvec, rotvec_to_rotation
from simulators.parameters import ArmParams

Mode = Literal["normal", "hang", "refuse"]
_log = logging.getLogger(__name__)

# RTDE package types.
_V, _v, _M, _O, _I, _S, _P, _U = (ord(c) for c in "VvMOISPU")
_HEADER = struct.Struct(">HB")
_PROTOCOL_VERSION = 2

# struct codes and value counts of the RTDE types.
_TYPE_CODES: dict[str, tuple[str, int]] = {
    "BOOL": ("?", 1),
    "UINT8": ("B", 1),
    "UINT32": ("I", 1),
    "UINT64": ("Q", 1),
    "INT32": ("i", 1),
    "DOUBLE": ("d", 1),
    "VECTOR3D": ("3d", 3),
    "VECTOR6D": ("6d", 6),
    "VECTOR6INT32": ("6i", 6),
    "VECTOR6UINT32": ("6I", 6),
}

# Output variables of the UR RTDE guide that ur_rtde 1.6.5 asks for (and a few more).
_OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D",
    "target_qd": "VECTOR6D",
    "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D",
    "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D",
    "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "ft_raw_wrench": "VECTOR6D",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": "VECTOR6D",
    "tcp_offset": "VECTOR6D",
    "speed_scaling_combined": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
}
_INPUT_TYPES: dict[str, str] = {
    "external_force_torque": "VECTOR6D",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
}
_REGISTER_PREFIXES = (
    ("output_int_register_", "INT32"),
    ("output_double_register_", "DOUBLE"),
    ("input_int_register_", "INT32"),
    ("input_double_register_", "DOUBLE"),
    ("input_bit_register_", "BOOL"),
)

# ur_rtde's command numbers (RTDE::RobotCommand::Type) that the emulation understands.
NO_CMD, SPEEDJ, SPEEDL, SERVOJ, SPEED_STOP, SERVO_STOP = 0, 9, 10, 11, 15, 16
SERVOL, PROTECTIVE_STOP, STOPL, STOPJ, SET_WATCHDOG, WATCHDOG, STOP_SCRIPT = (
    24,
    31,
    33,
    34,
    35,
    99,
    255,
)
COMMAND_NAMES: dict[int, str] = {
    SPEEDJ: "speedJ",
    SPEEDL: "speedL",
    SERVOJ: "servoJ",
    SPEED_STOP: "speedStop",
    SERVO_STOP: "servoStop",
    SERVOL: "servoL",
    PROTECTIVE_STOP: "triggerProtectiveStop",
    STOPL: "stopL",
    STOPJ: "stopJ",
    SET_WATCHDOG: "setWatchdog",
    WATCHDOG: "kickWatchdog",
    STOP_SCRIPT: "stopScript",
}
# Commands the control script answers "ready" without a done handshake (its real-time set).
_REALTIME = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
_READY, _DONE = 1, 2
_KICK_RECIPE = 11

# Values on the wire.
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 7
ROBOT_MODE_RUNNING = 7
RUNTIME_STOPPED, RUNTIME_PLAYING, RUNTIME_PAUSED = 1, 2, 4
_JOINT_MODE_RUNNING = 253

_DEFAULT_POSITION_BASE_M = (0.10, -0.45, 0.30)
_DEFAULT_ROTVEC = (0.0, math.pi, 0.0)  # tool z pointing down
_MAX_CLIENT_BACKLOG_BYTES = 1 << 20  # a client that stops reading is dropped, as UR does
_OWN_STALL_S = 0.02
"""A gap this long between two of the fake's own updates (it updates at every streamed
package, 2–8 ms) means the fake itself was not scheduled; the watchdog does not count it."""


def rtde_type(name: str, *, inputs: bool = False) -> str:
    """The RTDE type of a variable name, or ``"NOT_FOUND"``.

    Outputs may be any output variable or register, and the input registers too (a client may
    read them back); inputs only the input variables and registers.
    """
    if name in _INPUT_TYPES:
        return _INPUT_TYPES[name]
    if not inputs and name in _OUTPUT_TYPES:
        return _OUTPUT_TYPES[name]
    for prefix, kind in _REGISTER_PREFIXES:
        usable = not inputs or prefix.startswith("input")
        if usable and name.startswith(prefix) and name[len(prefix) :].isdigit():
            return kind
    return "NOT_FOUND"


@dataclass
class _Recipe:
    names: list[str]
    types: list[str]
    packer: struct.Struct = field(init=False)

    def __post_init__(self) -> None:
        self.packer = struct.Struct(">B" + "".join(_TYPE_CODES[t][0] for t in self.types))


@dataclass(frozen=True)
class ReceivedCommand:
    """A command the control-script emulation took from the input registers."""

    t_s: float
    code: int
    name: str
    values: tuple[float, ...]
    """The input double registers the command uses (servoL: pose (6), speed, acceleration,
    time, lookahead, gain)."""


class FakeURController:
    """A fake UR controller serving RTDE, the dashboard and the script port on loopback.

    Parameters
    ----------
    host : str
        Address to listen on (loopback).
    rtde_port, dashboard_port, script_port : int
        ur_rtde hard-codes 30004, 29999 and 30003; only a test with its own client could
        change them. ``dashboard_port``/``script_port`` None: not served.
    controller_version : tuple of 4 ints
        Reported by ``v`` and the dashboard; major > 3 (e-Series) makes ur_rtde use 500 Hz,
        major 3 (CB3) 125 Hz.
    arm : SimArm, optional
        The arm whose pose is streamed and which servoL moves; by default a UR5 at rest at
        (0.10, −0.45, 0.30) m with the tool pointing down.
    clock : Clock, optional
        Time line of the stream and the watchdog; real time by default (ur_rtde runs in real
        time, so a virtual clock makes sense only for a client of our own).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        rtde_port: int = 30004,
        dashboard_port: int | None = 29999,
        script_port: int | None = 30003,
        controller_version: tuple[int, int, int, int] = (5, 11, 1, 108318),
        arm: SimArm | None = None,
        clock: Clock | None = None,
    ) -> None:
        if len(controller_version) != 4 or not all(
            isinstance(v, int) and v >= 0 for v in controller_version
        ):
            raise ValueError(
                f"controller_version: expected 4 non-negative ints, got {controller_version!r}"
            )
        self.host = host
        self.ports: dict[str, int] = {"rtde": rtde_port}
        if dashboard_port is not None:
            self.ports["dashboard"] = dashboard_port
        if script_port is not None:
            self.ports["script"] = script_port
        self.controller_version: tuple[int, ...] = tuple(controller_version)
        self.clock: Clock = clock or RealClock()
        self._arm = arm or SimArm(
            ArmParams(servo_rate_hz=125.0 if controller_version[0] <= 3 else 500.0),
            _DEFAULT_POSITION_BASE_M,
            rotvec_to_rotation(_DEFAULT_ROTVEC),
        )
        self._lock = threading.RLock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._servers: dict[str, asyncio.Server] = {}
        self._writers: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._mode: Mode = "normal"
        self.reset()

    # --- lifecycle ------------------------------------------------------------------------------

    def start(self) -> FakeURController:
        """Open the ports (raises OSError naming the port if one is taken) and serve."""
        if self._thread is not None:
            return self
        loop = asyncio.new_event_loop()
        self._loop = loop
        self._thread = threading.Thread(target=loop.run_forever, name="fake-ur", daemon=True)
        self._thread.start()
        try:
            self._call(self._listen())
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Close every port and connection and end the server thread. Idempotent."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        with contextlib.suppress(Exception):
            self._call(self._shutdown())
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5.0)
        loop.close()
        self._loop = self._thread = None

    def __enter__(self) -> FakeURController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def reset(self) -> None:
        """Back to a healthy, idle controller: normal mode, no stops, no program, streaming,
        no connections; the arm keeps its pose (and ``controller_version`` its value). Drops
        the recorded traffic."""
        with self._lock:
            self._protective_stop = False
            self._emergency_stop = False
            self.protective_stop_reason: str | None = None
            self._streaming = True
            self._program_running = False
            self._runtime_state = RUNTIME_STOPPED
            self._executing = False
            self._out_int: dict[int, int] = {}
            self._out_double: dict[int, float] = {}
            self._in_int: dict[int, int] = {}
            self._in_double: dict[int, float] = {}
            self._reg_offset = 0
            self._watchdog_hz: float | None = None
            self._last_feed_s = 0.0
            self._t0_s = self.clock.now()
            self._t_arm_s = self._t0_s
            self.requested_outputs: list[list[str]] = []
            """Output names each RTDE client asked for, one list per ``O`` request."""
            self.requested_frequencies: list[float] = []
            self.requested_inputs: list[list[str]] = []
            self.commands: list[ReceivedCommand] = []
            """The control commands taken from the input registers, in order."""
            self.scripts: list[str] = []
            """Script texts received on the script port."""
            self.dashboard_requests: list[str] = []
            self.events: list[str] = []
            """Things the controller did on its own ("watchdog expired", ...)."""
            self.errors: list[str] = []
            """Exceptions inside the fake itself (a test should find none)."""
            self.connections = 0
            self._arm.unlock_protective_stop()
            self._arm.stop()
        if self._loop is not None:
            self.set_mode("normal")
            self.drop_connections()

    # --- switches -------------------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        return self._mode

    def set_mode(self, mode: Mode) -> None:
        """``"normal"``; ``"hang"``: accept connections and never answer; ``"refuse"``: close
        the listening ports (connections are refused). Existing connections are dropped on
        any change, so a client sees the new behaviour at once."""
        if mode not in ("normal", "hang", "refuse"):
            raise ValueError(f"mode: expected 'normal', 'hang' or 'refuse', got {mode!r}")
        if self._loop is None:
            self._mode = mode
            return
        previous, self._mode = self._mode, mode
        if previous != mode:
            self.drop_connections()
        if mode == "refuse":
            self._call(self._close_listeners())
        else:
            self._call(self._listen())

    def drop_connections(self) -> None:
        """Close every open connection (a lost link), keep listening."""
        if self._loop is not None:
            self._call(self._drop_all())

    def set_streaming(self, on: bool) -> None:
        """Stop (False) or resume sending data packages, keeping the connections: stale data."""
        with self._lock:
            self._streaming = on

    def trigger_protective_stop(self, reason: str = "protective stop (test)") -> None:
        """Put the robot into a protective stop: the arm halts, the program pauses."""
        with self._lock:
            self._protective_stop = True
            self.protective_stop_reason = reason
            self._arm.stop()
            if self._program_running:
                self._runtime_state = RUNTIME_PAUSED

    def unlock_protective_stop(self) -> None:
        """Clear the protective stop (the dashboard's ``unlock protective stop``)."""
        with self._lock:
            self._protective_stop = False
            self.protective_stop_reason = None
            self._arm.unlock_protective_stop()
            if self._program_running:
                self._runtime_state = RUNTIME_PLAYING

    def set_emergency_stop(self, on: bool) -> None:
        """Press (True) or release the robot's emergency stop."""
        with self._lock:
            self._emergency_stop = on
            if on:
                self._arm.stop()
                self._stop_program("emergency stop")

    # --- observations ---------------------------------------------------------------------------

    @property
    def arm(self) -> SimArm:
        """The simulated arm behind the controller (advance it with :meth:`pose`)."""
        return self._arm

    @property
    def program_running(self) -> bool:
        return self._program_running

    @property
    def watchdog_hz(self) -> float | None:
        """The minimum frequency set by setWatchdog (None: not armed)."""
        return self._watchdog_hz

    def pose(self) -> tuple[float, float, float, float, float, float]:
        """The actual TCP pose now, [x, y, z, rx, ry, rz] (m, rad), as streamed."""
        with self._lock:
            self._advance()
            return self._tcp_pose()

    def command_names(self) -> list[str]:
        return [c.name for c in self.commands]

    # --- controller model -----------------------------------------------------------------------

    def _advance(self) -> None:
        """Step the arm to now and run the watchdog (lock held)."""
        now = self.clock.now()
        dt = now - self._t_arm_s
        # The controller moves the arm at its servo ticks: one SimArm.step per tick, the
        # remainder kept for later. (Steps spanning several ticks can end a braking interval
        # mid-step, which SimArm.step does not handle.)
        period = 1.0 / self._arm.servo_rate_hz
        for _ in range(math.floor(dt / period)):
            self._arm.step(period)
            self._t_arm_s += period
        if dt > _OWN_STALL_S:
            # This process did not run for a while (a loaded host): input packages may be
            # waiting unread in the socket, so the silence is ours, not the client's.
            self._last_feed_s += dt
        if (
            self._watchdog_hz is not None
            and self._program_running
            and now - self._last_feed_s > 1.0 / self._watchdog_hz
        ):
            self.events.append(
                f"watchdog expired: no input for {now - self._last_feed_s:.3f} s "
                f"(minimum {self._watchdog_hz:g} Hz)"
            )
            self._arm.stop()
            self._stop_program("watchdog")
        if self._arm.protective_stop and not self._protective_stop:
            self._protective_stop = True
            self.protective_stop_reason = self._arm.fault_reason
            if self._program_running:
                self._runtime_state = RUNTIME_PAUSED

    def _tcp_pose(self) -> tuple[float, float, float, float, float, float]:
        p = self._arm.position_base
        r = rotation_to_rotvec(self._arm.rotation_base)
        return (float(p[0]), float(p[1]), float(p[2]), float(r[0]), float(r[1]), float(r[2]))

    def _safety_mode(self) -> int:
        if self._emergency_stop:
            return SAFETY_ROBOT_EMERGENCY_STOP
        if self._protective_stop:
            return SAFETY_PROTECTIVE_STOP
        return SAFETY_NORMAL

    def _safety_status_bits(self) -> int:
        if self._emergency_stop:
            return (1 << 6) | (1 << 7) | (1 << 10)
        if self._protective_stop:
            return (1 << 2) | (1 << 10)
        return 1

    def _values(self) -> Callable[[str], Any]:
        """A getter of the current value of each output variable (lock held)."""
        self._advance()
        pose = self._tcp_pose()
        v = self._arm.velocity_base
        w = self._arm.angular_velocity_base
        speed = (float(v[0]), float(v[1]), float(v[2]), float(w[0]), float(w[1]), float(w[2]))
        target = self._arm.target_position_base
        program = self._program_running
        fixed: dict[str, Any] = {
            "timestamp": self.clock.now() - self._t0_s,
            "actual_TCP_pose": pose,
            "target_TCP_pose": pose if target is None else (*target.tolist(), *pose[3:]),
            "actual_TCP_speed": speed,
            "target_TCP_speed": speed,
            "actual_q": (0.0, -1.571, 1.571, -1.571, -1.571, 0.0),
            "target_q": (0.0, -1.571, 1.571, -1.571, -1.571, 0.0),
            "joint_temperatures": (31.0,) * 6,
            "joint_mode": (_JOINT_MODE_RUNNING,) * 6,
            "robot_mode": ROBOT_MODE_RUNNING,
            "safety_mode": self._safety_mode(),
            "safety_status": self._safety_mode(),
            "safety_status_bits": self._safety_status_bits(),
            "robot_status_bits": 1 | (2 if program else 0),
            "runtime_state": self._runtime_state,
            "speed_scaling": 1.0,
            "speed_scaling_combined": 1.0,
            "target_speed_fraction": 1.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "actual_robot_current": 0.8,
            "actual_joint_voltage": (47.5,) * 6,
            "actual_tool_accelerometer": (0.0, 0.0, 9.81),
            "actual_execution_time": 0.3,
            "payload": 0.9,
            "payload_cog": (0.0, 0.0, 0.04),
        }

        def get(name: str) -> Any:
            if name in fixed:
                return fixed[name]
            if name.startswith("output_int_register_"):
                return self._out_int.get(int(name.rpartition("_")[2]), 0)
            if name.startswith("output_double_register_"):
                return self._out_double.get(int(name.rpartition("_")[2]), 0.0)
            kind = _OUTPUT_TYPES.get(name, "DOUBLE")
            count = _TYPE_CODES[kind][1]
            return 0 if count == 1 else (0,) * count

        return get

    def _stop_program(self, why: str) -> None:
        if self._program_running:
            self.events.append(f"program stopped: {why}")
        self._program_running = False
        self._runtime_state = RUNTIME_STOPPED
        self._watchdog_hz = None
        self._executing = False

    def _start_program(self) -> None:
        self._program_running = True
        self._runtime_state = RUNTIME_PAUSED if self._protective_stop else RUNTIME_PLAYING
        self._executing = False
        self._out_int[self._reg_offset] = _READY
        self._last_feed_s = self.clock.now()

    def _on_inputs(self, names: list[str], values: Sequence[Any], recipe_id: int = 0) -> None:
        """Input registers written by a client; run the control-script emulation (lock held).

        ur_rtde 1.6.5 kicks the watchdog by writing 0 to the command register through its
        11th input recipe (its 4th, of the same layout, clears the command): the write is
        the kick, so it is recorded as one by the recipe it came in.
        """
        command_register = f"input_int_register_{self._reg_offset}"
        flat = list(values)
        i = 0
        for name, kind in zip(names, (rtde_type(n, inputs=True) for n in names), strict=True):
            count = _TYPE_CODES[kind][1]
            value: Any = flat[i] if count == 1 else tuple(flat[i : i + count])
            i += count
            if name.startswith("input_int_register_"):
                self._in_int[int(name.rpartition("_")[2])] = int(value)
            elif name.startswith("input_double_register_"):
                self._in_double[int(name.rpartition("_")[2])] = float(value)
        if command_register not in names:
            return
        self._advance()
        # The RTDE watchdog watches this input being written (rtde_set_watchdog on it).
        self._last_feed_s = self.clock.now()
        code = self._in_int.get(self._reg_offset, 0)
        if recipe_id == _KICK_RECIPE and code == NO_CMD:
            self._record(WATCHDOG, 0)
        if self._program_running:
            self._run_command(code)

    def _run_command(self, code: int) -> None:
        off = self._reg_offset
        if code == NO_CMD:
            self._executing = False
            self._out_int[off] = _READY
            return
        if code == WATCHDOG:  # older ur_rtde versions sent the kick as a command of its own
            self._record(code, 0)
            return
        if code in _REALTIME:
            if code == SERVOL:
                self._record(code, 11)
                pose = [self._in_double.get(off + k, 0.0) for k in range(6)]
                if not (self._protective_stop or self._emergency_stop):
                    self._arm.servo_l(pose[:3], rotvec_to_rotation(pose[3:]))
            else:
                self._record(code, 0)
            self._out_int[off] = _READY
            return
        if self._executing:
            return
        self._executing = True
        self._record(code, 1)
        if code in (SERVO_STOP, STOPL, STOPJ, SPEED_STOP):
            self._arm.stop()
        elif code == SET_WATCHDOG:
            hz = self._in_double.get(off, 10.0)
            self._watchdog_hz = hz if hz > 0.0 else None
        elif code == PROTECTIVE_STOP:
            self.trigger_protective_stop("protective stop triggered by the client")
        elif code == STOP_SCRIPT:
            self._arm.stop()
            self._stop_program("stopScript")
            return
        self._out_int[off] = _DONE

    def _record(self, code: int, n_doubles: int) -> None:
        off = self._reg_offset
        values = tuple(self._in_double.get(off + k, 0.0) for k in range(n_doubles))
        self.commands.append(
            ReceivedCommand(
                self.clock.now() - self._t0_s, code, COMMAND_NAMES.get(code, f"cmd{code}"), values
            )
        )

    # --- the asyncio side (runs in the server thread) ------------------------------------------

    def _call(self, coro: Any, timeout: float = 5.0) -> Any:
        assert self._loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    async def _listen(self) -> None:
        handlers = {"rtde": self._serve_rtde, "dashboard": self._serve_dashboard}
        handlers["script"] = self._serve_script
        for name, port in self.ports.items():
            if name in self._servers:
                continue
            try:
                self._servers[name] = await asyncio.start_server(
                    self._guard(handlers[name]), self.host, port, reuse_address=True
                )
            except OSError as error:
                raise OSError(
                    error.errno,
                    f"fake UR controller: cannot listen on {self.host}:{port} "
                    f"({name}): {error.strerror}; is another fake or a URSim running?",
                ) from error

    async def _close_listeners(self) -> None:
        servers, self._servers = list(self._servers.values()), {}
        for server in servers:
            server.close()
        for server in servers:
            await server.wait_closed()

    async def _drop_all(self) -> None:
        for writer in list(self._writers):
            writer.transport.abort()
        self._writers.clear()
        await asyncio.sleep(0)

    async def _shutdown(self) -> None:
        await self._drop_all()
        for task in list(self._tasks):
            task.cancel()
        await self._close_listeners()

    def _guard(
        self, handler: Callable[[asyncio.StreamReader, asyncio.StreamWriter], Any]
    ) -> Callable[[asyncio.StreamReader, asyncio.StreamWriter], Any]:
        async def run(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            task = asyncio.current_task()
            assert task is not None
            self._tasks.add(task)
            self._writers.add(writer)
            with self._lock:
                self.connections += 1
            try:
                if self._mode == "hang":
                    # Accept, read, and say nothing: the peer that hangs ur_rtde's constructor.
                    while await reader.read(65536):
                        pass
                    return
                await handler(reader, writer)
            except (asyncio.IncompleteReadError, ConnectionError, OSError):
                pass
            except Exception as error:  # noqa: BLE001 - a bug of the fake: kept for the test
                with self._lock:
                    self.errors.append(f"{type(error).__name__}: {error}")
                _log.exception("fake UR controller: handler failed")
            finally:
                self._tasks.discard(task)
                self._writers.discard(writer)
                writer.transport.abort()

        return run

    async def _serve_rtde(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        session = _RtdeSession(self, writer)
        try:
            while True:
                size, kind = _HEADER.unpack(await reader.readexactly(_HEADER.size))
                if size < _HEADER.size:
                    return
                body = await reader.readexactly(size - _HEADER.size)
                session.handle(kind, body)
        finally:
            session.close()

    async def _serve_dashboard(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        writer.write(b"Connected: Universal Robots Dashboard Server\n")
        major, minor, bugfix, build = self.controller_version
        while True:
            line = (await reader.readline()).decode(errors="replace").strip()
            if not line and reader.at_eof():
                return
            with self._lock:
                self.dashboard_requests.append(line)
                reply = self._dashboard_reply(line, f"{major}.{minor}.{bugfix}.{build}")
            writer.write(reply.encode() + b"\n")
            if line == "quit":
                await writer.drain()
                return

    def _dashboard_reply(self, line: str, version: str) -> str:
        command = line.lower()
        if command == "polyscopeversion":
            return f"URSoftware {version} (Jan 01 2024)"
        if command == "get serial number":
            return "20235500001"
        if command == "is in remote control":
            return "true"
        if command == "stop":
            self._arm.stop()
            self._stop_program("dashboard stop")
            return "Stopped"
        if command == "unlock protective stop":
            self.unlock_protective_stop()
            return "Protective stop releasing"
        if command == "robotmode":
            return "Robotmode: RUNNING"
        if command == "safetystatus":
            names = {1: "NORMAL", 3: "PROTECTIVE_STOP", 7: "ROBOT_EMERGENCY_STOP"}
            return f"Safetystatus: {names[self._safety_mode()]}"
        if command == "running":
            return f"Program running: {str(self._program_running).lower()}"
        if command == "quit":
            return "Disconnected"
        return f"could not understand: '{line}'"

    async def _serve_script(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        text = b""
        while True:
            chunk = await reader.read(65536)
            if not chunk:
                break
            text += chunk
            if b"def " in text and text.rstrip().endswith(b"end"):
                # One complete program: the controller compiles and runs it.
                with self._lock:
                    self.scripts.append(text.decode(errors="replace"))
                    self._start_program()
                text = b""


class _RtdeSession:
    """One RTDE client connection: its recipes and its output stream."""

    def __init__(self, fake: FakeURController, writer: asyncio.StreamWriter) -> None:
        self.fake = fake
        self.writer = writer
        self.output: _Recipe | None = None
        self.frequency = 125.0
        self.inputs: dict[int, _Recipe] = {}
        self.stream: asyncio.Task[None] | None = None

    def send(self, kind: int, payload: bytes = b"") -> None:
        self.writer.write(_HEADER.pack(_HEADER.size + len(payload), kind) + payload)

    def handle(self, kind: int, body: bytes) -> None:
        fake = self.fake
        if kind == _V:
            (version,) = struct.unpack(">H", body[:2])
            self.send(_V, bytes([1 if version == _PROTOCOL_VERSION else 0]))
        elif kind == _v:
            self.send(_v, struct.pack(">IIII", *fake.controller_version))
        elif kind == _O:
            (self.frequency,) = struct.unpack(">d", body[:8])
            names = [n for n in body[8:].decode().split(",") if n]
            types = [rtde_type(n) for n in names]
            with fake._lock:
                fake.requested_outputs.append(names)
                fake.requested_frequencies.append(self.frequency)
            if "NOT_FOUND" in types:
                self.send(_O, bytes([0]) + ",".join(types).encode())
                return
            self.output = _Recipe(names, types)
            self.send(_O, bytes([1]) + ",".join(types).encode())
        elif kind == _I:
            names = [n for n in body.decode().split(",") if n]
            types = [rtde_type(n, inputs=True) for n in names]
            with fake._lock:
                fake.requested_inputs.append(names)
                ints = [int(n.rpartition("_")[2]) for n in names if "int_register" in n]
                if ints and not self.inputs:
                    fake._reg_offset = 24 if min(ints) >= 24 else 0
            if "NOT_FOUND" in types:
                self.send(_I, bytes([0]) + ",".join(types).encode())
                return
            recipe_id = len(self.inputs) + 1
            self.inputs[recipe_id] = _Recipe(names, types)
            self.send(_I, bytes([recipe_id]) + ",".join(types).encode())
        elif kind == _S:
            self.send(_S, bytes([1 if self.output is not None else 0]))
            if self.output is not None and self.stream is None:
                self.stream = asyncio.get_running_loop().create_task(self._stream())
        elif kind == _P:
            if self.stream is not None:
                self.stream.cancel()
                self.stream = None
            self.send(_P, bytes([1]))
        elif kind == _U and body:
            recipe = self.inputs.get(body[0])
            if recipe is not None and len(body) == recipe.packer.size:
                values = recipe.packer.unpack(body)[1:]
                with fake._lock:
                    fake._on_inputs(recipe.names, values, body[0])
        # Anything else is ignored, as the controller does with unknown packages.

    async def _stream(self) -> None:
        fake = self.fake
        recipe = self.output
        assert recipe is not None
        period = 1.0 / self.frequency if self.frequency > 0 else 1.0 / 125.0
        counts = [_TYPE_CODES[t][1] for t in recipe.types]
        t_next = fake.clock.now()
        while True:
            t_next += period
            await fake.clock.sleep_until(t_next)
            now = fake.clock.now()
            if now - t_next > 10 * period:
                t_next = now  # fell behind (a loaded host): no burst of stale packages
            with fake._lock:
                if not fake._streaming:
                    continue
                get = fake._values()
                flat: list[Any] = [1]
                for name, count in zip(recipe.names, counts, strict=True):
                    value = get(name)
                    if count == 1:
                        flat.append(value)
                    else:
                        flat.extend(value)
            if self.writer.transport.get_write_buffer_size() > _MAX_CLIENT_BACKLOG_BYTES:
                self.writer.transport.abort()
                return
            self.send(_U, recipe.packer.pack(*flat))

    def close(self) -> None:
        if self.stream is not None:
            self.stream.cancel()
