"""A one-line progress bar for long runs, on stderr, redrawn in place on a terminal."""

from __future__ import annotations

import sys
from typing import TextIO


class ProgressBar:
    """Shows ``fraction`` done and a free-text status; quiet when ``enabled`` is false."""

    def __init__(
        self, label: str, enabled: bool = True, width: int = 30, stream: TextIO | None = None
    ) -> None:
        self.label = label
        self.enabled = enabled
        self.width = width
        self.stream = stream or sys.stderr
        self._tty = self.stream.isatty()
        self._last_shown = -1

    def update(self, fraction: float, status: str = "") -> None:
        if not self.enabled:
            return
        fraction = min(max(fraction, 0.0), 1.0)
        permille = int(fraction * 1000)
        # Off a terminal, print a line per 10 %, not a flood of redraws.
        step = 1 if self._tty else 100
        if permille // step == self._last_shown // step and permille != 1000:
            return
        self._last_shown = permille
        filled = int(fraction * self.width)
        bar = "#" * filled + "." * (self.width - filled)
        line = f"{self.label} [{bar}] {fraction * 100:5.1f}% {status}"
        if self._tty:
            self.stream.write("\r" + line.ljust(100)[:120])
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._tty:
            self.stream.write("\n")
            self.stream.flush()
