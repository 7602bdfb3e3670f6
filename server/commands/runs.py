"""Summaries of repeated runs, shared by ``capnav simulate`` and ``capnav evaluate``."""

from __future__ import annotations

import statistics
from typing import Any

Run = dict[str, Any]


def group_runs(runs: list[Run], *keys: str) -> dict[tuple[Any, ...], list[Run]]:
    """Runs grouped by the values of ``keys``, in order of first appearance."""
    groups: dict[tuple[Any, ...], list[Run]] = {}
    for run in runs:
        groups.setdefault(tuple(run[k] for k in keys), []).append(run)
    return groups


def success_and_speeds(group: list[Run]) -> tuple[float, list[float]]:
    """The share of runs that reached the end, and the speeds (mm/s) of those that did."""
    done = [r for r in group if r["reached_end"]]
    return round(len(done) / len(group), 3), [r["speed_mm_s"] for r in done]


def mean_or_none(values: list[float], digits: int = 2) -> float | None:
    """The rounded mean, or None for no values (JSON null: nothing succeeded)."""
    return round(statistics.fmean(values), digits) if values else None
