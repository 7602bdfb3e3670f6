"""The scenario loader and the built-in library that mirrors the paper's experiments."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulators.environments import (
    Scenario,
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    parse_scenario,
)
from simulators.parameters import MATERIAL_PRESETS, PhysicsParams, SensorParams

# The environments of the paper and their stated lengths (Tables I–III), mm.
PAPER_LENGTH_MM = {
    "pvc-straight": 180.0,
    "colon-exvivo": 155.0,
    "tube-no1": 224.0,
    "tube-no2": 378.0,
    "tube-no3": 564.0,
    "tube-no4": 678.0,
    "colon-200": 200.0,
}
# Smallest bend radius the 35 mm rigid capsule is to pass (the brief's limits), mm.
MIN_BEND_RADIUS_MM = {name: 50.0 if name == "tube-no4" else 60.0 for name in PAPER_LENGTH_MM}
# Goals per environment (paper §III-C: one goal in Tube No.1, two elsewhere in Table III).
GOAL_COUNT = {"tube-no1": 1, "tube-no2": 2, "tube-no3": 2, "tube-no4": 2, "colon-200": 2}


def valid() -> dict[str, Any]:
    return {
        "name": "s-bend",
        "material": "pvc",
        "centerline_mm": [[-150, 0, 90], [-50, 40, 95], [50, -40, 100], [150, 0, 90]],
        "radius_mm": 10.0,
        "goals_s": [0.3, 0.7],
        "physics": {},
        "sensors": {},
    }


# --- the built-in library ------------------------------------------------------------------
def test_the_library_holds_the_papers_environments() -> None:
    assert set(builtin_scenarios()) == set(PAPER_LENGTH_MM)


@pytest.fixture(scope="module", params=sorted(PAPER_LENGTH_MM))
def builtin(request: pytest.FixtureRequest) -> Scenario:
    return load_scenario(request.param)


def test_builtin_loads_under_its_own_name(builtin: Scenario) -> None:
    assert builtin.source == f"builtin:{builtin.name}"
    assert builtin.tube.name == builtin.name
    assert "[A]" in builtin.description  # the bore or radius is an assumption, and says so


def test_builtin_has_the_papers_length(builtin: Scenario) -> None:
    assert abs(builtin.tube.length_m * 1e3 - PAPER_LENGTH_MM[builtin.name]) <= 1.0


def test_builtin_lies_over_the_array_at_patient_height(builtin: Scenario) -> None:
    # The whole spline, not only the given points: a spline can bulge between them.
    p = builtin.tube.points(np.linspace(0.0, builtin.tube.length_m, 2001))
    assert np.abs(p[:, 0]).max() <= 0.24
    assert np.abs(p[:, 1]).max() <= 0.18
    assert p[:, 2].min() >= 0.080
    assert p[:, 2].max() <= 0.110


def test_builtin_bends_are_passable(builtin: Scenario) -> None:
    assert builtin.tube.max_curvature_1_m <= 1.0 / (MIN_BEND_RADIUS_MM[builtin.name] * 1e-3)


def test_builtin_goals_material_and_bore(builtin: Scenario) -> None:
    assert all(0.0 <= g <= 1.0 for g in builtin.goals_s)
    assert len(builtin.goals_s) == GOAL_COUNT.get(builtin.name, 1)
    r = builtin.tube.radius(np.linspace(0.0, builtin.tube.length_m, 500))
    if builtin.name.startswith("colon"):
        assert builtin.material == "colon"
        assert (
            builtin.physics.friction_coefficient
            == MATERIAL_PRESETS["colon"]["friction_coefficient"]
        )
        # A collapsed lumen, narrower than the 8 mm capsule radius, that varies along the way.
        assert 0.004 <= r.min() < r.max() <= 0.006
    else:
        assert builtin.material == "pvc"
        assert builtin.physics == PhysicsParams()
        np.testing.assert_allclose(r, 0.011)


def test_straight_tube_is_straight() -> None:
    tube = load_scenario("pvc-straight").tube
    assert tube.max_curvature_1_m < 1e-9


def test_a_builtin_loads_from_its_file_as_well(tmp_path: Path) -> None:
    by_name = load_scenario("tube-no2")
    path = tmp_path / "copy.json"
    path.write_text(json.dumps(json.loads(_builtin_text("tube-no2"))), encoding="utf-8")
    by_path = load_scenario(path)
    assert by_path.source == str(path)
    assert by_path.tube.length_m == by_name.tube.length_m
    assert by_path.goals_s == by_name.goals_s


def _builtin_text(name: str) -> str:
    import importlib.resources

    return importlib.resources.files("simulators").joinpath(f"scenarios/{name}.json").read_text()


# --- parsing ------------------------------------------------------------------------------------
def test_a_valid_scenario_parses_with_defaults() -> None:
    scenario = parse_scenario(valid(), "s-bend.json")
    assert scenario.name == "s-bend"
    assert scenario.goals_s == (0.3, 0.7)
    assert scenario.description == ""
    assert scenario.sensors == SensorParams()
    np.testing.assert_allclose(scenario.tube.sample(0.0).point, [-0.15, 0.0, 0.09])
    np.testing.assert_allclose(scenario.tube.sample(1e9).point, [0.15, 0.0, 0.09])
    data = valid()
    for key in ("goals_s", "physics", "sensors"):
        del data[key]
    assert parse_scenario(data, "minimal.json").goals_s == ()


def test_overrides_take_effect() -> None:
    data = valid()
    data["material"] = "colon"
    data["physics"] = {"friction_coefficient": 0.12, "peristalsis": True}
    data["sensors"] = {"noise_uT": 0.8, "dead": [3, 41], "stuck": [7.0]}
    scenario = parse_scenario(data, "over.json")
    assert scenario.physics.friction_coefficient == 0.12
    assert scenario.physics.peristalsis is True
    # The rest of the colon preset stays.
    assert (
        scenario.physics.tissue_hoop_stiffness_N_per_m
        == MATERIAL_PRESETS["colon"]["tissue_hoop_stiffness_N_per_m"]
    )
    assert scenario.sensors.noise_uT == 0.8
    assert scenario.sensors.dead == (3, 41)
    assert scenario.sensors.stuck == (7,)
    assert all(type(i) is int for i in scenario.sensors.stuck)


def test_per_point_radius_is_used() -> None:
    data = valid()
    data["radius_mm"] = [10, 12, 8, 11]
    tube = parse_scenario(data, "r.json").tube
    r = tube.radius(tube.knots_s_m)
    np.testing.assert_allclose(r, [0.010, 0.012, 0.008, 0.011], atol=1e-6)


def _set(path: str, value: Any) -> Any:
    def mutate(data: dict[str, Any]) -> None:
        keys = path.split(".")
        target: Any = data
        for key in keys[:-1]:
            target = target[int(key)] if isinstance(target, list) else target[key]
        last = keys[-1]
        if value is _DELETE:
            del target[last]
        elif isinstance(target, list):
            target[int(last)] = value
        else:
            target[last] = value

    return mutate


_DELETE = object()

BAD_FIELDS = [
    ("missing name", _set("name", _DELETE), "name: missing"),
    ("empty name", _set("name", " "), "name: expected a non-empty string"),
    ("bad material", _set("material", "steel"), 'material: expected "pvc" or "colon", got "steel"'),
    (
        "one point",
        _set("centerline_mm", [[0, 0, 90]]),
        "centerline_mm: expected a list of at least 2",
    ),
    (
        "non-numeric point",
        _set("centerline_mm.1.0", "a"),
        'centerline_mm[1][0]: expected a finite number, got "a"',
    ),
    (
        "boolean coordinate",
        _set("centerline_mm.1.0", True),
        "centerline_mm[1][0]: expected a finite number",
    ),
    (
        "two coordinates",
        _set("centerline_mm.2", [1, 2]),
        "centerline_mm[2]: expected a point [x, y, z]",
    ),
    (
        "NaN coordinate",
        _set("centerline_mm.1.2", float("nan")),
        "centerline_mm[1][2]: expected a finite number, got NaN",
    ),
    (
        "repeated point",
        _set("centerline_mm.2", [-50, 40, 95]),
        "centerline_mm[2]: repeats the previous point",
    ),
    ("negative radius", _set("radius_mm", -1), "radius_mm: expected a positive number"),
    (
        "negative radius at a point",
        _set("radius_mm", [10, 10, -1, 10]),
        "radius_mm[2]: expected a positive number, got -1",
    ),
    ("wrong radius count", _set("radius_mm", [10, 10, 10]), "radius_mm: expected one number or 4"),
    ("goal 1.5", _set("goals_s", [0.3, 1.5]), "goals_s[1]: expected a number in [0, 1], got 1.5"),
    ("goals not a list", _set("goals_s", 0.5), "goals_s: expected a list"),
    ("unknown top-level key", _set("colour", "red"), "unknown key 'colour'"),
    (
        "unknown physics name",
        _set("physics", {"frction": 0.3}),
        "physics.frction: unknown parameter",
    ),
    ("physics not an object", _set("physics", [1]), "physics: expected an object"),
    (
        "wrong type in sensors",
        _set("sensors", {"noise_uT": "loud"}),
        "sensors.noise_uT: expected a number",
    ),
    (
        "dead index 80",
        _set("sensors", {"dead": [3, 80]}),
        "sensors.dead[1]: expected an integer sensor index in [0, 80), got 80",
    ),
    (
        "fractional stuck index",
        _set("sensors", {"stuck": [2.5]}),
        "sensors.stuck[0]: expected an integer",
    ),
    (
        "background not 3 numbers",
        _set("sensors", {"background_uT": [1, 2]}),
        "sensors.background_uT: expected 3 numbers",
    ),
    ("description not text", _set("description", 3), "description: expected a string"),
    # Values of the right kind outside their domain fail at load, naming the field (they
    # used to load, then divide by zero, hang or run nonsense once the world was built).
    ("no frame rate", _set("sensors", {"rate_hz": 0}), "sensors.rate_hz: expected a positive"),
    ("negative frame rate", _set("sensors", {"rate_hz": -100}), "sensors.rate_hz: expected a pos"),
    (
        "sweep longer than a frame",
        _set("sensors", {"rate_hz": 200}),
        "sensors.sweep_s: expected at most the frame period",
    ),
    (
        "negative noise",
        _set("sensors", {"noise_uT": -0.8}),
        "sensors.noise_uT: expected a number >=",
    ),
    ("no sensor pitch", _set("sensors", {"pitch_mm": 0}), "sensors.pitch_mm: expected a positive"),
    (
        "NaN in the background",
        _set("sensors", {"background_uT": [float("nan"), 0, 0]}),
        "sensors.background_uT: expected a list of finite numbers",
    ),
    (
        "infinite dead index",
        _set("sensors", {"dead": [float("inf")]}),
        "sensors.dead: expected a list of finite numbers",
    ),
    (
        "NaN dead index",
        _set("sensors", {"dead": [float("nan")]}),
        "sensors.dead: expected a list of finite numbers",
    ),
    (
        "massless capsule",
        _set("physics", {"capsule_mass_g": 0}),
        "physics.capsule_mass_g: expected",
    ),
    ("no time step", _set("physics", {"physics_dt_s": 0}), "physics.physics_dt_s: expected a pos"),
    (
        "negative friction",
        _set("physics", {"friction_coefficient": -0.25}),
        "physics.friction_coefficient: expected a number >= 0",
    ),
    (
        "negative length",
        _set("physics", {"capsule_length_mm": -35}),
        "physics.capsule_length_mm: expected a positive",
    ),
    (
        "ring wider than the capsule",
        _set("physics", {"ring_outer_diameter_mm": 20}),
        "physics.ring_inner_diameter_mm, ring_outer_diameter_mm: expected inner < outer",
    ),
    (
        "all the roll into the tissue",
        _set("physics", {"twist_transfer": 1.0}),
        "physics.twist_transfer: expected a fraction in [0, 1)",
    ),
    (
        "peristalsis range reversed",
        _set("physics", {"peristalsis_force_mN": [30, 5]}),
        "physics.peristalsis_force_mN: expected [lowest, highest]",
    ),
    (
        "an integer too long for a float",
        _set("physics", {"fold_load_N": 10**400}),
        "physics.fold_load_N: expected a finite number",
    ),
    ("a radius too long for a float", _set("radius_mm", 10**400), "radius_mm: expected a positive"),
    (
        "a lumen below the array",
        _set("centerline_mm", [[-20, 0, -30], [20, 0, -30]]),
        "centerline_mm: the lumen dips below the sensor plane (z = 0) 0 mm along it",
    ),
    (
        "a lumen whose wall touches through the array",
        _set("radius_mm", 95),
        "the patient lies on the array, above it",
    ),
]


@pytest.mark.parametrize(("label", "mutate", "message"), BAD_FIELDS, ids=[b[0] for b in BAD_FIELDS])
def test_each_malformed_field_is_named(label: str, mutate: Any, message: str) -> None:
    data = copy.deepcopy(valid())
    mutate(data)
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, "tube-x.json")
    text = str(info.value)
    assert text.startswith("tube-x.json: ")
    assert message in text
    assert "\n" not in text


def test_a_malformed_file_names_the_file_and_field(tmp_path: Path) -> None:
    path = tmp_path / "tube-x.json"
    data = valid()
    data["radius_mm"] = [10, 10, -1, 10]
    path.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(
        ScenarioError, match=r"tube-x\.json: radius_mm\[2\]: expected a positive number, got -1$"
    ):
        load_scenario(path)


def test_nan_written_in_the_json_file_is_caught(tmp_path: Path) -> None:
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(valid()).replace("95]", "NaN]", 1), encoding="utf-8")
    with pytest.raises(
        ScenarioError, match=r"centerline_mm\[1\]\[2\]: expected a finite number, got NaN"
    ):
        load_scenario(path)


def test_invalid_json_gives_the_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text('{\n  "name": "x",\n  "material": "pvc",,\n}\n', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"broken\.json: invalid JSON at line 3, column"):
        load_scenario(path)


def test_duplicate_keys_are_an_error(tmp_path: Path) -> None:
    path = tmp_path / "dup.json"
    text = json.dumps(valid())
    path.write_text(text[:-1] + ', "radius_mm": 5}', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"dup\.json: radius_mm: duplicate key"):
        load_scenario(path)


def test_top_level_must_be_an_object(tmp_path: Path) -> None:
    path = tmp_path / "list.json"
    path.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(
        ScenarioError, match=r"list\.json: expected a JSON object at the top level, got a list"
    ):
        load_scenario(path)


@pytest.mark.parametrize("what", ["no-such-scenario", "missing/file.json"])
def test_unknown_names_and_missing_files_list_the_builtins(what: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(what)
    text = str(info.value)
    assert text.startswith(what)
    assert all(name in text for name in PAPER_LENGTH_MM)
    assert "\n" not in text
