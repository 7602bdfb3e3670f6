"""``capnav evaluate``: the paper's experiments in simulation, closed loop, beside its tables.

Closed loop means: simulated sensors → the localizer → the Navigator (automatic propulsion,
trajectory following, backward AP, tele-operation by a simulated operator) → the simulated
arm and motor → physics (:mod:`server.evaluation`); the truth only scores the runs.

- ``--table ap``: Table I, AP insertion success rate and speed (PVC tube, colon; 3 methods).
- ``--table tf``: Table II, trajectory following along a specified trajectory (same cells).
- ``--table navigation``: Table III, whole examinations in five environments under RRMA.
- ``--scenario FILE``: AP insertions in any scenario; with ``--withdrawal``, examinations.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import statistics
from pathlib import Path
from typing import Any

import threadpoolctl

from server.commands.progress import ProgressBar
from server.commands.runs import group_runs, mean_or_none, success_and_speeds
from server.evaluation.closed_loop import InsertionResult, run_insertion
from server.evaluation.navigation import (
    examination_record,
    run_examination,
    run_tracking,
    tracking_record,
)
from simulators.environments import load_scenario
from simulators.world import Actuation

SCHEMA = "capnav.evaluate/1"
TABLE_I_ENVIRONMENTS = ("pvc-straight", "colon-exvivo")
"""The built-in scenarios of the paper's Tables I and II: the 180 mm PVC tube, the 155 mm colon."""
TABLE_III_ENVIRONMENTS = ("tube-no1", "tube-no2", "tube-no3", "tube-no4", "colon-200")
"""Table III's five environments."""
TABLE_I_PAPER: dict[tuple[str, str], tuple[float, float | None]] = {
    ("pvc-straight", "dma"): (1.0, 0.81),
    ("pvc-straight", "crma"): (1.0, 8.41),
    ("pvc-straight", "rrma"): (1.0, 8.70),
    ("colon-exvivo", "dma"): (0.0, None),
    ("colon-exvivo", "crma"): (0.4, 2.58),
    ("colon-exvivo", "rrma"): (1.0, 2.48),
}
"""The paper's Table I: (success rate, mean speed mm/s) per environment and method."""
TABLE_II_PAPER: dict[tuple[str, str], tuple[float, float | None, float | None]] = {
    ("pvc-straight", "dma"): (1.0, 15.3, 2.8),
    ("pvc-straight", "crma"): (1.0, 9.8, 2.2),
    ("pvc-straight", "rrma"): (1.0, 3.8, 2.5),
    ("colon-exvivo", "dma"): (0.0, None, None),
    ("colon-exvivo", "crma"): (1.0, 9.2, 3.8),
    ("colon-exvivo", "rrma"): (1.0, 7.9, 4.2),
}
"""The paper's Table II: (success rate, tracking error mean and std, mm)."""
TABLE_III_PAPER: dict[str, tuple[float, dict[str, tuple[float, float, float | None, float]]]] = {
    "tube-no1": (
        2.29,
        {"teleop": (2.9, 2.1, None, 0.66), "backward_ap": (2.7, 1.9, None, 0.95),
         "tf": (2.8, 2.3, None, 2.74)},
    ),
    "tube-no2": (
        2.80,
        {"teleop": (3.1, 2.5, 6.8, 0.50), "backward_ap": (3.3, 2.8, 7.8, 0.88),
         "tf": (3.7, 3.1, 5.3, 1.68)},
    ),
    "tube-no3": (
        1.83,
        {"teleop": (2.1, 1.6, 12.4, 0.74), "backward_ap": (2.4, 1.8, 11.28, 0.77),
         "tf": (2.2, 1.6, 5.6, 1.60)},
    ),
    "tube-no4": (
        2.30,
        {"teleop": (2.4, 1.8, 12.6, 0.71), "backward_ap": (2.5, 1.7, 12.2, 0.78),
         "tf": (3.2, 2.7, 9.5, 1.88)},
    ),
    "colon-200": (
        5.10,
        {"teleop": (4.7, 3.1, 5.6, 0.52), "backward_ap": (3.4, 3.1, 2.7, 0.76),
         "tf": (3.6, 3.1, 1.5, 0.78)},
    ),
}  # fmt: skip
"""The paper's Table III: insertion speed (mm/s), then per withdrawal method the accuracy
mean and std (mm), the repeatability (mm; none in tube No.1, one goal) and the speed (mm/s)."""
WITHDRAWAL_METHODS = ("teleop", "backward-ap", "tf")
_ORDER = (Actuation.DMA, Actuation.CRMA, Actuation.RRMA)


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "evaluate",
        help="run the paper's experiments in simulation, closed loop",
        description=(
            "Closed-loop evaluation: simulated sensors, the localizer, the Navigator, the "
            "simulated arm and motor, physics. --table ap|tf|navigation runs the paper's "
            "Table I, II or III; --scenario runs any scenario (insertions, or whole "
            "examinations with --withdrawal)."
        ),
    )
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--table",
        choices=("ap", "tf", "navigation"),
        help="a table of the paper (ap: Table I, tf: Table II, navigation: Table III)",
    )
    what.add_argument("--scenario", help="a built-in scenario name or a scenario JSON file")
    parser.add_argument(
        "--actuation",
        default=None,
        choices=[a.value for a in Actuation],
        help="with --scenario: the method (default rrma)",
    )
    parser.add_argument(
        "--withdrawal",
        default=None,
        metavar="METHODS",
        help="with --scenario: run examinations, withdrawing by these comma-separated "
        f"methods ({', '.join(WITHDRAWAL_METHODS)})",
    )
    parser.add_argument("--trials", type=int, default=5, help="runs per cell (seeds S, S+1...)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first trial")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes")
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds per insertion or tracking run "
        "(default: a minute plus the length at 0.5 mm/s)",
    )
    parser.add_argument(
        "--json", type=Path, default=None, metavar="OUT.json", help=f"write {SCHEMA}"
    )
    parser.add_argument(
        "--plots", type=Path, default=None, metavar="DIR", help="save plots of paths and runs"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=run)


