"""A simulated I2C bus with TCA9548A muxes, MPU-9250s and emulated AK8963 register maps.

:class:`SimI2CBus` has the surface of ``smbus2.SMBus`` (so it satisfies
:class:`drivers.i2c.I2CBus`) and raises ``OSError`` as the kernel does: ``EREMOTEIO`` when
nothing acknowledges an address, ``EIO`` when two devices answer at once. Behind it the AK8963
driver runs its real register path: WIA, fuse-ROM ASA, CNTL1 modes, ST1/ST2 and the data
registers, routed through mux channels and MPU-9250 bypass switches.

**Measurements.** Each :class:`EmulatedAK8963` asks a *field source*
``source(sensor_index, t_s) -> (counts, overflow)`` for its sample at the instant ``t_s`` the
sample was taken: ``counts`` int16 (3,) is what the sensor should report *after* the host's
sensitivity adjustment, in the chip's own axes, and ``overflow`` its HOFL bit. The chip stores
``round(counts / factor(ASA))`` in its registers (its real sensitivity), so the driver's Hadj
recovers ``counts`` to within half a raw count times the factor (≤ 0.75 count).
:class:`WorldFieldSource` feeds the chips from a :class:`simulators.world.World`'s magnetometer
frames (the simulator's raw counts, mapped from the array axes to each chip's axes).

**Device timing.** In continuous mode the k-th sample is taken at ``t_mode + (k+1)/odr`` (the
mode write starts the chip's timer; ``odr`` = 100 Hz × (1 + ``odr_error``) in mode 2, 8 Hz ×
(1 + ``odr_error``) in mode 1; a single measurement is one sample a 100 Hz period after the
write, then power-down). A read sees DRDY when a sample newer than the last one read exists,
and DOR when more than one arrived since (one was skipped). The data registers and ST1 are
latched by the first ST1/data access and released by reading ST2, which also clears DRDY and
DOR.

**Bus timing.** Each transaction costs, on its bus's own time line,

    t = (9 · bytes + framing_bits) / clock_hz + host_overhead_s

(9 bits a byte: 8 data + ACK; framing 2 bits for START/STOP plus 1 for a repeated start);
see :class:`I2CTiming`. A mux select is 2 bytes, a register write 3, a register read 4, a
block read of n registers 3 + n, a NACKed address 1. The buses are independent, parallel
time lines: :class:`SimBusClock` gives each bus a *lane* and answers ``now()`` in a thread
with that thread's lane time, so a driver that timestamps readings with the injected clock
from its bus worker threads sees the times the bus model says, while the base clock stays
the world's time.

**Faults.** ``EmulatedAK8963.dead`` (NACK), ``stuck_power_down`` (ignores mode writes),
``force_overflow`` (HOFL on every sample), ``wia`` (another chip at 0x0C); a dead mux; a failed
bus (every transfer raises ``EIO``, an unplugged adapter).
"""

from __future__ import annotations

import errno
import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.clock import Clock
from drivers.types import MagFrame, SensorFlag
from simulators.clock import SimClock
from simulators.world import World

FieldSource = Callable[[int, float], tuple[NDArray[np.int16], bool]]
"""``source(sensor_index, t_s) -> (counts int16 (3,) in chip axes, overflow)``."""

_MAX_COUNTS = 32760
"""[S] AK8963 data range, ±32760 counts."""

