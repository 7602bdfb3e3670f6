"""The simulated station as its localizer knows it: what calibration would give it.

The localizer never sees the simulator's truth. It gets the sensors' nominal positions, a
background captured with no magnets present (as ``capnav calibrate background`` does), the
noise level and the capsule's nominal moment; the actuator pose it gets later comes from the
arm's and motor's reports.
"""

from __future__ import annotations

import numpy as np

from algorithms.localization import ArrayModel
from simulators.world import World


def array_model_for(world: World, background_frames: int = 20) -> ArrayModel:
    """The calibrated array model of ``world``'s station.

    Parameters
    ----------
    world : World
        The simulated station.
    background_frames : int
        Sweeps averaged for the background capture, with neither magnet present.
    """
    sensors = world.sensors
    n = sensors.n_sensors
    frames = [
        sensors.measure(0.0, np.zeros(n), None, None, None, None, None).B_T
        for _ in range(background_frames)
    ]
    return ArrayModel(
        sensor_positions_m=sensors.layout.positions_m,
        background_T=np.mean(frames, axis=0),
        noise_T=world.scenario.sensors.noise_uT * 1e-6,
        capsule_moment_Am2=world.scenario.physics.capsule_moment_Am2,
    )