# One job: (kind, scenario, actuation, seed, time limit, withdrawal methods, keep traces).
Job = tuple[str, str, str, int, float | None, tuple[str, ...], bool]


def _one_run(job: Job) -> dict[str, Any]:
    """One closed-loop run (in a worker process); returns its JSON-able record."""
    kind, name, actuation, seed, time_limit, methods, traces = job
    scenario = load_scenario(name)
    if kind == "insertion":
        return run_record(run_insertion(scenario, actuation, seed, time_limit))
    if kind == "tracking":
        return tracking_record(run_tracking(scenario, actuation, seed, time_limit))
    record = examination_record(
        run_examination(scenario, seed, methods, actuation, keep_traces=traces)
    )
    record["actuation"] = actuation
    record["scenario"] = name  # what loads it again (a built-in name or a file), for plots
    return record


def run_record(result: InsertionResult) -> dict[str, Any]:
    """One insertion's figures, units in the key names."""
    return {
        "environment": result.scenario,
        "actuation": result.actuation,
        "seed": result.seed,
        "reached_end": result.reached_end,
        "stalled": result.stalled,
        "time_s": round(result.time_s, 3),
        "length_mm": round(result.length_m * 1e3, 1),
        "distance_mm": round(result.distance_m * 1e3, 1),
        "speed_mm_s": round(result.speed_mm_s, 3),
        "frames": result.frames,
        "lost_frames": result.lost_frames,
        "position_rmse_mm": None
        if math.isnan(result.position_rmse_m)
        else round(result.position_rmse_m * 1e3, 3),
    }


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return round(statistics.fmean(values), 2), round(std, 2)


