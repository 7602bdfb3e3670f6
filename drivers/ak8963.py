"""Register-level driver of one AK8963 magnetometer (the one inside an MPU-9250) on an I2C bus.

The sequence, after the AK8963 register map (ref peers_protocols §2c; RM-MPU-9250A-00):

1. optionally open the MPU-9250's bypass, so that the AK8963 appears at 0x0C on the segment
   (:meth:`AK8963.setup_mpu9250_bypass`: WHO_AM_I 0x75 = 0x71, wake, I2C master off, BYPASS_EN);
2. :meth:`~AK8963.probe`: WIA (0x00) must read 0x48;
3. :meth:`~AK8963.read_asa`: power-down, fuse-ROM mode, read ASAX..ASAZ (0x10–0x12),
   power-down. The sensitivity adjustment is Hadj = H × ((ASA − 128) × 0.5 / 128 + 1);
4. :meth:`~AK8963.start_continuous_16bit_100hz`: CNTL1 = 0x16 (BIT = 16-bit output,
   0.15 µT/LSB; MODE = continuous measurement 2, 100 Hz);
5. :meth:`~AK8963.read`: ST1, HXL..HZH, ST2 in one 8-byte block from 0x02. ST1.DRDY says a new
   sample is there, ST1.DOR that one was skipped since the last read, ST2.HOFL that the sum of
   the axes overflowed (the data are invalid). Reading ST2 ends the read cycle: the chip
   protects the data registers from ST1/data access until ST2 is read, so a driver that
   skipped ST2 would see the same sample forever.

Every mode change goes through power-down, and each CNTL1 write is read back: that checks it
took (a chip stuck in power-down is caught at once) and spaces mode changes by one more
transaction (≈ 0.15 ms at 400 kHz with the host's overhead), which covers the datasheet's
100 µs minimum between modes without a sleep.

Each public operation first selects the sensor's mux channel, so a sensor object is correct
whatever else happened on the bus. All calls block (run them in the bus's worker thread).
Errors: a bus failure becomes :class:`~drivers.errors.DriverConnectionError`, a wrong answer
:class:`~drivers.errors.DriverProtocolError`, both naming bus, mux and channel.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import NoReturn

import numpy as np
from numpy.typing import NDArray

from drivers.errors import DriverConnectionError, DriverProtocolError
from drivers.i2c import I2CBus, MuxSelector

AK8963_ADDRESS = 0x0C
"""[S] fixed 7-bit address of the AK8963 inside an MPU-9250."""
WIA_VALUE = 0x48
"""[S] the AK8963's device id (WIA, register 0x00)."""
MPU9250_WHO_AM_I_VALUE = 0x71
"""[S] MPU-9250 WHO_AM_I (0x75). (An MPU-9255 answers 0x73; it is not accepted.)"""


class Reg(IntEnum):
    """AK8963 registers."""

    WIA = 0x00
    INFO = 0x01
    ST1 = 0x02
    HXL = 0x03
    HXH = 0x04
    HYL = 0x05
    HYH = 0x06
    HZL = 0x07
    HZH = 0x08
    ST2 = 0x09
    CNTL1 = 0x0A
    CNTL2 = 0x0B
    ASTC = 0x0C
    I2CDIS = 0x0F
    ASAX = 0x10
    ASAY = 0x11
    ASAZ = 0x12


class Mode(IntEnum):
    """CNTL1 MODE[3:0]."""

    POWER_DOWN = 0x0
    SINGLE = 0x1
    CONTINUOUS_1 = 0x2
    """8 Hz."""
    EXTERNAL_TRIGGER = 0x4
    CONTINUOUS_2 = 0x6
    """100 Hz."""
    SELF_TEST = 0x8
    FUSE_ROM = 0xF


class MPU9250Reg(IntEnum):
    """The MPU-9250 registers the bypass setup touches."""

    INT_PIN_CFG = 0x37
    USER_CTRL = 0x6A
    PWR_MGMT_1 = 0x6B
    WHO_AM_I = 0x75


