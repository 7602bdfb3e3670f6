"""RMD CAN frames of both generations against byte layouts written out by hand.

The V4 frames are the worked examples of MyActuator's "Motor Motion Protocol V4.2" (§2.12,
2.14, 2.15, 2.17–2.21, 2.29, 2.30, 2.32); the V1 frames are composed by hand from the GYEMS
V1.61 field tables (peers_protocols.md §2a). Wire counts are clockwise-positive and capnav's
angles counter-clockwise-positive, so a wire "+360°" is −2π rad here.
"""

from __future__ import annotations

import math
import random

import pytest

from drivers import rmd_protocol as rp
from drivers.errors import DriverProtocolError


def frame(text: str) -> bytes:
    return bytes.fromhex(text)


DEG = math.radians(1.0)
CENTIDEG = math.radians(0.01)


# --- ids -----------------------------------------------------------------------------------


def test_ids_of_both_generations() -> None:
    assert rp.request_id(1) == 0x141 and rp.request_id(32) == 0x160
    assert rp.reply_id(1, "v1") == 0x141 and rp.reply_id(32, "v1") == 0x160
    assert rp.reply_id(1, "v4") == 0x241 and rp.reply_id(32, "v4") == 0x260
    assert rp.generation_of_reply_id(5, 0x145) == "v1"
    assert rp.generation_of_reply_id(5, 0x245) == "v4"
    assert rp.generation_of_reply_id(5, 0x246) is None
    for bad in (0, 33):
        with pytest.raises(ValueError, match="motor_id"):
            rp.request_id(bad)


# --- requests (host side), and the device side decoding them back ----------------------------


@pytest.mark.parametrize(
    ("command", "text"),
    [
        (rp.Command.MOTOR_OFF, "80 00 00 00 00 00 00 00"),
        (rp.Command.MOTOR_STOP, "81 00 00 00 00 00 00 00"),
        (rp.Command.MOTOR_RUN, "88 00 00 00 00 00 00 00"),
        (rp.Command.READ_MULTI_TURN_ANGLE, "92 00 00 00 00 00 00 00"),
        (rp.Command.READ_STATUS_1, "9A 00 00 00 00 00 00 00"),
        (rp.Command.CLEAR_ERRORS, "9B 00 00 00 00 00 00 00"),
        (rp.Command.READ_STATUS_2, "9C 00 00 00 00 00 00 00"),
        (rp.Command.READ_FIRMWARE_DATE, "B2 00 00 00 00 00 00 00"),
        (rp.Command.READ_MODEL, "B5 00 00 00 00 00 00 00"),
    ],
)
def test_argument_less_requests(command: int, text: str) -> None:
    assert rp.encode_simple(command) == frame(text)


def test_simple_encoder_refuses_commands_with_arguments() -> None:
    with pytest.raises(ValueError, match="0xA2"):
        rp.encode_simple(rp.Command.SPEED)


@pytest.mark.parametrize(
    ("speed_rad_s", "text"),
    [
        # V4.2 §2.20.4: 0x00002710 = 10000 → 100 dps (clockwise), and −100 dps.
        (-100.0 * DEG, "A2 00 00 00 10 27 00 00"),
        (100.0 * DEG, "A2 00 00 00 F0 D8 FF FF"),
        (0.0, "A2 00 00 00 00 00 00 00"),
    ],
)
def test_speed_request(speed_rad_s: float, text: str) -> None:
    assert rp.encode_speed(speed_rad_s) == frame(text)
    assert rp.decode_speed_request(frame(text)) == pytest.approx(speed_rad_s, abs=1e-12)


def test_position_request_of_the_v42_example() -> None:
    # §2.21.4: maxSpeed 0x01F4 = 500 dps, angle 0x00008CA0 = 36000 → 360° (clockwise).
    text = "A4 00 F4 01 A0 8C 00 00"
    assert rp.encode_position(-2.0 * math.pi, 500.0 * DEG) == frame(text)
    decoded = rp.decode_position_request(frame(text))
    assert decoded.angle_rad == pytest.approx(-2.0 * math.pi, abs=1e-12)
    assert decoded.max_speed_rad_s == pytest.approx(500.0 * DEG, abs=1e-12)


def test_position_request_counter_clockwise_and_speed_rounded_down() -> None:
    # +45° counter-clockwise = −4500 = 0xFFFFEE6C on the wire; 180.9 dps is sent as 180.
    assert rp.encode_position(math.radians(45.0), math.radians(180.9)) == frame(
        "A4 00 B4 00 6C EE FF FF"
    )


def test_position_limit_zero_means_unlimited_and_is_never_sent() -> None:
    assert rp.decode_position_request(frame("A4 00 00 00 00 00 00 00")).max_speed_rad_s is None
    with pytest.raises(ValueError, match="max_speed_rad_s"):
        rp.encode_position(0.0, math.radians(0.5))  # would floor to 0 = unlimited
    with pytest.raises(ValueError, match="max_speed_rad_s"):
        rp.encode_position(0.0, math.radians(65536.0))


