"""``capnav bench``: measurements (not pass/fail tests) whose figures go to BENCHMARKS.md."""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
from pathlib import Path
from typing import Any

from drivers.clock import perf_seconds
from simulators.environments import load_scenario
from simulators.oracle import OracleController
from simulators.world import Actuation, World


def register(commands: Any) -> None:
    parser = commands.add_parser("bench", help="measure speed and accuracy figures")
    parser.add_argument(
        "target", choices=["sim", "localization", "mpc", "drivers"], help="what to measure"
    )
    parser.add_argument("--json", type=Path, default=None, metavar="OUT.json")
    parser.add_argument("--scenario", default="tube-no4", help="for sim: the scenario to run")
    parser.add_argument(
        "--seconds",
        type=float,
        default=60.0,
        help="for sim: simulated seconds; for loops: seconds of load (at most 600)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="for sim: runs, the median is kept")
    parser.set_defaults(run=run)


def machine() -> dict[str, Any]:
    """The machine the figures were taken on."""
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }


def _timed_oracle_run(scenario_name: str, seconds: float, seed: int) -> tuple[World, float, int]:
    """Run the RRMA oracle with 100 Hz frames for ``seconds``; return the world, wall s, frames."""
    world = World(load_scenario(scenario_name), Actuation.RRMA, seed=seed)
    controller = OracleController(world, Actuation.RRMA)
    frames = 0
    start = perf_seconds()
    t_next = 0.0
    while world.t_s < seconds:
        controller.update()
        t_next += controller.period_s
        frames += len(world.advance_to(t_next, frames=True))
    return world, perf_seconds() - start, frames


def bench_sim(scenario_name: str, seconds: float, repeats: int = 3) -> dict[str, Any]:
    """Real-time factor of the world with the full error model and 100 Hz sensor frames.

    The RRMA oracle drives the actuator through the longest tube, so the arm, the motor, the
    rolling capsule and the sensor sweep are busy all along. One process, one thread (numpy
    on 3-vectors and 80-sensor arrays does not use BLAS threads). The run is repeated with
    different seeds and the median taken, because a shared VM's timing varies by 20 %.
    """
    if not seconds > 0:
        raise ValueError(f"--seconds: expected a positive number, got {seconds}")
    if repeats < 1:
        raise ValueError(f"--repeats: expected at least 1, got {repeats}")
    rtfs = []
    for seed in range(repeats):
        world, wall, frames = _timed_oracle_run(scenario_name, seconds, seed)
        rtfs.append(world.t_s / wall)
        sim_s = world.t_s
    # Per-part costs, measured on the last world afterwards.
    step_times = []
    for _ in range(2000):
        t0 = perf_seconds()
        world.step()
        step_times.append(perf_seconds() - t0)
    frame_times = []
    for _ in range(300):
        t0 = perf_seconds()
        world._measure(world.t_s - 0.02)
        frame_times.append(perf_seconds() - t0)
    return {
        "schema": "capnav.bench.sim/1",
        "scenario": scenario_name,
        "actuation": "rrma",
        "repeats": repeats,
        "sim_s": round(sim_s, 3),
        "rtf": round(statistics.median(rtfs), 1),
        "rtf_min": round(min(rtfs), 1),
        "rtf_max": round(max(rtfs), 1),
        "frames": frames,
        "frame_rate_hz": round(frames / sim_s, 1),
        "physics_rate_hz": round(1.0 / world.dt_s, 1),
        "physics_step_us_median": round(statistics.median(step_times) * 1e6, 1),
        "frame_us_median": round(statistics.median(frame_times) * 1e6, 1),
        "note": "frame_us_median times one frame alone; in the run, frames are swept in "
        "batches per control period, which costs less per frame",
    }


def _report(figures: dict[str, Any], path: Path | None) -> int:
    """Print and write the figures, with the machine they were taken on."""
    text = json.dumps({**figures, "machine": machine()}, indent=2)
    print(text)
    if path is not None:
        path.write_text(text + "\n", encoding="utf-8")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.target == "drivers":
        from server.commands.bench_drivers import bench_drivers

        return _report(bench_drivers(), args.json)
    if args.target == "mpc":
        from server.commands.bench_mpc import bench_mpc

        return _report(bench_mpc(), args.json)
    if args.target == "localization":
        from server.commands.bench_localization import bench_localization

        return _report(bench_localization(), args.json)
    result = bench_sim(args.scenario, args.seconds, args.repeats)
    _report(result, args.json)
    print(f"rtf {result['rtf']}x real time", file=sys.stderr)
    return 0
