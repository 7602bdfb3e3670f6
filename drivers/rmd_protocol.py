"""The GYEMS / MyActuator RMD-L CAN protocol, both generations, as pure encode/decode functions.

Two incompatible generations share one frame format: CAN 2.0A, 1 Mbit/s, DLC 8, little-endian,
requests to ``0x140 + id`` (id 1..32), ``DATA[0]`` the command byte, echoed in the reply.

``"v1"`` — GYEMS "RMD servo motor control protocol (CAN BUS) V1.61" / V2.x
    Replies on the request id ``0x140 + id``. 0x92 carries the multi-turn angle as a signed
    56-bit value in D1..D7; 0x9C carries a raw single-turn encoder count; 0x9A has one error
    byte (bit 0 low voltage, bit 3 over-temperature); 0x9B clears errors; 0x88 resumes after
    0x81. No communication watchdog, no version command.
``"v4"`` — MyActuator "Motor Motion Protocol V4.2" (driver V3)
    Replies on ``0x240 + id``. 0x92 carries int32 in D4..D7; 0x9C carries the output angle in
    whole degrees; 0x9A has a 16-bit errorState; 0xB3 arms the communication-interruption
    protection; 0xB2 reads the firmware date; 0xB5 the model. No 0x9B and no 0x88.

Units and sign (the one place)
------------------------------
Everything crossing this module's API is SI (rad, rad/s, A, V, °C). The protocol counts angles
and speeds positive **clockwise** looking at the output-shaft face (V1.61: 0x92 "positive =
CW"; V4.2 0x94: the angle "increases clockwise"). capnav counts them positive
**counter-clockwise** about the shaft, i.e. right-handed about the axis pointing out of the
shaft face. So every angle and speed is negated on the wire: ``protocol = PROTOCOL_SIGN × api``
with :data:`PROTOCOL_SIGN` = −1, applied only by :func:`_to_centideg` and :func:`_from_centideg`
and their speed twins here. If a motor turns the wrong way on the bench, this constant is the
one thing to change.

Host side: ``encode_*`` requests and ``decode_*`` replies. Device side (the simulator):
``decode_*_request`` and ``encode_*_reply``. Decoders raise
:class:`~drivers.errors.DriverProtocolError` for a frame the protocol does not allow; encoders
raise ``ValueError`` for a value the frame cannot carry (host side) or saturate to the field's
range (device side, as a motor reports what fits).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Final, Literal

from drivers.errors import DriverProtocolError

Generation = Literal["v1", "v4"]
GENERATIONS: Final[tuple[Generation, ...]] = ("v1", "v4")

REQUEST_BASE_ID: Final = 0x140
"""Single-motor requests go to ``0x140 + id`` in both generations."""
V1_REPLY_BASE_ID: Final = 0x140
"""GYEMS V1.x replies on the request id."""
V4_REPLY_BASE_ID: Final = 0x240
"""MyActuator V4.x replies on ``0x240 + id``."""
MOTOR_IDS: Final = range(1, 33)
FRAME_LENGTH: Final = 8

PROTOCOL_SIGN: Final = -1
"""Wire angle/speed = PROTOCOL_SIGN × capnav angle/speed (CW-positive wire, CCW-positive API)."""

V1_CURRENT_A_PER_LSB: Final = 33.0 / 2048.0
"""V1.61 0x9C iq: −2048..2048 ≙ −33..33 A (RMD-L; model dependent)."""
V4_CURRENT_A_PER_LSB: Final = 0.01
"""V4.2 0x9C iq: 0.01 A/LSB."""
V1_ENCODER_COUNTS: Final = 1 << 14
"""V1.61 0x9C encoder: 14-bit single-turn count on the RMD-L (16-bit on some models)."""


class Command(IntEnum):
    """Command bytes (``DATA[0]``) used here."""

    MOTOR_OFF = 0x80
    """Torque off; clears the running state (V1: also the multi-turn angle). Reply = echo."""
    MOTOR_STOP = 0x81
    """Stop and hold; keeps the closed-loop mode. Reply = echo."""
    MOTOR_RUN = 0x88
    """V1 only: resume after 0x81. Reply = echo."""
    READ_MULTI_TURN_ANGLE = 0x92
    READ_STATUS_1 = 0x9A
    """Temperature, voltage, error flags."""
    CLEAR_ERRORS = 0x9B
    """V1 only: clear the error flags; replies in the 0x9A layout."""
    READ_STATUS_2 = 0x9C
    """Temperature, torque current, speed, angle/encoder."""
    SPEED = 0xA2
    """Speed closed loop, int32 0.01 dps/LSB; replies in the 0x9C layout."""
    POSITION = 0xA4
    """Multi-turn position, int32 0.01°/LSB, with maxSpeed uint16 1 dps/LSB; 0x9C layout."""
    READ_FIRMWARE_DATE = 0xB2
    """V4 only: the firmware date as uint32 YYYYMMDD."""
    COMM_WATCHDOG = 0xB3
    """V4 only: communication-interruption protection time, uint32 ms (0 = off). Echoed."""
    READ_MODEL = 0xB5
    """V4 only: the motor model, 7 ASCII characters."""
    WATCHDOG_TRIPPED = 0xF1
    """V4 only, unsolicited: sent once a second while the 0xB3 protection has cut the output."""


SIMPLE_COMMANDS: Final = frozenset(
    {
        Command.MOTOR_OFF,
        Command.MOTOR_STOP,
        Command.MOTOR_RUN,
        Command.READ_MULTI_TURN_ANGLE,
        Command.READ_STATUS_1,
        Command.CLEAR_ERRORS,
        Command.READ_STATUS_2,
        Command.READ_FIRMWARE_DATE,
        Command.READ_MODEL,
    }
)
"""Requests with no argument: the command byte and seven zeros."""

V1_ONLY: Final = frozenset({Command.MOTOR_RUN, Command.CLEAR_ERRORS})
V4_ONLY: Final = frozenset(
    {
        Command.READ_FIRMWARE_DATE,
        Command.COMM_WATCHDOG,
        Command.READ_MODEL,
        Command.WATCHDOG_TRIPPED,
    }
)
STATUS_2_REPLIES: Final = frozenset({Command.READ_STATUS_2, Command.SPEED, Command.POSITION})
"""Commands whose reply has the 0x9C layout."""

V1_ERROR_BITS: Final[dict[int, str]] = {0x01: "low_voltage", 0x08: "over_temperature"}
"""V1.61 0x9A D7: bit 0 voltage (1 = under-voltage protection), bit 3 temperature."""
V4_ERROR_BITS: Final[dict[int, str]] = {
    0x0002: "stall",
    0x0004: "low_voltage",
    0x0008: "over_voltage",
    0x0010: "over_current",
    0x0040: "power_overrun",
    0x0080: "calibration_write_error",
    0x0100: "over_speed",
    0x1000: "over_temperature",
    0x2000: "encoder_calibration_error",
}
"""V4.2 0x9A errorState (D6..D7), "System_errorState table 1"."""

CAN_ERROR_CLASSES: Final[dict[int, str]] = {
    0x001: "tx_timeout",
    0x002: "lost_arbitration",
    0x004: "controller_problem",
    0x008: "protocol_violation",
    0x010: "transceiver_status",
    0x020: "no_acknowledgement",
    0x040: "bus_off",
    0x080: "bus_error",
    0x100: "controller_restarted",
}
"""Error-frame classes in the id of a SocketCAN error frame (``linux/can/error.h``)."""
FATAL_CAN_ERRORS: Final = 0x001 | 0x040
"""Classes after which no reply can come (the controller gave up or went bus-off)."""


@dataclass(frozen=True, slots=True)
class Status1:
    """Reply to 0x9A (and V1 0x9B): temperature, supply voltage, error flags."""

    temperature_c: int
    voltage_v: float
    error_flags: int
    """The raw error bits (V1: one byte, V4: errorState); names: :func:`error_names`."""
    brake_released: bool | None = None
    """V4 D3 (1 = brake release commanded); None on V1."""


@dataclass(frozen=True, slots=True)
class Status2:
    """The 0x9C layout, also the reply to 0xA2 and 0xA4."""

    temperature_c: int
    current_a: float
    """Torque current iq, A."""
    speed_rad_s: float
    """Output-shaft speed, rad/s (1 dps resolution)."""
    angle_rad: float | None = None
    """V4: output-shaft multi-turn angle, rad (1° resolution, saturating at ±32767°)."""
    encoder_raw: int | None = None
    """V1: single-turn encoder count (clockwise-increasing, :data:`V1_ENCODER_COUNTS` a turn)."""


@dataclass(frozen=True, slots=True)
class PositionRequest:
    """A decoded 0xA4 request."""

    angle_rad: float
    max_speed_rad_s: float | None
    """None when the request says 0 (V4: speed left to the position loop, i.e. unlimited)."""


# --- ids ---------------------------------------------------------------------------------------


def _check_id(motor_id: int) -> None:
    if motor_id not in MOTOR_IDS:
        raise ValueError(f"motor_id: expected 1..32, got {motor_id!r}")


def request_id(motor_id: int) -> int:
    """The CAN id requests go to, ``0x140 + motor_id``."""
    _check_id(motor_id)
    return REQUEST_BASE_ID + motor_id


def reply_id(motor_id: int, generation: Generation) -> int:
    """The CAN id replies come from: ``0x140 + id`` (V1) or ``0x240 + id`` (V4)."""
    _check_id(motor_id)
    return (V1_REPLY_BASE_ID if generation == "v1" else V4_REPLY_BASE_ID) + motor_id


def generation_of_reply_id(motor_id: int, can_id: int) -> Generation | None:
    """Which generation replies on ``can_id`` for this motor, or None if neither."""
    if can_id == V1_REPLY_BASE_ID + motor_id:
        return "v1"
    if can_id == V4_REPLY_BASE_ID + motor_id:
        return "v4"
    return None


# --- units and the sign (the only place it is applied) ----------------------------------------


def _to_centideg(angle_rad: float) -> int:
    """capnav rad (CCW+) → wire 0.01° (CW+), rounded to the nearest count."""
    return round(PROTOCOL_SIGN * math.degrees(angle_rad) * 100.0)


def _from_centideg(count: int) -> float:
    """Wire 0.01° (CW+) → capnav rad (CCW+)."""
    return PROTOCOL_SIGN * math.radians(count / 100.0)


def _to_wire_dps(speed_rad_s: float, scale: float) -> float:
    """capnav rad/s → wire dps × ``scale`` (unrounded)."""
    return PROTOCOL_SIGN * math.degrees(speed_rad_s) * scale


def _from_wire_dps(count: int, scale: float) -> float:
    """Wire (dps × ``scale``) count → capnav rad/s."""
    return PROTOCOL_SIGN * math.radians(count / scale)


def _from_wire_deg(count: int) -> float:
    return PROTOCOL_SIGN * math.radians(float(count))


def _saturate(value: float, lo: int, hi: int) -> int:
    return int(min(max(round(value), lo), hi))


# --- frame helpers ----------------------------------------------------------------------------


def _check_reply(data: bytes | bytearray, expected: int | frozenset[int]) -> None:
    if len(data) != FRAME_LENGTH:
        raise DriverProtocolError(f"reply of {len(data)} bytes, expected {FRAME_LENGTH}")
    allowed = {expected} if isinstance(expected, int) else expected
    if data[0] not in allowed:
        names = "/".join(f"0x{c:02X}" for c in sorted(allowed))
        raise DriverProtocolError(f"reply with command byte 0x{data[0]:02X}, expected {names}")


def _check_generation(generation: str) -> None:
    if generation not in GENERATIONS:
        raise ValueError(f"generation: expected 'v1' or 'v4', got {generation!r}")


# --- host side: requests ----------------------------------------------------------------------


def encode_simple(command: int) -> bytes:
    """A request with no argument (reads, stop, off, run): the command byte and seven zeros."""
    if command not in SIMPLE_COMMANDS:
        raise ValueError(f"command 0x{command:02X} is not an argument-less request")
    return bytes((command, 0, 0, 0, 0, 0, 0, 0))


def encode_speed(speed_rad_s: float) -> bytes:
    """0xA2: run at ``speed_rad_s`` (capnav sign), int32 0.01 dps/LSB in D4..D7."""
    if not math.isfinite(speed_rad_s):
        raise ValueError(f"speed_rad_s: expected a finite speed, got {speed_rad_s!r}")
    count = round(_to_wire_dps(speed_rad_s, 100.0))
    if not -(2**31) <= count < 2**31:
        raise ValueError(f"speed_rad_s: {speed_rad_s!r} does not fit the int32 of 0.01 dps")
    return struct.pack("<B3xi", Command.SPEED, count)


def encode_position(angle_rad: float, max_speed_rad_s: float) -> bytes:
    """0xA4: go to the multi-turn ``angle_rad`` at up to ``max_speed_rad_s``.

    The angle is int32 0.01°/LSB in D4..D7; the speed limit uint16 1 dps/LSB in D2..D3,
    rounded *down* so the limit is never exceeded. The wire value 0 means "no limit" on V4, so
    a limit below 1 dps is refused rather than sent as 0.
    """
    if not math.isfinite(angle_rad):
        raise ValueError(f"angle_rad: expected a finite angle, got {angle_rad!r}")
    if not (math.isfinite(max_speed_rad_s) and max_speed_rad_s > 0.0):
        raise ValueError(
            f"max_speed_rad_s: expected a positive speed limit, got {max_speed_rad_s!r}"
        )
    count = _to_centideg(angle_rad)
    if not -(2**31) <= count < 2**31:
        raise ValueError(f"angle_rad: {angle_rad!r} does not fit the int32 of 0.01°")
    limit = math.floor(math.degrees(max_speed_rad_s) + 1e-9)
    if not 1 <= limit <= 0xFFFF:
        raise ValueError(
            f"max_speed_rad_s: {max_speed_rad_s!r} rad/s is outside the 1..65535 dps the "
            "frame carries (0 would mean unlimited)"
        )
    return struct.pack("<BxHi", Command.POSITION, limit, count)


def encode_watchdog(timeout_ms: int) -> bytes:
    """0xB3 (V4): communication-interruption protection time, uint32 ms in D4..D7; 0 = off."""
    if isinstance(timeout_ms, bool) or not isinstance(timeout_ms, int):
        raise ValueError(f"timeout_ms: expected an integer, got {timeout_ms!r}")
    if not 0 <= timeout_ms < 2**32:
        raise ValueError(f"timeout_ms: expected 0..2**32-1 ms, got {timeout_ms!r}")
    return struct.pack("<B3xI", Command.COMM_WATCHDOG, timeout_ms)


# --- host side: replies -----------------------------------------------------------------------


def decode_status_1(data: bytes | bytearray, generation: Generation) -> Status1:
    """The 0x9A reply (also V1's 0x9B).

    V1: D1 temperature int8 °C, D3..D4 voltage uint16 0.1 V, D7 error byte.
    V4: D1 temperature int8 °C, D3 brake, D4..D5 voltage uint16 0.1 V, D6..D7 errorState.
    """
    _check_generation(generation)
    if generation == "v1":
        _check_reply(data, frozenset({Command.READ_STATUS_1, Command.CLEAR_ERRORS}))
        _, temp, voltage, error = struct.unpack("<Bbx H 2x B", data)
        return Status1(temperature_c=temp, voltage_v=voltage / 10.0, error_flags=error)
    _check_reply(data, Command.READ_STATUS_1)
    _, temp, brake, voltage, error = struct.unpack("<Bbx B H H", data)
    return Status1(
        temperature_c=temp,
        voltage_v=voltage / 10.0,
        error_flags=error,
        brake_released=bool(brake),
    )


def decode_status_2(data: bytes | bytearray, generation: Generation) -> Status2:
    """The 0x9C layout (replies to 0x9C, 0xA2, 0xA4).

    Both: D1 temperature int8 °C, D2..D3 iq int16, D4..D5 speed int16 1 dps. D6..D7: V1 the
    single-turn encoder uint16, V4 the output angle int16 1°.
    """
    _check_generation(generation)
    _check_reply(data, STATUS_2_REPLIES)
    if generation == "v1":
        _, temp, iq, speed, encoder = struct.unpack("<BbhhH", data)
        return Status2(
            temperature_c=temp,
            current_a=iq * V1_CURRENT_A_PER_LSB,
            speed_rad_s=_from_wire_dps(speed, 1.0),
            encoder_raw=encoder,
        )
    _, temp, iq, speed, degrees = struct.unpack("<Bbhhh", data)
    return Status2(
        temperature_c=temp,
        current_a=iq * V4_CURRENT_A_PER_LSB,
        speed_rad_s=_from_wire_dps(speed, 1.0),
        angle_rad=_from_wire_deg(degrees),
    )


def decode_multi_turn_angle(data: bytes | bytearray, generation: Generation) -> float:
    """The 0x92 reply, rad: V1 signed 56 bits in D1..D7, V4 int32 in D4..D7, 0.01°/LSB."""
    _check_generation(generation)
    _check_reply(data, Command.READ_MULTI_TURN_ANGLE)
    if generation == "v1":
        count = int.from_bytes(data[1:8], "little", signed=True)
    else:
        (count,) = struct.unpack_from("<i", data, 4)
    return _from_centideg(count)


def decode_firmware_date(data: bytes | bytearray) -> int:
    """The 0xB2 reply (V4): the firmware date as the integer YYYYMMDD (D4..D7)."""
    _check_reply(data, Command.READ_FIRMWARE_DATE)
    (date,) = struct.unpack_from("<I", data, 4)
    return int(date)


def decode_model(data: bytes | bytearray) -> str:
    """The 0xB5 reply (V4): the model, seven ASCII characters in D1..D7 (trailing NULs and
    blanks dropped; bytes outside ASCII shown as ``?``)."""
    _check_reply(data, Command.READ_MODEL)
    return bytes(data[1:8]).decode("ascii", errors="replace").replace("\ufffd", "?").rstrip("\x00 ")


def is_echo(request: bytes | bytearray, reply: bytes | bytearray) -> bool:
    """Whether ``reply`` repeats ``request`` byte for byte: the normal reply to 0x80, 0x81,
    0x88 and 0xB3, and how a V4 motor answers the first command after its 0xB3 protection
    tripped (it does not execute it)."""
    return bytes(request) == bytes(reply)


def error_names(flags: int, generation: Generation) -> tuple[str, ...]:
    """Names of the set error bits, lowest bit first; unknown bits as ``"bit<n>"``."""
    _check_generation(generation)
    table = V1_ERROR_BITS if generation == "v1" else V4_ERROR_BITS
    names = []
    for bit in range(16):
        mask = 1 << bit
        if flags & mask:
            names.append(table.get(mask, f"bit{bit}"))
    return tuple(names)


def over_temperature_flag(generation: Generation) -> int:
    """The generation's over-temperature error bit."""
    _check_generation(generation)
    return 0x08 if generation == "v1" else 0x1000


def can_error_names(error_class: int) -> tuple[str, ...]:
    """Names of the classes set in a SocketCAN error frame's id (``linux/can/error.h``);
    unknown bits as ``"class<hex>"``. Other interfaces may not fill the id this way."""
    names = [name for mask, name in CAN_ERROR_CLASSES.items() if error_class & mask]
    rest = error_class & ~sum(CAN_ERROR_CLASSES)
    if rest:
        names.append(f"class0x{rest:X}")
    return tuple(names)


# --- device side: requests --------------------------------------------------------------------


def _check_request(data: bytes | bytearray, command: int) -> None:
    if len(data) != FRAME_LENGTH:
        raise DriverProtocolError(f"request of {len(data)} bytes, expected {FRAME_LENGTH}")
    if data[0] != command:
        raise DriverProtocolError(f"request 0x{data[0]:02X}, expected 0x{command:02X}")


def decode_speed_request(data: bytes | bytearray) -> float:
    """A 0xA2 request → the commanded speed, rad/s (capnav sign)."""
    _check_request(data, Command.SPEED)
    (count,) = struct.unpack_from("<i", data, 4)
    return _from_wire_dps(count, 100.0)


def decode_position_request(data: bytes | bytearray) -> PositionRequest:
    """A 0xA4 request → target angle (rad) and speed limit (rad/s, None for "0")."""
    _check_request(data, Command.POSITION)
    limit, count = struct.unpack_from("<Hi", data, 2)
    return PositionRequest(
        angle_rad=_from_centideg(count),
        max_speed_rad_s=math.radians(limit) if limit else None,
    )


def decode_watchdog_request(data: bytes | bytearray) -> int:
    """A 0xB3 request → the protection time, ms (0 = off)."""
    _check_request(data, Command.COMM_WATCHDOG)
    (timeout_ms,) = struct.unpack_from("<I", data, 4)
    return int(timeout_ms)


# --- device side: replies ---------------------------------------------------------------------


def encode_status_1_reply(
    status: Status1, generation: Generation, command: int = Command.READ_STATUS_1
) -> bytes:
    """The 0x9A layout for ``generation`` (``command`` 0x9B for V1's clear-errors reply)."""
    _check_generation(generation)
    temp = _saturate(status.temperature_c, -128, 127)
    voltage = _saturate(status.voltage_v * 10.0, 0, 0xFFFF)
    if generation == "v1":
        return struct.pack("<Bbx H 2x B", command, temp, voltage, status.error_flags & 0xFF)
    brake = 1 if status.brake_released else 0
    return struct.pack("<Bbx B H H", command, temp, brake, voltage, status.error_flags & 0xFFFF)


def encode_status_2_reply(command: int, status: Status2, generation: Generation) -> bytes:
    """The 0x9C layout, under ``command`` (0x9C, 0xA2 or 0xA4). Fields saturate.

    V1 needs ``status.encoder_raw`` (or derives nothing: 0); V4 ``status.angle_rad``.
    """
    _check_generation(generation)
    if command not in STATUS_2_REPLIES:
        raise ValueError(f"command 0x{command:02X} does not reply in the 0x9C layout")
    temp = _saturate(status.temperature_c, -128, 127)
    speed = _saturate(_to_wire_dps(status.speed_rad_s, 1.0), -32768, 32767)
    if generation == "v1":
        iq = _saturate(status.current_a / V1_CURRENT_A_PER_LSB, -2048, 2048)
        encoder = (status.encoder_raw or 0) & 0xFFFF
        return struct.pack("<BbhhH", command, temp, iq, speed, encoder)
    iq = _saturate(status.current_a / V4_CURRENT_A_PER_LSB, -32768, 32767)
    angle = status.angle_rad or 0.0
    degrees = _saturate(PROTOCOL_SIGN * math.degrees(angle), -32767, 32767)
    return struct.pack("<Bbhhh", command, temp, iq, speed, degrees)


def v1_encoder_count(angle_rad: float) -> int:
    """The V1 single-turn encoder count of a shaft at ``angle_rad`` (capnav sign): the
    clockwise angle modulo one turn, in :data:`V1_ENCODER_COUNTS` steps."""
    turns = (PROTOCOL_SIGN * angle_rad / (2.0 * math.pi)) % 1.0
    return int(turns * V1_ENCODER_COUNTS) % V1_ENCODER_COUNTS


def encode_multi_turn_angle_reply(angle_rad: float, generation: Generation) -> bytes:
    """The 0x92 reply for a shaft at ``angle_rad``, saturating to the field (int56 / int32)."""
    _check_generation(generation)
    count = _to_centideg(angle_rad)
    if generation == "v1":
        count = min(max(count, -(2**55)), 2**55 - 1)
        return bytes((Command.READ_MULTI_TURN_ANGLE,)) + count.to_bytes(7, "little", signed=True)
    count = min(max(count, -(2**31)), 2**31 - 1)
    return struct.pack("<B3xi", Command.READ_MULTI_TURN_ANGLE, count)


def encode_firmware_date_reply(date_yyyymmdd: int) -> bytes:
    """The 0xB2 reply (V4) for a firmware dated YYYYMMDD."""
    if not 0 <= date_yyyymmdd < 2**32:
        raise ValueError(f"date_yyyymmdd: expected a uint32, got {date_yyyymmdd!r}")
    return struct.pack("<B3xI", Command.READ_FIRMWARE_DATE, date_yyyymmdd)


def encode_model_reply(model: str) -> bytes:
    """The 0xB5 reply (V4): ``model`` as up to seven ASCII characters, NUL-padded."""
    raw = model.encode("ascii")
    if len(raw) > 7:
        raise ValueError(f"model: at most 7 ASCII characters, got {model!r}")
    return bytes((Command.READ_MODEL,)) + raw.ljust(7, b"\x00")


def encode_watchdog_tripped_notice() -> bytes:
    """The unsolicited 0xF1 frame a V4 motor sends while its 0xB3 protection holds the output
    cut. Its payload is undocumented ("without data"): the command byte and zeros here."""
    return bytes((Command.WATCHDOG_TRIPPED, 0, 0, 0, 0, 0, 0, 0))
