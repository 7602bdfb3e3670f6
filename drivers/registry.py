"""Implementations chosen by name from the configuration, imported only when asked for.

Vendor libraries (ur_rtde, python-can, smbus2) are imported by the implementation modules,
never here, so the simulated station runs where none of them is installed. The simulated
devices live in :mod:`simulators`; they are named here as strings and imported lazily, so
``drivers`` has no import-time dependency on them.
"""

from __future__ import annotations

import importlib
from typing import Any

from drivers.errors import DriverUnavailableError

IMPLEMENTATIONS: dict[str, dict[str, str]] = {
    "arm": {
        "ur": "drivers.ur_arm:URArm",
        "sim": "simulators.station:SimArmDevice",
    },
    "rotator": {
        "rmd": "drivers.rmd:RMDMotor",
        "sim": "simulators.station:SimRotatorDevice",
    },
    "magnetometers": {
        "ak8963": "drivers.ak8963_array:AK8963Array",
        "sim": "simulators.station:SimMagnetometerDevice",
    },
}


def implementation(role: str, name: str) -> Any:
    """The class registered for ``role`` under ``name``.

    Raises
    ------
    DriverUnavailableError
        If the role or name is unknown (the message lists the known ones), or the module
        cannot be imported here (a missing vendor library, for example).
    """
    if role not in IMPLEMENTATIONS:
        raise DriverUnavailableError(
            f"unknown device role {role!r} (known: {', '.join(IMPLEMENTATIONS)})"
        )
    table = IMPLEMENTATIONS[role]
    if name not in table:
        raise DriverUnavailableError(
            f"unknown implementation {name!r} (known: {', '.join(table)})", device=role
        )
    module_name, _, class_name = table[name].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise DriverUnavailableError(
            f"implementation {name!r} needs {error.name or module_name}, not installed here",
            device=role,
        ) from error
    try:
        return getattr(module, class_name)
    except AttributeError as error:
        raise DriverUnavailableError(f"{table[name]} does not exist", device=role) from error