# Register numbers (duplicated from the datasheet rather than imported from the driver: the
# emulation must not share the driver's constants, or a wrong constant would go unnoticed).
_WIA, _INFO, _ST1, _HXL, _HZH, _ST2, _CNTL1, _CNTL2, _ASTC, _I2CDIS = (
    0x00,
    0x01,
    0x02,
    0x03,
    0x08,
    0x09,
    0x0A,
    0x0B,
    0x0C,
    0x0F,
)
_ASAX, _ASAZ = 0x10, 0x12
_MODE_POWER_DOWN, _MODE_SINGLE, _MODE_CONT1, _MODE_EXT, _MODE_CONT2 = 0x0, 0x1, 0x2, 0x4, 0x6
_MODE_SELF_TEST, _MODE_FUSE_ROM = 0x8, 0xF
_VALID_MODES = {
    _MODE_POWER_DOWN,
    _MODE_SINGLE,
    _MODE_CONT1,
    _MODE_EXT,
    _MODE_CONT2,
    _MODE_SELF_TEST,
    _MODE_FUSE_ROM,
}
_MODE_CHANGE_GAP_S = 100e-6
"""[S] AK8963: wait at least 100 µs after power-down before setting another mode."""
_MPU_INT_PIN_CFG, _MPU_USER_CTRL, _MPU_PWR_MGMT_1, _MPU_WHO_AM_I = 0x37, 0x6A, 0x6B, 0x75


