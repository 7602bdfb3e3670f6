"""The REST API (documented at /docs, /openapi.json): thin routes over :mod:`.operations`.

Commands go through :func:`~server.daemon.operations.execute` (the WebSocket does the same);
reads go straight to the station's views. Every /api route but /api/health needs a bearer
token (401 without one).
"""

from __future__ import annotations

import asyncio
import json
import pathlib
from collections.abc import AsyncIterator
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import (
    FileResponse,
    JSONResponse,
    PlainTextResponse,
    Response,
    StreamingResponse,
)

from server.daemon.auth import Principal, bearer
from server.daemon.compute import WorkerError
from server.daemon.kinematics import registration_of
from server.daemon.metrics import exposition
from server.daemon.operations import OPERATIONS, OpResult, UnreadableBody, execute
from server.daemon.recorder import Recorder
from server.daemon.station import Station

router = APIRouter()


async def payload_of(request: Request) -> Any:
    """The request's JSON body, read here rather than by FastAPI: a body FastAPI refused
    was a 422 before the role and the lease were judged (an observer's bad body was not
    told it may not command), and went unaudited."""
    raw = await request.body()
    if not raw.strip():
        return None
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError) as error:
        return UnreadableBody(f"body: not JSON ({error})")


Payload = Annotated[Any, Depends(payload_of)]
ExaminationId = Annotated[int, PathParam(ge=1, le=2**63 - 1)]
"""SQLite's integer range: a larger id overflowed in the query (a 500)."""
_CHUNK_BYTES = 1 << 20


# The dependencies are coroutines on purpose: FastAPI runs a plain ``def`` dependency in its
# thread pool, two thread hand-overs per request for a dictionary look-up, each waiting for
# the GIL behind the loops (an e-stop request paid them too).


async def station_of(request: Request) -> Station:
    station: Station = request.app.state.station
    return station


StationDep = Annotated[Station, Depends(station_of)]


async def principal_of(request: Request) -> Principal:
    station: Station = request.app.state.station
    principal = station.auth.principal(bearer(request.headers.get("authorization")))
    if principal is None:
        raise HTTPException(
            401, "missing or unknown bearer token", headers={"WWW-Authenticate": "Bearer"}
        )
    return principal


Who = Annotated[Principal, Depends(principal_of)]


def respond(result: OpResult) -> JSONResponse:
    if result.ok:
        return JSONResponse(result.data)
    return JSONResponse({"detail": result.detail}, status_code=result.status)


@router.get("/api/health", tags=["status"])
async def health() -> dict[str, bool]:
    return {"ok": True}


@router.get("/api/whoami", tags=["auth"])
async def whoami(who: Who) -> dict[str, str]:
    return {"name": who.name, "role": who.role}


@router.get("/api/status", tags=["status"])
async def status(station: StationDep, who: Who) -> dict[str, Any]:
    return station.status()


@router.post("/api/lease", tags=["auth"])
async def lease_acquire(station: StationDep, who: Who) -> JSONResponse:
    return respond(await execute(station, who, "lease_acquire", {}))


@router.delete("/api/lease", tags=["auth"])
async def lease_release(station: StationDep, who: Who) -> JSONResponse:
    return respond(await execute(station, who, "lease_release", {}))


@router.post("/api/workflow/{action}", tags=["workflow"])
async def workflow_action(
    action: str, station: StationDep, who: Who, body: Payload
) -> JSONResponse:
    """calibrate, start_insertion, pause, resume, finish_insertion, generate_path,
    start_withdrawal {"method", "visits"}, set_method {"method"}, confirm_goal, abort,
    acknowledge, reset. 409 with the reason when the state does not allow it."""
    op = OPERATIONS.get(action)
    if op is None or not op.workflow:
        names = [name for name, o in OPERATIONS.items() if o.workflow]
        return JSONResponse(
            {"detail": f"unknown action {action!r} (known: {', '.join(names)})"}, 404
        )
    return respond(await execute(station, who, action, body))


@router.post("/api/estop", tags=["safety"])
async def estop(station: StationDep, who: Who) -> JSONResponse:
    """Safe stop now (motor stop, arm stop), latched until acknowledge. Any role."""
    return respond(await execute(station, who, "estop", {}))


@router.post("/api/jog", tags=["workflow"])
async def jog(station: StationDep, who: Who, body: Payload) -> JSONResponse:
    """A tele-operation jog (the WebSocket is the usual way: resend every <= 0.25 s)."""
    return respond(await execute(station, who, "jog", body))


@router.get("/api/path", tags=["path"])
async def path(station: StationDep, who: Who) -> dict[str, Any]:
    nav = station.workflow.navigator
    if nav is None or nav.path is None:
        raise HTTPException(404, "no path yet")
    s = np.linspace(0.0, 1.0, 201)
    points = np.asarray(nav.path.point(s))
    return {
        "length_m": nav.path.length_m,
        "points_m": points.tolist(),
        "s": s.tolist(),
        "insertion_m": np.asarray(_recorded(nav)[1]).tolist(),
    }


def _recorded(nav: Any) -> tuple[Any, Any]:
    """The insertion's recorded times and positions (a 503 without a compute worker)."""
    try:
        times, points = nav.insertion_samples()
    except WorkerError as error:
        raise HTTPException(503, f"the compute worker is not there: {error}") from None
    return times, points


@router.get("/api/insertion", tags=["path"])
async def insertion(station: StationDep, who: Who) -> dict[str, Any]:
    """The positions the insertion has recorded so far (the path is fitted to them): a page
    opened during an examination draws the trail from the start, not from when it opened."""
    nav = station.workflow.navigator
    if nav is None:
        raise HTTPException(404, "no examination yet")
    times, points = _recorded(nav)
    return {"t_s": np.asarray(times).tolist(), "points_m": np.asarray(points).tolist()}


