"""``capnav simulate``: run the simulated world under the ground-truth (oracle) controller."""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

from server.commands.liveview import LiveView
from server.commands.progress import ProgressBar
from server.commands.runs import group_runs, mean_or_none, success_and_speeds
from simulators.clock import SimClock
from simulators.environments import builtin_scenarios, load_scenario
from simulators.oracle import OracleRun, run_oracle, time_limit_for
from simulators.world import Actuation, World


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "simulate",
        help="run the simulated world with a ground-truth propulsion controller",
        description=(
            "Run one insertion in the simulated world. With --oracle the actuator is driven from "
            "the true capsule pose (no localization), to judge the physics on its own. "
            f"Built-in scenarios: {', '.join(builtin_scenarios())}."
        ),
    )
    parser.add_argument(
        "--scenario",
        required=True,
        help="a built-in name or a scenario JSON file; several separated by commas, or 'all'",
    )
    parser.add_argument(
        "--actuation",
        default="rrma",
        help="dma, crma or rrma; several separated by commas, or 'all'",
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=1,
        help="runs per scenario and method (seeds seed, seed+1, ...)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes")
    parser.add_argument(
        "--oracle",
        action="store_true",
        help="drive from the true capsule pose (required; capnav evaluate drives from the "
        "localizer's estimates)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="fixes the station's errors and the tissue"
    )
    parser.add_argument(
        "--time-limit", type=float, default=None, metavar="S", help="simulated seconds"
    )
    parser.add_argument(
        "--plot", type=Path, default=None, metavar="FILE.png", help="save a plot of the run"
    )
    parser.add_argument(
        "--json", type=Path, default=None, metavar="OUT.json", help="write the summary"
    )
    parser.add_argument("--live", action="store_true", help="show the run live in the terminal")
    parser.add_argument(
        "--pace", type=float, default=1.0, help="with --live: simulated seconds per real second"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=run)


def _actuations(text: str) -> list[Actuation]:
    names = [a.value for a in Actuation] if text == "all" else [t.strip() for t in text.split(",")]
    known = [a.value for a in Actuation]
    for name in names:
        if name not in known:
            raise ValueError(f"--actuation: expected {', '.join(known)} or all, got {name!r}")
    return [Actuation(name) for name in names]


def _scenario_names(text: str) -> list[str]:
    return (
        builtin_scenarios() if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
    )


def run(args: argparse.Namespace) -> int:
    if not args.oracle:
        raise ValueError(
            "--oracle is required: simulate drives from the true capsule pose; "
            "capnav evaluate --scenario runs the same closed loop through the localizer"
        )
    if args.pace <= 0 or not math.isfinite(args.pace):
        raise ValueError(f"--pace: expected a positive number, got {args.pace}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise ValueError(f"--time-limit: expected a positive number, got {args.time_limit}")
    if args.trials < 1:
        raise ValueError(f"--trials: expected at least 1, got {args.trials}")
    if args.jobs < 1:
        raise ValueError(f"--jobs: expected at least 1, got {args.jobs}")
    actuations = _actuations(args.actuation)
    names = _scenario_names(args.scenario)
    # Load everything first: a bad scenario is reported before any run starts.
    scenarios = [load_scenario(name) for name in names]
    if len(scenarios) > 1 or len(actuations) > 1 or args.trials > 1:
        if args.live:
            raise ValueError("--live shows one run: give one scenario, one method, one trial")
        return _run_matrix(args, names, actuations)
    scenario = scenarios[0]
    actuation = actuations[0]
    world = World(scenario, actuation, seed=args.seed)
    limit = (
        args.time_limit if args.time_limit is not None else time_limit_for(scenario.tube.length_m)
    )

    progress = ProgressBar(
        f"{scenario.name} {actuation.value}", enabled=not args.quiet and not args.live
    )
    live = LiveView(scenario.tube) if args.live else None
    clock = SimClock(pace=args.pace) if args.live else None
    last_drawn = [-math.inf]

    def on_tick(w: World) -> None:
        s = w.capsule.s_m
        if clock is not None and live is not None:
            clock.wait_until(w.t_s)
            if w.t_s - last_drawn[0] >= 0.1:
                last_drawn[0] = w.t_s
                live.draw(w)
        progress.update(
            s / scenario.tube.length_m,
            f"s={s * 1e3:6.1f}/{scenario.tube.length_m * 1e3:.0f} mm t={w.t_s:6.1f} s",
        )

    result = run_oracle(world, actuation, time_limit_s=limit, on_tick=on_tick)
    progress.close()
    if live is not None:
        live.close()
    summary = summarise(result)
    print(format_summary(summary))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if args.plot is not None:
        from server.commands.plots import plot_oracle_run

        plot_oracle_run(result, scenario.tube, args.plot)
        print(f"plot: {args.plot}", file=sys.stderr)
    return 0


def _one_run(job: tuple[str, str, int, float | None]) -> dict[str, Any]:
    """One oracle run in a worker process; returns its summary."""
    name, actuation, seed, time_limit = job
    scenario = load_scenario(name)
    world = World(scenario, Actuation(actuation), seed=seed)
    return summarise(run_oracle(world, Actuation(actuation), time_limit_s=time_limit))


def _run_matrix(args: argparse.Namespace, names: list[str], actuations: list[Actuation]) -> int:
    jobs = [
        (name, actuation.value, args.seed + trial, args.time_limit)
        for name in names
        for actuation in actuations
        for trial in range(args.trials)
    ]
    progress = ProgressBar("oracle runs", enabled=not args.quiet)
    results: list[dict[str, Any]] = []
    if args.jobs == 1:
        for job in jobs:
            results.append(_one_run(job))
            progress.update(len(results) / len(jobs), f"{len(results)}/{len(jobs)}")
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs) as pool:
            for summary in pool.map(_one_run, jobs):
                results.append(summary)
                progress.update(len(results) / len(jobs), f"{len(results)}/{len(jobs)}")
    progress.close()
    table = aggregate(results)
    print(format_table(table))
    if args.json is not None:
        document = {"schema": "capnav.simulate.matrix/1", "summary": table, "runs": results}
        args.json.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    return 0


