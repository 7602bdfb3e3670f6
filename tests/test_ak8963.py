"""The AK8963 register-level driver on the simulated I2C bus: WIA, fuse-ROM ASA and the
sensitivity adjustment, the 16-bit continuous mode, ST1/ST2 (DRDY, DOR, HOFL), mux routing,
the MPU-9250 bypass, a dead sensor, and LinuxI2CBus's error conversion."""

from __future__ import annotations

import errno
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from drivers.ak8963 import AK8963, SensorAddress, sensitivity_factor
from drivers.errors import DriverConnectionError, DriverProtocolError
from drivers.i2c import LinuxI2CBus, MuxSelector
from simulators.i2c_device import EmulatedAK8963, SimBusClock, SimI2CBus

SAMPLE_S = 0.01  # the chip's 100 Hz continuous mode 2


def _const(counts: tuple[int, int, int], overflow: bool = False) -> Any:
    value = np.array(counts, dtype=np.int16)
    return lambda index, t_s: (value, overflow)


class RecordingBus:
    """Passes every call through to a bus and records it (name, arguments)."""

    def __init__(self, bus: SimI2CBus) -> None:
        self.bus = bus
        self.calls: list[tuple[Any, ...]] = []

    def write_byte_data(self, addr: int, reg: int, value: int, /) -> None:
        self.calls.append(("write_byte_data", addr, reg, value))
        self.bus.write_byte_data(addr, reg, value)

    def read_byte_data(self, addr: int, reg: int, /) -> int:
        self.calls.append(("read_byte_data", addr, reg))
        return self.bus.read_byte_data(addr, reg)

    def read_i2c_block_data(self, addr: int, reg: int, n: int, /) -> list[int]:
        self.calls.append(("read_i2c_block_data", addr, reg, n))
        return self.bus.read_i2c_block_data(addr, reg, n)

    def write_byte(self, addr: int, value: int, /) -> None:
        self.calls.append(("write_byte", addr, value))
        self.bus.write_byte(addr, value)

    def close(self) -> None:
        self.bus.close()


def _one_sensor(
    source: Any = None, asa: tuple[int, int, int] = (176, 177, 165), mpu: bool = False
) -> tuple[SimBusClock, SimI2CBus, EmulatedAK8963, AK8963]:
    clock = SimBusClock()
    bus = SimI2CBus(3, clock)
    chip = bus.add_ak8963(
        7,
        source or _const((100, -200, 300)),
        mux_address=0x70,
        channel=5,
        mpu9250_address=0x68 if mpu else None,
        asa=asa,
    )
    where = SensorAddress(bus=3, mux_address=0x70, channel=5, mpu9250_address=0x68 if mpu else None)
    return clock, bus, chip, AK8963(bus, where)


def _started(source: Any = None, asa: tuple[int, int, int] = (176, 177, 165)) -> Any:
    clock, bus, chip, sensor = _one_sensor(source, asa)
    sensor.probe()
    sensor.read_asa()
    sensor.start_continuous_16bit_100hz()
    return clock, bus, chip, sensor


def test_probe_accepts_wia_0x48_and_returns_info() -> None:
    _, _, chip, sensor = _one_sensor()
    assert sensor.probe() == chip.info


def test_a_wrong_wia_is_a_protocol_error_naming_bus_mux_and_channel() -> None:
    _, _, chip, sensor = _one_sensor()
    chip.wia = 0x49
    with pytest.raises(DriverProtocolError, match=r"i2c-3 mux 0x70 ch 5.*WIA reads 0x49"):
        sensor.probe()