@pytest.mark.parametrize(
    ("timeout_ms", "text"),
    [(1000, "B3 00 00 00 E8 03 00 00"), (0, "B3 00 00 00 00 00 00 00")],  # §2.30.4
)
def test_watchdog_request(timeout_ms: int, text: str) -> None:
    assert rp.encode_watchdog(timeout_ms) == frame(text)
    assert rp.decode_watchdog_request(frame(text)) == timeout_ms


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: rp.encode_speed(float("nan")), "speed_rad_s"),
        (lambda: rp.encode_speed(1e9), "int32"),
        (lambda: rp.encode_position(float("inf"), 1.0), "angle_rad"),
        (lambda: rp.encode_position(1e9, 1.0), "int32"),
        (lambda: rp.encode_position(0.0, -1.0), "max_speed_rad_s"),
        (lambda: rp.encode_watchdog(-1), "timeout_ms"),
        (lambda: rp.encode_watchdog(2**32), "timeout_ms"),
    ],
)
def test_host_encoders_refuse_what_the_frame_cannot_carry(call: object, match: str) -> None:
    assert callable(call)
    with pytest.raises(ValueError, match=match):
        call()


def test_speed_and_angle_round_trips_are_within_half_an_lsb() -> None:
    rng = random.Random(7)
    for _ in range(500):
        speed = rng.uniform(-50.0, 50.0)
        back = rp.decode_speed_request(rp.encode_speed(speed))
        assert abs(back - speed) <= 0.5 * math.radians(0.01) + 1e-12
        angle = rng.uniform(-1000.0, 1000.0)
        limit = rng.uniform(0.1, 100.0)
        decoded = rp.decode_position_request(rp.encode_position(angle, limit))
        assert abs(decoded.angle_rad - angle) <= 0.5 * CENTIDEG + 1e-9
        assert decoded.max_speed_rad_s is not None
        assert limit - DEG < decoded.max_speed_rad_s <= limit + 1e-12


# --- replies -------------------------------------------------------------------------------


def test_v4_status_1_of_the_v42_example() -> None:
    # §2.14.4: 50 °C, brake released, 0x01E5 = 48.5 V, errorState 0x0004 low voltage.
    text = "9A 32 00 01 E5 01 04 00"
    status = rp.decode_status_1(frame(text), "v4")
    assert status == rp.Status1(50, 48.5, 0x0004, True)
    assert rp.error_names(status.error_flags, "v4") == ("low_voltage",)
    assert rp.encode_status_1_reply(status, "v4") == frame(text)


def test_v1_status_1_layout() -> None:
    # D1 temperature int8, D3..D4 voltage 0.1 V, D7 error byte (bit 0 low V, bit 3 over-T).
    text = "9A F6 00 F0 00 00 00 09"
    status = rp.decode_status_1(frame(text), "v1")
    assert status.temperature_c == -10
    assert status.voltage_v == pytest.approx(24.0)
    assert status.error_flags == 0x09 and status.brake_released is None
    assert rp.error_names(status.error_flags, "v1") == ("low_voltage", "over_temperature")
    assert rp.encode_status_1_reply(status, "v1") == frame(text)
    # 0x9B (clear errors) answers in the same layout.
    cleared = frame("9B 1E 00 F0 00 00 00 00")
    assert rp.decode_status_1(cleared, "v1").error_flags == 0
    assert rp.encode_status_1_reply(rp.Status1(30, 24.0, 0), "v1", 0x9B) == cleared


def test_v4_error_names_combine() -> None:
    # §2.14.3 remark: 0x0016 = stall + low voltage + over current.
    assert rp.error_names(0x0016, "v4") == ("stall", "low_voltage", "over_current")
    assert rp.error_names(0x1000, "v4") == ("over_temperature",)
    assert rp.error_names(0x0001, "v4") == ("bit0",)
    assert rp.error_names(0, "v1") == ()
    assert rp.over_temperature_flag("v1") == 0x08 and rp.over_temperature_flag("v4") == 0x1000


@pytest.mark.parametrize(
    ("command", "text", "current_a", "speed_dps", "angle_deg"),
    [
        # §2.15.4 / §2.20.4 / §2.21.4: 50 °C, 1 A, 500 dps, 45° (all clockwise).
        (0x9C, "9C 32 64 00 F4 01 2D 00", 1.0, 500, 45),
        (0xA2, "A2 32 64 00 F4 01 2D 00", 1.0, 500, 45),
        (0xA4, "A4 32 64 00 F4 01 2D 00", 1.0, 500, 45),
        # §2.20.4 example 2: −1 A, −500 dps, −45°.
        (0xA2, "A2 32 9C FF 0C FE D3 FF", -1.0, -500, -45),
    ],
)
def test_v4_status_2_of_the_v42_examples(
    command: int, text: str, current_a: float, speed_dps: int, angle_deg: int
) -> None:
    status = rp.decode_status_2(frame(text), "v4")
    assert status.temperature_c == 50
    assert status.current_a == pytest.approx(current_a)
    assert status.speed_rad_s == pytest.approx(-speed_dps * DEG)
    assert status.angle_rad == pytest.approx(-angle_deg * DEG)
    assert status.encoder_raw is None
    assert rp.encode_status_2_reply(command, status, "v4") == frame(text)


