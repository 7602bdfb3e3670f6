"""SimClock: virtual time for the simulated station and the lock-step harness.

Free-running (``pace=None``), virtual time jumps to each requested moment at once, so a
simulation runs as fast as the host allows. Paced (``pace=N``), virtual time advances at N ×
real time, which is what a person watching a demo wants.
"""

from __future__ import annotations

import asyncio
import time


class SimClock:
    """Virtual seconds, starting at ``start_s``.

    Parameters
    ----------
    pace : float or None
        None: free-running. Otherwise the ratio of virtual to real time (1.0: real time).
    start_s : float
        The virtual time at construction.
    """

    def __init__(self, pace: float | None = None, start_s: float = 0.0) -> None:
        if pace is not None and not pace > 0:
            raise ValueError(f"pace: expected a positive ratio or None, got {pace!r}")
        self.pace = pace
        self._t = float(start_s)
        self._real_origin = time.monotonic()
        self._virtual_origin = self._t

    def now(self) -> float:
        if self.pace is None:
            return self._t
        elapsed = time.monotonic() - self._real_origin
        return max(self._t, self._virtual_origin + elapsed * self.pace)

    def advance_to(self, t_s: float) -> None:
        """Move virtual time forward to ``t_s`` (never backward). Free-running only."""
        if t_s > self._t:
            self._t = t_s

    def wait_until(self, t_s: float) -> None:
        """Block the calling thread until ``t_s`` (paced), or jump there (free-running).

        For synchronous command-line runs; the daemon uses :meth:`sleep_until`.
        """
        if self.pace is not None:
            delay = (t_s - self.now()) / self.pace
            if delay > 0:
                time.sleep(delay)
        self.advance_to(t_s)

    async def sleep_until(self, t_s: float) -> None:
        if self.pace is not None:
            delay = (t_s - self.now()) / self.pace
            await asyncio.sleep(max(delay, 0.0))
        else:
            await asyncio.sleep(0)
        self.advance_to(t_s)
