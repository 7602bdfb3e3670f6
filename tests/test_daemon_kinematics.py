"""The daemon's command → arm/motor mapping: the shaft is kept the way round the arm holds it."""

from __future__ import annotations

import math

import numpy as np

from algorithms.actuation_force import ActuationStrategy
from server.config import GeometryConfig
from server.daemon.kinematics import ActuatorMapping, nominal_kinematics


def test_a_reversed_shaft_is_recognised_in_the_world_frame_of_a_yawed_base() -> None:
    kinematics = nominal_kinematics(GeometryConfig())  # the base is yawed (−90° by default)
    mapping = ActuatorMapping(kinematics, math.radians(720.0))
    capsule = np.array([0.0, 0.0, 0.09])
    center = capsule + np.array([0.0, 0.0, 0.15])
    # The arm holds the shaft along world +x ...
    _, held = kinematics.flange_for(center, np.array([1.0, 0.0, 0.0]))
    command = ActuationStrategy().command(0.3, capsule, np.array([1.0, 0.0, 0.0]), None, center)
    # ... and straight above a capsule lying along x the strategy asks for −x (ref §3.2).
    assert command.spin_axis @ np.array([1.0, 0.0, 0.0]) < -0.99
    served = mapping.served(command, held)
    assert np.allclose(served.spin_axis, -command.spin_axis)
    assert served.motor_target == -command.motor_target
    assert np.allclose(served.moment_dir, command.moment_dir)
    # Held the same way round as commanded: served as it is.
    _, aligned = kinematics.flange_for(center, command.spin_axis)
    assert mapping.served(command, aligned) is command