@router.get("/api/goals", tags=["path"])
async def goals(station: StationDep, who: Who) -> dict[str, Any]:
    return {"goals": station.workflow.goals_view()}


@router.post("/api/goals", tags=["path"])
async def add_goal(station: StationDep, who: Who, body: Payload) -> JSONResponse:
    """{"s": 0.4, "name": ...} or {"point_m": [x, y, z], "name": ...} (snapped to the path)."""
    return respond(await execute(station, who, "add_goal", body))


@router.put("/api/goals/order", tags=["path"])
async def order_goals(station: StationDep, who: Who, body: Payload) -> JSONResponse:
    return respond(await execute(station, who, "order_goals", body))


@router.patch("/api/goals/{goal_id}", tags=["path"])
async def rename_goal(goal_id: int, station: StationDep, who: Who, body: Payload) -> JSONResponse:
    body = {} if body is None else body
    params = {**body, "id": goal_id} if isinstance(body, dict) else body  # else: refused
    return respond(await execute(station, who, "rename_goal", params))


@router.delete("/api/goals/{goal_id}", tags=["path"])
async def delete_goal(goal_id: int, station: StationDep, who: Who) -> JSONResponse:
    return respond(await execute(station, who, "delete_goal", {"id": goal_id}))


@router.get("/api/results", tags=["path"])
async def results(station: StationDep, who: Who) -> dict[str, Any]:
    return {"results": station.workflow.results_view()}


@router.get("/api/geometry", tags=["config"])
async def geometry(station: StationDep, who: Who) -> dict[str, Any]:
    sensors = np.asarray(station.devices.magnetometers.sensor_positions_m)
    return {
        "sensors_m": sensors.tolist(),
        "patient_plane_z_m": station.limits.patient_plane_z_m,
        "workspace": {
            "min_actuator_z_m": station.limits.patient_plane_z_m
            + station.config.safety.actuator_radius_m
            + station.config.safety.min_patient_clearance_m,
            "min_capsule_distance_m": station.config.safety.min_capsule_distance_m,
        },
    }


@router.get("/api/config", tags=["config"])
async def config(station: StationDep, who: Who) -> dict[str, Any]:
    data = station.config.model_dump(mode="json")
    tokens = data.get("auth", {}).get("tokens")
    if tokens:
        for entry in tokens:
            entry["token"] = "***"
    return data


@router.get("/api/calibration", tags=["config"])
async def calibration(station: StationDep, who: Who) -> dict[str, Any]:
    return {
        "calibrated": station.workflow.calibrated,
        "background": station.background_figures,
        "registration": station.registration.as_dict(),
        "actuator_geometry": registration_of(station.mapping.kinematics).as_dict(),
    }


@router.get("/api/audit", tags=["auth"])
async def audit(
    station: StationDep, who: Who, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> dict[str, Any]:
    if station.storage is None:
        return {"audit": []}
    return {"audit": station.storage.audit_log(limit)}


@router.get("/api/examinations", tags=["history"])
async def examinations(station: StationDep, who: Who) -> dict[str, Any]:
    assert station.storage is not None
    return {"examinations": station.storage.examinations()}


@router.get("/api/examinations/{examination_id}", tags=["history"])
async def examination(
    examination_id: ExaminationId, station: StationDep, who: Who
) -> dict[str, Any]:
    assert station.storage is not None
    found = station.storage.examination(examination_id)
    if found is None:
        raise HTTPException(404, f"no examination {examination_id}")
    return found


@router.get("/api/examinations/{examination_id}/recording", tags=["history"])
async def recording(
    examination_id: ExaminationId,
    station: StationDep,
    who: Who,
    part: Annotated[int | None, Query(ge=0)] = None,
) -> Response:
    """The examination's MCAP file (the newest part unless ``part`` is given: a resumed
    examination has one part per daemon run)."""
    path = station.recording_file(examination_id, part)
    if path is None or not path.exists():
        raise HTTPException(404, f"no recording for examination {examination_id}")
    headers = {"Content-Disposition": f'attachment; filename="{path.name}"'}
    recorder = station.recorder
    if recorder is not None and recorder.path == path:
        # The live recording grows while it is sent: send what is on the disk after a flush
        # (a readable file up to there), not a length that the file then outgrows. The flush
        # waits for the writer and the file may be hundreds of MB: both off the event loop
        # (on it, a download stalled the loops 0.7 s and the station safe-stopped).
        size = await asyncio.to_thread(_flushed_size, recorder, path)
        headers["Content-Length"] = str(size)
        return StreamingResponse(
            _file_prefix(path, size), media_type="application/octet-stream", headers=headers
        )
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


def _flushed_size(recorder: Recorder, path: pathlib.Path) -> int:
    recorder.flush()
    return path.stat().st_size


async def _file_prefix(path: pathlib.Path, size: int) -> AsyncIterator[bytes]:
    """The first ``size`` bytes of ``path``, read in a thread a chunk at a time."""
    with path.open("rb") as stream:
        left = size
        while left > 0:
            chunk = await asyncio.to_thread(stream.read, min(left, _CHUNK_BYTES))
            if not chunk:
                return
            left -= len(chunk)
            yield chunk


@router.get("/metrics", tags=["status"], response_class=PlainTextResponse)
async def metrics(station: StationDep) -> PlainTextResponse:
    return PlainTextResponse(exposition(station), media_type="text/plain; version=0.0.4")
