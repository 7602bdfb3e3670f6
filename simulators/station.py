"""The simulated station: the simulated arm, motor and magnetometer array behind the device
protocols of :mod:`drivers.protocols`, all wired to one simulated world.

The daemon talks to these exactly as to the real hardware: connect, enable, stream servo
targets, command the motor, await magnetometer frames. Time is the station's
:class:`~simulators.clock.SimClock`: a background task advances the world to the clock's
present every sensor period and queues the frames that completed, so a paced clock gives a
real-time (or N× real-time) station.

Faults can be injected (:meth:`SimStation.inject`) to exercise the daemon's watchdogs: an arm
that drops its link or goes into protective stop, a motor fault, a sensor array that falls
silent, a sensor that dies.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from typing import TYPE_CHECKING, Final

import numpy as np
from numpy.typing import NDArray

from drivers.errors import (
    DeviceFaultError,
    DriverConnectionError,
    DriverStateError,
    DriverTimeoutError,
)
from drivers.protocols import ArmState, DeviceInfo, DeviceState, RotatorState
from drivers.types import MagFrame, SensorFlag
from simulators.clock import SimClock
from simulators.environments import Scenario
from simulators.world import Actuation, World

if TYPE_CHECKING:
    from simulators.rmd_device import SimRMDDevice

FAULTS: Final = ("arm_disconnect", "arm_protective_stop", "motor_fault", "sensor_silence")
"""The faults :meth:`SimStation.inject` knows, besides ``"sensor_dead:<index>"``."""

_FRAME_QUEUE = 64
"""Frames kept for a slow reader; older ones are dropped (and counted)."""
_MOTOR_FAULT_BITS = 0x1000
"""The V4 over-temperature bit, reported by an injected motor fault."""


class SimStation:
    """One simulated world and the clock it runs on, shared by the three simulated devices.

    Parameters
    ----------
    scenario : Scenario
        The tube and the parameter overrides.
    clock : SimClock
        The station's time; paced for the daemon, free-running for lock-step tests.
    seed : int
        Fixes the station's calibration errors, the tissue and the noise.
    actuation : Actuation
        Which capsule is in the tube (threaded for CRMA).
    """

    def __init__(
        self,
        scenario: Scenario,
        clock: SimClock,
        seed: int = 0,
        actuation: Actuation = Actuation.RRMA,
    ) -> None:
        self.scenario = scenario
        self.clock = clock
        self.world = World(scenario, actuation, seed=seed)
        self.frames: deque[MagFrame] = deque(maxlen=_FRAME_QUEUE)
        self.frames_dropped = 0
        self.faults: set[str] = set()
        self.dead_sensors: set[int] = set()
        self._new_frame = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self.motor_drive: SimRMDDevice | None = None
        """The simulated RMD-L driving the world's motor on a virtual bus, if the station has
        one (an injected motor fault is then reported by it, in its own frames)."""
        self.world.advance_to(clock.now(), frames=False)

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        """Start advancing the world with the clock (idempotent). Needs a running loop."""
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="sim-station")

    async def stop(self) -> None:
        """Stop advancing the world."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _run(self) -> None:
        period = self.world.frame_period_s
        t_next = self.world.t_s
        while True:
            t_next += period
            await self.clock.sleep_until(t_next)
            self.advance(self.clock.now())

    def advance(self, t_s: float) -> None:
        """Advance the world to ``t_s`` and queue the frames completed on the way."""
        for frame in self.world.advance_to(t_s):
            if "sensor_silence" in self.faults:
                continue
            if self.dead_sensors:
                frame = _with_dead(frame, self.dead_sensors)
            if len(self.frames) == self.frames.maxlen:
                self.frames_dropped += 1
            self.frames.append(frame)
            self._new_frame.set()

    def current(self) -> float:
        """Bring the world to the clock's present; the time its state is valid at, s.

        A device's state is stamped with the instant it describes (a real arm or motor
        reports its present pose): the world steps in physics steps and the background task
        only every sensor period (later on a loaded host), so a state read between its runs
        would otherwise describe an instant up to a period or more before the clock's now.
        """
        self.advance(self.clock.now())
        return self.world.t_s

    async def next_frame(self, timeout_s: float) -> MagFrame:
        """The oldest queued frame, waiting up to ``timeout_s`` of real time for one."""
        while not self.frames:
            self._new_frame.clear()
            try:
                await asyncio.wait_for(self._new_frame.wait(), timeout_s)
            except TimeoutError as error:
                # After a pause of the host the timeout and the world's next sweeps come due
                # in the same turn of the event loop, the timeout first: a sweep completed by
                # now is no silence (a real array's would be in its buffer).
                self.advance(self.clock.now())
                if self.frames:
                    break
                raise DriverTimeoutError(
                    f"no frame within {timeout_s:.2f} s", device="magnetometers"
                ) from error
        return self.frames.popleft()

    # ------------------------------------------------------------------ faults
    def inject(self, fault: str) -> None:
        """Inject a fault: one of :data:`FAULTS`, or ``"sensor_dead:<index>"``."""
        if fault.startswith("sensor_dead:"):
            index = _parse_index(fault, self.world.sensors.n_sensors)
            self.dead_sensors.add(index)
            return
        if fault not in FAULTS:
            raise ValueError(
                f"fault: expected one of {', '.join(FAULTS)} or sensor_dead:<i>, got {fault!r}"
            )
        self.faults.add(fault)
        if fault == "arm_protective_stop":
            self.world.arm.stop()
        if fault == "motor_fault":
            self.world.motor.off()
            if self.motor_drive is not None:
                self.motor_drive.inject_over_temperature()

    def clear(self, fault: str | None = None) -> None:
        """Clear one injected fault, or all of them."""
        if fault is None:
            self.faults.clear()
            self.dead_sensors.clear()
        elif fault.startswith("sensor_dead:"):
            self.dead_sensors.discard(_parse_index(fault, self.world.sensors.n_sensors))
        else:
            self.faults.discard(fault)
        if self.motor_drive is not None and "motor_fault" not in self.faults:
            self.motor_drive.cool_down()