@dataclass(frozen=True)
class I2CTiming:
    """The bus-timing model (see the module docstring for the formula)."""

    clock_hz: float = 400e3
    """[S] I2C fast mode, the highest rate both the TCA9548A and the AK8963 support."""
    bits_per_byte: int = 9
    """[S] 8 data bits and the acknowledge bit."""
    start_stop_bits: float = 2.0
    """[D] a START and a STOP condition take about one bit time each."""
    repeated_start_bits: float = 1.0
    """[D] the repeated START between a read's register write and its data phase."""
    host_overhead_s: float = 100e-6
    """[A] host time per transaction outside the wire: the i2c-dev ioctl, the adapter's setup
    and completion interrupt. Native SoC controllers take tens of µs; a USB-I2C adapter that
    answers each transfer in a USB (micro)frame takes 0.125–1 ms, which would make the sweep
    far slower (deploy/i2c.md)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.clock_hz) and self.clock_hz > 0):
            raise ValueError(f"clock_hz: expected a positive rate, got {self.clock_hz!r}")
        if self.bits_per_byte < 8:
            raise ValueError(f"bits_per_byte: expected >= 8, got {self.bits_per_byte!r}")
        for name in ("start_stop_bits", "repeated_start_bits", "host_overhead_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a number >= 0, got {value!r}")

    def transaction_s(self, n_bytes: int, repeated_start: bool = False) -> float:
        """Time of one transaction of ``n_bytes`` on the wire (address byte included), s."""
        bits = self.bits_per_byte * n_bytes + self.start_stop_bits
        if repeated_start:
            bits += self.repeated_start_bits
        return bits / self.clock_hz + self.host_overhead_s

    @property
    def sensor_read_s(self) -> float:
        """One sensor in a sweep: the mux select (2 bytes) and the 8-register block read
        (3 + 8 bytes with a repeated start), s."""
        return self.transaction_s(2) + self.transaction_s(11, repeated_start=True)

    def sweep_s(self, sensors_per_bus: int) -> float:
        """The model's time for one bus to read ``sensors_per_bus`` sensors; buses run in
        parallel, so this is the sweep time of an array whose fullest bus has that many."""
        return sensors_per_bus * self.sensor_read_s


class _Lane:
    """The time line of one bus: the end of its last transaction."""

    __slots__ = ("t_s",)

    def __init__(self) -> None:
        self.t_s = -math.inf


class SimBusClock:
    """A :class:`drivers.clock.Clock` over a base clock, where each simulated bus keeps time.

    ``now()`` called from a thread that last ran a transaction on a bus returns
    ``max(base.now(), that bus's lane time)``; elsewhere the base time. A transaction starts at
    ``max(lane, base.now())``, so the buses advance in parallel from the base time and a lane
    left behind from an earlier sweep never pulls time backwards. ``sleep_until`` is the
    base's (pass the sweep's end to bring the base clock up to the slowest bus).

    Parameters
    ----------
    base : Clock, optional
        The world's clock; a free-running :class:`SimClock` at 0 if omitted.
    """

    def __init__(self, base: Clock | None = None) -> None:
        self.base: Clock = base if base is not None else SimClock()
        self._local = threading.local()

    def now(self) -> float:
        t = self.base.now()
        lane: _Lane | None = getattr(self._local, "lane", None)
        return t if lane is None else max(t, lane.t_s)

    async def sleep_until(self, t_s: float) -> None:
        await self.base.sleep_until(t_s)

    def advance_to(self, t_s: float) -> None:
        """Move a free-running base :class:`SimClock` forward (for synchronous tests)."""
        if not isinstance(self.base, SimClock):
            raise TypeError("advance_to: the base clock is not a SimClock")
        self.base.advance_to(t_s)

    def _charge(self, lane: _Lane, cost_s: float) -> float:
        """Book ``cost_s`` on ``lane``; bind the lane to this thread. Returns the end time."""
        start = max(lane.t_s, self.base.now())
        lane.t_s = start + cost_s
        self._local.lane = lane
        return lane.t_s


class _Device:
    """Something with an I2C address on a segment."""

    address: int
    dead: bool = False

    def answers(self) -> bool:
        return not self.dead

    def read_register(self, reg: int, t_s: float) -> int:
        raise NotImplementedError

    def write_register(self, reg: int, value: int, t_s: float) -> None:
        raise NotImplementedError

    def send_byte(self, value: int, t_s: float) -> None:
        raise NotImplementedError

    def end_read(self, t_s: float) -> None:
        """The STOP after a read (the AK8963 ends nothing here; ST2 does)."""


class SimTCA9548A(_Device):
    """A TCA9548A: one control register, a bit per downstream channel."""

    def __init__(self, address: int) -> None:
        if not 0x70 <= address <= 0x77:
            raise ValueError(f"address: a TCA9548A sits at 0x70..0x77, got 0x{address:02X}")
        self.address = address
        self.mask = 0
        self.channels: list[dict[int, _Device]] = [{} for _ in range(8)]
        self.selects = 0
        self.violations: list[str] = []

    def send_byte(self, value: int, t_s: float) -> None:
        self.mask = value & 0xFF
        self.selects += 1

    def write_register(self, reg: int, value: int, t_s: float) -> None:
        # The mux has no register pointer: both bytes land in the control register.
        self.violations.append(f"register write 0x{reg:02X} to a TCA9548A")
        self.mask = value & 0xFF

    def read_register(self, reg: int, t_s: float) -> int:
        self.violations.append(f"register read 0x{reg:02X} from a TCA9548A")
        self.mask = reg & 0xFF
        return self.mask


class SimMPU9250(_Device):
    """The MPU-9250 around an AK8963: WHO_AM_I and the bypass switch (other registers just
    store what is written)."""

    def __init__(self, address: int = 0x68, who_am_i: int = 0x71) -> None:
        if address not in (0x68, 0x69):
            raise ValueError(f"address: an MPU-9250 sits at 0x68/0x69, got 0x{address:02X}")
        self.address = address
        self.who_am_i = who_am_i
        self._reset()

    def _reset(self) -> None:
        # [A] powered up asleep with the bypass closed and the I2C master off.
        self.regs: dict[int, int] = {_MPU_PWR_MGMT_1: 0x40, _MPU_USER_CTRL: 0, _MPU_INT_PIN_CFG: 0}

    @property
    def bypass_open(self) -> bool:
        """BYPASS_EN set and the I2C master off: the AK8963 is on the segment."""
        bypass = bool(self.regs[_MPU_INT_PIN_CFG] & 0x02)
        master = bool(self.regs[_MPU_USER_CTRL] & 0x20)
        return bypass and not master and not self.dead

    @property
    def awake(self) -> bool:
        return not self.regs[_MPU_PWR_MGMT_1] & 0x40

    def read_register(self, reg: int, t_s: float) -> int:
        if reg == _MPU_WHO_AM_I:
            return self.who_am_i
        return self.regs.get(reg, 0)

    def write_register(self, reg: int, value: int, t_s: float) -> None:
        if reg == _MPU_PWR_MGMT_1 and value & 0x80:
            self._reset()
            return
        if reg != _MPU_WHO_AM_I:
            self.regs[reg] = value & 0xFF

    def send_byte(self, value: int, t_s: float) -> None:
        pass  # sets the register pointer; nothing to model


class EmulatedAK8963(_Device):
    """The AK8963 register map with its 100 Hz sampling, data protection and fuse ROM.

    Parameters
    ----------
    index : int
        The sensor's index in the array (passed to ``source``).
    source : FieldSource
        Where samples come from (see the module docstring).
    asa : tuple of 3 ints
        The fuse-ROM sensitivity bytes; the registers hold ``counts / factor(asa)``.
    odr_error : float
        Relative error of the chip's sample rate (its oscillator), e.g. 0.01 = 1 % fast.
    mpu : SimMPU9250, optional
        The MPU-9250 whose bypass switch the chip sits behind.
    info : int
        The INFO register.

    Attributes
    ----------
    block_reads : int
        Block reads served (the driver's reads).
    violations : list of str
        Uses the datasheet forbids (mode change without power-down, within 100 µs of it, ASA
        read outside fuse-ROM mode, writes to read-only registers).
    """

    def __init__(
        self,
        index: int,
        source: FieldSource,
        asa: tuple[int, int, int] = (176, 177, 165),
        odr_error: float = 0.0,
        mpu: SimMPU9250 | None = None,
        info: int = 0x9A,
    ) -> None:
        if len(asa) != 3 or any(not 0 <= int(a) <= 255 for a in asa):
            raise ValueError(f"asa: expected three bytes, got {asa!r}")
        if not (math.isfinite(odr_error) and -0.5 < odr_error < 0.5):
            raise ValueError(f"odr_error: expected a small relative error, got {odr_error!r}")
        self.address = 0x0C
        self.index = index
        self.source = source
        self.asa: tuple[int, int, int] = (int(asa[0]), int(asa[1]), int(asa[2]))
        self.factor = np.array([(a - 128) * 0.5 / 128 + 1 for a in self.asa])
        """(3,) the chip's true sensitivity factors."""
        self._factors = (float(self.factor[0]), float(self.factor[1]), float(self.factor[2]))
        self.odr_error = odr_error
        self.mpu = mpu
        self.info = info
        self.wia = 0x48
        self.stuck_power_down = False
        self.force_overflow = False
        self.i2c_disabled = False
        self.block_reads = 0
        self.violations: list[str] = []
        self._reset()

    def _reset(self) -> None:
        self.cntl1 = 0x00
        self.astc = 0x00
        self._mode_t = -math.inf
        self._power_down_t = -math.inf
        self._base_k = 0
        """Global index of the current run's first sample."""
        self._frozen_k = -1
        """Newest sample taken when the chip left a sampling mode."""
        self._consumed_k = -1
        self._latched = False
        self._latched_k = -1
        self._st1 = 0
        self._data = (0, 0, 0)
        self._hofl = False
        self._bitm = False
        self._run_bitm = False
        """CNTL1.BIT of the run that took the samples (ST2.BITM reports it)."""

    # ------------------------------------------------------------------ sampling
    @property
    def mode(self) -> int:
        return self.cntl1 & 0x0F

    def _rate_hz(self) -> float | None:
        base = {_MODE_CONT1: 8.0, _MODE_CONT2: 100.0, _MODE_SINGLE: 100.0}.get(self.mode)
        return None if base is None else base * (1.0 + self.odr_error)

    def _newest_k(self, t_s: float) -> int:
        """Global index of the newest sample taken by ``t_s`` (−1: none yet)."""
        rate = self._rate_hz()
        if rate is None:
            return self._frozen_k
        taken = math.floor((t_s - self._mode_t) * rate + 1e-9)
        if self.mode == _MODE_SINGLE:
            taken = min(taken, 1)
        if taken <= 0:
            return self._frozen_k
        return self._base_k + taken - 1

    def _sample_time(self, k: int) -> float:
        rate = self._rate_hz() or 100.0
        return self._mode_t + (k - self._base_k + 1) / rate

    def _latch(self, t_s: float) -> None:
        if self._latched:
            return
        self._latched = True
        newest = self._newest_k(t_s)
        if newest > self._consumed_k:
            counts, overflow = self.source(self.index, self._sample_time(newest))
            # The chip's own sensitivity: it holds counts / factor, rounded half to even as
            # np.rint does, within its output range.
            fx, fy, fz = self._factors
            self._data = (
                max(-_MAX_COUNTS, min(_MAX_COUNTS, round(float(counts[0]) / fx))),
                max(-_MAX_COUNTS, min(_MAX_COUNTS, round(float(counts[1]) / fy))),
                max(-_MAX_COUNTS, min(_MAX_COUNTS, round(float(counts[2]) / fz))),
            )
            self._hofl = bool(overflow) or self.force_overflow
            self._bitm = self._run_bitm
            # More than one sample since the last one read: the chip skipped (overwrote) some.
            dor = 0x02 if newest - self._consumed_k > 1 else 0x00
            self._st1 = 0x01 | dor
            self._latched_k = newest
        else:
            self._st1 = 0x00
            self._latched_k = self._consumed_k

    def _finish_cycle(self) -> None:
        if self._latched:
            self._consumed_k = self._latched_k
        self._latched = False
        self._st1 = 0x00

    # ------------------------------------------------------------------ registers
    def answers(self) -> bool:
        visible = self.mpu is None or self.mpu.bypass_open
        return visible and not self.dead and not self.i2c_disabled

    def read_register(self, reg: int, t_s: float) -> int:
        if reg == _WIA:
            return self.wia
        if reg == _INFO:
            return self.info
        if reg == _ST1:
            self._latch(t_s)
            return self._st1
        if _HXL <= reg <= _HZH:
            self._latch(t_s)
            value = self._data[(reg - _HXL) // 2] & 0xFFFF
            return value & 0xFF if (reg - _HXL) % 2 == 0 else value >> 8
        if reg == _ST2:
            st2 = (0x08 if self._hofl else 0) | (0x10 if self._bitm else 0)
            self._finish_cycle()
            return st2
        if reg == _CNTL1:
            self._update_single(t_s)
            return self.cntl1
        if reg == _CNTL2:
            return 0x00  # SRST clears itself
        if reg == _ASTC:
            return self.astc
        if _ASAX <= reg <= _ASAZ:
            if self.mode != _MODE_FUSE_ROM:
                self.violations.append("ASA read outside fuse-ROM mode")
                return 0x00
            return self.asa[reg - _ASAX]
        return 0x00

    def _update_single(self, t_s: float) -> None:
        # Single measurement: the chip returns to power-down once its sample is taken.
        if self.mode == _MODE_SINGLE and self._newest_k(t_s) >= self._base_k:
            self._frozen_k = self._base_k
            self.cntl1 &= 0x10

    def write_register(self, reg: int, value: int, t_s: float) -> None:
        if reg == _CNTL1:
            self._write_cntl1(value, t_s)
        elif reg == _CNTL2:
            if value & 0x01:
                self._reset()
        elif reg == _ASTC:
            self.astc = value & 0x40
        elif reg == _I2CDIS:
            if value == 0x1B:
                self.i2c_disabled = True
        else:
            self.violations.append(f"write to read-only register 0x{reg:02X}")

    def _write_cntl1(self, value: int, t_s: float) -> None:
        mode = value & 0x0F
        if mode not in _VALID_MODES:
            self.violations.append(f"invalid CNTL1 mode 0x{mode:X}")
            return
        self._update_single(t_s)
        if self.stuck_power_down:
            return
        if mode == _MODE_POWER_DOWN:
            if self.mode != _MODE_POWER_DOWN:
                self._frozen_k = self._newest_k(t_s)
                self._power_down_t = t_s
            self.cntl1 = value & 0x1F
            return
        if self.mode != _MODE_POWER_DOWN:
            self.violations.append(f"mode 0x{mode:X} set without power-down first")
            self._frozen_k = self._newest_k(t_s)
        elif t_s - self._power_down_t < _MODE_CHANGE_GAP_S:
            self.violations.append(
                f"mode 0x{mode:X} set {1e6 * (t_s - self._power_down_t):.0f} µs after power-down"
            )
        self.cntl1 = value & 0x1F
        self._mode_t = t_s
        self._base_k = self._frozen_k + 1
        self._run_bitm = bool(value & 0x10)

    def send_byte(self, value: int, t_s: float) -> None:
        pass  # a register-pointer write with no data


class SimI2CBus:
    """One simulated I2C segment, used like ``smbus2.SMBus`` (see the module docstring).

    Parameters
    ----------
    number : int
        Its bus number (for messages; the driver's layout names buses by number).
    clock : SimBusClock, optional
        Shared by all buses of a station and given to the driver; a private one if omitted.
    timing : I2CTiming
        The bus-timing model.

    Attributes
    ----------
    transactions : int
        Transactions run (including the NACKed).
    busy_s : float
        Total bus time booked, s.
    failed : bool
        Fault injection: every transfer raises ``EIO`` (an unplugged adapter).
    """

    def __init__(
        self, number: int = 0, clock: SimBusClock | None = None, timing: I2CTiming | None = None
    ) -> None:
        self.number = number
        self.clock = clock if clock is not None else SimBusClock()
        self.timing = timing if timing is not None else I2CTiming()
        self._lane = _Lane()
        self._trunk: dict[int, _Device] = {}
        self._muxes: list[SimTCA9548A] = []
        self.sensors: dict[int, EmulatedAK8963] = {}
        self.transactions = 0
        self.busy_s = 0.0
        self.failed = False
        self.closed = False
        self.contentions = 0
        self._cost_send = self.timing.transaction_s(2)
        self._cost_write = self.timing.transaction_s(3)
        self._cost_read = self.timing.transaction_s(4, repeated_start=True)
        self._cost_nack = self.timing.transaction_s(1)

    # ------------------------------------------------------------------ wiring
    def add_mux(self, address: int = 0x70) -> SimTCA9548A:
        """Put a TCA9548A on the trunk."""
        if address in self._trunk:
            raise ValueError(f"address 0x{address:02X} is already taken on sim i2c-{self.number}")
        mux = SimTCA9548A(address)
        self._trunk[address] = mux
        self._muxes.append(mux)
        return mux

    def mux(self, address: int) -> SimTCA9548A:
        for mux in self._muxes:
            if mux.address == address:
                return mux
        raise KeyError(f"no TCA9548A at 0x{address:02X} on sim i2c-{self.number}")

    def _segment(self, mux_address: int | None, channel: int | None) -> dict[int, _Device]:
        if mux_address is None:
            return self._trunk
        if channel is None or not 0 <= channel < 8:
            raise ValueError(f"channel: expected 0..7, got {channel!r}")
        try:
            mux = self.mux(mux_address)
        except KeyError:
            mux = self.add_mux(mux_address)
        return mux.channels[channel]

    def add_ak8963(
        self,
        index: int,
        source: FieldSource,
        mux_address: int | None = None,
        channel: int | None = None,
        mpu9250_address: int | None = 0x68,
        asa: tuple[int, int, int] = (176, 177, 165),
        odr_error: float = 0.0,
    ) -> EmulatedAK8963:
        """Attach a sensor (and its MPU-9250, unless ``mpu9250_address`` is None) to the trunk
        or to a mux channel (the mux is created on first use)."""
        segment = self._segment(mux_address, channel)
        mpu = None
        if mpu9250_address is not None:
            if mpu9250_address in segment:
                raise ValueError(f"address 0x{mpu9250_address:02X} is taken on that segment")
            mpu = SimMPU9250(mpu9250_address)
            segment[mpu9250_address] = mpu
        if 0x0C in segment:
            raise ValueError("address 0x0C is taken on that segment")
        chip = EmulatedAK8963(index, source, asa=asa, odr_error=odr_error, mpu=mpu)
        segment[0x0C] = chip
        self.sensors[index] = chip
        return chip

    # ------------------------------------------------------------------ transfers
    def _resolve(self, addr: int, cost_s: float) -> tuple[_Device, float]:
        """The one device that acknowledges ``addr``, and the transaction's end time.

        Raises ``OSError`` as the kernel does: ``EREMOTEIO`` for a NACK (booking only the
        address byte), ``EIO`` for an adapter failure or two devices answering at once.
        """
        if self.closed:
            raise OSError(errno.EBADF, f"sim i2c-{self.number} is closed")
        self.transactions += 1
        if self.failed:
            self._book(self._cost_nack)
            raise OSError(errno.EIO, f"sim i2c-{self.number}: adapter failure")
        found = []
        device = self._trunk.get(addr)
        if device is not None and device.answers():
            found.append(device)
        for mux in self._muxes:
            if not mux.mask or mux.dead:
                continue
            for channel in range(8):
                if mux.mask >> channel & 1:
                    device = mux.channels[channel].get(addr)
                    if device is not None and device.answers():
                        found.append(device)
        if not found:
            self._book(self._cost_nack)
            raise OSError(errno.EREMOTEIO, f"no ACK from 0x{addr:02X} on sim i2c-{self.number}")
        if len(found) > 1:
            self.contentions += 1
            self._book(cost_s)
            raise OSError(
                errno.EIO, f"{len(found)} devices answer 0x{addr:02X} on sim i2c-{self.number}"
            )
        return found[0], self._book(cost_s)

    def _book(self, cost_s: float) -> float:
        self.busy_s += cost_s
        return self.clock._charge(self._lane, cost_s)

    def write_byte(self, addr: int, value: int, /) -> None:
        device, t = self._resolve(addr, self._cost_send)
        device.send_byte(value, t)

    def write_byte_data(self, addr: int, reg: int, value: int, /) -> None:
        device, t = self._resolve(addr, self._cost_write)
        device.write_register(reg, value, t)

    def read_byte_data(self, addr: int, reg: int, /) -> int:
        device, t = self._resolve(addr, self._cost_read)
        return device.read_register(reg, t)

    def read_i2c_block_data(self, addr: int, reg: int, n: int, /) -> list[int]:
        if not 1 <= n <= 32:
            raise ValueError(f"n: expected 1..32 bytes, got {n!r}")
        device, t = self._resolve(addr, self.timing.transaction_s(3 + n, repeated_start=True))
        if isinstance(device, EmulatedAK8963):
            device.block_reads += 1
        return [device.read_register(reg + i, t) for i in range(n)]

    def close(self) -> None:
        self.closed = True

    @property
    def lane_t_s(self) -> float:
        """The end of this bus's last transaction on its time line, s."""
        return self._lane.t_s


class Placement(Protocol):
    """Where a sensor sits, as the driver's layout describes it (structural: the driver's
    ``SensorConfig`` satisfies it)."""

    @property
    def index(self) -> int: ...

    @property
    def bus(self) -> int: ...

    @property
    def mux_address(self) -> int | None: ...

    @property
    def channel(self) -> int | None: ...

    @property
    def mpu9250_address(self) -> int | None: ...


def build_sim_buses(
    placements: Iterable[Placement],
    source: FieldSource,
    clock: SimBusClock,
    timing: I2CTiming | None = None,
    seed: int = 0,
    dead: Iterable[int] = (),
    asa: tuple[int, int, int] | None = None,
) -> dict[int, SimI2CBus]:
    """The buses of a station wired as a layout says, every sensor fed by ``source``.

    Parameters
    ----------
    placements : iterable of Placement
        The sensors (index, bus, mux, channel, MPU-9250).
    source : FieldSource
        The field source of every chip.
    clock : SimBusClock
        Shared by the buses (and to be given to the driver).
    seed : int
        Draws each chip's ASA bytes, uniform in 160..190 ([A]: the spread of fuse values
        that AK8963s commonly report).
    dead : iterable of int
        Sensors that never acknowledge.
    asa : tuple of 3 ints, optional
        The same ASA bytes for every chip instead of drawn ones.

    Returns
    -------
    dict
        Bus number → :class:`SimI2CBus`.
    """
    rng = np.random.default_rng(seed)
    buses: dict[int, SimI2CBus] = {}
    dead_set = {int(i) for i in dead}
    for placement in placements:
        bus = buses.get(placement.bus)
        if bus is None:
            bus = buses[placement.bus] = SimI2CBus(placement.bus, clock, timing)
        a = rng.integers(160, 191, 3)  # drawn even when overridden: same seed, same station
        chip = bus.add_ak8963(
            placement.index,
            source,
            mux_address=placement.mux_address,
            channel=placement.channel,
            mpu9250_address=placement.mpu9250_address,
            asa=asa if asa is not None else (int(a[0]), int(a[1]), int(a[2])),
        )
        chip.dead = placement.index in dead_set
    return buses


def sim_bus_factory(buses: dict[int, SimI2CBus]) -> Callable[[int], SimI2CBus]:
    """A driver bus factory over ``buses``: opening reopens a closed bus; an unknown number
    raises ``FileNotFoundError`` as a missing ``/dev/i2c-N`` does."""

    def open_bus(number: int) -> SimI2CBus:
        bus = buses.get(number)
        if bus is None:
            raise FileNotFoundError(errno.ENOENT, f"no sim bus i2c-{number}")
        bus.closed = False
        return bus

    return open_bus


class WorldFieldSource:
    """Feeds emulated chips from a :class:`World`'s magnetometer frames.

    A chip's sample at ``t_s`` is the simulator's raw counts of the newest frame completed by
    then (:attr:`SimMagnetometerArray.last_counts`, already quantised, clipped and overflow-
    flagged by the simulator's AK8963 model), turned from the array axes into the chip's axes.
    With ``advance=True`` the source steps the world itself up to ``t_s`` (a standalone bench
    or test); otherwise the world's owner steps it and hands over the frames with
    :meth:`observe`. Thread-safe: the buses' worker threads call it at once.

    Parameters
    ----------
    world : World
    axes : ndarray, shape (S, 3, 3), optional
        Each chip's axis map, ``b_array = axes[i] @ b_chip`` (signed permutations; the
        driver's layout); identity if omitted.
    advance : bool
        Step the world to each requested instant.
    """

    def __init__(
        self, world: World, axes: NDArray[np.float64] | None = None, advance: bool = True
    ) -> None:
        n = world.sensors.n_sensors
        maps = np.broadcast_to(np.eye(3), (n, 3, 3)) if axes is None else np.asarray(axes)
        if maps.shape != (n, 3, 3):
            raise ValueError(f"axes: expected shape ({n}, 3, 3), got {maps.shape}")
        if not np.allclose(np.abs(maps).sum(axis=1), 1.0) or not np.allclose(
            np.abs(maps).sum(axis=2), 1.0
        ):
            raise ValueError("axes: expected signed permutation matrices")
        self.world = world
        self.advance = advance
        self._to_chip = np.rint(np.transpose(maps, (0, 2, 1))).astype(np.int64)
        self._lock = threading.Lock()
        self._frame: MagFrame | None = None
        self._counts = np.zeros((n, 3), dtype=np.int16)

    def observe(self, frames: Iterable[MagFrame]) -> None:
        """Take the newest of ``frames`` (as ``world.advance_to`` returned them)."""
        with self._lock:
            self._take(list(frames))

    def _take(self, frames: list[MagFrame]) -> None:
        counts = self.world.sensors.last_counts
        if frames and counts is not None:
            self._frame = frames[-1]
            self._counts = counts

    def __call__(self, index: int, t_s: float) -> tuple[NDArray[np.int16], bool]:
        with self._lock:
            if self.advance and t_s > self.world.t_s:
                self._take(self.world.advance_to(t_s))
            frame = self._frame
            counts = self._counts[index]
        overflow = frame is not None and bool(frame.flags[index] & SensorFlag.OVERFLOW)
        chip = (self._to_chip[index] @ counts.astype(np.int64)).astype(np.int16)
        return chip, overflow

    @property
    def frame(self) -> MagFrame | None:
        """The simulator frame the chips are currently fed from."""
        return self._frame
