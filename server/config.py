"""The station configuration: which devices, with which options, validated before anything runs.

A TOML file (``capnav serve --config FILE``, ``capnav hw check --config FILE``); with no file,
the simulated station. Unknown keys are errors, so a typo cannot silently fall back to a
default. ``deploy/station.example.toml`` documents every key for the real hardware.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class _Strict(BaseModel):
    # NaN compares false with every limit, so a NaN patient plane would switch its check off
    # silently; an infinite age or force limit is no limit. Neither is a configuration.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


ActuationName = Literal["dma", "crma", "rrma"]
"""The paper's three actuation methods: dragging (DMA), continuous rotation (CRMA, a threaded
capsule) and reciprocal rotation (RRMA, the paper's system)."""


class NavigationConfig(_Strict):
    """How the Navigator moves the capsule."""

    actuation: ActuationName = "rrma"
    """The actuation method of every phase. RRMA is the paper's system; CRMA turns the magnet
    on continuously (motor speed mode) and needs a threaded capsule; DMA drags the capsule
    with the magnet held still."""


class SimulationConfig(_Strict):
    """The simulated world behind the ``sim`` devices."""

    scenario: str = "pvc-straight"
    """A built-in scenario name or a scenario JSON file."""
    seed: int = 0
    actuation: ActuationName | None = None
    """Which capsule is in the tube (CRMA's is threaded); unset: the one
    ``[navigation] actuation`` is made for. Set apart from it, the Navigator drives a capsule
    its method was not made for (a study of the mismatch)."""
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
    bus: Literal["none", "virtual"] = "none"
    """``virtual``: the simulated motor is a simulated RMD-L on python-can's virtual bus,
    driven by the real RMD driver, frame by frame (its e-stop is a 0x81 frame on that bus);
    ``none``: the daemon calls the simulated motor directly."""
    generation: Literal["v1", "v4"] = "v4"
    """The protocol generation the simulated RMD-L speaks on the virtual bus."""
    reply_timeout_s: float = Field(default=0.25, gt=0.0)
    """The driver's reply timeout on the virtual bus (real s). Longer than the hardware's
    0.05 s: the simulated drive answers from the daemon's own event loop, so its replies wait
    behind the daemon's work (measured: 1.4 ms median, up to 94 ms under load), which a real
    drive's do not."""
    watchdog_ms: int = Field(default=200, ge=0, le=60_000)
    """The simulated drive's communication watchdog (0xB3), as on the hardware."""
    host_silence_s: float = Field(default=0.2, gt=0.0)
    """The driver's host-side stop, as on the hardware."""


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


class ServerConfig(_Strict):
    """Where ``capnav serve`` listens, and the rates of its loops."""

    host: str = "127.0.0.1"
    """Loopback by default: exposing the daemon is a deliberate choice (deploy/daemon.md)."""
    port: int = Field(default=8000, ge=1, le=65535)
    control_rate_hz: float = Field(default=20.0, ge=10.0, le=50.0)
    """Navigator steps per second (the issue asks for at least 10 Hz)."""
    motor_rate_hz: float = Field(default=100.0, ge=20.0, le=500.0)
    """Motor state reads and command hand-over."""
    telemetry_rate_hz: float = Field(default=60.0, ge=1.0, le=120.0)
    """The broadcast tick; each client gets its own chosen rate, up to this."""
    client_queue: int = Field(default=64, ge=4, le=4096)
    """Messages a WebSocket client may have pending; older ones are dropped."""
    max_loop_rate_hz: float = Field(default=600.0, ge=50.0)
    """Ceiling on any loop's rate in REAL seconds: on a simulated clock paced N x faster, a
    500 Hz servo loop would otherwise ask for 500·N ticks per real second."""


class TokenConfig(_Strict):
    name: str = Field(min_length=1)
    role: Literal["operator", "observer"]
    token: str = Field(min_length=8)


class AuthConfig(_Strict):
    """Bearer tokens. None on a simulated station: the two development tokens of the README."""

    tokens: tuple[TokenConfig, ...] | None = None
    lease_s: float = Field(default=30.0, gt=0.0, le=3600.0)
    """How long the control lease lasts without renewal, real seconds."""


class StorageConfig(_Strict):
    """Where examinations, the audit log and the recordings go."""

    directory: Path = Path("var")
    """Holds ``capnav.sqlite3`` and ``recordings/``. No comma: an examination's recording
    parts are stored as one comma-joined list of paths."""
    record: bool = True
    """Write an MCAP recording per examination."""
    flush_s: float = Field(default=0.25, gt=0.0, le=10.0)
    """Longest time a recorded message waits in memory before it is on disk (real s)."""

    @model_validator(mode="after")
    def _no_comma_in_directory(self) -> StorageConfig:
        if "," in str(self.directory):
            raise ValueError(
                f"directory {str(self.directory)!r}: must not contain a comma (the recording "
                "parts are stored comma-joined: a comma would split a path in two)"
            )
        return self


class GeometryConfig(_Strict):
    """The station's nominal geometry (the hardware's; the simulated station has its own).

    The installer's measurements: the starting point of the actuator registration
    (``POST /api/workflow/register``), whose result the station then uses and stores.
    """

    base_position_m: tuple[float, float, float] = (0.0, 0.48, 0.12)
    """Robot base origin in the array frame, m."""
    base_yaw_deg: float = -90.0
    """Rotation of the base frame about the array z axis."""
    magnet_offset_m: float = Field(default=0.09, gt=0.0, le=0.5)
    """Magnet centre along the flange z axis, m."""
    actuator_moment_Am2: float = Field(default=67.7, gt=0.0)
    capsule_moment_Am2: float = Field(default=0.96, gt=0.0)
    sensor_noise_uT: float = Field(default=0.5, gt=0.0)
    """Per-axis noise used until a background capture measures it."""
    start_direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """The lumen's direction at the entry (the operator's knowledge); start_insertion may
    override it."""


class SafetyConfig(_Strict):
    """The supervisor's limits and watchdogs. Every [A] here is a conservative first choice."""

    patient_plane_z_m: float | None = None
    """Top of the patient (array frame, m). None: 0.10 m on the hardware; on the simulated
    station 10 mm above the highest point of the tube's wall."""
    min_patient_clearance_m: float = Field(default=0.005, ge=0.0)
    """Gap kept between the actuator sphere's surface and the patient plane."""
    actuator_radius_m: float = Field(default=0.025, gt=0.0)
    min_capsule_distance_m: float = Field(default=0.10, gt=0.0)
    """Closest actuator-centre to capsule-estimate distance."""
    max_force_N: float = Field(default=0.5, gt=0.0)
    """Largest possible dipole force on the capsule at the commanded distance,
    3·µ0·|m_a|·|m_c| / (2π d⁴) (the aligned-on-axis maximum)."""
    max_speed_m_s: float = Field(default=0.05, gt=0.0, le=0.25)
    """Actuator setpoint speed limit (the arm's own cap is 0.25 m/s)."""
    max_accel_m_s2: float = Field(default=0.5, gt=0.0, le=2.0)
    max_axis_rate_rad_s: float = Field(default=0.5, gt=0.0, le=1.0)
    """How fast the actuator's shaft may turn (the UR5's own cap here is 1 rad/s)."""
    arm_reach_m: float | None = Field(default=None, gt=0.0)
    """Flange distance from the base origin: None takes the arm's (UR5 0.85 m)."""
    arm_min_reach_m: float | None = Field(default=None, ge=0.0)
    """Closest flange distance from the base origin: None takes the arm's."""
    frame_age_s: float = Field(default=0.15, gt=0.0)
    """Newest magnetometer frame older than this: safe stop (sensor loss)."""
    localization_loss_s: float = Field(default=1.0, gt=0.0)
    """Without a usable estimate while moving: hold at once, safe stop after this long."""
    min_quality: float = Field(default=0.2, ge=0.0, le=1.0)
    """An estimate below this quality counts as no estimate."""
    device_stale_s: float = Field(default=0.25, gt=0.0)
    """Arm or motor state older than this: a lost connection."""
    host_stall_s: float = Field(default=0.05, gt=0.0)
    """Watchdog ticks this much farther apart than their period mean the event loop (or the
    machine under it) was away for the excess: no loop ran, the sensors' and devices'
    included, so the ages of the frames and of the arm's and motor's state leave that time
    out (:class:`server.daemon.safety.StallLedger`). Measured on the 2-vCPU VM: pauses of the
    whole machine of up to 170 ms, which latched a "sensor loss" a few seconds after
    `make run`, idle. In simulated seconds, like every time here."""
    max_host_stall_s: float = Field(default=0.5, gt=0.0)
    """A single stall this long is itself a safe stop (the station went unsupervised), and
    no age is discounted by more: a device that is really gone is found at most this much
    later than its limit, however often the host stalls. While moving the limit is also
    ``frame_age_s``: the capsule and the turning magnet do not pause with the host."""
    max_missed_control: int = Field(default=5, ge=1)
    """Consecutive missed control deadlines before a safe stop."""
    jog_deadman_s: float = Field(default=0.3, gt=0.0, le=2.0)
    """A jog not renewed within this long stops (the API asks clients to resend every
    0.25 s)."""

    @model_validator(mode="after")
    def _reach_in_order(self) -> SafetyConfig:
        low, high = self.arm_min_reach_m, self.arm_reach_m
        if low is not None and high is not None and low >= high:
            raise ValueError(f"arm_min_reach_m ({low}) must be below arm_reach_m ({high})")
        return self

    @model_validator(mode="after")
    def _stall_limits_in_order(self) -> SafetyConfig:
        if self.host_stall_s >= self.max_host_stall_s:
            raise ValueError(
                f"host_stall_s ({self.host_stall_s}) must be below max_host_stall_s "
                f"({self.max_host_stall_s})"
            )
        return self


class StationConfig(_Strict):
    """The whole station. Every section is optional; the defaults are the simulated station."""

    simulation: SimulationConfig = SimulationConfig()
    navigation: NavigationConfig = NavigationConfig()
    arm: ArmConfig = SimArmConfig()
    rotator: RotatorConfig = SimRotatorConfig()
    magnetometers: MagnetometersConfig = SimMagnetometersConfig()
    server: ServerConfig = ServerConfig()
    auth: AuthConfig = AuthConfig()
    storage: StorageConfig = StorageConfig()
    geometry: GeometryConfig = GeometryConfig()
    safety: SafetyConfig = SafetyConfig()

    @property
    def simulated_capsule(self) -> ActuationName:
        """The actuation the simulated capsule is made for: ``[simulation] actuation``, or
        unset, ``[navigation] actuation``."""
        return self.simulation.actuation or self.navigation.actuation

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