def _parse_index(fault: str, count: int) -> int:
    text = fault.partition(":")[2]
    if not text.isdigit() or not 0 <= int(text) < count:
        raise ValueError(f"fault: sensor index must be 0..{count - 1}, got {text!r}")
    return int(text)


def _with_dead(frame: MagFrame, dead: set[int]) -> MagFrame:
    B = frame.B_T.copy()
    flags = frame.flags.copy()
    index = np.fromiter(dead, dtype=np.intp)
    B[index] = 0.0
    flags[index] = SensorFlag.DEAD
    return MagFrame(frame.t_s, frame.sample_t_s, B, flags)


class _SimDevice:
    """The lifecycle shared by the simulated devices (drivers.protocols.Device)."""

    role = "device"

    def __init__(self, station: SimStation) -> None:
        self.station = station
        self._state = DeviceState.DISCONNECTED
        self._fault_reason: str | None = None

    @property
    def state(self) -> DeviceState:
        return self._state

    @property
    def fault_reason(self) -> str | None:
        return self._fault_reason

    def _fault(self, reason: str) -> None:
        self._state = DeviceState.FAULT
        self._fault_reason = reason

    def _require(self, *states: DeviceState) -> None:
        if self._state not in states:
            if self._state is DeviceState.FAULT:
                raise DeviceFaultError(f"in FAULT: {self._fault_reason}", device=self.role)
            wanted = " or ".join(s.value.upper() for s in states)
            raise DriverStateError(
                f"needs {wanted}, is {self._state.value.upper()}", device=self.role
            )

    def _info(self, description: str, **details: str) -> DeviceInfo:
        return DeviceInfo(self.role, "sim", description, dict(details))

    async def connect(self) -> DeviceInfo:
        self._check_link()
        self.station.start()
        self._state = DeviceState.CONNECTED
        self._fault_reason = None
        return self.describe()

    def describe(self) -> DeviceInfo:
        raise NotImplementedError

    def _check_link(self) -> None:
        """Raise DriverConnectionError where an injected fault cuts the link."""

    async def enable(self) -> None:
        self._require(DeviceState.CONNECTED, DeviceState.ENABLED)
        self._state = DeviceState.ENABLED

    async def disable(self) -> None:
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        self._make_safe()
        self._state = DeviceState.CONNECTED
        self._fault_reason = None

    async def disconnect(self) -> None:
        if self._state is not DeviceState.DISCONNECTED:
            self._make_safe()
        self._state = DeviceState.DISCONNECTED

    def _make_safe(self) -> None:
        """Stop whatever this device moves."""