def test_sensitivity_factor_follows_the_datasheet_formula() -> None:
    # Hadj = H × ((ASA − 128) × 0.5 / 128 + 1), evaluated by hand:
    # ASA 0 → −64/128 + 1 = 0.5; 128 → 1; 255 → 63.5/128 + 1 = 1.49609375.
    np.testing.assert_array_equal(sensitivity_factor((0, 128, 255)), [0.5, 1.0, 1.49609375])
    with pytest.raises(ValueError, match="asa"):
        sensitivity_factor((0, 128, 256))
    with pytest.raises(ValueError, match="asa"):
        sensitivity_factor((1, 2))  # type: ignore[arg-type]


def test_asa_is_read_in_fuse_rom_mode_and_applied_to_every_reading() -> None:
    # Factors by hand: (200 − 128) × 0.5 / 128 + 1 = 1.28125; (100 − 128) × 0.5 / 128 + 1
    # = 0.890625; 128 → 1. The chip stores counts / factor, rounded: 1281 / 1.28125 =
    # 999.80 → 1000; −891 / 0.890625 = −1000.42 → −1000; 500 stays 500.
    clock, bus, chip, sensor = _one_sensor(_const((1281, -891, 500)), asa=(200, 100, 128))
    recorder = RecordingBus(bus)
    sensor.bus = recorder
    sensor.selector = MuxSelector(recorder)
    assert sensor.read_asa() == (200, 100, 128)
    np.testing.assert_array_equal(sensor.sensitivity, [1.28125, 0.890625, 1.0])
    # The mode sequence: power-down, fuse ROM, the 3-byte ASA block, power-down.
    cntl1_writes = [c[3] for c in recorder.calls if c[:3] == ("write_byte_data", 0x0C, 0x0A)]
    assert cntl1_writes == [0x00, 0x0F, 0x00]
    assert ("read_i2c_block_data", 0x0C, 0x10, 3) in recorder.calls
    assert chip.cntl1 == 0x00 and chip.violations == []

    sensor.start_continuous_16bit_100hz()
    clock.advance_to(clock.now() + SAMPLE_S)
    reading = sensor.read()
    assert reading.raw == (1000, -1000, 500)
    assert reading.adjusted == (1000 * 1.28125, -1000 * 0.890625, 500.0)
    np.testing.assert_allclose(reading.field_T, np.array(reading.adjusted) * 0.15e-6)


def test_continuous_mode_writes_cntl1_0x16_after_power_down() -> None:
    _, bus, chip, sensor = _one_sensor()
    recorder = RecordingBus(bus)
    sensor.bus = recorder
    sensor.selector = MuxSelector(recorder)
    sensor.start_continuous_16bit_100hz()
    cntl1_writes = [c[3] for c in recorder.calls if c[:3] == ("write_byte_data", 0x0C, 0x0A)]
    assert cntl1_writes == [0x00, 0x16]
    assert chip.cntl1 == 0x16 and chip.violations == []


def test_a_sensor_stuck_in_power_down_is_caught_by_the_readback() -> None:
    _, _, chip, sensor = _one_sensor()
    chip.stuck_power_down = True
    with pytest.raises(DriverProtocolError, match=r"CNTL1 reads 0x00 after writing 0x16"):
        sensor.start_continuous_16bit_100hz()


def test_one_read_is_a_mux_select_and_one_8_byte_block_from_st1() -> None:
    clock, bus, _, sensor = _started()
    recorder = RecordingBus(bus)
    sensor.bus = recorder
    sensor.selector = MuxSelector(recorder)
    clock.advance_to(clock.now() + SAMPLE_S)
    sensor.read()
    assert recorder.calls == [("write_byte", 0x70, 1 << 5), ("read_i2c_block_data", 0x0C, 0x02, 8)]