CNTL1_BIT_16 = 0x10
"""CNTL1.BIT: 1 = 16-bit output (0.15 µT/LSB), 0 = 14-bit (0.6 µT/LSB)."""
CNTL1_CONTINUOUS_16BIT_100HZ = CNTL1_BIT_16 | Mode.CONTINUOUS_2
"""0x16, as PX4's ``AK8963_CONTINUOUS_16BIT``."""
CNTL2_SRST = 0x01
ST1_DRDY = 0x01
ST1_DOR = 0x02
ST2_HOFL = 0x08
ST2_BITM = 0x10
INT_PIN_CFG_BYPASS_EN = 0x02
USER_CTRL_I2C_MST_EN = 0x20
PWR_MGMT_1_WAKE_AUTO_CLOCK = 0x01
"""SLEEP = 0, CLKSEL = 1 (the PLL when ready, else the internal oscillator)."""

LSB_16BIT_T = 0.15e-6
"""[S] tesla per count at 16-bit output."""
LSB_14BIT_T = 0.6e-6
"""[S] tesla per count at 14-bit output."""
MAX_COUNTS = 32760
"""[S] the data registers' range, ±32760 counts (±4912 µT at 16 bit)."""
DATA_BLOCK_LENGTH = 8
"""ST1, HXL..HZH, ST2."""

_DATA = struct.Struct("<hhh")


def sensitivity_factor(asa: NDArray[np.integer] | tuple[int, int, int]) -> NDArray[np.float64]:
    """The fuse-ROM sensitivity adjustment, ``(ASA − 128) × 0.5 / 128 + 1`` per axis.

    Parameters
    ----------
    asa : array_like of int, shape (3,)
        ASAX, ASAY, ASAZ (0–255).

    Returns
    -------
    ndarray, shape (3,)
        Factors (0.5 … 1.498) to multiply the raw counts with.
    """
    values = np.asarray(asa)
    if values.shape != (3,) or not np.issubdtype(values.dtype, np.integer):
        raise ValueError(f"asa: expected 3 integers, got {asa!r}")
    if ((values < 0) | (values > 0xFF)).any():
        raise ValueError(f"asa: expected bytes 0..255, got {values.tolist()}")
    out: NDArray[np.float64] = (values.astype(np.float64) - 128.0) * 0.5 / 128.0 + 1.0
    return out


@dataclass(frozen=True)
class SensorAddress:
    """Where one AK8963 sits: bus, optional mux channel, its address and its MPU-9250."""

    bus: int
    """N of ``/dev/i2c-N`` (or the simulated bus's number)."""
    mux_address: int | None = None
    """The TCA9548A in front of it (0x70–0x77), or None if it sits on the trunk."""
    channel: int | None = None
    """Mux channel 0–7 (None without a mux)."""
    address: int = AK8963_ADDRESS
    mpu9250_address: int | None = None
    """The MPU-9250 whose bypass must be opened first (0x68/0x69), or None."""

    def __post_init__(self) -> None:
        if (self.mux_address is None) != (self.channel is None):
            raise ValueError("mux_address, channel: give both or neither")
        if self.mux_address is not None and not 0x70 <= self.mux_address <= 0x77:
            raise ValueError(f"mux_address: expected 0x70..0x77, got {self.mux_address!r}")
        if self.channel is not None and not 0 <= self.channel <= 7:
            raise ValueError(f"channel: expected 0..7, got {self.channel!r}")
        if not 0 <= self.address <= 0x7F:
            raise ValueError(f"address: expected a 7-bit address, got {self.address!r}")
        if self.mpu9250_address is not None and self.mpu9250_address not in (0x68, 0x69):
            raise ValueError(f"mpu9250_address: expected 0x68 or 0x69, got {self.mpu9250_address}")

    def __str__(self) -> str:
        where = f"i2c-{self.bus}"
        if self.mux_address is not None:
            where += f" mux 0x{self.mux_address:02X} ch {self.channel}"
        return f"{where} AK8963 0x{self.address:02X}"


@dataclass(frozen=True, slots=True)
class AK8963Reading:
    """One data block as the chip gave it, with the sensitivity adjustment applied."""

    raw: tuple[int, int, int]
    """HX, HY, HZ as the registers hold them (int16 counts, chip axes)."""
    adjusted: tuple[float, float, float]
    """``raw × sensitivity`` (Hadj), counts."""
    st1: int
    st2: int

    @property
    def data_ready(self) -> bool:
        """ST1.DRDY: a sample not read before."""
        return bool(self.st1 & ST1_DRDY)

    @property
    def overrun(self) -> bool:
        """ST1.DOR: at least one sample was skipped since the previous read."""
        return bool(self.st1 & ST1_DOR)

    @property
    def overflow(self) -> bool:
        """ST2.HOFL: the magnetic sensor overflowed; the data are invalid."""
        return bool(self.st2 & ST2_HOFL)

    @property
    def sixteen_bit(self) -> bool:
        """ST2.BITM: the data are 16-bit (0.15 µT/LSB), else 14-bit (0.6 µT/LSB)."""
        return bool(self.st2 & ST2_BITM)

    @property
    def lsb_T(self) -> float:
        """Tesla per count of this reading (from ST2.BITM)."""
        return LSB_16BIT_T if self.sixteen_bit else LSB_14BIT_T

    @property
    def field_T(self) -> NDArray[np.float64]:
        """(3,) the adjusted field in the chip's axes, T."""
        return np.asarray(self.adjusted, dtype=np.float64) * self.lsb_T


