"""Fan-out to WebSocket clients: one bounded, drop-oldest queue per client.

The telemetry loop builds one snapshot per tick and offers it to every client whose chosen
rate makes it due; workflow events and command results go to the clients too. A client that
reads slowly loses its oldest messages (counted), never slows the loop: ``offer`` only
appends to a deque.
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Any

from server.daemon.auth import Principal


class ClientQueue:
    """The outgoing messages of one client."""

    def __init__(self, principal: Principal, capacity: int, rate_hz: float = 10.0) -> None:
        self.principal = principal
        self.rate_hz = rate_hz
        self.next_t_s = 0.0
        self.dropped = 0
        self.sent = 0
        self._items: deque[dict[str, Any]] = deque(maxlen=capacity)
        self._event = asyncio.Event()

    def offer(self, message: dict[str, Any]) -> None:
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(message)
        self._event.set()

    async def get(self) -> dict[str, Any]:
        while not self._items:
            self._event.clear()
            await self._event.wait()
        self.sent += 1
        return self._items.popleft()

    def __len__(self) -> int:
        return len(self._items)


class TelemetryHub:
    """The connected clients."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.clients: set[ClientQueue] = set()

    def connect(self, principal: Principal) -> ClientQueue:
        client = ClientQueue(principal, self.capacity)
        self.clients.add(client)
        return client

    def disconnect(self, client: ClientQueue) -> None:
        self.clients.discard(client)

    def due(self, t_s: float) -> list[ClientQueue]:
        """Clients whose telemetry is due at ``t_s`` (real seconds), advancing their schedule."""
        out = []
        for client in self.clients:
            if t_s >= client.next_t_s:
                period = 1.0 / client.rate_hz
                # Keep the phase, but do not burst after a stall.
                client.next_t_s = max(client.next_t_s + period, t_s + 0.5 * period)
                out.append(client)
        return out

    def broadcast(self, message: dict[str, Any]) -> None:
        for client in self.clients:
            client.offer(message)

    @property
    def dropped(self) -> int:
        return sum(c.dropped for c in self.clients)