def test_drdy_is_set_once_per_new_sample_and_dor_when_one_was_skipped() -> None:
    counter = iter(range(1, 1000))

    def rising(index: int, t_s: float) -> tuple[NDArray[np.int16], bool]:
        return np.array([next(counter), 0, 0], dtype=np.int16), False

    clock, _, chip, sensor = _started(rising, asa=(128, 128, 128))
    assert not sensor.read().data_ready  # nothing sampled yet
    clock.advance_to(clock.now() + SAMPLE_S)
    fresh = sensor.read()
    assert fresh.data_ready and not fresh.overrun and not fresh.overflow and fresh.sixteen_bit
    again = sensor.read()
    assert not again.data_ready and not again.overrun
    assert again.raw == fresh.raw  # the registers keep the last sample
    clock.advance_to(clock.now() + 2.5 * SAMPLE_S)  # two samples land, the first is lost
    late = sensor.read()
    assert late.data_ready and late.overrun
    assert late.raw[0] == fresh.raw[0] + 1  # the source is asked for the newest sample only
    after = sensor.read()
    assert not after.overrun  # reading ST2 cleared it
    assert chip.violations == []


def test_hofl_is_reported_from_st2() -> None:
    clock, _, _, sensor = _started(_const((32760, 32760, 32760), overflow=True))
    clock.advance_to(clock.now() + SAMPLE_S)
    reading = sensor.read()
    assert reading.data_ready and reading.overflow

    clock2, _, chip2, sensor2 = _started()
    chip2.force_overflow = True
    clock2.advance_to(clock2.now() + SAMPLE_S)
    assert sensor2.read().overflow


def test_reading_st2_ends_the_data_protected_cycle() -> None:
    """Why the driver reads ST1..ST2 in one block: without ST2 the chip keeps its data."""
    counter = iter(range(1, 1000))

    def rising(index: int, t_s: float) -> tuple[NDArray[np.int16], bool]:
        return np.array([next(counter), 0, 0], dtype=np.int16), False

    clock, bus, _, _ = _started(rising, asa=(128, 128, 128))
    clock.advance_to(clock.now() + SAMPLE_S)
    assert bus.read_byte_data(0x0C, 0x02) & 0x01  # ST1: DRDY, data latched
    first = bus.read_byte_data(0x0C, 0x03)
    clock.advance_to(clock.now() + 3 * SAMPLE_S)
    assert bus.read_byte_data(0x0C, 0x03) == first  # still the latched sample
    bus.read_byte_data(0x0C, 0x09)  # ST2 releases it
    assert bus.read_byte_data(0x0C, 0x02) == 0x03  # DRDY and DOR: samples were skipped
    assert bus.read_byte_data(0x0C, 0x03) == first + 1


def test_reads_through_the_mux_reach_the_chosen_channel_only() -> None:
    clock = SimBusClock()
    bus = SimI2CBus(2, clock)
    chips = [
        bus.add_ak8963(
            c, _const((1000 * (c + 1), 0, 0)), 0x70, c, mpu9250_address=None, asa=(128,) * 3
        )
        for c in range(8)
    ]
    selector = MuxSelector(bus)
    sensors = [AK8963(bus, SensorAddress(2, 0x70, c), selector) for c in range(8)]
    for s in sensors:
        s.start_continuous_16bit_100hz()
    clock.advance_to(clock.now() + SAMPLE_S)
    reading = sensors[5].read()
    assert bus.mux(0x70).mask == 1 << 5
    assert reading.raw[0] == 6000
    assert [c.block_reads for c in chips] == [0, 0, 0, 0, 0, 1, 0, 0]


def test_two_muxes_on_one_bus_never_have_channels_open_together() -> None:
    clock = SimBusClock()
    bus = SimI2CBus(2, clock)
    bus.add_ak8963(0, _const((1, 0, 0)), 0x70, 2, mpu9250_address=None, asa=(128,) * 3)
    bus.add_ak8963(1, _const((2, 0, 0)), 0x71, 2, mpu9250_address=None, asa=(128,) * 3)
    selector = MuxSelector(bus)
    a = AK8963(bus, SensorAddress(2, 0x70, 2), selector)
    b = AK8963(bus, SensorAddress(2, 0x71, 2), selector)
    a.start_continuous_16bit_100hz()
    b.start_continuous_16bit_100hz()
    clock.advance_to(clock.now() + SAMPLE_S)
    assert (a.read().raw[0], b.read().raw[0], a.read().raw[0]) == (1, 2, 1)
    assert bus.contentions == 0
    assert bus.mux(0x71).mask == 0 and bus.mux(0x70).mask == 1 << 2
    # Without the selector's care (a second selector that does not know about 0x70) two
    # AK8963s answer 0x0C at once: that is the fault the selector prevents.
    AK8963(bus, SensorAddress(2, 0x71, 2), MuxSelector(bus)).select()
    with pytest.raises(DriverConnectionError, match="2 devices answer"):
        a.read()  # its selector believes 0x70 is the only open mux