def aggregate(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Success rate and speed of the successful runs, per scenario and method."""
    rows = []
    for (scenario, actuation), runs in group_runs(results, "scenario", "actuation").items():
        success_rate, speeds = success_and_speeds(runs)
        rows.append(
            {
                "scenario": scenario,
                "length_mm": runs[0]["length_mm"],
                "actuation": actuation,
                "trials": len(runs),
                "success_rate": success_rate,
                "speed_mm_s_mean": mean_or_none(speeds),
                "speed_mm_s_std": round(statistics.stdev(speeds), 2) if len(speeds) > 1 else None,
                "max_twist_deg_mean": round(statistics.fmean(r["max_twist_deg"] for r in runs), 0),
                "reached_mm_mean": round(statistics.fmean(r["distance_mm"] for r in runs), 1),
            }
        )
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    header = (
        f"{'scenario':<14}{'length':>8}  {'method':<6}{'success':>9}{'speed mm/s':>16}"
        f"{'reached mm':>12}{'twist deg':>11}"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        speed = "-" if r["speed_mm_s_mean"] is None else f"{r['speed_mm_s_mean']:.2f}"
        if r["speed_mm_s_std"] is not None:
            speed += f" ± {r['speed_mm_s_std']:.2f}"
        lines.append(
            f"{r['scenario']:<14}{r['length_mm']:>8.0f}  {r['actuation']:<6}"
            f"{r['success_rate'] * 100:>8.0f}%{speed:>16}{r['reached_mm_mean']:>12.1f}"
            f"{r['max_twist_deg_mean']:>11.0f}"
        )
    return "\n".join(lines)


def summarise(result: OracleRun) -> dict[str, Any]:
    """The run's figures as a JSON-able dict (SI names carry their units)."""
    return {
        "schema": "capnav.simulate/1",
        "scenario": result.scenario,
        "actuation": result.actuation,
        "seed": result.seed,
        "reached_end": result.reached_end,
        "stalled": result.stalled,
        "time_s": round(result.time_s, 3),
        "length_mm": round(result.length_m * 1e3, 1),
        "distance_mm": round(result.distance_m * 1e3, 1),
        "speed_mm_s": round(result.speed_mm_s, 3),
        "max_twist_deg": round(math.degrees(result.max_twist_rad), 1),
        "final_twist_deg": round(math.degrees(result.final_twist_rad), 1),
    }


def format_summary(summary: dict[str, Any]) -> str:
    outcome = (
        "reached the end"
        if summary["reached_end"]
        else ("stalled" if summary["stalled"] else "ran out of time")
    )
    return (
        f"{summary['scenario']} / {summary['actuation']} / seed {summary['seed']}: {outcome}\n"
        f"  time {summary['time_s']:.1f} s, covered {summary['distance_mm']:.1f} of "
        f"{summary['length_mm']:.1f} mm, average speed {summary['speed_mm_s']:.2f} mm/s\n"
        f"  tissue twist: max {summary['max_twist_deg']:.0f} deg, "
        f"final {summary['final_twist_deg']:.0f} deg"
    )
