"""A live top view of the simulated world in the terminal (no display needed)."""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING, TextIO

import numpy as np

if TYPE_CHECKING:
    from simulators.environments import Tube
    from simulators.world import World

_WIDTH, _HEIGHT = 64, 20
_X_RANGE_M = (-0.30, 0.30)
_Y_RANGE_M = (-0.24, 0.24)


class LiveView:
    """Draws the sensor grid, the tube, the capsule (O), its trail (*) and the actuator (A)."""

    def __init__(self, tube: Tube, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stdout
        self._tty = self.stream.isatty()
        self._base = [[" "] * _WIDTH for _ in range(_HEIGHT)]
        for x in np.linspace(-0.27, 0.27, 10):
            for y in np.linspace(-0.21, 0.21, 8):
                self._put(self._base, x, y, "+")
        for p in tube.points(np.linspace(0.0, tube.length_m, 400)):
            self._put(self._base, p[0], p[1], ".")
        self._trail: list[tuple[float, float]] = []
        self._drawn = False

    @staticmethod
    def _cell(x: float, y: float) -> tuple[int, int] | None:
        col = int((x - _X_RANGE_M[0]) / (_X_RANGE_M[1] - _X_RANGE_M[0]) * (_WIDTH - 1) + 0.5)
        row = int((_Y_RANGE_M[1] - y) / (_Y_RANGE_M[1] - _Y_RANGE_M[0]) * (_HEIGHT - 1) + 0.5)
        if 0 <= col < _WIDTH and 0 <= row < _HEIGHT:
            return row, col
        return None

    def _put(self, grid: list[list[str]], x: float, y: float, char: str) -> None:
        cell = self._cell(x, y)
        if cell is not None:
            grid[cell[0]][cell[1]] = char

    def draw(self, world: World) -> None:
        capsule = world.capsule.state()
        actuator = world.actuator_pose()
        self._trail.append((float(capsule.position[0]), float(capsule.position[1])))
        grid = [row[:] for row in self._base]
        for x, y in self._trail:
            self._put(grid, x, y, "*")
        self._put(grid, actuator.center_m[0], actuator.center_m[1], "A")
        self._put(grid, capsule.position[0], capsule.position[1], "O")
        tube = world.scenario.tube
        status = (
            f" t={world.t_s:7.1f} s  s={capsule.s_m * 1e3:6.1f}/{tube.length_m * 1e3:.0f} mm  "
            f"v={capsule.speed_m_s * 1e3:6.2f} mm/s  "
            f"roll={math.degrees(capsule.roll_rad) % 360:5.1f} deg  "
            f"twist={math.degrees(capsule.twist_rad):6.1f} deg"
        )
        lines = ["".join(row) for row in grid] + [status]
        if self._tty:
            if self._drawn:
                self.stream.write(f"\x1b[{len(lines)}F")
            self.stream.write("\n".join(line.ljust(_WIDTH) for line in lines) + "\n")
        else:
            self.stream.write(status + "\n")
        self._drawn = True
        self.stream.flush()

    def close(self) -> None:
        self.stream.flush()