class SimArmDevice(_SimDevice):
    """The simulated UR5 behind :class:`drivers.protocols.Arm`."""

    role = "arm"

    @property
    def servo_rate_hz(self) -> float:
        return self.station.world.arm.servo_rate_hz

    def describe(self) -> DeviceInfo:
        arm = self.station.world.arm
        return self._info(
            "simulated UR5",
            robot_mode="RUNNING",
            safety_mode="PROTECTIVE_STOP" if arm.protective_stop else "NORMAL",
            servo_rate_hz=f"{arm.servo_rate_hz:g}",
        )

    def _check_link(self) -> None:
        if "arm_disconnect" in self.station.faults:
            raise DriverConnectionError("simulated controller unreachable", device=self.role)

    def _watch(self) -> None:
        """Turn injected faults and the arm's own protective stop into FAULT."""
        if self._state is DeviceState.DISCONNECTED:
            return
        arm = self.station.world.arm
        if "arm_disconnect" in self.station.faults:
            self._fault("link to the controller lost")
        elif "arm_protective_stop" in self.station.faults or arm.protective_stop:
            self._fault(f"protective stop: {arm.fault_reason or 'triggered by the controller'}")

    async def read_state(self) -> ArmState:
        self._watch()
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        if "arm_disconnect" in self.station.faults:
            raise DriverConnectionError("link to the controller lost", device=self.role)
        t_s = self.station.current()
        arm = self.station.world.arm
        stopped = "arm_protective_stop" in self.station.faults or arm.protective_stop
        return ArmState(
            t_s=t_s,
            tcp_position_base_m=arm.position_base,
            tcp_rotation_base=arm.rotation_base,
            protective_stop=stopped,
            emergency_stop=False,
            robot_mode="RUNNING",
            safety_mode="PROTECTIVE_STOP" if stopped else "NORMAL",
        )

    async def servo_l(
        self, position_base_m: NDArray[np.float64], rotation_base: NDArray[np.float64]
    ) -> None:
        self._watch()
        self._require(DeviceState.ENABLED)
        self.station.world.arm.servo_l(position_base_m, rotation_base)

    async def stop(self) -> None:
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        self.station.world.arm.stop()

    def _make_safe(self) -> None:
        self.station.world.arm.stop()

    async def disable(self) -> None:
        await super().disable()
        arm = self.station.world.arm
        if arm.protective_stop and "arm_protective_stop" not in self.station.faults:
            arm.unlock_protective_stop()


class SimRotatorDevice(_SimDevice):
    """The simulated RMD-L-90 behind :class:`drivers.protocols.Rotator`."""

    role = "rotator"

    def describe(self) -> DeviceInfo:
        return self._info("simulated RMD-L-90", generation="sim", firmware="sim")

    def _watch(self) -> None:
        if "motor_fault" in self.station.faults and self._state is not DeviceState.DISCONNECTED:
            self._fault("motor reports over_temperature")

    async def read_state(self) -> RotatorState:
        self._watch()
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        t_s = self.station.current()
        motor = self.station.world.motor
        faulted = "motor_fault" in self.station.faults
        return RotatorState(
            t_s=t_s,
            angle_rad=motor.encoder_angle_rad(),
            speed_rad_s=motor.speed_rad_s,
            temperature_c=85.0 if faulted else 35.0,
            voltage_v=24.0,
            error_flags=_MOTOR_FAULT_BITS if faulted else 0,
            errors=("over_temperature",) if faulted else (),
        )

    async def command_speed(self, speed_rad_s: float) -> None:
        self._command_check(speed_rad_s, "speed_rad_s")
        self.station.world.motor.command_speed(speed_rad_s)

    async def command_position(self, angle_rad: float, max_speed_rad_s: float) -> None:
        self._command_check(angle_rad, "angle_rad")
        self._command_check(max_speed_rad_s, "max_speed_rad_s")
        self.station.world.motor.command_position(angle_rad, max_speed_rad_s)

    def _command_check(self, value: float, name: str) -> None:
        self._watch()
        self._require(DeviceState.ENABLED)
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")

    async def stop(self) -> None:
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        self.station.world.motor.stop()

    async def off(self) -> None:
        if self._state is DeviceState.DISCONNECTED:
            raise DriverStateError("not connected", device=self.role)
        self.station.world.motor.off()

    def _make_safe(self) -> None:
        self.station.world.motor.stop()


class SimMagnetometerDevice(_SimDevice):
    """The simulated 8 × 10 AK8963 array behind :class:`drivers.protocols.MagnetometerArray`."""

    role = "magnetometers"

    def __init__(self, station: SimStation, frame_timeout_s: float = 0.5) -> None:
        super().__init__(station)
        self.frame_timeout_s = frame_timeout_s

    @property
    def sensor_positions_m(self) -> NDArray[np.float64]:
        return self.station.world.sensors.layout.positions_m

    def describe(self) -> DeviceInfo:
        n = self.station.world.sensors.n_sensors
        alive = n - len(self.station.world.scenario.sensors.dead) - len(self.station.dead_sensors)
        return self._info("simulated 8 x 10 AK8963 array", alive=f"{alive}/{n}")

    async def enable(self) -> None:
        await super().enable()
        # Continuous measurement starts now: older frames are not this session's.
        self.station.frames.clear()

    async def read_frame(self) -> MagFrame:
        self._require(DeviceState.ENABLED)
        return await self.station.next_frame(self.frame_timeout_s)

    def frames_queued(self) -> int:
        if self._state is not DeviceState.ENABLED:
            return 0
        # Sweeps completed since the background task last ran count too, as a real array's
        # would be in its buffer (so the world is advanced to the present, as a read would).
        self.station.advance(self.station.clock.now())
        return len(self.station.frames)
