"""``capnav replay FILE.mcap [--json OUT.json]``: re-run localization on a daemon recording.

The recording holds what the daemon's localizer had: the raw frames (``/mag/raw``), the
actuator's reported pose (``/actuator/report``) and, as metadata, the sensor positions, the
background, the noise and the capsule's moment. The output is the ``capnav.localize/1``
document of ``capnav localize``; a recording cut short by a crash replays up to its last
flush.
"""

from __future__ import annotations

import argparse
import ast
import json
from pathlib import Path
from typing import Any

import numpy as np

from algorithms.localization import ArrayModel, Tracker
from algorithms.localization.report_history import ActuatorReportHistory
from drivers.clock import perf_seconds
from server.commands.localize import SCHEMA, _frame
from server.daemon.recorder import read_metadata, read_recording


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "replay",
        help="re-run localization on a daemon recording (MCAP)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("input", type=Path, metavar="FILE.mcap")
    parser.add_argument("--json", type=Path, default=None, metavar="OUT.json")
    parser.set_defaults(run=run)


def _metadata(path: Path) -> dict[str, Any]:
    meta = read_metadata(path).get("capnav")
    if meta is None:
        raise ValueError(f"{path}: no capnav metadata (not a daemon recording)")
    try:
        return {
            "sensors": np.asarray(ast.literal_eval(meta["sensor_positions_m"]), float),
            "background": ast.literal_eval(meta["background_T"]),
            "noise_T": float(meta["noise_T"]),
            "capsule_moment_Am2": float(meta["capsule_moment_Am2"]),
            "start_direction": np.asarray(ast.literal_eval(meta["start_direction"]), float),
        }
    except (KeyError, ValueError, SyntaxError) as error:
        raise ValueError(f"{path}: capnav metadata: {error}") from error


def replay(path: Path) -> dict[str, Any]:
    """The ``capnav.localize/1`` document of the recording's frames."""
    meta = _metadata(path)
    sensors = meta["sensors"]
    background = (
        np.zeros_like(sensors) if meta["background"] is None else np.asarray(meta["background"])
    )
    tracker = Tracker(
        ArrayModel(
            sensor_positions_m=sensors,
            background_T=background,
            noise_T=meta["noise_T"],
            capsule_moment_Am2=meta["capsule_moment_Am2"],
        )
    )
    tracker.hint_direction(meta["start_direction"])
    reports = ActuatorReportHistory(capacity=4096)
    frames: list[dict[str, Any]] = []
    times: list[float] = []
    pending: list[dict[str, Any]] = []
    # Frames are localized once the actuator reports cover their sweep (reports and frames
    # are recorded by different loops, so they interleave in the file).
    last_report = -np.inf
    for message in read_recording(path, {"/mag/raw", "/actuator/report"}):
        data = message.data
        if message.topic == "/actuator/report":
            if data["t_s"] > last_report:
                reports.add(data["t_s"], data["center_m"], data["moment_Am2"])
                last_report = data["t_s"]
        else:
            pending.append(data)
        while pending and max(pending[0]["sample_t_s"]) <= last_report:
            _localize(tracker, reports, pending.pop(0), frames, times)
    for data in pending:
        if last_report > -np.inf:
            _localize(tracker, reports, data, frames, times)
    ordered = sorted(times) or [0.0]
    return {
        "schema": SCHEMA,
        "frames": frames,
        "solve_time_ms": {
            "median": round(float(np.median(ordered)) * 1e3, 4),
            "p99": round(float(np.percentile(ordered, 99)) * 1e3, 4),
        },
    }


def _localize(
    tracker: Tracker,
    reports: ActuatorReportHistory,
    data: dict[str, Any],
    frames: list[dict[str, Any]],
    times: list[float],
) -> None:
    B = np.asarray(data["B_T"], float)
    flags = np.asarray(data["flags"], np.uint8)
    usable = ((flags & 1) != 0) & ((flags & (2 | 8)) == 0)
    centers, moments = reports.at(np.asarray(data["sample_t_s"], float))
    start = perf_seconds()
    estimate = tracker.update(float(data["t_s"]), B, usable, centers, moments)
    times.append(perf_seconds() - start)
    frames.append(_frame(estimate))


def run(args: argparse.Namespace) -> int:
    if not args.input.exists():
        raise ValueError(f"{args.input}: no such file")
    document = replay(args.input)
    text = json.dumps(document, allow_nan=False)
    if args.json is not None:
        args.json.write_text(text + "\n", encoding="utf-8")
    lost = sum(1 for f in document["frames"] if f["status"] in ("lost", "no_data"))
    print(
        f"{len(document['frames'])} frames, {lost} without an estimate, solve median "
        f"{document['solve_time_ms']['median']:.3f} ms, "
        f"p99 {document['solve_time_ms']['p99']:.3f} ms"
    )
    return 0