class AK8963:
    """One AK8963 on a bus, behind an optional TCA9548A channel and MPU-9250.

    Parameters
    ----------
    bus : I2CBus
        The segment's bus (shared with the other sensors on it; one thread uses it).
    where : SensorAddress
        Where the sensor sits; used for routing and in every error message.
    selector : MuxSelector, optional
        The bus's mux state, shared by all sensors of the bus (needed when several muxes share
        one bus). A private one is made if omitted.

    Attributes
    ----------
    asa : tuple of int or None
        The fuse-ROM adjustment bytes once :meth:`read_asa` has run.
    sensitivity : ndarray, shape (3,)
        Per-axis factors applied by :meth:`read`; ones until :meth:`read_asa` has run.
    """

    def __init__(self, bus: I2CBus, where: SensorAddress, selector: MuxSelector | None = None):
        self.bus = bus
        self.where = where
        self.selector = selector if selector is not None else MuxSelector(bus)
        self.asa: tuple[int, int, int] | None = None
        self.sensitivity: NDArray[np.float64] = np.ones(3)
        self._factors = (1.0, 1.0, 1.0)

    # ------------------------------------------------------------------ bus access
    def _io_error(self, what: str, error: Exception) -> NoReturn:
        raise DriverConnectionError(f"{what}: {error}", device=str(self.where)) from error

    def select(self) -> None:
        """Route the bus to this sensor's mux channel (or close the muxes for a trunk sensor).

        Raises
        ------
        DriverConnectionError
            The mux did not acknowledge.
        """
        try:
            self.selector.select(self.where.mux_address, self.where.channel)
        except (OSError, DriverConnectionError) as error:
            self._io_error("mux channel select failed", error)

    def _read(self, addr: int, reg: int) -> int:
        try:
            return self.bus.read_byte_data(addr, reg)
        except (OSError, DriverConnectionError) as error:
            self._io_error(f"read of 0x{addr:02X} register 0x{reg:02X} failed", error)

    def _write(self, addr: int, reg: int, value: int) -> None:
        try:
            self.bus.write_byte_data(addr, reg, value)
        except (OSError, DriverConnectionError) as error:
            self._io_error(f"write of 0x{addr:02X} register 0x{reg:02X} failed", error)

    def _block(self, reg: int, n: int) -> list[int]:
        try:
            data = self.bus.read_i2c_block_data(self.where.address, reg, n)
        except (OSError, DriverConnectionError) as error:
            self._io_error(f"block read of {n} bytes from 0x{reg:02X} failed", error)
        if len(data) != n:
            raise DriverProtocolError(
                f"block read from 0x{reg:02X} returned {len(data)} bytes, expected {n}",
                device=str(self.where),
            )
        return data

    def _set_mode(self, cntl1: int) -> None:
        self._write(self.where.address, Reg.CNTL1, cntl1)
        back = self._read(self.where.address, Reg.CNTL1)
        if back != cntl1:
            raise DriverProtocolError(
                f"CNTL1 reads 0x{back:02X} after writing 0x{cntl1:02X} "
                "(sensor stuck in power-down or reset?)",
                device=str(self.where),
            )

    # ------------------------------------------------------------------ setup
    def setup_mpu9250_bypass(self) -> None:
        """Make the AK8963 reachable through its MPU-9250: check WHO_AM_I, wake the chip,
        turn its I2C master off and set BYPASS_EN.

        Raises
        ------
        ValueError
            The sensor's address has no MPU-9250.
        DriverProtocolError
            WHO_AM_I is not 0x71.
        DriverConnectionError
            The MPU-9250 did not acknowledge.
        """
        mpu = self.where.mpu9250_address
        if mpu is None:
            raise ValueError(f"{self.where}: no MPU-9250 address in the layout")
        self.select()
        who = self._read(mpu, MPU9250Reg.WHO_AM_I)
        if who != MPU9250_WHO_AM_I_VALUE:
            raise DriverProtocolError(
                f"MPU-9250 at 0x{mpu:02X} answers WHO_AM_I 0x{who:02X}, "
                f"expected 0x{MPU9250_WHO_AM_I_VALUE:02X}",
                device=str(self.where),
            )
        self._write(mpu, MPU9250Reg.PWR_MGMT_1, PWR_MGMT_1_WAKE_AUTO_CLOCK)
        # Read-modify-write: USER_CTRL and INT_PIN_CFG hold other settings we leave alone.
        user_ctrl = self._read(mpu, MPU9250Reg.USER_CTRL)
        self._write(mpu, MPU9250Reg.USER_CTRL, user_ctrl & ~USER_CTRL_I2C_MST_EN & 0xFF)
        pin_cfg = self._read(mpu, MPU9250Reg.INT_PIN_CFG)
        self._write(mpu, MPU9250Reg.INT_PIN_CFG, pin_cfg | INT_PIN_CFG_BYPASS_EN)

    def probe(self) -> int:
        """Check that an AK8963 answers: WIA must be 0x48.

        Returns
        -------
        int
            The INFO register (device information, for the logs).

        Raises
        ------
        DriverProtocolError
            WIA is wrong (another device at 0x0C, or a bad channel).
        DriverConnectionError
            Nothing acknowledged.
        """
        self.select()
        wia = self._read(self.where.address, Reg.WIA)
        if wia != WIA_VALUE:
            raise DriverProtocolError(
                f"WIA reads 0x{wia:02X}, expected 0x{WIA_VALUE:02X} (not an AK8963?)",
                device=str(self.where),
            )
        return self._read(self.where.address, Reg.INFO)

    def read_asa(self) -> tuple[int, int, int]:
        """Read the fuse-ROM sensitivity bytes and keep them for :meth:`read`.

        Leaves the chip powered down.

        Returns
        -------
        tuple of int
            ASAX, ASAY, ASAZ.
        """
        self.select()
        self._set_mode(Mode.POWER_DOWN)
        self._set_mode(Mode.FUSE_ROM)
        data = self._block(Reg.ASAX, 3)
        self._set_mode(Mode.POWER_DOWN)
        asa = (data[0], data[1], data[2])
        self.asa = asa
        self.sensitivity = sensitivity_factor(asa)
        self.sensitivity.setflags(write=False)
        self._factors = (
            float(self.sensitivity[0]),
            float(self.sensitivity[1]),
            float(self.sensitivity[2]),
        )
        return asa

    def start_continuous_16bit_100hz(self) -> None:
        """Power down, then CNTL1 = 0x16 (16-bit, continuous mode 2 at 100 Hz).

        Raises
        ------
        DriverProtocolError
            CNTL1 did not take the mode.
        """
        self.select()
        self._set_mode(Mode.POWER_DOWN)
        self._set_mode(CNTL1_CONTINUOUS_16BIT_100HZ)

    def power_down(self) -> None:
        """CNTL1 = power-down (no readback: this runs at shutdown, best effort)."""
        self.select()
        self._write(self.where.address, Reg.CNTL1, Mode.POWER_DOWN)

    def soft_reset(self) -> None:
        """CNTL2.SRST: every register back to its reset value (power-down)."""
        self.select()
        self._write(self.where.address, Reg.CNTL2, CNTL2_SRST)

    # ------------------------------------------------------------------ hot path
    def read(self) -> AK8963Reading:
        """Select the channel and read ST1, HX..HZ, ST2 in one block (ends the read cycle).

        Costs two transactions: the mux write (2 bytes) and the 11-byte block read.

        Raises
        ------
        DriverConnectionError
            The mux or the sensor did not acknowledge.
        DriverProtocolError
            The block came back short.
        """
        self.select()
        data = self._block(Reg.ST1, DATA_BLOCK_LENGTH)
        hx, hy, hz = _DATA.unpack(bytes(data[1:7]))
        fx, fy, fz = self._factors
        return AK8963Reading(
            raw=(hx, hy, hz), adjusted=(hx * fx, hy * fy, hz * fz), st1=data[0], st2=data[7]
        )
