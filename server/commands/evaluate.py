"""``capnav evaluate``: the paper's experiments in simulation, closed loop, beside its tables.

Closed loop means: simulated sensors → the tracker → automatic propulsion → the simulated arm
and motor → physics (:mod:`server.evaluation.closed_loop`); the truth only scores the runs.
Only Table I (``--table ap``: AP insertion success rate and speed) is implemented so far.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
from pathlib import Path
from typing import Any

from server.commands.progress import ProgressBar
from server.commands.runs import group_runs, mean_or_none, success_and_speeds
from server.evaluation.closed_loop import InsertionResult, run_insertion
from simulators.environments import load_scenario
from simulators.world import Actuation

SCHEMA = "capnav.evaluate/1"
TABLE_I_ENVIRONMENTS = ("pvc-straight", "colon-exvivo")
"""The built-in scenarios of the paper's Table I: the 180 mm PVC tube, the 155 mm colon."""
TABLE_I_PAPER: dict[tuple[str, str], tuple[float, float | None]] = {
    ("pvc-straight", "dma"): (1.0, 0.81),
    ("pvc-straight", "crma"): (1.0, 8.41),
    ("pvc-straight", "rrma"): (1.0, 8.70),
    ("colon-exvivo", "dma"): (0.0, None),
    ("colon-exvivo", "crma"): (0.4, 2.58),
    ("colon-exvivo", "rrma"): (1.0, 2.48),
}
"""The paper's Table I: (success rate, mean speed mm/s) per environment and method."""
_ORDER = (Actuation.DMA, Actuation.CRMA, Actuation.RRMA)


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "evaluate",
        help="run the paper's experiments in simulation, closed loop",
        description=(
            "Closed-loop evaluation: simulated sensors, the localizer, automatic propulsion "
            "(default settings), the simulated arm and motor, physics. --table ap runs the "
            "paper's Table I (PVC tube and colon; DMA, CRMA, RRMA)."
        ),
    )
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--table", choices=("ap",), help="a table of the paper (ap: Table I)")
    what.add_argument("--scenario", help="a built-in scenario name or a scenario JSON file")
    parser.add_argument(
        "--actuation",
        default="rrma",
        choices=[a.value for a in Actuation],
        help="with --scenario: the method (default rrma)",
    )
    parser.add_argument("--trials", type=int, default=5, help="runs per cell (seeds S, S+1...)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first trial")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes")
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds per run (default: a minute plus the length at 0.5 mm/s)",
    )
    parser.add_argument(
        "--json", type=Path, default=None, metavar="OUT.json", help=f"write {SCHEMA}"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=run)


Job = tuple[str, str, int, float | None]


def _one_run(job: Job) -> dict[str, Any]:
    """One closed-loop insertion (in a worker process); returns its JSON-able record."""
    name, actuation, seed, time_limit = job
    return run_record(run_insertion(load_scenario(name), actuation, seed, time_limit))


def run_record(result: InsertionResult) -> dict[str, Any]:
    """One run's figures, units in the key names."""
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


def summarise(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Summary rows of the ``capnav.evaluate/1`` schema: success rate and the mean speed of
    the successful runs (null when none succeeded), per environment and method."""
    rows = []
    for (environment, actuation), group in group_runs(runs, "environment", "actuation").items():
        success_rate, speeds = success_and_speeds(group)
        rows.append(
            {
                "environment": environment,
                "length_mm": group[0]["length_mm"],
                "actuation": actuation,
                "insertion": {
                    "trials": len(group),
                    "success_rate": success_rate,
                    "speed_mm_s": mean_or_none(speeds),
                },
            }
        )
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    """The summary beside the paper's Table I values, where the paper has them."""
    header = (
        f"{'environment':<14}{'length':>7}  {'method':<6}{'trials':>7}{'success':>9}"
        f"{'speed mm/s':>12}   {'paper success':>13}{'paper mm/s':>11}"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        ins = r["insertion"]
        speed = "-" if ins["speed_mm_s"] is None else f"{ins['speed_mm_s']:.2f}"
        paper = TABLE_I_PAPER.get((r["environment"], r["actuation"]))
        if paper is None:
            paper_success = paper_speed = ""
        else:
            paper_success = f"{paper[0] * 100:.0f}%"
            paper_speed = "-" if paper[1] is None else f"{paper[1]:.2f}"
        lines.append(
            f"{r['environment']:<14}{r['length_mm']:>7.0f}  {r['actuation']:<6}"
            f"{ins['trials']:>7}{ins['success_rate'] * 100:>8.0f}%{speed:>12}   "
            f"{paper_success:>13}{paper_speed:>11}"
        )
    return "\n".join(lines)


def evaluate(jobs: list[Job], workers: int = 1, quiet: bool = True) -> dict[str, Any]:
    """Run the jobs (in ``workers`` processes) and return the ``capnav.evaluate/1`` document."""
    progress = ProgressBar("closed-loop runs", enabled=not quiet)
    runs: list[dict[str, Any]] = []
    if workers == 1:
        for job in jobs:
            runs.append(_one_run(job))
            progress.update(len(runs) / len(jobs), f"{len(runs)}/{len(jobs)}")
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
            for record in pool.map(_one_run, jobs):
                runs.append(record)
                progress.update(len(runs) / len(jobs), f"{len(runs)}/{len(jobs)}")
    progress.close()
    return {"schema": SCHEMA, "summary": summarise(runs), "runs": runs}


def run(args: argparse.Namespace) -> int:
    if args.trials < 1:
        raise ValueError(f"--trials: expected at least 1, got {args.trials}")
    if args.jobs < 1:
        raise ValueError(f"--jobs: expected at least 1, got {args.jobs}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise ValueError(f"--time-limit: expected a positive number, got {args.time_limit}")
    if args.table == "ap":
        cells = [(name, a.value) for name in TABLE_I_ENVIRONMENTS for a in _ORDER]
    else:
        load_scenario(args.scenario)  # a bad scenario is reported before any run starts
        cells = [(args.scenario, args.actuation)]
    jobs: list[Job] = [
        (name, actuation, args.seed + trial, args.time_limit)
        for name, actuation in cells
        for trial in range(args.trials)
    ]
    document = evaluate(jobs, args.jobs, quiet=args.quiet)
    print(format_table(document["summary"]))
    if args.json is not None:
        args.json.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    return 0
