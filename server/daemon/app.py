"""The FastAPI application: the station's lifespan, the routes, the UI's static files.

:func:`create_app` takes a factory so tests and the loop benchmark can hand in their own
station; ``capnav serve`` builds it from the configuration.
"""

from __future__ import annotations

import gc
import logging
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from server.daemon import api, ws
from server.daemon.station import Station

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parents[2] / "webui" / "static"
_SWITCH_INTERVAL_S = 0.0005
"""The GIL hand-over interval while the daemon runs. Python's default (5 ms) lets a helper
thread (the recorder's flush) hold the event loop up for 5 ms at a time; the sensor loop's
lateness budget is 5 ms at p99. (Localization and the Navigator run in the compute worker
process, :mod:`.compute`, not in threads of this one.)"""


def create_app(station_factory: Callable[[], Station], freeze_heap: bool = False) -> FastAPI:
    """The daemon's application.

    Parameters
    ----------
    station_factory : callable
        Builds the station, inside the lifespan.
    freeze_heap : bool
        Before the station starts, move every object alive then (the imported libraries,
        the station's parts) out of the garbage collector's reach (:func:`gc.freeze`). Measured on
        the simulated station: a full collection over them paused the event loop 30–86 ms,
        several sensor periods. ``capnav serve`` sets it; tests, which build many apps in one
        process, do not (frozen objects are never collected).
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        previous = sys.getswitchinterval()
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        station = station_factory()
        app.state.station = station
        if freeze_heap:
            # Before the devices start: the full collection takes a while, and once the
            # motor is enabled its watchdog counts every stall of this loop.
            gc.collect()
            gc.freeze()
        await station.start()
        try:
            yield
        finally:
            if freeze_heap:
                gc.unfreeze()
            await station.stop()
            sys.setswitchinterval(previous)

    app = FastAPI(
        title="capnav",
        summary="Autonomous magnetic navigation of a robotic capsule endoscope",
        version="0.1.0",
        lifespan=lifespan,
    )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, error: RequestValidationError) -> JSONResponse:
        parts = []
        for item in error.errors():
            where = ".".join(str(x) for x in item.get("loc", ())) or "request"
            parts.append(f"{where}: {item.get('msg', 'invalid')}")
        return JSONResponse({"detail": "; ".join(parts)}, status_code=422)

    app.include_router(api.router)
    app.include_router(ws.router)

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    if STATIC.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app
