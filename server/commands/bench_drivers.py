"""``capnav bench drivers``: the driver-level figures of issue 5.

- the RMD motor command round trip on python-can's virtual bus, both protocol generations;
- the 80-sensor AK8963 sweep over the emulated register-level I2C buses, in the bus-timing
  model's time (10 buses in parallel, 400 kHz), against the 10 ms of a 100 Hz frame.
"""

from __future__ import annotations

import asyncio
import statistics
from typing import Any

import numpy as np

from drivers.ak8963_array import DEFAULT_LAYOUT_PATH, AK8963Array, load_layout
from drivers.rmd_bench import bench_round_trip
from simulators.i2c_device import I2CTiming, SimBusClock, build_sim_buses, sim_bus_factory


def _constant_source(index: int, t_s: float) -> tuple[np.ndarray, bool]:
    return np.array([100, -50, 3000], dtype=np.int16), False


async def _sweeps(frames: int) -> dict[str, Any]:
    layout = load_layout(DEFAULT_LAYOUT_PATH)
    clock = SimBusClock()
    buses = build_sim_buses(layout.sensors, _constant_source, clock)
    array = AK8963Array(clock, layout, sim_bus_factory(buses))
    await array.connect()
    await array.enable()
    spans = []
    try:
        for _ in range(frames):
            frame = await array.read_frame()
            spans.append(float(frame.sample_t_s.max() - frame.t_s))
    finally:
        await array.disconnect()
    return {
        "sensors": layout.n_sensors,
        "buses": len({s.bus for s in layout.sensors}),
        "sweep_ms_median": round(statistics.median(spans) * 1e3, 3),
        "sweep_ms_max": round(max(spans) * 1e3, 3),
        "single_bus_sweep_ms_model": round(I2CTiming().sweep_s(layout.n_sensors) * 1e3, 3),
        "frame_budget_ms": 10.0,
    }


def bench_drivers(round_trips: int = 2000, frames: int = 200) -> dict[str, Any]:
    return {
        "schema": "capnav.bench.drivers/1",
        "rmd_round_trip": {g: bench_round_trip(round_trips, g) for g in ("v1", "v4")},
        "ak8963_sweep": asyncio.run(_sweeps(frames)),
    }
