"""Plots of simulated runs (matplotlib, written to files; no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from simulators.environments import Tube
    from simulators.oracle import OracleRun


def plot_oracle_run(result: OracleRun, tube: Tube, path: Path) -> None:
    """Top view of the tube, capsule and actuator paths; arc length and speed over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, progress) = plt.subplots(1, 2, figsize=(12, 4.8))
    centre = tube.points(np.linspace(0.0, tube.length_m, 500)) * 1e3
    top.plot(centre[:, 0], centre[:, 1], color="0.7", lw=6, label="lumen")
    if len(result.positions_m):
        top.plot(
            result.positions_m[:, 0] * 1e3, result.positions_m[:, 1] * 1e3, "b-", label="capsule"
        )
        top.plot(
            result.actuator_m[:, 0] * 1e3,
            result.actuator_m[:, 1] * 1e3,
            "r--",
            lw=1,
            label="actuator",
        )
    gx, gy = np.meshgrid(np.linspace(-270, 270, 10), np.linspace(-210, 210, 8))
    top.plot(gx.ravel(), gy.ravel(), "k+", ms=4, label="sensors")
    top.set_aspect("equal")
    top.set_xlabel("x (mm)")
    top.set_ylabel("y (mm)")
    top.set_title(f"{result.scenario} / {result.actuation} (top view)")
    top.legend(loc="upper right", fontsize=8)
    progress.plot(result.t_s, result.s_m * 1e3, "b-")
    progress.axhline(result.length_m * 1e3, color="0.5", ls=":")
    progress.set_xlabel("t (s)")
    progress.set_ylabel("arc length (mm)")
    progress.set_title(
        f"average {result.speed_mm_s:.2f} mm/s, max twist {np.degrees(result.max_twist_rad):.0f}°"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
