"""The station configuration: which devices, with which options, validated before anything runs.

A TOML file (``capnav serve --config FILE``, ``capnav hw check --config FILE``); with no file,
the simulated station. Unknown keys are errors, so a typo cannot silently fall back to a
default. ``deploy/station.example.toml`` documents every key for the real hardware.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SimulationConfig(_Strict):
    """The simulated world behind the ``sim`` devices."""

    scenario: str = "pvc-straight"
    """A built-in scenario name or a scenario JSON file."""
    seed: int = 0
    actuation: Literal["dma", "crma", "rrma"] = "rrma"
    """Which capsule is in the tube: CRMA's is threaded."""
    pace: float = Field(default=1.0, gt=0.0)
    """Simulated seconds per real second."""


class SimArmConfig(_Strict):
    implementation: Literal["sim"] = "sim"


class URArmConfig(_Strict):
    implementation: Literal["ur"]
    host: str
    """The controller's address (RTDE on port 30004)."""
    connect_timeout_s: float = Field(default=3.0, gt=0.0)
    request_timeout_s: float = Field(default=0.5, gt=0.0)
    lookahead_s: float = Field(default=0.1, ge=0.03, le=0.2)
    """servoL lookahead time (ur_rtde: 0.03–0.2 s)."""
    gain: float = Field(default=300.0, ge=100.0, le=2000.0)
    """servoL gain (ur_rtde: 100–2000)."""


class SimRotatorConfig(_Strict):
    implementation: Literal["sim"] = "sim"


class RMDRotatorConfig(_Strict):
    implementation: Literal["rmd"]
    interface: str = "socketcan"
    """The python-can interface: ``socketcan`` on Linux, ``virtual`` for tests."""
    channel: str = "can0"
    motor_id: int = Field(default=1, ge=1, le=32)
    bitrate: int = 1_000_000
    reply_timeout_s: float = Field(default=0.05, gt=0.0)
    watchdog_ms: int = Field(default=200, ge=0, le=60_000)
    """The motor's own communication watchdog (V4 firmware, command 0xB3); 0 disarms it."""
    host_silence_s: float = Field(default=0.2, gt=0.0)
    """The host-side stop: no command for this long while moving, and capnav stops the motor."""


class SimMagnetometersConfig(_Strict):
    implementation: Literal["sim"] = "sim"
    frame_timeout_s: float = Field(default=0.5, gt=0.0)


class AK8963MagnetometersConfig(_Strict):
    implementation: Literal["ak8963"]
    layout: Path = Path("deploy/magnetometer-layout.json")
    """Each sensor's position and its bus, multiplexer and channel, and how many sensors may
    fail to answer at connect (``max_dead``)."""


ArmConfig = Annotated[SimArmConfig | URArmConfig, Field(discriminator="implementation")]
RotatorConfig = Annotated[
    SimRotatorConfig | RMDRotatorConfig, Field(discriminator="implementation")
]
MagnetometersConfig = Annotated[
    SimMagnetometersConfig | AK8963MagnetometersConfig, Field(discriminator="implementation")
]


class StationConfig(_Strict):
    """The whole station. Every section is optional; the defaults are the simulated station."""

    simulation: SimulationConfig = SimulationConfig()
    arm: ArmConfig = SimArmConfig()
    rotator: RotatorConfig = SimRotatorConfig()
    magnetometers: MagnetometersConfig = SimMagnetometersConfig()

    @property
    def simulated(self) -> bool:
        """Whether any device is simulated (then the simulation section is used)."""
        return "sim" in (
            self.arm.implementation,
            self.rotator.implementation,
            self.magnetometers.implementation,
        )


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file and the key."""


def load_config(path: Path | None) -> StationConfig:
    """Read and validate ``path`` (TOML); None gives the simulated station's defaults."""
    if path is None:
        return StationConfig()
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise ConfigError(f"{path}: no such file") from error
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from error
    return parse_config(data, str(path))


def parse_config(data: dict[str, object], source: str) -> StationConfig:
    """Validate a configuration mapping; the first problem becomes one clear line."""
    try:
        return StationConfig.model_validate(data)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise ConfigError(f"{source}: {where}: {first['msg']}") from error
