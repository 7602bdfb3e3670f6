"""``capnav calibrate``: the procedures run against the simulated world and recover its truth."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from server.cli import main
from simulators.parameters import SensorParams


def _run(tmp_path: Path, *args: str) -> dict[str, Any]:
    out = tmp_path / "out.json"
    assert main(["calibrate", *args, "--json", str(out)]) == 0
    document: dict[str, Any] = json.loads(out.read_text())
    assert document["schema"] == "capnav.calibrate/1"
    return document


def test_registration_recovers_the_simulated_base_translation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    document = _run(tmp_path, "registration", "--scenario", "pvc-straight", "--seed", "1")
    result = document["registration"]["result"]
    truth = document["registration"]["truth"]
    assert result["converged"]
    # It started a tape measure away (20 mm, 2°) and ends within 1 mm: the actuator's field
    # at 25 cm changes by ~10 µT per mm (ref §1.3), so 1 mm is where registration stops
    # being the localization's largest error.
    assert truth["start"]["base_translation_error_norm_mm"] > 15.0
    assert truth["fit"]["base_translation_error_norm_mm"] < 1.0
    assert truth["fit"]["magnet_offset_error_norm_mm"] < 1.0
    assert truth["fit"]["base_rotation_error_deg"] < 0.1
    # The floor is what the TRUE geometry leaves on the same data (noise plus the simulated
    # sensors' gain/alignment/placement errors). The fit minimises the whitened residual, so
    # it ends at or below the floor, and not far below it: it cannot fit the sensors' errors.
    assert result["whitened_rms"] <= truth["floor_whitened_rms"] * (1 + 1e-9)
    assert result["residual_uT"] == pytest.approx(truth["floor_uT"], rel=0.05)
    # The floor itself is the sensors' calibration error: 0.5 % gain and 0.5° alignment of
    # fields of a few hundred µT is a few µT, well above the averaged noise.
    assert truth["noise_floor_uT"] < result["residual_uT"] < 10.0
    printed = capsys.readouterr().out
    assert "registration: 27 poses" in printed and "vs truth" in printed


def test_background_finds_the_dead_and_the_stuck_sensor(tmp_path: Path) -> None:
    scenario = tmp_path / "bad-sensors.json"
    scenario.write_text(
        json.dumps(
            {
                "name": "bad-sensors",
                "material": "pvc",
                "centerline_mm": [[-90, 0, 90], [90, 0, 90]],
                "radius_mm": 11.0,
                "sensors": {"dead": [3], "stuck": [41]},
            }
        )
    )
    document = _run(tmp_path, "background", "--scenario", str(scenario), "--frames", "50")
    result, truth = document["result"], document["truth"]
    assert result["dead"] == [3] and result["stuck"] == [41] and result["noisy"] == []
    noise = SensorParams().noise_uT
    # The pooled scatter is the noise (with quantisation: LSB²/12 adds 0.4 %), and the
    # background is known to σ/√50; the worst of 234 components stays within 5 of those.
    assert result["residual_uT"] == pytest.approx(noise, rel=0.05)
    assert truth["background_error_max_uT"] < 5 * noise / math.sqrt(50)


def test_moments_recover_both_magnitudes(tmp_path: Path) -> None:
    document = _run(tmp_path, "moments", "--scenario", "pvc-straight", "--seed", "2")
    capsule = document["capsule"]
    # The ring is a dipole to ~3e-3 at these distances and the sensors' gains scatter by
    # 0.5 %: 1 % bounds the capsule's |m|, against the N38 grades' ±1.2 % Br spread.
    assert abs(capsule["truth"]["magnitude_error_pct"]) < 1.0
    assert capsule["truth"]["position_error_mm"] < 2.0
    # The actuator's |m| from the registration beats the N42 datasheet's ±1.5 % threefold.
    assert abs(document["registration"]["truth"]["fit"]["moment_error_pct"]) < 0.5


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["registration", "--scenario", "pvc-straight", "--frames", "1"], "--frames"),
        (["background", "--scenario", "no-such-scenario"], "no-such-scenario"),
        (["moments", "--scenario", "pvc-straight", "--start-error-mm", "-3"], "--start-error"),
    ],
)
def test_bad_arguments_give_one_line(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["calibrate", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("capnav calibrate:") and message in err and "\n" not in err
