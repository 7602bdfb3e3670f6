"""``capnav hw check``: connect to each configured device and say what was found."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import Any

from drivers.errors import DriverError
from drivers.protocols import Device
from server.config import load_config
from server.devices import build_devices


def register(commands: Any) -> None:
    hw = commands.add_parser("hw", help="hardware utilities")
    sub = hw.add_subparsers(dest="hw_command", required=True, metavar="HW_COMMAND")
    check = sub.add_parser(
        "check",
        help="connect to each configured device and report what it found",
        description=(
            "Connect (read-only) to the arm, the motor and the magnetometer array of the "
            "configuration, report firmware or protocol generation, live sensors and the arm's "
            "mode, then disconnect. Exits non-zero if any device fails. Without --config, the "
            "simulated station."
        ),
    )
    check.add_argument("--config", type=Path, default=None, metavar="FILE.toml")
    check.add_argument("--json", type=Path, default=None, metavar="OUT.json")
    check.set_defaults(run=run)


async def check_devices(config_path: Path | None) -> list[dict[str, Any]]:
    """Connect to each device in turn; one report per device, failures included."""
    config = load_config(config_path)
    devices = build_devices(config)
    reports = []
    try:
        for role, device in (
            ("arm", devices.arm),
            ("rotator", devices.rotator),
            ("magnetometers", devices.magnetometers),
        ):
            reports.append(await _check_one(role, device))
    finally:
        for device in (devices.arm, devices.rotator, devices.magnetometers):
            await device.disconnect()
        if devices.sim is not None:
            await devices.sim.stop()
    return reports


async def _check_one(role: str, device: Device) -> dict[str, Any]:
    try:
        info = await device.connect()
    except DriverError as error:
        return {"role": role, "ok": False, "error": str(error)}
    return {
        "role": role,
        "ok": True,
        "implementation": info.implementation,
        "description": info.description,
        "details": info.details,
    }


def run(args: argparse.Namespace) -> int:
    reports = asyncio.run(check_devices(args.config))
    for report in reports:
        if report["ok"]:
            details = ", ".join(f"{k}={v}" for k, v in report["details"].items())
            print(f"{report['role']:<14} ok    {report['description']} ({details})")
        else:
            print(f"{report['role']:<14} FAIL  {report['error']}")
    if args.json is not None:
        args.json.write_text(json.dumps(reports, indent=2) + "\n", encoding="utf-8")
    failed = [r["role"] for r in reports if not r["ok"]]
    if failed:
        print(f"capnav hw check: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
