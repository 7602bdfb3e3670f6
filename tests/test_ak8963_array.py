"""The AK8963 array on simulated buses: the layout file, per-sensor timestamps on parallel
buses, the bus-timing model's sweep time, dead and failing sensors, DOR/HOFL flags, re-arming,
axis maps and a run fed by the simulated world."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from drivers.ak8963_array import (
    DEFAULT_LAYOUT_PATH,
    AK8963Array,
    LayoutError,
    MagnetometerLayout,
    load_layout,
    parse_layout,
)
from drivers.errors import DeviceFaultError, DriverConnectionError, DriverStateError
from drivers.protocols import DeviceState, MagnetometerArray
from drivers.registry import implementation
from drivers.types import SensorFlag
from simulators.environments import load_scenario
from simulators.i2c_device import (
    I2CTiming,
    SimBusClock,
    SimI2CBus,
    WorldFieldSource,
    build_sim_buses,
    sim_bus_factory,
)
from simulators.magnetometers import grid_layout
from simulators.parameters import SensorParams
from simulators.world import Actuation, World

LSB_T = 0.15e-6
LAYOUT = load_layout(DEFAULT_LAYOUT_PATH)


def _source(index: int, t_s: float) -> tuple[NDArray[np.int16], bool]:
    """A distinct, constant reading per sensor (counts after adjustment, chip axes)."""
    return np.array([100 + index, -50 - 2 * index, 3000], dtype=np.int16), False


def _station(
    layout: MagnetometerLayout = LAYOUT, dead: tuple[int, ...] = (), source: Any = _source
) -> tuple[AK8963Array, dict[int, SimI2CBus], SimBusClock]:
    clock = SimBusClock()
    buses = build_sim_buses(layout.sensors, source, clock, dead=dead)
    return AK8963Array(clock, layout, sim_bus_factory(buses)), buses, clock


def _chip(buses: dict[int, SimI2CBus], index: int) -> Any:
    bus = LAYOUT.sensors[index].bus
    return buses[bus].sensors[index]


def _layout_data(**changes: Any) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(Path(DEFAULT_LAYOUT_PATH).read_text(encoding="utf-8"))
    data.update(changes)
    return data


# ---------------------------------------------------------------------------- layout


def test_the_layout_file_matches_the_simulators_grid() -> None:
    grid = grid_layout(SensorParams())
    assert LAYOUT.n_sensors == grid.n_sensors == 80
    np.testing.assert_allclose(LAYOUT.positions_m, grid.positions_m, atol=1e-12)
    buses = LAYOUT.buses()
    assert len(buses) == 10
    for sensors in buses.values():
        indices = [s.index for s in sensors]
        # One simulator bus (column) per layout bus, read in the simulator's slot order.
        assert len(set(grid.bus[indices].tolist())) == 1
        assert grid.slot[indices].tolist() == list(range(8))
        assert [s.channel for s in sensors] == list(range(8))
        assert {s.mux_address for s in sensors} == {0x70}
        assert {s.mpu9250_address for s in sensors} == {0x68}
    np.testing.assert_array_equal(LAYOUT.axes, np.broadcast_to(np.eye(3), (80, 3, 3)))


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"schema": "other/1"}, "schema"),
        ({"colour": "red"}, "colour"),
        ({"max_dead": 80}, "max_dead"),
        ({"rate_hz": 200}, "rate_hz"),
        ({"defaults": {"axes": ["+x", "+y", "-z"]}}, "mirror image"),
        ({"defaults": {"axes": ["+x", "+x", "+z"]}}, "same way"),
        ({"defaults": {"mpu9250": "0x6A"}}, "mpu9250_address"),
    ],
)
def test_a_bad_layout_names_the_field(change: dict[str, Any], field: str) -> None:
    with pytest.raises(LayoutError, match=field):
        parse_layout(_layout_data(**change), "test.json")


def test_a_layout_with_two_sensors_on_one_channel_is_refused() -> None:
    data = _layout_data()
    data["sensors"][1] = {**data["sensors"][1], "bus": 1}
    with pytest.raises(LayoutError, match=r"index 1.*shares bus 1 mux 112 channel 0"):
        parse_layout(data, "test.json")


def test_the_registry_names_this_class_and_it_is_a_magnetometer_array() -> None:
    assert implementation("magnetometers", "ak8963") is AK8963Array
    array, _, _ = _station()
    assert isinstance(array, MagnetometerArray)


# ---------------------------------------------------------------------------- sweeps


@pytest.mark.asyncio
async def test_a_dead_sensor_is_flagged_and_the_others_read_their_values() -> None:
    array, buses, _ = _station(dead=(41,))
    try:
        info = await array.connect()
        assert info.details["alive"] == "79/80" and info.details["dead"] == "41"
        await array.enable()
        frame = await array.read_frame()
    finally:
        await array.disconnect()
    assert frame.flags[41] == SensorFlag.DEAD
    others = np.arange(80) != 41
    assert np.all(frame.flags[others] == SensorFlag.VALID)
    np.testing.assert_array_equal(frame.B_T[41], 0.0)
    # Each chip holds round(counts / factor); the driver's Hadj gives back counts to within
    # half a raw count times the factor.
    expected = np.array([_source(i, 0.0)[0] for i in range(80)], dtype=float)
    factor = np.array([_chip(buses, i).factor for i in range(80)])
    error = np.abs(frame.B_T / LSB_T - expected)[others]
    assert np.all(error <= 0.5 * factor[others] + 1e-9)
    assert array.asa[41].tolist() == [-1, -1, -1]
    np.testing.assert_array_equal(array.asa[0], _chip(buses, 0).asa)


@pytest.mark.asyncio
async def test_timestamps_are_per_sensor_and_advance_along_each_bus() -> None:
    array, _, _ = _station()
    timing = I2CTiming()
    try:
        await array.connect()
        await array.enable()
        frames = [await array.read_frame() for _ in range(3)]
    finally:
        await array.disconnect()
    for frame in frames:
        for sensors in LAYOUT.buses().values():
            t = frame.sample_t_s[[s.index for s in sensors]]
            # Each reading on a bus is stamped one sensor read later than the one before it,
            # the first one read after the sweep started.
            np.testing.assert_allclose(np.diff(t), timing.sensor_read_s, rtol=1e-9)
            np.testing.assert_allclose(t[0] - frame.t_s, timing.sensor_read_s, rtol=1e-9)
        # The buses run in parallel: the same slot on every bus is read at the same time.
        by_slot = frame.sample_t_s.reshape(8, 10)
        np.testing.assert_allclose(by_slot - by_slot[:, :1], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff([f.t_s for f in frames]), 0.01, rtol=1e-9)
    assert array.stats.missed_sweeps == 0


def _model_sensor_read_s() -> float:
    """The bus model's cost of one sensor, written out: a 2-byte mux write and an 11-byte
    block read with a repeated start, at 9 bits a byte, 400 kHz, 2 framing bits per
    transaction and 100 µs of host overhead per transaction."""
    select = (2 * 9 + 2) / 400e3 + 100e-6  # 150 µs
    block = (11 * 9 + 2 + 1) / 400e3 + 100e-6  # 355 µs
    return select + block


@pytest.mark.asyncio
async def test_80_sensors_on_10_parallel_buses_sweep_within_10_ms() -> None:
    array, _, _ = _station()
    try:
        await array.connect()
        await array.enable()
        frame = await array.read_frame()
    finally:
        await array.disconnect()
    sweep_s = float(frame.sample_t_s.max() - frame.t_s)
    assert sweep_s == pytest.approx(8 * _model_sensor_read_s(), rel=1e-9)  # 4.04 ms
    assert sweep_s < 0.010
    assert array.stats.last_sweep_s == pytest.approx(sweep_s)


@pytest.mark.asyncio
async def test_one_bus_cannot_sweep_at_100_hz() -> None:
    """64 sensors (8 muxes × 8 channels, the most one bus can address in bypass) on one bus
    already take three sweep periods; 80 would need 80 × 0.505 ms = 40 ms."""
    entries = [
        {
            "index": 8 * m + c,
            "position_mm": [0.0, 0.0, 0.0],
            "bus": 1,
            "mux": 0x70 + m,
            "channel": c,
        }
        for m in range(8)
        for c in range(8)
    ]
    data = {
        "schema": "capnav.magnetometer-layout/1",
        "max_dead": 0,
        "defaults": {"mpu9250": "0x68"},
        "sensors": entries,
    }
    layout = parse_layout(data, "one-bus")
    array, buses, _ = _station(layout)
    try:
        await array.connect()
        await array.enable()
        frames = [await array.read_frame() for _ in range(2)]
    finally:
        await array.disconnect()
    sweep_s = float(frames[0].sample_t_s.max() - frames[0].t_s)
    # Switching to another mux first closes the one open: 8 extra 2-byte writes a sweep
    # (the first closes 0x77, left open by the sweep before).
    closes = 8 * ((2 * 9 + 2) / 400e3 + 100e-6)
    assert sweep_s == pytest.approx(64 * _model_sensor_read_s() + closes, rel=1e-9)
    assert sweep_s > 0.010
    assert 80 * _model_sensor_read_s() > 0.010
    assert buses[1].contentions == 0
    # Late sweeps skip their missed slots instead of bunching up: each 33.5 ms sweep runs
    # over three 10 ms slots, so the next starts on the fourth.
    assert frames[1].t_s - frames[0].t_s == pytest.approx(0.04, rel=1e-9)
    assert array.stats.missed_sweeps == 2 * 3


@pytest.mark.asyncio
async def test_a_sensor_that_stops_answering_is_dead_for_that_frame_only() -> None:
    array, buses, _ = _station()
    try:
        await array.connect()
        await array.enable()
        await array.read_frame()
        _chip(buses, 23).dead = True
        failed = await array.read_frame()
        _chip(buses, 23).dead = False
        recovered = await array.read_frame()
        stats = array.stats
    finally:
        await array.disconnect()
    assert failed.flags[23] == SensorFlag.DEAD
    assert np.count_nonzero(failed.flags == SensorFlag.VALID) == 79
    assert recovered.flags[23] & SensorFlag.VALID
    assert stats.read_errors[23] == 1 and stats.read_errors.sum() == 1
    # The failed read was still stamped, in its place on the bus.
    bus = [s.index for s in LAYOUT.buses()[LAYOUT.sensors[23].bus]]
    assert np.all(np.diff(failed.sample_t_s[bus]) > 0)


@pytest.mark.asyncio
async def test_too_many_dead_sensors_at_connect_fail_the_connection() -> None:
    array, _, _ = _station(dead=tuple(range(9)))
    with pytest.raises(DriverConnectionError, match=r"9 of 80 sensors do not answer"):
        await array.connect()
    assert array.state is DeviceState.DISCONNECTED


@pytest.mark.asyncio
async def test_losing_two_buses_mid_run_faults_the_array() -> None:
    array, buses, _ = _station()
    try:
        await array.connect()
        await array.enable()
        buses[3].failed = buses[4].failed = True
        with pytest.raises(DeviceFaultError, match="16 of 80 sensors dead"):
            await array.read_frame()
        assert array.state is DeviceState.FAULT and array.fault_reason
        with pytest.raises(DriverStateError, match="fault"):
            await array.read_frame()
        buses[3].failed = buses[4].failed = False
        await array.disable()
        assert array.state is DeviceState.CONNECTED and array.fault_reason is None
        await array.enable()
        assert np.all((await array.read_frame()).flags & SensorFlag.VALID)
        await array.disconnect()
        assert array.state is DeviceState.DISCONNECTED and buses[3].closed
        # A fresh connect opens the buses again and starts from zeroed counters.
        assert (await array.connect()).details["alive"] == "80/80"
        assert array.stats.read_errors.sum() == 0
    finally:
        await array.disconnect()
    assert array.state is DeviceState.DISCONNECTED


@pytest.mark.asyncio
async def test_read_frame_needs_enable() -> None:
    array, _, _ = _station()
    try:
        with pytest.raises(DriverStateError, match="disconnected"):
            await array.read_frame()
        await array.connect()
        with pytest.raises(DriverStateError, match="connected"):
            await array.read_frame()
    finally:
        await array.disconnect()


@pytest.mark.asyncio
async def test_dor_and_missing_drdy_follow_the_chips_own_sample_rate() -> None:
    """A chip 30 % fast produces two samples in some sweep periods (DOR), one 30 % slow
    produces none in some (no DRDY: not VALID, the registers' old value)."""
    array, buses, _ = _station()
    _chip(buses, 12).odr_error = 0.3
    _chip(buses, 57).odr_error = -0.3
    try:
        await array.connect()
        await array.enable()
        frames = [await array.read_frame() for _ in range(20)]
        stats = array.stats
    finally:
        await array.disconnect()
    flags = np.array([f.flags for f in frames])
    fast, slow = flags[:, 12], flags[:, 57]
    assert np.all(fast & SensorFlag.VALID)
    # 20 periods at 130 Hz hold 26 samples: about 6 sweeps see two (±1 for the phase).
    assert 5 <= np.count_nonzero(fast & SensorFlag.DATA_OVERRUN) <= 7
    # 20 periods at 70 Hz hold 14 samples: about 6 sweeps see none.
    empty = np.count_nonzero((slow & SensorFlag.VALID) == 0)
    assert 5 <= empty <= 7 and stats.no_data[57] == empty
    assert stats.rearms[57] == 0  # never three misses in a row at 70 Hz
    stale = [k for k in range(1, 20) if not slow[k] & SensorFlag.VALID]
    for k in stale:
        np.testing.assert_array_equal(frames[k].B_T[57], frames[k - 1].B_T[57])
    others = np.delete(flags, [12, 57], axis=1)
    assert np.all(others == SensorFlag.VALID)


@pytest.mark.asyncio
async def test_hofl_marks_the_reading_unusable() -> None:
    array, buses, _ = _station()
    _chip(buses, 30).force_overflow = True
    try:
        await array.connect()
        await array.enable()
        frame = await array.read_frame()
        stats = array.stats
    finally:
        await array.disconnect()
    assert frame.flags[30] == SensorFlag.VALID | SensorFlag.OVERFLOW
    assert not frame.usable[30] and frame.usable.sum() == 79
    assert stats.overflows[30] == 1


@pytest.mark.asyncio
async def test_a_sensor_stuck_in_power_down_is_re_armed_and_never_valid() -> None:
    array, buses, _ = _station()
    try:
        await array.connect()
        _chip(buses, 66).stuck_power_down = True
        await array.enable()  # logs that sensor 66 did not start; not fatal
        frames = [await array.read_frame() for _ in range(6)]
        stats = array.stats
    finally:
        await array.disconnect()
    assert all(f.flags[66] == 0 for f in frames)  # answers, but nothing new: neither VALID nor DEAD
    assert stats.rearms[66] == 2  # after sweeps 3 and 6
    assert stats.read_errors[66] == 3  # the failed start and the two failed re-arms


@pytest.mark.asyncio
async def test_the_axis_map_turns_chip_axes_into_the_array_frame() -> None:
    data = _layout_data()
    # A board with its accelerometer arrows along the array axes: the AK8963's X is +y, its Y
    # is +x and its Z is −z.
    data["sensors"][7] = {**data["sensors"][7], "axes": ["+y", "+x", "-z"]}
    layout = parse_layout(data, "axes.json")
    clock = SimBusClock()
    value = np.array([128, 256, 512], np.int16)
    buses = build_sim_buses(layout.sensors, lambda i, t: (value, False), clock, asa=(128, 128, 128))
    array = AK8963Array(clock, layout, sim_bus_factory(buses))
    try:
        await array.connect()
        await array.enable()
        frame = await array.read_frame()
    finally:
        await array.disconnect()
    np.testing.assert_allclose(frame.B_T[7] / LSB_T, [256, 128, -512])
    np.testing.assert_allclose(frame.B_T[6] / LSB_T, [128, 256, 512])


def _world(dead: tuple[int, ...] = ()) -> World:
    scenario = load_scenario("tube-no1")
    sensors = dataclasses.replace(scenario.sensors, dead=dead)
    return World(dataclasses.replace(scenario, sensors=sensors), Actuation.RRMA, seed=5)


def _turned_layout() -> MagnetometerLayout:
    data = _layout_data()
    for k in (0, 44, 79):
        data["sensors"][k] = {**data["sensors"][k], "axes": ["+y", "+x", "-z"]}
    return parse_layout(data, "turned.json")


@pytest.mark.asyncio
async def test_a_run_fed_by_the_simulated_world_reads_the_simulators_values() -> None:
    world = _world(dead=(3,))
    layout = _turned_layout()
    # The world's owner steps it and hands the frames over, so every chip of a sweep is fed
    # from the same simulator frame.
    source = WorldFieldSource(world, axes=layout.axes, advance=False)
    clock = SimBusClock()
    buses = build_sim_buses(layout.sensors, source, clock, dead=world.scenario.sensors.dead)
    array = AK8963Array(clock, layout, sim_bus_factory(buses))
    factor = np.array([buses[s.bus].sensors[s.index].factor for s in layout.sensors])
    # The ASA round trip costs at most half a raw count times the factor, per chip axis,
    # which the axis map moves to the array axis it points along.
    bound = 0.5 * np.abs(np.einsum("sij,sj->si", layout.axes, factor)) * LSB_T + 1e-15
    ok = np.arange(80) != 3
    try:
        await array.connect()
        await array.enable()
        for k in range(3):
            source.observe(world.advance_to(0.05 * (k + 1)))
            sim = source.frame
            assert sim is not None
            frame = await array.read_frame()
            assert frame.flags[3] == SensorFlag.DEAD and sim.flags[3] == SensorFlag.DEAD
            assert np.all(frame.flags[ok] == sim.flags[ok])
            assert np.all(np.abs(frame.B_T - sim.B_T)[ok] <= bound[ok])
    finally:
        await array.disconnect()


def test_the_world_source_steps_the_world_and_maps_to_chip_axes() -> None:
    world = _world()
    layout = _turned_layout()
    source = WorldFieldSource(world, axes=layout.axes)
    counts, overflow = source(44, 0.1)
    assert world.t_s >= 0.1 - 1e-9
    raw = world.sensors.last_counts
    assert raw is not None and source.frame is not None
    # Chip X points along +y, Y along +x, Z along −z: chip = (b_y, b_x, −b_z).
    assert counts.tolist() == [raw[44, 1], raw[44, 0], -raw[44, 2]]
    assert counts.dtype == np.int16
    assert overflow == bool(source.frame.flags[44] & SensorFlag.OVERFLOW)
    assert source(0, 0.1)[0].tolist() == [raw[0, 1], raw[0, 0], -raw[0, 2]]
    assert source(1, 0.1)[0].tolist() == raw[1].tolist()
    with pytest.raises(ValueError, match="axes"):
        WorldFieldSource(world, axes=np.ones((80, 3, 3)))
