"""The I2C bus seam under the magnetometer drivers, its Linux implementation, and TCA9548A muxes.

:class:`I2CBus` is the handful of SMBus calls the AK8963 driver needs. It is shaped like
``smbus2.SMBus`` (positional arguments, the same names and results), so a raw ``SMBus``, the
simulated bus of :mod:`simulators.i2c_device` and :class:`LinuxI2CBus` all satisfy it. Every
call blocks until the transfer is done (a few hundred µs at 400 kHz): callers run each bus in
its own worker thread, never on the event loop.

Errors: a device that does not acknowledge, or a failing adapter, raises ``OSError`` from a raw
``SMBus`` (errno ``EREMOTEIO``/``ENXIO``/``EIO``) and from the simulator;
:class:`LinuxI2CBus` converts that to :class:`~drivers.errors.DriverConnectionError` naming the
bus and the address. Users of the protocol accept both (the AK8963 driver converts again, adding
the mux channel).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Protocol

from drivers.errors import DriverConnectionError, DriverUnavailableError

log = logging.getLogger(__name__)

SMBUS_BLOCK_MAX = 32
"""The longest SMBus block transfer, bytes (I2C_SMBUS_BLOCK_MAX; smbus2 enforces it)."""
TCA9548A_ADDRESSES = range(0x70, 0x78)
"""The eight addresses a TCA9548A can take (A2..A0 straps)."""
TCA9548A_CHANNELS = 8


class I2CBus(Protocol):
    """One I2C segment as seen from the host (blocking calls; see the module docstring).

    Addresses are 7-bit (0x00–0x7F), registers and values bytes.
    """

    def write_byte_data(self, addr: int, reg: int, value: int, /) -> None:
        """Write ``value`` to register ``reg`` of the device at ``addr``."""
        ...

    def read_byte_data(self, addr: int, reg: int, /) -> int:
        """Read register ``reg`` of the device at ``addr``."""
        ...

    def read_i2c_block_data(self, addr: int, reg: int, n: int, /) -> list[int]:
        """Read ``n`` (1–32) consecutive registers from ``reg`` in one transaction (write the
        register, repeated start, read ``n`` bytes), as the device auto-increments."""
        ...

    def write_byte(self, addr: int, value: int, /) -> None:
        """Write one byte with no register (a TCA9548A's channel mask)."""
        ...

    def close(self) -> None:
        """Release the bus; calling it twice is harmless."""
        ...


class LinuxI2CBus:
    """``/dev/i2c-N`` through smbus2 (the ``i2c-dev`` kernel module; see ``deploy/i2c.md``).

    The bus clock (400 kHz for this array) is set by the adapter's driver or device tree, not
    here. Linux adapters time out a stuck transfer themselves (typically 1 s), so no call blocks
    forever.

    Parameters
    ----------
    bus_number : int
        N of ``/dev/i2c-N``.
    smbus_factory : callable, optional
        Opens bus N and returns an ``smbus2.SMBus``-like object; ``smbus2.SMBus`` by default
        (imported here, lazily, so the simulated station needs no smbus2).

    Raises
    ------
    DriverUnavailableError
        smbus2 is not installed.
    DriverConnectionError
        The device node is missing or cannot be opened (module not loaded, no permission).
    """

    def __init__(self, bus_number: int, smbus_factory: Callable[[int], Any] | None = None) -> None:
        if not isinstance(bus_number, int) or bus_number < 0:
            raise ValueError(f"bus_number: expected a non-negative integer, got {bus_number!r}")
        self.bus_number = bus_number
        self.name = f"i2c-{bus_number}"
        if smbus_factory is None:
            try:
                import smbus2
            except ImportError as error:
                raise DriverUnavailableError("smbus2 is not installed", device=self.name) from error
            smbus_factory = smbus2.SMBus
        try:
            self._bus: Any = smbus_factory(bus_number)
        except OSError as error:
            raise DriverConnectionError(
                f"cannot open /dev/{self.name}: {error.strerror or error} "
                "(is the i2c-dev module loaded and the node readable? see deploy/i2c.md)",
                device=self.name,
            ) from error
        self._closed = False

    def _fail(self, what: str, addr: int, error: OSError) -> DriverConnectionError:
        return DriverConnectionError(
            f"{what} at address 0x{addr:02X} failed: {error.strerror or error}", device=self.name
        )

    def write_byte_data(self, addr: int, reg: int, value: int, /) -> None:
        _check_args(addr, reg, value)
        try:
            self._bus.write_byte_data(addr, reg, value)
        except OSError as error:
            raise self._fail(f"write of register 0x{reg:02X}", addr, error) from error

    def read_byte_data(self, addr: int, reg: int, /) -> int:
        _check_args(addr, reg)
        try:
            return int(self._bus.read_byte_data(addr, reg))
        except OSError as error:
            raise self._fail(f"read of register 0x{reg:02X}", addr, error) from error

    def read_i2c_block_data(self, addr: int, reg: int, n: int, /) -> list[int]:
        _check_args(addr, reg)
        if not 1 <= n <= SMBUS_BLOCK_MAX:
            raise ValueError(f"n: expected 1..{SMBUS_BLOCK_MAX} bytes, got {n!r}")
        try:
            data = self._bus.read_i2c_block_data(addr, reg, n)
        except OSError as error:
            raise self._fail(f"block read of {n} bytes from 0x{reg:02X}", addr, error) from error
        return [int(b) for b in data]

    def write_byte(self, addr: int, value: int, /) -> None:
        _check_args(addr, 0, value)
        try:
            self._bus.write_byte(addr, value)
        except OSError as error:
            raise self._fail(f"write of 0x{value:02X}", addr, error) from error

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._bus.close()
        except OSError as error:
            # Closing a file descriptor can only fail if it is already gone; nothing to undo.
            log.warning("%s: close failed: %s", self.name, error)

    def __repr__(self) -> str:
        return f"LinuxI2CBus({self.bus_number})"


class MuxSelector:
    """Routes one bus to one channel of its TCA9548A multiplexers.

    A TCA9548A connects its downstream channels whose bits are set in its control register
    (one byte, written with no register address). Several muxes can share a bus (0x70–0x77);
    two channels enabled at once would put two AK8963s on 0x0C, so selecting a channel on one
    mux first closes the mux used before.

    The mask is written on every :meth:`select`, even if unchanged: a mux that browned out
    forgets it, and the write costs only two bytes.
    """

    def __init__(self, bus: I2CBus) -> None:
        self.bus = bus
        self._open_mux: int | None = None

    def select(self, mux_address: int | None, channel: int | None) -> None:
        """Connect ``channel`` (0–7) of the mux at ``mux_address``; ``None`` for a sensor on
        the trunk (closes any open mux).

        Raises whatever the bus raises (``OSError`` or ``DriverConnectionError``); a mux the
        failed write may have opened is closed by the next select of another mux.
        """
        if self._open_mux is not None and self._open_mux != mux_address:
            self.bus.write_byte(self._open_mux, 0x00)
            self._open_mux = None
        if mux_address is not None:
            if channel is None or not 0 <= channel < TCA9548A_CHANNELS:
                raise ValueError(f"channel: expected 0..7 behind a mux, got {channel!r}")
            # Recorded before the write: if it fails half-way the mux may be open, and the
            # next select on another mux must close it.
            self._open_mux = mux_address
            self.bus.write_byte(mux_address, 1 << channel)

    def release(self) -> None:
        """Close the open mux, if any (best effort at shutdown; errors propagate)."""
        if self._open_mux is not None:
            mux, self._open_mux = self._open_mux, None
            self.bus.write_byte(mux, 0x00)


def _check_args(addr: int, reg: int, value: int = 0) -> None:
    if not 0 <= addr <= 0x7F:
        raise ValueError(f"addr: expected a 7-bit address 0x00..0x7F, got {addr!r}")
    if not 0 <= reg <= 0xFF:
        raise ValueError(f"reg: expected a byte 0x00..0xFF, got {reg!r}")
    if not 0 <= value <= 0xFF:
        raise ValueError(f"value: expected a byte 0x00..0xFF, got {value!r}")
