"""Magnetic localization of the capsule: the joint capsule + actuator fit, its global
initialisation, the adaptive sub-array and the per-frame tracker.

Pure numpy/scipy; no clocks, no I/O. Sensor flags come in as a boolean ``usable`` mask.
"""

from algorithms.localization.initialization import (
    Initialisation,
    SearchGrid,
    global_search,
    initialise,
)
from algorithms.localization.solver import solve_pose, solve_problem
from algorithms.localization.subarray import select_subarray
from algorithms.localization.tracker import SensorCalibration, Tracker, quality_of
from algorithms.localization.types import (
    ActuatorPrior,
    ArrayModel,
    Estimate,
    PoseState,
    SolveResult,
    Status,
    TrackerConfig,
)

__all__ = [
    "ActuatorPrior",
    "ArrayModel",
    "Estimate",
    "Initialisation",
    "PoseState",
    "SearchGrid",
    "SensorCalibration",
    "SolveResult",
    "Status",
    "Tracker",
    "TrackerConfig",
    "global_search",
    "initialise",
    "quality_of",
    "select_subarray",
    "solve_pose",
    "solve_problem",
]
