"""Devices built from the station configuration, through the driver registry.

The simulated devices share one :class:`~simulators.station.SimStation` on a paced
:class:`~simulators.clock.SimClock`; the real ones run on the host's :class:`RealClock`.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.clock import Clock, RealClock
from drivers.protocols import Arm, MagnetometerArray, Rotator
from drivers.registry import implementation
from server.config import (
    AK8963MagnetometersConfig,
    RMDRotatorConfig,
    SimRotatorConfig,
    StationConfig,
    URArmConfig,
)
from simulators.clock import SimClock
from simulators.environments import load_scenario
from simulators.station import SimStation
from simulators.world import Actuation


@dataclass
class StationDevices:
    """The three devices of a station, and the simulated world behind them if any."""

    arm: Arm
    rotator: Rotator
    magnetometers: MagnetometerArray
    clock: Clock
    sim: SimStation | None = None
    peers: list[Any] = field(default_factory=list)
    """Simulated peers on a bus (a :class:`~simulators.rmd_device.SimRMDDevice`), started
    before the devices connect and closed after they disconnect."""


def build_sim_station(config: StationConfig) -> SimStation:
    """The simulated world the ``sim`` devices share, on a clock paced as configured, with
    the capsule :attr:`~server.config.StationConfig.simulated_capsule` names."""
    simulation = config.simulation
    return SimStation(
        load_scenario(simulation.scenario),
        SimClock(pace=simulation.pace),
        seed=simulation.seed,
        actuation=Actuation(config.simulated_capsule),
    )


def build_devices(config: StationConfig) -> StationDevices:
    """Instantiate (not connect) the configured devices.

    Raises
    ------
    drivers.errors.DriverUnavailableError
        If an implementation cannot be used here (a vendor library missing, for example).
    ValueError
        If real and simulated devices are mixed: they would run on different clocks.
    """
    kinds = {
        config.arm.implementation,
        config.rotator.implementation,
        config.magnetometers.implementation,
    }
    if "sim" in kinds and len(kinds) > 1:
        raise ValueError(
            "arm, rotator, magnetometers: mixing simulated and real devices is not supported "
            f"(got {config.arm.implementation}, {config.rotator.implementation}, "
            f"{config.magnetometers.implementation}); use capnav hw check to test one device"
        )
    if "sim" in kinds:
        sim = build_sim_station(config)
        peers: list[Any] = []
        rotator_options = config.rotator
        assert isinstance(rotator_options, SimRotatorConfig)
        if rotator_options.bus == "virtual":
            rotator, drive = build_rotator_on_virtual_bus(sim, rotator_options)
            peers.append(drive)
        else:
            rotator = implementation("rotator", "sim")(sim)
        return StationDevices(
            arm=implementation("arm", "sim")(sim),
            rotator=rotator,
            magnetometers=implementation("magnetometers", "sim")(
                sim,
                frame_timeout_s=config.magnetometers.frame_timeout_s,  # type: ignore[union-attr]
            ),
            clock=sim.clock,
            sim=sim,
            peers=peers,
        )
    clock = RealClock()
    return StationDevices(
        arm=build_arm(config.arm, clock),  # type: ignore[arg-type]
        rotator=build_rotator(config.rotator, clock),  # type: ignore[arg-type]
        magnetometers=build_magnetometers(config.magnetometers, clock),  # type: ignore[arg-type]
        clock=clock,
    )


_bus_numbers = itertools.count()


def build_rotator_on_virtual_bus(sim: SimStation, options: SimRotatorConfig) -> tuple[Any, Any]:
    """The real RMD driver and a simulated RMD-L driving the world's motor, on a virtual bus.

    The channel is unique to this process and station (python-can's virtual buses are
    process-wide by channel name). Returns ``(driver, simulated drive)``; the drive must be
    started (on the running loop) before the driver connects.
    """
    from simulators.rmd_device import SimRMDDevice

    channel = f"capnav-sim-{os.getpid()}-{next(_bus_numbers)}"
    drive = SimRMDDevice(
        channel,
        options.generation,
        sim.clock,
        params=sim.world.motor_params,
        motor=sim.world.motor,
        advance_to=sim.advance,
        state_t=lambda: sim.world.t_s,
    )
    sim.motor_drive = drive
    driver = build_rotator(
        RMDRotatorConfig(
            implementation="rmd",
            interface="virtual",
            channel=channel,
            reply_timeout_s=options.reply_timeout_s,
            watchdog_ms=options.watchdog_ms,
            host_silence_s=options.host_silence_s,
        ),
        sim.clock,
    )
    return driver, drive


def build_arm(options: URArmConfig, clock: Clock) -> Any:
    return implementation("arm", options.implementation)(
        options.host,
        lookahead_s=options.lookahead_s,
        gain=options.gain,
        connect_timeout_s=options.connect_timeout_s,
        request_timeout_s=options.request_timeout_s,
        clock=clock,
    )


def build_rotator(options: RMDRotatorConfig, clock: Clock) -> Any:
    return implementation("rotator", options.implementation)(
        options.channel,
        interface=options.interface,
        motor_id=options.motor_id,
        bitrate=options.bitrate,
        reply_timeout_s=options.reply_timeout_s,
        watchdog_ms=options.watchdog_ms,
        host_silence_s=options.host_silence_s,
        clock=clock,
    )


def build_magnetometers(options: AK8963MagnetometersConfig, clock: Clock) -> Any:
    return implementation("magnetometers", options.implementation)(clock, layout=options.layout)


def hardware_device_from_env(role: str, value: str) -> Any:
    """A real device named by an environment variable, for the hardware contract suites.

    ``arm``: the controller's host; ``rotator``: ``channel[:motor_id]`` on SocketCAN;
    ``magnetometers``: the layout file.
    """
    clock = RealClock()
    if role == "arm":
        return build_arm(URArmConfig(implementation="ur", host=value), clock)
    if role == "rotator":
        channel, _, motor_id = value.partition(":")
        return build_rotator(
            RMDRotatorConfig(
                implementation="rmd",
                channel=channel,
                motor_id=int(motor_id or 1),
                # The contract lets one command run for a second without re-sending it.
                host_silence_s=2.0,
            ),
            clock,
        )
    if role == "magnetometers":
        layout = AK8963MagnetometersConfig(implementation="ak8963", layout=Path(value))
        return build_magnetometers(layout, clock)
    raise ValueError(f"role: expected arm, rotator or magnetometers, got {role!r}")
