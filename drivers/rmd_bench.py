"""The RMD command round trip on python-can's virtual bus, for ``capnav bench``.

:func:`bench_round_trip` connects a real :class:`drivers.rmd.RMDMotor` to a minimal responder
on a second virtual bus of the same channel (a motor that answers every request at once in the
chosen generation's layout, with no dynamics) and times ``n`` speed commands, each from the
call until its reply is decoded. What it measures is the driver's own path: encode, send,
python-can's Notifier hop into the loop, the wait, decode; plus the responder's identical hop.
The target is p99 ≤ 1 ms.

(The full simulator, :class:`simulators.rmd_device.SimRMDDevice`, cannot be used here:
``drivers`` must not import ``simulators``.)
"""

from __future__ import annotations

import asyncio
import itertools
import math
import statistics
from typing import Final

import can

from drivers import rmd_protocol as rp
from drivers.clock import RealClock, perf_seconds
from drivers.rmd import RMDMotor

_POLL_S: Final = 0.02
_channel_numbers = itertools.count()


async def _respond(bus: can.BusABC, reader: can.AsyncBufferedReader, generation: str) -> None:
    """Answer each request to motor 1 with a well-formed reply of ``generation``."""
    gen: rp.Generation = "v1" if generation == "v1" else "v4"
    reply_id = rp.reply_id(1, gen)
    status1 = rp.encode_status_1_reply(rp.Status1(30, 24.0, 0, True), gen)
    at_rest = rp.Status2(30, 0.0, 0.0, angle_rad=0.0, encoder_raw=0)
    replies: dict[int, bytes] = {
        rp.Command.READ_STATUS_1: status1,
        rp.Command.READ_MULTI_TURN_ANGLE: rp.encode_multi_turn_angle_reply(0.0, gen),
        rp.Command.READ_FIRMWARE_DATE: rp.encode_firmware_date_reply(20220206),
        rp.Command.READ_MODEL: rp.encode_model_reply("BENCH"),
    }
    for command in rp.STATUS_2_REPLIES:
        replies[command] = rp.encode_status_2_reply(command, at_rest, gen)
    while True:
        msg = await reader.get_message()
        if msg.arbitration_id != rp.request_id(1) or msg.is_error_frame:
            continue
        data = bytes(msg.data)
        payload = replies.get(data[0], data)  # the rest (stop, off, run, 0xB3) are echoed
        bus.send(can.Message(arbitration_id=reply_id, is_extended_id=False, data=payload))


async def bench_round_trip_async(n: int = 2000, generation: str = "v4") -> dict[str, float]:
    """Time ``n`` command round trips (0xA2) on the running loop.

    Returns
    -------
    dict
        ``n``, ``median_ms``, ``p90_ms``, ``p99_ms``, ``max_ms``, ``mean_ms``.
    """
    if n < 1:
        raise ValueError(f"n: expected at least one round trip, got {n!r}")
    if generation not in rp.GENERATIONS:
        raise ValueError(f"generation: expected 'v1' or 'v4', got {generation!r}")
    channel = f"rmd-bench-{next(_channel_numbers)}"
    loop = asyncio.get_running_loop()
    bus = can.Bus(interface="virtual", channel=channel)
    reader = can.AsyncBufferedReader()
    notifier = can.Notifier(bus, [reader], timeout=_POLL_S, loop=loop)
    responder = loop.create_task(_respond(bus, reader, generation))
    # No background task (host-silence stop, keep-alive) to interleave with the commands.
    motor = RMDMotor(
        channel,
        interface="virtual",
        reply_timeout_s=0.5,
        watchdog_ms=0,
        host_silence_s=None,
        clock=RealClock(),
    )
    times: list[float] = []
    try:
        await motor.connect()
        await motor.enable()
        for i in range(n):
            speed = math.radians(10.0 + i % 7)
            t0 = perf_seconds()
            await motor.command_speed(speed)
            times.append(perf_seconds() - t0)
    finally:
        await motor.disconnect()
        responder.cancel()
        await asyncio.gather(responder, return_exceptions=True)
        notifier.stop()
        bus.shutdown()
    ms = sorted(t * 1e3 for t in times)
    return {
        "n": float(n),
        "median_ms": statistics.median(ms),
        "p90_ms": ms[min(n - 1, math.ceil(0.90 * n) - 1)],
        "p99_ms": ms[min(n - 1, math.ceil(0.99 * n) - 1)],
        "max_ms": ms[-1],
        "mean_ms": statistics.fmean(ms),
    }


def bench_round_trip(n: int = 2000, generation: str = "v4") -> dict[str, float]:
    """:func:`bench_round_trip_async` in a fresh event loop (for the command line)."""
    return asyncio.run(bench_round_trip_async(n, generation))
