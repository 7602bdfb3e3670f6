"""``/ws?token=...``: telemetry at the client's rate, jogs, the REST operations, the e-stop.

Each client has a bounded drop-oldest queue (:class:`~server.daemon.telemetry.ClientQueue`);
one task sends from it and one reads the client's messages, so a slow reader only loses its
own oldest messages.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.daemon.auth import Principal
from server.daemon.operations import execute
from server.daemon.station import Station
from server.daemon.telemetry import ClientQueue

router = APIRouter()
log = logging.getLogger(__name__)

_MIN_RATE_HZ, _MAX_RATE_HZ = 1.0, 60.0
_MAX_PENDING = 32
"""Messages of one client waiting for their turn (a client that floods gets refusals)."""


@router.websocket("/ws")
async def websocket(ws: WebSocket) -> None:
    station: Station = ws.app.state.station
    principal = station.auth.principal(ws.query_params.get("token"))
    if principal is None:
        await ws.close(code=4401, reason="missing or unknown token")
        return
    await ws.accept()
    client = station.hub.connect(principal)
    sender = asyncio.create_task(_send(ws, client))
    # Messages are answered in order, one at a time, by one task; an e-stop is not put in
    # that line: it is answered at once, beside whatever the line is doing (an acknowledge
    # may wait seconds for a safe stop, a calibration ten for its frames).
    pending: asyncio.Queue[str] = asyncio.Queue(maxsize=_MAX_PENDING)
    started: set[asyncio.Task[None]] = set()
    runner = asyncio.create_task(_answer_in_order(station, principal, client, pending, started))
    estops: set[asyncio.Task[None]] = set()
    try:
        while True:
            frame = await ws.receive()
            if frame["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(frame.get("code", 1000))
            text = frame.get("text")
            if text is None:
                # A binary frame: receive_text() raised KeyError and cut the connection.
                client.offer(_error("result", "expected a JSON text frame, got a binary one"))
                continue
            if _is_estop(text):
                task = asyncio.create_task(_answer(station, principal, client, text))
                estops.add(task)
                task.add_done_callback(estops.discard)
            elif pending.full():
                client.offer(_error("result", f"more than {_MAX_PENDING} messages unanswered"))
            else:
                pending.put_nowait(text)
    except WebSocketDisconnect:
        pass
    finally:
        station.hub.disconnect(client)
        # What has started is carried out (an abort cut off while it waited for the control
        # step left the insertion running). Of what waits in the line, the stops are carried
        # out in their order (the physician who sent one and closed the page meant it) and
        # the rest is dropped with the client.
        runner.cancel()
        sender.cancel()
        for task in (runner, sender):
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                await task
        stops = [text for text in _drain(pending) if _action_of(text) in _STOPS]
        if stops:
            task = asyncio.create_task(_answer_each(station, principal, client, stops))
            started.add(task)
        if started:
            await asyncio.gather(*started, return_exceptions=True)


_STOPS = ("abort", "pause")
"""The actions that only stop motion: carried out even when their client has gone before
their turn came (an e-stop never waits for a turn)."""


def _drain(pending: asyncio.Queue[str]) -> list[str]:
    texts = []
    while not pending.empty():
        texts.append(pending.get_nowait())
    return texts


async def _answer_each(
    station: Station, principal: Principal, client: ClientQueue, texts: list[str]
) -> None:
    for text in texts:
        await _answer(station, principal, client, text)


def _is_estop(text: str) -> bool:
    return _action_of(text) == "estop"


def _action_of(text: str) -> object:
    """The action a message asks for ("estop" for an e-stop message), or None."""
    try:
        message = json.loads(text)
    except json.JSONDecodeError:
        return None
    if not isinstance(message, dict):
        return None
    kind = message.get("type")
    if kind == "estop":
        return "estop"
    return message.get("action") if kind == "action" else None


async def _answer_in_order(
    station: Station,
    principal: Principal,
    client: ClientQueue,
    pending: asyncio.Queue[str],
    started: set[asyncio.Task[None]],
) -> None:
    """Answer the line's messages one at a time; each runs in a task of its own in
    ``started``, shielded, so cancelling the line does not cut one off halfway."""
    while True:
        text = await pending.get()
        task = asyncio.create_task(_answer(station, principal, client, text))
        started.add(task)
        task.add_done_callback(started.discard)
        await asyncio.shield(task)


async def _answer(station: Station, principal: Principal, client: ClientQueue, text: str) -> None:
    try:
        reply = await _handle(station, principal, client, text)
    except Exception as error:  # one bad message must not cut the link
        # Closing would drop the operator's connection (and the e-stop key on it).
        log.exception("websocket message failed: %.200s", text)
        reply = {
            "type": "result",
            "id": None,
            "ok": False,
            "status": 500,
            "detail": f"internal error: {type(error).__name__}: {error}",
        }
    if reply is not None:
        client.offer(reply)


async def _send(ws: WebSocket, client: ClientQueue) -> None:
    while True:
        message = await client.get()
        await ws.send_text(message.text)


def _error(kind: str, detail: str, ident: Any = None) -> dict[str, Any]:
    return {"type": "result", "id": ident, "ok": False, "status": 422, "detail": detail}


async def _handle(
    station: Station, principal: Principal, client: ClientQueue, text: str
) -> dict[str, Any] | None:
    try:
        message = json.loads(text)
    except json.JSONDecodeError as error:
        return _error("result", f"not JSON: {error}")
    if not isinstance(message, dict):
        return _error("result", "expected a JSON object")
    kind = message.get("type")
    ident = message.get("id")
    if kind == "subscribe":
        rate = message.get("rate_hz", 10)
        if (
            isinstance(rate, bool)
            or not isinstance(rate, int | float)
            or not _MIN_RATE_HZ <= rate <= _MAX_RATE_HZ
        ):
            return _error("result", f"rate_hz: expected {_MIN_RATE_HZ:g}-{_MAX_RATE_HZ:g}", ident)
        client.rate_hz = float(rate)
        client.next_t_s = 0.0
        return {"type": "result", "id": ident, "ok": True, "status": 200, "detail": "", "data": {}}
    name: Any
    params: Any
    if kind == "estop":
        name, params = "estop", {}
    elif kind == "jog":
        name = "jog"
        params = {k: v for k, v in message.items() if k not in ("type", "id")}
    elif kind == "action":
        name = message.get("action")
        if not isinstance(name, str):
            return _error("result", "action: expected the operation's name", ident)
        params = message.get("params") or {}
    else:
        return _error("result", f"type: expected subscribe, jog, action or estop, got {kind!r}")
    result = await execute(station, principal, name, params)
    return {
        "type": "result",
        "id": ident,
        "ok": result.ok,
        "status": result.status,
        "detail": result.detail,
        "data": result.data,
    }
