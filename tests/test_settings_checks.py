"""Every settings class refuses a value that is not finite or is out of range, naming it,
at construction: later, such a value is a wrong motion rather than an error."""

from __future__ import annotations

import math
from typing import Any

import pytest

from algorithms.actuation_force import ActuationStrategy, PlacementLimits
from algorithms.navigator import NavigatorConfig
from algorithms.operator_model import OperatorParams
from algorithms.propulsion import PropulsionSettings
from algorithms.settings_checks import check_fields
from algorithms.trajectory_following import FollowerSettings

REFUSED: list[tuple[type, str, Any]] = [
    # A negative cap moved the actuator away from its placement (x = -19 mm for +84 mm).
    (PropulsionSettings, "max_actuator_speed_mm_s", -10.0),
    (PropulsionSettings, "governor_rate_deg_s", math.nan),
    (PropulsionSettings, "stall_lead_step_deg", -10.0),
    (PropulsionSettings, "max_step_gap_s", 0.0),
    (PropulsionSettings, "lead_angle_deg", 60.0),  # beyond max_lead_angle_deg
    (PropulsionSettings, "v_slow_mm_s", 20.0),  # above v_max_mm_s
    (FollowerSettings, "placement_samples", 2),  # failed at the first step, state changed
    (FollowerSettings, "placement_samples", 16.5),
    (FollowerSettings, "placement_evaluations", True),
    (ActuationStrategy, "flip_threshold", math.nan),
    (ActuationStrategy, "rrma_frequency_hz", math.inf),
    (PlacementLimits, "min_height_m", math.nan),  # its penalty vanished: max(0, nan) = 0
    (PlacementLimits, "max_distance_m", math.inf),
    (OperatorParams, "interval_max_s", math.inf),
    (OperatorParams, "confirm_looks", 2.5),
    (NavigatorConfig, "goal_tolerance_m", -0.002),
    (NavigatorConfig, "progress_timeout_s", math.nan),
    (NavigatorConfig, "max_step_gap_s", math.inf),
]


@pytest.mark.parametrize(("cls", "name", "value"), REFUSED)
def test_a_bad_setting_is_refused_by_name(cls: type, name: str, value: Any) -> None:
    with pytest.raises(ValueError, match=name):
        cls(**{name: value})


@pytest.mark.parametrize(
    "cls",
    [
        PropulsionSettings,
        FollowerSettings,
        ActuationStrategy,
        PlacementLimits,
        OperatorParams,
        NavigatorConfig,
    ],
)
def test_the_defaults_are_accepted(cls: type) -> None:
    cls()


def test_the_message_names_the_class_the_field_and_the_value() -> None:
    class Settings:
        speed = -1.0
        count = 3
        flag = True

    with pytest.raises(
        ValueError, match=r"^Settings\.speed: expected a positive number, got -1\.0$"
    ):
        check_fields(Settings(), positive=("speed",))
    with pytest.raises(ValueError, match=r"^Settings\.count: expected an integer >= 4, got 3$"):
        check_fields(Settings(), integers={"count": 4})
    with pytest.raises(ValueError, match=r"Settings\.flag: expected a finite number, got True"):
        check_fields(Settings(), finite=("flag",))
    check_fields(Settings(), non_negative=("count",), integers={"count": 3})
