"""The command line: `capnav simulate` and `capnav bench sim`, their outputs and their errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.cli import main
from server.commands import bench, evaluate, simulate


def test_simulate_writes_a_summary_and_a_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.json"
    plot = tmp_path / "run.png"
    status = main(
        [
            "simulate",
            "--scenario",
            "pvc-straight",
            "--actuation",
            "crma",
            "--oracle",
            "--quiet",
            "--json",
            str(out),
            "--plot",
            str(plot),
        ]
    )
    assert status == 0
    summary = json.loads(out.read_text())
    assert summary["schema"] == "capnav.simulate/1"
    assert summary["reached_end"] is True
    assert summary["length_mm"] == pytest.approx(180.0, abs=1.0)
    assert summary["speed_mm_s"] > 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "reached the end" in capsys.readouterr().out


def test_simulate_matrix_aggregates_trials(tmp_path: Path) -> None:
    out = tmp_path / "matrix.json"
    status = main(
        [
            "simulate",
            "--scenario",
            "pvc-straight",
            "--actuation",
            "rrma,dma",
            "--oracle",
            "--trials",
            "2",
            "--quiet",
            "--time-limit",
            "5",
            "--json",
            str(out),
        ]
    )
    assert status == 0
    document = json.loads(out.read_text())
    assert [row["actuation"] for row in document["summary"]] == ["rrma", "dma"]
    assert all(row["trials"] == 2 for row in document["summary"])
    assert sorted({run["seed"] for run in document["runs"]}) == [0, 1]
    # Five simulated seconds cannot cover 180 mm at 10 mm/s.
    assert all(row["success_rate"] == 0.0 for row in document["summary"])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["simulate", "--scenario", "pvc-straight"], "--oracle is required"),
        (["simulate", "--scenario", "nowhere", "--oracle"], "built-in"),
        (
            ["simulate", "--scenario", "pvc-straight", "--oracle", "--actuation", "push"],
            "--actuation",
        ),
        (["simulate", "--scenario", "pvc-straight", "--oracle", "--pace", "0"], "--pace"),
        (["simulate", "--scenario", "pvc-straight", "--oracle", "--trials", "0"], "--trials"),
        (["bench", "sim", "--seconds", "-1"], "--seconds"),
    ],
)
def test_bad_arguments_give_one_clear_line_and_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1


@pytest.mark.parametrize(
    ("command", "option", "where", "message"),
    [
        (["evaluate", "--scenario", "pvc-straight"], "--json", "missing/x.json", "does not exist"),
        (["evaluate", "--scenario", "pvc-straight"], "--plots", "a-file", "is not a directory"),
        (["simulate", "--scenario", "pvc-straight", "--oracle"], "--plot", ".", "is a directory"),
        (["bench", "sim"], "--json", ".", "is a directory"),
    ],
)
def test_an_output_that_cannot_be_written_is_refused_before_the_run(
    command: list[str],
    option: str,
    where: str,
    message: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # The runs these commands would start take from seconds to half an hour; none may start.
    def must_not_run(args: object) -> int:
        raise AssertionError("the run started")

    for module in (bench, evaluate, simulate):
        monkeypatch.setattr(module, "run", must_not_run)  # what the sub-parser registers
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a-file").write_text("", encoding="utf-8")
    assert main([*command, option, where]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"capnav {command[0]}: {option}: ") and message in err, err


def test_a_malformed_scenario_file_names_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps({"name": "x", "material": "pvc", "centerline_mm": [[0, 0, 90]], "radius_mm": 10})
    )
    assert main(["simulate", "--scenario", str(bad), "--oracle"]) == 2
    assert "centerline_mm" in capsys.readouterr().err


def test_bench_sim_reports_the_real_time_factor(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "sim", "--seconds", "2", "--repeats", "1", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["rtf"] > 0
    assert figures["frame_rate_hz"] == pytest.approx(100.0, rel=0.05)
    assert {"physics_step_us_median", "frame_us_median", "machine"} <= figures.keys()


def test_bench_drivers_reports_round_trips_and_the_modelled_sweep() -> None:
    from server.commands.bench_drivers import bench_drivers

    figures = bench_drivers(round_trips=50, frames=5)
    assert set(figures["rmd_round_trip"]) == {"v1", "v4"}
    assert figures["rmd_round_trip"]["v4"]["n"] == 50
    sweep = figures["ak8963_sweep"]
    # The bus-timing model is deterministic: 10 parallel buses of 8 sensors fit a 100 Hz
    # frame, one bus of 80 does not.
    assert sweep["sweep_ms_max"] < sweep["frame_budget_ms"] < sweep["single_bus_sweep_ms_model"]


def test_bench_mpc_reports_its_solve_times(tmp_path: Path) -> None:
    from server.commands.bench_mpc import bench_mpc

    out = tmp_path / "bench-mpc.json"
    assert main(["bench", "mpc", "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    # Like every bench document: its schema, and the machine it was measured on.
    assert written["schema"] == "capnav.bench.mpc/1" and "processor" in written["machine"]
    figures = bench_mpc(n_solves=20)
    assert figures["scenarios"] >= 3 and figures["horizon"] >= 10
    assert figures["failures"] == 0
    assert {"solve_ms_median", "solve_ms_p99", "solver"} <= figures.keys()