def summarise(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Summary rows of the ``capnav.evaluate/1`` schema, per environment and method: the keys
    each kind of run measures (insertion, tracking, withdrawal); means over the successful
    runs (null when none succeeded)."""
    rows = []
    for (environment, actuation), group in group_runs(runs, "environment", "actuation").items():
        row: dict[str, Any] = {
            "environment": environment,
            "length_mm": group[0]["length_mm"],
            "actuation": actuation,
        }
        if "reached_end" in group[0]:
            success_rate, speeds = success_and_speeds(group)
            row["insertion"] = {
                "trials": len(group),
                "success_rate": success_rate,
                "speed_mm_s": mean_or_none(speeds),
            }
        elif "tracking_error_mm" in group[0]:
            done = [r for r in group if r["reached"]]
            mean, std = _mean_std([r["tracking_error_mm"] for r in done])
            row["tracking"] = {
                "trials": len(group),
                "success_rate": round(len(done) / len(group), 3),
                "error_mm_mean": mean,
                "error_mm_std": std,
            }
        else:
            inserted = [r for r in group if r["inserted"]]
            row["insertion"] = {
                "trials": len(group),
                "success_rate": round(len(inserted) / len(group), 3),
                "speed_mm_s": mean_or_none([r["insertion_speed_mm_s"] for r in inserted]),
            }
            row["withdrawal"] = _withdrawal_summary(inserted)
        rows.append(row)
    return rows


def _withdrawal_summary(examinations: list[dict[str, Any]]) -> dict[str, Any]:
    methods: list[str] = []
    for r in examinations:
        methods += [m for m in r["withdrawal"] if m not in methods]
    summary: dict[str, Any] = {}
    for method in methods:
        visits = [
            v for r in examinations for v in r["withdrawal"].get(method, {}).get("visits", [])
        ]
        reached = [v for v in visits if v["reached"]]
        repeats = [
            r["withdrawal"][method]["repeatability_mm"]
            for r in examinations
            if r["withdrawal"].get(method, {}).get("repeatability_mm") is not None
        ]
        mean, std = _mean_std([v["accuracy_mm"] for v in reached])
        cell: dict[str, Any] = {
            "visits": len(visits),
            "success_rate": round(len(reached) / len(visits), 3) if visits else 0.0,
            "accuracy_mm_mean": mean,
            "accuracy_mm_std": std,
            "speed_mm_s": mean_or_none([v["speed_mm_s"] for v in reached]),
        }
        if repeats:
            cell["repeatability_mm"] = round(statistics.fmean(repeats), 2)
        summary[method] = cell
    return summary


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_table(rows: list[dict[str, Any]]) -> str:
    """The summary beside the paper's values, where the paper has them."""
    blocks = []
    insertions = [r for r in rows if "insertion" in r and "withdrawal" not in r]
    if insertions:
        header = (
            f"{'environment':<14}{'length':>7}  {'method':<6}{'trials':>7}{'success':>9}"
            f"{'speed mm/s':>12}   {'paper success':>13}{'paper mm/s':>11}"
        )
        lines = ["Table I: automatic propulsion", header, "-" * len(header)]
        for r in insertions:
            ins = r["insertion"]
            paper = TABLE_I_PAPER.get((r["environment"], r["actuation"]))
            p_success = "" if paper is None else f"{paper[0] * 100:.0f}%"
            p_speed = "" if paper is None else _fmt(paper[1])
            lines.append(
                f"{r['environment']:<14}{r['length_mm']:>7.0f}  {r['actuation']:<6}"
                f"{ins['trials']:>7}{ins['success_rate'] * 100:>8.0f}%"
                f"{_fmt(ins['speed_mm_s']):>12}   {p_success:>13}{p_speed:>11}"
            )
        blocks.append("\n".join(lines))
    tracking = [r for r in rows if "tracking" in r]
    if tracking:
        header = (
            f"{'environment':<14}{'method':<6}{'trials':>7}{'success':>9}{'error mm':>15}"
            f"   {'paper success':>13}{'paper error mm':>16}"
        )
        lines = ["Table II: trajectory following", header, "-" * len(header)]
        for r in tracking:
            tr = r["tracking"]
            err = f"{_fmt(tr['error_mm_mean'])} ± {_fmt(tr['error_mm_std'])}"
            paper2 = TABLE_II_PAPER.get((r["environment"], r["actuation"]))
            p_success = "" if paper2 is None else f"{paper2[0] * 100:.0f}%"
            p_err = "" if paper2 is None else f"{_fmt(paper2[1], 1)} ± {_fmt(paper2[2], 1)}"
            lines.append(
                f"{r['environment']:<14}{r['actuation']:<6}{tr['trials']:>7}"
                f"{tr['success_rate'] * 100:>8.0f}%{err:>15}   {p_success:>13}{p_err:>16}"
            )
        blocks.append("\n".join(lines))
    navigation = [r for r in rows if "withdrawal" in r]
    if navigation:
        header = (
            f"{'environment':<12}{'insert mm/s':>12}  {'method':<12}{'success':>8}"
            f"{'accuracy mm':>15}{'repeat mm':>10}{'mm/s':>7}   "
            f"{'paper: acc mm':>14}{'rep':>6}{'mm/s':>6}{'ins':>6}"
        )
        lines = ["Table III: navigation (insertion by AP under RRMA)", header, "-" * len(header)]
        for r in navigation:
            paper3 = TABLE_III_PAPER.get(r["environment"])
            ins = r["insertion"]
            first = True
            for key, cell in r["withdrawal"].items():
                acc = f"{_fmt(cell['accuracy_mm_mean'])} ± {_fmt(cell['accuracy_mm_std'])}"
                p_cells = (
                    ""
                    if paper3 is None or key not in paper3[1]
                    else (
                        f"{paper3[1][key][0]:>9.1f} ± {paper3[1][key][1]:.1f}"
                        f"{_fmt(paper3[1][key][2], 1):>6}{paper3[1][key][3]:>6.2f}"
                    )
                )
                p_ins = f"{paper3[0]:>6.2f}" if paper3 is not None and first else ""
                env = r["environment"] if first else ""
                speed = _fmt(ins["speed_mm_s"]) if first else ""
                lines.append(
                    f"{env:<12}{speed:>12}  {key:<12}{cell['success_rate'] * 100:>7.0f}%"
                    f"{acc:>15}{_fmt(cell.get('repeatability_mm')):>10}"
                    f"{_fmt(cell['speed_mm_s']):>7}   {p_cells:<26}{p_ins}"
                )
                first = False
            if first:
                lines.append(f"{r['environment']:<12}{'-':>12}  insertion failed in every trial")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _one_blas_thread() -> None:
    """A worker process's BLAS runs on its own thread: the pool already gives every core a
    process, and the closed loop's small matrices gain nothing from more threads (they only
    compete with the other workers)."""
    threadpoolctl.threadpool_limits(limits=1, user_api="blas")


def _longest_first(jobs: list[Job]) -> list[int]:
    """Job indices, the longest tube first: handed out in that order, the last runs to
    finish are short ones, and no worker is left running a long one alone at the end."""
    lengths = {name: load_scenario(name).tube.length_m for name in {job[1] for job in jobs}}
    return sorted(range(len(jobs)), key=lambda i: -lengths[jobs[i][1]])


def evaluate(jobs: list[Job], workers: int = 1, quiet: bool = True) -> dict[str, Any]:
    """Run the jobs (in ``workers`` processes) and return the ``capnav.evaluate/1`` document
    (its runs in the jobs' order, whichever finished first)."""
    progress = ProgressBar("closed-loop runs", enabled=not quiet)
    records: dict[int, dict[str, Any]] = {}

    def done(index: int, record: dict[str, Any]) -> None:
        records[index] = record
        progress.update(len(records) / len(jobs), f"{len(records)}/{len(jobs)}")

    if workers == 1:
        for index, job in enumerate(jobs):
            done(index, _one_run(job))
    else:
        with concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, initializer=_one_blas_thread
        ) as pool:
            futures = {pool.submit(_one_run, jobs[i]): i for i in _longest_first(jobs)}
            for future in concurrent.futures.as_completed(futures):
                done(futures[future], future.result())
    progress.close()
    runs = [records[i] for i in range(len(jobs))]
    return {"schema": SCHEMA, "summary": summarise(runs), "runs": runs}


