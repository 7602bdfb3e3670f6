"""MCAP recording of an examination: raw frames, arm and motor states, estimates, commands and
workflow events, on JSON channels (Foxglove's well-known JSON schemas where one fits).

Messages are handed to a writer thread through an unbounded queue, so neither the loops nor
a slow disk wait on each other, and no message is dropped. The thread encodes, writes
ZSTD-compressed chunks and flushes them (``Writer.flush``) at least every ``flush_s`` real
seconds and whenever asked (:meth:`Recorder.flush`, e.g. on a safe stop), so after a crash
the file holds everything up to the last flush: :func:`read_recording` reads such a file,
which has no summary or footer, up to its last complete record.

Topics: ``/mag/raw`` (capnav.MagFrame), ``/arm/state``, ``/motor/state``,
``/capsule/pose`` (foxglove.PoseInFrame), ``/capsule/estimate`` (capnav.Estimate),
``/actuator/pose`` (foxglove.PoseInFrame), ``/actuator/command``, ``/workflow/event``
(foxglove.Log).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from drivers.clock import Clock

log = logging.getLogger(__name__)

_VEC3 = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_QUAT = {
    "type": "object",
    "properties": {
        "x": {"type": "number"},
        "y": {"type": "number"},
        "z": {"type": "number"},
        "w": {"type": "number"},
    },
}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
POSE_IN_FRAME = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
    },
}
LOG = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
    },
}


def _object(title: str, **properties: str) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": {name: {"description": text} for name, text in properties.items()},
    }


TOPICS: dict[str, tuple[str, dict[str, Any]]] = {
    "/mag/raw": (
        "capnav.MagFrame",
        _object(
            "capnav.MagFrame",
            t_s="frame time, s (station clock)",
            sample_t_s="(S,) sample instants, s",
            B_T="(S,3) raw readings, array frame, T",
            flags="(S,) SensorFlag bits",
        ),
    ),
    "/arm/state": (
        "capnav.ArmState",
        _object(
            "capnav.ArmState",
            t_s="s",
            tcp_position_base_m="(3,) flange position, base frame, m",
            tcp_rotation_base="(3,3) flange rotation, base frame",
            protective_stop="bool",
            robot_mode="str",
            safety_mode="str",
        ),
    ),
    "/motor/state": (
        "capnav.RotatorState",
        _object(
            "capnav.RotatorState",
            t_s="s",
            angle_rad="rad",
            speed_rad_s="rad/s",
            temperature_c="degC",
            error_flags="int",
            errors="list of names",
        ),
    ),
    "/capsule/pose": ("foxglove.PoseInFrame", POSE_IN_FRAME),
    "/capsule/estimate": (
        "capnav.Estimate",
        _object(
            "capnav.Estimate",
            t_s="frame time, s",
            position_m="(3,) m",
            moment_dir="(3,)",
            heading="(3,) or null",
            velocity_m_s="(3,) m/s",
            residual_T="T",
            quality="0..1",
            status="tracking|initialised|reinitialised|degraded|lost|no_data",
            sensors_used="int",
            failure="why the fit from the track was refused, or null",
        ),
    ),
    "/actuator/pose": ("foxglove.PoseInFrame", POSE_IN_FRAME),
    "/actuator/report": (
        "capnav.ActuatorReport",
        _object(
            "capnav.ActuatorReport",
            t_s="report time, s",
            center_m="(3,) actuator centre from the arm's and motor's reports, m",
            moment_Am2="(3,) actuator moment, A·m²",
        ),
    ),
    "/actuator/command": (
        "capnav.ActuatorCommand",
        _object(
            "capnav.ActuatorCommand",
            t_s="s",
            mode="hold|ap|tf|backward-ap|teleop",
            center_m="(3,) commanded magnet centre, m",
            spin_axis="(3,)",
            motor_mode="position|speed",
            motor_target="rad or rad/s",
            rejected="reason the safety supervisor gave, or null",
        ),
    ),
    "/workflow/event": ("foxglove.Log", LOG),
}


def stamp(t_s: float) -> dict[str, int]:
    sec = math.floor(t_s)
    return {"sec": int(sec), "nsec": round((t_s - sec) * 1e9) % 1_000_000_000}


def pose_in_frame(t_s: float, position: Any, axis: Any | None = None) -> dict[str, Any]:
    """A foxglove.PoseInFrame in the ``world`` (array) frame; the orientation turns +x onto
    ``axis`` (the capsule heading or the actuator shaft) when it is known."""
    x, y, z = (float(v) for v in position)
    q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    if axis is not None:
        a = np.asarray(axis, dtype=float)
        n = float(np.linalg.norm(a))
        if n > 0 and np.isfinite(n):
            a = a / n
            # The shortest rotation from +x to a: axis x × a, half angle.
            c = float(np.clip(a[0], -1.0, 1.0))
            w = math.sqrt(max(0.0, (1.0 + c) / 2.0))
            if w < 1e-9:
                q = {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}
            else:
                s = 1.0 / (2.0 * w)
                q = {"x": 0.0, "y": -a[2] * s, "z": a[1] * s, "w": w}
    return {
        "timestamp": stamp(t_s),
        "frame_id": "world",
        "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": q},
    }


def log_message(t_s: float, message: str, level: int = 2) -> dict[str, Any]:
    return {
        "timestamp": stamp(t_s),
        "level": level,
        "message": message,
        "name": "capnav",
        "file": "",
        "line": 0,
    }


@dataclass(frozen=True)
class _Item:
    topic: str
    t_s: float
    data: Any


_FLUSH = object()
_CLOSE = object()


class Recorder:
    """Writes one MCAP file from a thread.

    Parameters
    ----------
    path : Path
        The file; created with its folder.
    clock : Clock
        Gives each message's log time (the station clock, in ns).
    flush_s : float
        Longest real time a message waits before it is flushed to the file.
    metadata : dict
        Written as the ``capnav`` metadata record (sensor positions, config...).
    """

    def __init__(
        self,
        path: Path,
        clock: Clock,
        flush_s: float = 0.25,
        metadata: dict[str, str] | None = None,
    ) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.clock = clock
        self.flush_s = flush_s
        self.written = 0
        self.failed: str | None = None
        """Why the writer thread stopped (a full disk, an I/O error); nothing is written since."""
        self.dropped = 0
        """Messages given after the failure (not queued: the queue would only grow)."""
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._flushed = threading.Event()
        self._stream: BinaryIO = path.open("wb")
        self._writer = Writer(self._stream, chunk_size=256 * 1024)
        self._writer.start(profile="", library="capnav")
        if metadata:
            self._writer.add_metadata("capnav", metadata)
        self._channels: dict[str, int] = {}
        for topic, (name, schema) in TOPICS.items():
            schema_id = self._writer.register_schema(
                name, "jsonschema", json.dumps(schema).encode()
            )
            self._channels[topic] = self._writer.register_channel(topic, "json", schema_id)
        self._writer.flush()
        self._thread = threading.Thread(target=self._run, name="capnav-recorder", daemon=True)
        self._thread.start()

    def write(self, topic: str, data: Any, t_s: float | None = None) -> None:
        """Queue one message (never blocks; drops only once the writer has failed)."""
        if topic not in self._channels:
            raise ValueError(f"topic: unknown {topic!r} (known: {', '.join(self._channels)})")
        if self.failed is not None:
            self.dropped += 1
            return
        self._queue.put(_Item(topic, self.clock.now() if t_s is None else t_s, data))

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Write out everything queued so far; wait (real time) until it is on the file."""
        if self.failed is not None:
            # Nothing more will be written; the dying writer may still be finishing what it
            # wrote (its index): wait for that, so what is on the file is all there will be.
            self._thread.join(timeout_s)
            return False
        self._flushed.clear()
        self._queue.put(_FLUSH)
        return self._flushed.wait(timeout_s)

    def close(self) -> None:
        """Write everything, finish the file (summary, footer) and stop the thread."""
        self._queue.put(_CLOSE)
        self._thread.join(10.0)
        if self.failed is not None:
            # The thread died without finishing the file: what it wrote is readable as a
            # crashed recording is (read_recording stops at the first incomplete record).
            with contextlib.suppress(OSError):
                self._stream.close()

    def _run(self) -> None:
        pending = 0
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self.flush_s)
                except queue.Empty:
                    item = _FLUSH if pending else None
                if item is None:
                    continue
                if item is _CLOSE:
                    self._writer.finish()
                    self._stream.close()
                    self._flushed.set()
                    return
                if item is _FLUSH:
                    self._writer.flush()
                    pending = 0
                    self._flushed.set()
                    continue
                self._add(item)
                pending += 1
                if pending >= 2000:
                    self._writer.flush()
                    pending = 0
        except Exception as error:  # noqa: BLE001 - whatever ends the writer ends the record
            # Any error, not only the disk's: a thread that died with ``failed`` unset left
            # the station moving with nothing recorded and its queue growing without end.
            self.failed = f"{type(error).__name__}: {error}"
            log.error("recorder %s: %s", self.path, self.failed)
            with contextlib.suppress(Exception):
                self._writer.finish()  # what was written stays readable, with its index
            with contextlib.suppress(OSError):
                self._stream.close()
            self._flushed.set()

    def _add(self, item: _Item) -> None:
        data = json.dumps(item.data, default=_plain, allow_nan=True).encode()
        t_ns = max(0, int(item.t_s * 1e9))
        self._writer.add_message(self._channels[item.topic], t_ns, data, t_ns)
        self.written += 1


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema: str
    log_time_ns: int
    data: Any


def read_recording(path: Path, topics: set[str] | None = None) -> Iterator[RecordedMessage]:
    """Every message of an MCAP file, in file order, also of a file whose writer never
    finished (a crash): reading stops at the first incomplete record."""
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    with path.open("rb") as stream:
        reader = StreamReader(stream, skip_magic=False, emit_chunks=False, validate_crcs=True)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception:  # noqa: BLE001 - a truncated tail ends the readable part
                return
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (topics is not None and channel.topic not in topics):
                    continue
                schema = schemas.get(channel.schema_id)
                yield RecordedMessage(
                    channel.topic,
                    schema.name if schema else "",
                    record.log_time,
                    json.loads(record.data),
                )


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP file (also an unfinished one), by name."""
    out: dict[str, dict[str, str]] = {}
    with path.open("rb") as stream:
        records = StreamReader(stream, skip_magic=False, emit_chunks=False).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return out
            except Exception:  # noqa: BLE001 - a truncated tail ends the readable part
                return out
            if isinstance(record, Metadata):
                out[record.name] = dict(record.metadata)
