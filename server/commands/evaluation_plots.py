"""Plots of ``capnav evaluate`` runs (matplotlib, written to files; no display needed).

One file per examination: the top view of the lumen, the path generated from the insertion,
the goals, and each withdrawal method's true capsule track; and the side view (arc length
of the track over time is in the JSON).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from simulators.environments import load_scenario

_COLOURS = {"tf": "tab:green", "backward_ap": "tab:orange", "teleop": "tab:purple"}
"""By the methods' keys in the evaluation JSON (``WITHDRAWAL_KEY``)."""


def save_plots(runs: list[dict[str, Any]], directory: Path) -> list[Path]:
    """Write the plots of the examination runs (those with a path) into ``directory``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for run in runs:
        points = run.get("path_points_m")
        if not points:
            continue
        tube = load_scenario(run.get("scenario", run["environment"])).tube
        centre = tube.points(np.linspace(0.0, tube.length_m, 400)) * 1e3
        path = np.asarray(points) * 1e3
        fig, (top, side) = plt.subplots(1, 2, figsize=(13, 5))
        for ax, (i, j), label in ((top, (0, 1), "y"), (side, (0, 2), "z")):
            ax.plot(centre[:, i], centre[:, j], color="0.8", lw=8, label="lumen")
            ax.plot(path[:, i], path[:, j], "b-", lw=1.5, label="generated path")
            for method, w in run["withdrawal"].items():
                trace = np.asarray(w.get("trace_m") or np.zeros((0, 3))) * 1e3
                if len(trace):
                    ax.plot(
                        trace[:, i],
                        trace[:, j],
                        "-",
                        lw=1,
                        color=_COLOURS.get(method),
                        label=f"{method} (true)",
                    )
                for v in w["visits"]:
                    f = np.asarray(v["final_position_m"]) * 1e3
                    ax.plot(f[i], f[j], "x", color=_COLOURS.get(method), ms=7)
            for s in run["goals_s"]:
                g = path[min(round(s * (len(path) - 1)), len(path) - 1)]
                ax.plot(g[i], g[j], "o", mfc="gold", mec="k", ms=9)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel(f"{label} (mm)")
        top.set_aspect("equal")
        top.set_title(f"{run['environment']} seed {run['seed']}: top view (goals: gold)")
        side.set_title("side view")
        top.legend(loc="best", fontsize=7)
        fig.tight_layout()
        out = directory / f"{run['environment']}-seed{run['seed']}.png"
        fig.savefig(out, dpi=100)
        plt.close(fig)
        written.append(out)
    return written