def test_mpu9250_bypass_exposes_the_ak8963() -> None:
    _, _, chip, sensor = _one_sensor(mpu=True)
    assert chip.mpu is not None
    chip.mpu.regs[0x6A] = 0x20 | 0x40  # I2C master on, FIFO on (must be kept)
    with pytest.raises(DriverConnectionError, match="Errno 121"):
        sensor.probe()  # hidden behind the MPU-9250's I2C master
    sensor.setup_mpu9250_bypass()
    assert chip.mpu.bypass_open and chip.mpu.awake
    assert chip.mpu.regs[0x6A] == 0x40
    assert sensor.probe() == chip.info


def test_a_wrong_who_am_i_is_a_protocol_error() -> None:
    _, _, chip, sensor = _one_sensor(mpu=True)
    assert chip.mpu is not None
    chip.mpu.who_am_i = 0x70
    with pytest.raises(DriverProtocolError, match="WHO_AM_I 0x70"):
        sensor.setup_mpu9250_bypass()


def test_a_dead_sensor_raises_a_connection_error_naming_its_place() -> None:
    _, _, chip, sensor = _started()
    chip.dead = True
    with pytest.raises(DriverConnectionError, match=r"i2c-3 mux 0x70 ch 5") as info:
        sensor.read()
    assert isinstance(info.value.__cause__, OSError)
    assert info.value.__cause__.errno == errno.EREMOTEIO


def test_a_dead_mux_fails_the_select() -> None:
    _, bus, _, sensor = _started()
    bus.mux(0x70).dead = True
    with pytest.raises(DriverConnectionError, match="mux channel select failed"):
        sensor.read()


def test_linux_bus_on_a_missing_device_node_raises_a_connection_error() -> None:
    with pytest.raises(DriverConnectionError, match=r"i2c-99.*/dev/i2c-99"):
        LinuxI2CBus(99)


def test_linux_bus_converts_os_errors_and_carries_the_driver() -> None:
    """The real smbus path with the simulator standing in for the kernel's SMBus."""
    clock = SimBusClock()
    sim = SimI2CBus(4, clock)
    sim.add_ak8963(0, _const((10, 20, 30)), 0x70, 1, mpu9250_address=0x68, asa=(128,) * 3)
    bus = LinuxI2CBus(4, smbus_factory=lambda n: sim)
    with pytest.raises(DriverConnectionError, match=r"i2c-4: read of register 0x00 at .*0x0C"):
        bus.read_byte_data(0x0C, 0x00)  # no mux channel open
    with pytest.raises(ValueError, match="addr"):
        bus.read_byte_data(0x80, 0x00)
    with pytest.raises(ValueError, match=r"n: expected 1\.\.32"):
        bus.read_i2c_block_data(0x0C, 0x02, 33)
    sensor = AK8963(bus, SensorAddress(4, 0x70, 1, mpu9250_address=0x68))
    sensor.setup_mpu9250_bypass()
    sensor.probe()
    sensor.read_asa()
    sensor.start_continuous_16bit_100hz()
    clock.advance_to(clock.now() + SAMPLE_S)
    assert sensor.read().raw == (10, 20, 30)
    bus.close()
    bus.close()
    assert sim.closed