def _methods(text: str | None) -> tuple[str, ...]:
    if text is None:
        return ()
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in methods if m not in WITHDRAWAL_METHODS]
    if unknown or not methods:
        raise ValueError(
            f"--withdrawal: expected comma-separated methods from "
            f"{', '.join(WITHDRAWAL_METHODS)}, got {text!r}"
        )
    repeated = sorted({m for m in methods if methods.count(m) > 1})
    if repeated:
        # Each method's withdrawal is one result per examination: a second would overwrite it.
        raise ValueError(f"--withdrawal: {', '.join(repeated)} named more than once in {text!r}")
    return methods


def build_jobs(args: argparse.Namespace) -> list[Job]:
    """The runs the arguments ask for (validated before any starts)."""
    if args.trials < 1:
        raise ValueError(f"--trials: expected at least 1, got {args.trials}")
    if args.jobs < 1:
        raise ValueError(f"--jobs: expected at least 1, got {args.jobs}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise ValueError(f"--time-limit: expected a positive number, got {args.time_limit}")
    methods = _methods(args.withdrawal)
    if methods and args.table is not None:
        raise ValueError("--withdrawal: goes with --scenario (the tables fix their methods)")
    if args.actuation is not None and args.table is not None:
        raise ValueError("--actuation: goes with --scenario (the tables fix their actuations)")
    traces = args.plots is not None
    cells: list[tuple[str, str, str, tuple[str, ...]]]
    if args.table in ("ap", "tf"):
        kind = "insertion" if args.table == "ap" else "tracking"
        cells = [(kind, name, a.value, ()) for name in TABLE_I_ENVIRONMENTS for a in _ORDER]
    elif args.table == "navigation":
        cells = [
            ("examination", name, "rrma", WITHDRAWAL_METHODS) for name in TABLE_III_ENVIRONMENTS
        ]
    else:
        load_scenario(args.scenario)  # a bad scenario is reported before any run starts
        kind = "examination" if methods else "insertion"
        cells = [(kind, args.scenario, args.actuation or Actuation.RRMA.value, methods)]
    return [
        (kind, name, actuation, args.seed + trial, args.time_limit, m, traces)
        for kind, name, actuation, m in cells
        for trial in range(args.trials)
    ]


def run(args: argparse.Namespace) -> int:
    jobs = build_jobs(args)
    document = evaluate(jobs, args.jobs, quiet=args.quiet)
    print(format_table(document["summary"]))
    if args.json is not None:
        args.json.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    if args.plots is not None:
        from server.commands.evaluation_plots import save_plots

        written = save_plots(document["runs"], args.plots)
        print(f"plots: {len(written)} files in {args.plots}")
    return 0


__all__: list[str] = ["SCHEMA", "build_jobs", "evaluate", "format_table", "register", "summarise"]