def test_v1_status_2_layout() -> None:
    # D2..D3 iq 2048 ≙ 33 A, D4..D5 speed 300 dps (clockwise), D6..D7 encoder 8192 (half turn).
    text = "9C 1E 00 08 2C 01 00 20"
    status = rp.decode_status_2(frame(text), "v1")
    assert status.temperature_c == 30
    assert status.current_a == pytest.approx(33.0)
    assert status.speed_rad_s == pytest.approx(-300.0 * DEG)
    assert status.encoder_raw == 0x2000 and status.angle_rad is None
    assert rp.encode_status_2_reply(0x9C, status, "v1") == frame(text)


def test_v1_encoder_count_is_the_clockwise_angle_modulo_a_turn() -> None:
    assert rp.v1_encoder_count(0.0) == 0
    assert rp.v1_encoder_count(-math.pi) == 8192  # half a turn clockwise
    assert rp.v1_encoder_count(-math.pi / 2) == 4096
    assert rp.v1_encoder_count(math.pi / 2) == 3 * 4096  # counter-clockwise wraps


@pytest.mark.parametrize(
    ("generation", "text", "angle_rad"),
    [
        # V4.2 §2.12.4: int32 at D4..D7, 36000 → 360° clockwise.
        ("v4", "92 00 00 00 A0 8C 00 00", -2.0 * math.pi),
        # V1: signed 56 bits at D1..D7.
        ("v1", "92 A0 8C 00 00 00 00 00", -2.0 * math.pi),
        ("v1", "92 60 73 FF FF FF FF FF", 2.0 * math.pi),  # −36000
        ("v1", "92 00 00 00 00 01 00 00", -math.radians(2**32 / 100)),  # beyond int32
    ],
)
def test_multi_turn_angle(generation: rp.Generation, text: str, angle_rad: float) -> None:
    assert rp.decode_multi_turn_angle(frame(text), generation) == pytest.approx(angle_rad)
    assert rp.encode_multi_turn_angle_reply(angle_rad, generation) == frame(text)


def test_v4_firmware_date_and_model_of_the_v42_examples() -> None:
    date = frame("B2 00 00 00 2E 89 34 01")  # §2.29.4: 0x0134892E = 20220206
    assert rp.decode_firmware_date(date) == 20220206
    assert rp.encode_firmware_date_reply(20220206) == date
    model = frame("B5 58 38 53 32 56 31 30")  # §2.32.4: "X8S2V10"
    assert rp.decode_model(model) == "X8S2V10"
    assert rp.encode_model_reply("X8S2V10") == model
    assert rp.decode_model(rp.encode_model_reply("L90")) == "L90"


def test_echoes_and_the_watchdog_notice() -> None:
    stop = rp.encode_simple(rp.Command.MOTOR_STOP)
    assert rp.is_echo(stop, frame("81 00 00 00 00 00 00 00"))
    speed = rp.encode_speed(1.0)
    assert not rp.is_echo(speed, rp.encode_status_2_reply(0xA2, rp.Status2(30, 0.0, 1.0), "v4"))
    assert rp.encode_watchdog_tripped_notice()[0] == 0xF1


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: rp.decode_status_1(frame("9A 32 00 01 E5 01 04"), "v4"), "7 bytes"),
        (lambda: rp.decode_status_1(frame("9B 32 00 01 E5 01 04 00"), "v4"), "0x9B"),
        (lambda: rp.decode_status_2(frame("9A 32 64 00 F4 01 2D 00"), "v4"), "0x9A"),
        (lambda: rp.decode_multi_turn_angle(frame("9C 00 00 00 00 00 00 00"), "v1"), "0x9C"),
        (lambda: rp.decode_firmware_date(frame("B5 00 00 00 00 00 00 00")), "0xB5"),
        (lambda: rp.decode_speed_request(frame("A2 00 00 00")), "4 bytes"),
    ],
)
def test_decoders_refuse_frames_the_protocol_does_not_allow(call: object, match: str) -> None:
    assert callable(call)
    with pytest.raises(DriverProtocolError, match=match):
        call()


def test_device_encoders_saturate_to_the_field() -> None:
    # V4 0x9C angle is int16 whole degrees: ±32767° at most.
    far = rp.Status2(30, 0.0, 0.0, angle_rad=-math.radians(40000.0))
    assert rp.encode_status_2_reply(0x9C, far, "v4")[6:8] == frame("FF 7F")
    hot = rp.Status1(200, 24.0, 0)
    assert rp.decode_status_1(rp.encode_status_1_reply(hot, "v1"), "v1").temperature_c == 127


def test_can_error_frame_classes() -> None:
    assert rp.can_error_names(0x040) == ("bus_off",)
    assert rp.can_error_names(0x020 | 0x004) == ("controller_problem", "no_acknowledgement")
    assert rp.can_error_names(0x800) == ("class0x800",)
    assert rp.FATAL_CAN_ERRORS & 0x040 and not rp.FATAL_CAN_ERRORS & 0x020
