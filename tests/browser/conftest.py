"""Browser tests of the physician UI: headless Debian Chromium driving the real daemon.

Each test module starts its own daemon — the app ``capnav serve`` runs, under uvicorn on a
thread, on a free port — on the simulated station with a short tube and a paced clock, so
every module begins from a fresh station (idle, no path, no goals); being in-process, a test
can inject faults into the simulated devices. Playwright (sync API) drives /usr/bin/chromium;
it never downloads a browser. Every page collects console errors and uncaught exceptions, and a test
fails on any that it did not expect by name.

Screenshots and measurements go to ``test-artifacts/`` at the repository root.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import threading
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from drivers.clock import RealClock
from server.config import StationConfig
from server.daemon.app import create_app
from server.daemon.station import Station

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
OPERATOR_TOKEN = "capnav-operator"
OBSERVER_TOKEN = "capnav-observer"
PACE = float(os.environ.get("CAPNAV_UI_PACE", "1"))
"""Simulated seconds per real second: real time, as the station runs. Here the daemon shares
the two cores with Chromium (software rendering) and the page, so it gets no head-room for a
faster clock: at pace 2 the compute worker, the daemon and Chromium asked for ~1.9 cores, the
daemon's event loop fell up to 0.6 s behind (a safe stop, once in about ten runs) and TF
missed half of its visits; at pace 1 it fell at most 0.24 s behind and the browser tests took
no longer (69 s against 75 s)."""
STARTUP_TIMEOUT_S = 60.0
WATCHDOG_REAL_S = 0.5
"""Real seconds of host stall the sensor and device watchdogs tolerate in these tests."""

# A short straight PVC tube (60 mm), 90 mm above the array: a whole examination fits in
# seconds of wall time at PACE.
SCENARIO = {
    "name": "browser-short",
    "material": "pvc",
    "centerline_mm": [[-30.0, 0.0, 90.0], [30.0, 0.0, 90.0]],
    "radius_mm": 11.0,
    "physics": {},
    "sensors": {},
}
SCENARIO_START_M = [c / 1000 for c in SCENARIO["centerline_mm"][0]]  # type: ignore[index]
MIN_INSERTION_SAMPLES = 10
"""An insertion the API helper finishes has recorded at least this many positions (the path
needs 5)."""
INSERTION_DONE_X_M = 0.0
"""The physician finishes the insertion when the capsule's estimate has come 30 mm, half-way
(the capsule is 35 mm long: its centre cannot reach the very end)."""
INSERTION_TIMEOUT_S = 90.0

if not CHROMIUM.exists():  # pragma: no cover - set up by `make browser`
    pytest.fail(
        f"{CHROMIUM} is missing: run `make browser` (apt-get install chromium)", pytrace=False
    )

from playwright.sync_api import Browser, ConsoleMessage, Page, sync_playwright  # noqa: E402
from playwright.sync_api import TimeoutError as PlaywrightTimeout  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Daemon:
    """The real daemon (``create_app`` + uvicorn, as ``capnav serve`` runs it) on a thread,
    on a fresh simulated station; a small HTTP client for set-up and checks; and direct
    access to the simulated devices to inject faults."""

    def __init__(self, config: StationConfig) -> None:
        self.app = create_app(lambda: Station(config))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))
        port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        self.server = uvicorn.Server(
            uvicorn.Config(
                self.app,
                log_level="warning",
                ws="websockets-sansio",
                lifespan="on",
                timeout_graceful_shutdown=3,
            )
        )
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self._run, name="capnav-daemon", daemon=True)
        self.log = _LogTail()
        self.logger = logging.getLogger("server")
        self.logger_level = self.logger.level
        self.logger.setLevel(logging.INFO)
        self.logger.addHandler(self.log)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self.server.serve(sockets=[self.sock]))
        self.loop.close()

    def start(self) -> None:
        self.thread.start()
        clock = RealClock()
        deadline = clock.now() + STARTUP_TIMEOUT_S
        while not self.server.started:
            if not self.thread.is_alive() or clock.now() > deadline:
                raise RuntimeError(f"the daemon did not start:\n{self.log_tail()}")
            self.thread.join(timeout=0.02)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=20)
        self.sock.close()
        self.logger.removeHandler(self.log)
        self.logger.setLevel(self.logger_level)

    @property
    def station(self) -> Station:
        station: Station = self.app.state.station
        return station

    def on_loop(self, fn: Callable[[], Any]) -> Any:
        """Runs ``fn`` on the daemon's event loop (its thread) and returns its result."""

        async def call() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(call(), self.loop).result(timeout=10)

    def inject(self, fault: str) -> None:
        """A fault of the simulated station (simulators.station.FAULTS)."""
        sim = self.station.devices.sim
        assert sim is not None, "not a simulated station"
        self.on_loop(lambda: sim.inject(fault))

    def clear_faults(self) -> None:
        sim = self.station.devices.sim
        assert sim is not None
        self.on_loop(sim.clear)

    def request(
        self, method: str, path: str, body: object = None, token: str = OPERATOR_TOKEN
    ) -> tuple[int, Any]:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {token}")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=10) as response:
                text = response.read().decode()
                return response.status, json.loads(text) if text else None
        except urllib.error.HTTPError as error:
            text = error.read().decode()
            try:
                return error.code, json.loads(text)
            except ValueError:
                return error.code, text

    def status(self) -> dict[str, Any]:
        code, body = self.request("GET", "/api/status")
        assert code == 200, body
        result: dict[str, Any] = body
        return result

    def wait(
        self, predicate: Callable[[dict[str, Any]], bool], what: str, timeout_s: float
    ) -> None:
        """Polls /api/status until ``predicate`` holds."""
        clock = RealClock()
        deadline = clock.now() + timeout_s
        status = self.status()
        while not predicate(status):
            if clock.now() > deadline:
                raise AssertionError(f"timed out waiting for {what}; status: {status}")
            self.thread.join(timeout=0.1)
            status = self.status()

    def act(self, action: str, params: dict[str, Any] | None = None) -> Any:
        code, body = self.request("POST", f"/api/workflow/{action}", params or {})
        assert code == 200, (action, code, body)
        return body

    def drive_to_goals(self, goals_s: tuple[float, ...], advance_m: float = 0.015) -> None:
        """Set-up through the API (not under test here): calibrate, insert ``advance_m``,
        generate the path and set goals, so a test can start from the goals step."""
        code, body = self.request("POST", "/api/lease", {})
        assert code == 200, body
        if self.status()["state"] == "idle":
            self.act("calibrate", {"frames": 10})
        self.wait(lambda s: s["state"] == "ready", "ready", 60)
        self.act("start_insertion")
        x_end = SCENARIO_START_M[0] + advance_m
        self.wait(
            lambda s: s["estimate"] is not None and s["estimate"]["position_m"][0] > x_end,
            f"the capsule {advance_m * 1000:.0f} mm in",
            INSERTION_TIMEOUT_S,
        )
        # The capsule stays where an earlier test left it (it may be that far in already):
        # the insertion also has to record enough for a path.
        self.wait(
            lambda s: (
                len(self.request("GET", "/api/insertion")[1]["points_m"]) >= MIN_INSERTION_SAMPLES
            ),
            f"{MIN_INSERTION_SAMPLES} recorded insertion samples",
            INSERTION_TIMEOUT_S,
        )
        self.act("finish_insertion")
        self.wait(lambda s: s["state"] in ("path", "goals"), "path", 10)
        if self.status()["state"] == "path":
            self.act("generate_path")
        self.wait(lambda s: s["state"] == "goals", "goals", 30)
        for i, s in enumerate(goals_s):
            code, body = self.request("POST", "/api/goals", {"s": s, "name": f"goal {i + 1}"})
            assert code == 200, body

    def log_tail(self, n: int = 40) -> str:
        return "\n".join(self.log.lines[-n:])

    def diagnosis(self) -> str:
        """What the station was doing, for a wait that timed out: its workflow and
        estimate, the simulated capsule's true place, and the recent log."""
        try:
            status = self.status()
        except (AssertionError, OSError) as error:
            return f"no status: {error}\n{self.log_tail(20)}"
        estimate = status.get("estimate") or {}
        lines = [
            f"state {status['state']} (phase {status['phase']}, paused {status['paused']}, "
            f"busy {status['busy']}), fault {status['fault']}, hold {status['hold_reason']}",
            f"estimate {estimate.get('status')} at {estimate.get('position_m')} "
            f"(failure {estimate.get('failure')}, quality {estimate.get('quality')})",
        ]
        sim = self.station.devices.sim
        if sim is not None:
            world = sim.world
            history = world.recent_history()
            if len(history):
                lines.append(f"true capsule at {history[-1, 1:4].tolist()}, t {world.t_s:.2f} s")
        lines.append(
            "loops (p99 lateness, missed): "
            + ", ".join(
                f"{name} {loop['lateness_p99_ms']:.0f} ms {loop['missed']}"
                for name, loop in status["loops"].items()
            )
        )
        return "\n".join([*lines, self.log_tail(20)])


class _LogTail(logging.Handler):
    """The daemon's recent log lines, for failure reports."""

    def __init__(self) -> None:
        super().__init__(level=logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"{record.name}: {record.getMessage()}")
        del self.lines[:-200]


def station_config(work: Path) -> StationConfig:
    """The simulated station with the short tube, paced at PACE, storing under ``work``.

    The watchdog times bound simulated time; a stall of the (shared, 2-core) host costs PACE
    times as much of it, so they scale with the pace, as in the daemon's own tests, and allow
    a stall of WATCHDOG_REAL_S: the browser, the page and the daemon share the two cores here.
    A stall of the event loop itself (measured: 0.52 s under the whole suite) is left out of
    the ages up to twice that (``max_host_stall_s``), beyond which it is a stop.
    """
    scenario = work / "scenario.json"
    scenario.write_text(json.dumps(SCENARIO))
    return StationConfig.model_validate(
        {
            "simulation": {"scenario": str(scenario), "pace": PACE, "seed": 1},
            "storage": {"directory": str(work / "data"), "flush_s": 0.05},
            "server": {"max_loop_rate_hz": 150.0},
            "safety": {
                "frame_age_s": WATCHDOG_REAL_S * PACE,
                "device_stale_s": WATCHDOG_REAL_S * PACE,
                "host_stall_s": 0.05 * PACE,
                "max_host_stall_s": 2.0 * WATCHDOG_REAL_S * PACE,
                "localization_loss_s": 2.0 * PACE,
                "max_missed_control": 40,
            },
        }
    )


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    """A fresh simulated station behind the real daemon, for one test module."""
    server = Daemon(station_config(tmp_path_factory.mktemp("daemon")))
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session", autouse=True)
def _fresh_failure_screenshots() -> None:
    """Screenshots of failures are from this run only."""
    for old in ARTIFACTS.glob("FAILED-*.png"):
        old.unlink()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    # Module scope, not session: while sync Playwright runs, its event loop counts as running
    # in the main thread, and pytest-asyncio could not run the async tests of other modules.
    # Playwright's launch() gives every run a fresh temporary profile (user-data dir).
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield chromium
        finally:
            chromium.close()


@dataclass
class PageErrors:
    """Console errors and uncaught exceptions of a page; some may be expected by a test."""

    messages: list[str] = field(default_factory=list)
    expected: list[str] = field(default_factory=list)

    def expect(self, fragment: str) -> None:
        """Allow console errors containing ``fragment`` (e.g. the 401 of a bad login)."""
        self.expected.append(fragment)

    def unexpected(self) -> list[str]:
        return [m for m in self.messages if not any(f in m for f in self.expected)]


@dataclass
class UI:
    page: Page
    daemon: Daemon
    errors: PageErrors

    def login(self, token: str = OPERATOR_TOKEN) -> None:
        self.page.goto(self.daemon.url + "/")
        self.page.locator("#login-token").fill(token)
        self.page.locator("#login-submit").click()
        self.page.locator("#login").wait_for(state="hidden")
        self.page.locator('#conn[data-ok="true"]').wait_for()
        self.page.wait_for_function("window.capnav.ui.status !== null")

    def state(self) -> str:
        value: str = self.page.evaluate("window.capnav.ui.status && window.capnav.ui.status.state")
        return value

    def _timed_out(self, what: str, timeout_s: float, error: Exception) -> AssertionError:
        """A page wait that timed out, with what the station was doing then."""
        failure = AssertionError(f"{what}: not within {timeout_s:.0f} s\n{self.daemon.diagnosis()}")
        failure.__cause__ = error
        return failure

    def wait_state(self, *states: str, timeout_s: float = 30.0) -> None:
        try:
            self.page.wait_for_function(
                "states => window.capnav.ui.status"
                " && states.includes(window.capnav.ui.status.state)",
                arg=list(states),
                timeout=timeout_s * 1000,
            )
        except PlaywrightTimeout as error:
            raise self._timed_out(f"state {' or '.join(states)}", timeout_s, error) from error

    def action_button(self, action: str) -> Any:
        return self.page.locator(f'#actions button[data-action="{action}"]')

    def wait_sustained(
        self, condition: str, arg: Any = None, hold_s: float = 1.0, timeout_s: float = 30.0
    ) -> None:
        """Waits until the JS ``condition`` (a function of ``arg``) has held for ``hold_s``:
        as a physician judges the capsule's progress, not on one outlying estimate."""
        self.page.evaluate("() => { window.__since = null; }")
        try:
            self.page.wait_for_function(
                """([cond, arg, holdMs]) => {
                    const ok = (new Function("arg", `return (${cond})(arg);`))(arg);
                    if (!ok) { window.__since = null; return false; }
                    if (window.__since === null) window.__since = performance.now();
                    return performance.now() - window.__since >= holdMs;
                }""",
                arg=[condition, arg, hold_s * 1000],
                polling=100,
                timeout=timeout_s * 1000,
            )
        except PlaywrightTimeout as error:
            raise self._timed_out(
                f"{condition} (arg {arg}) held for {hold_s} s", timeout_s, error
            ) from error

    def wait_enabled(self, action: str, timeout_s: float = 30.0) -> None:
        """Waits until the workflow button of ``action`` is enabled."""
        try:
            self.page.wait_for_function(
                'a => { const b = document.querySelector(`#actions button[data-action="${a}"]`);'
                " return b !== null && !b.disabled; }",
                arg=action,
                timeout=timeout_s * 1000,
            )
        except PlaywrightTimeout as error:
            raise self._timed_out(f"the {action} button enabled", timeout_s, error) from error

    def screenshot(self, name: str) -> Path:
        ARTIFACTS.mkdir(exist_ok=True)
        path = ARTIFACTS / f"{name}.png"
        self.page.screenshot(path=str(path))
        print(f"screenshot: {path}")
        return path


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    """Keeps each phase's report on the test item, so fixtures can see a failure."""
    report = yield
    setattr(item, f"report_{report.when}", report)
    return report


@pytest.fixture
def make_ui(
    browser: Browser, daemon: Daemon, request: pytest.FixtureRequest
) -> Iterator[Callable[[], UI]]:
    """Opens fresh browser contexts (own sessionStorage) on the daemon; checks their errors."""
    opened: list[tuple[Any, PageErrors]] = []

    def make() -> UI:
        context = browser.new_context(
            viewport={"width": 1600, "height": 1000}, accept_downloads=True
        )
        page = context.new_page()
        errors = PageErrors()

        def on_console(message: ConsoleMessage) -> None:
            if message.type == "error":
                errors.messages.append(f"console: {message.text} @ {message.location}")

        page.on("console", on_console)
        page.on("pageerror", lambda error: errors.messages.append(f"pageerror: {error}"))
        opened.append((context, errors))
        return UI(page=page, daemon=daemon, errors=errors)

    yield make
    report = getattr(request.node, "report_call", None)
    failed = report is not None and report.failed
    problems: list[str] = []
    for i, (context, errors) in enumerate(opened):
        if failed:
            # The page as it was when the test failed, and the daemon's last words.
            ARTIFACTS.mkdir(exist_ok=True)
            shot = ARTIFACTS / f"FAILED-{request.node.name}-{i}.png"
            for page in context.pages:
                page.screenshot(path=str(shot))
            print(f"screenshot of the failure: {shot}\ndaemon log:\n{daemon.log_tail()}")
        context.close()
        problems.extend(errors.unexpected())
    assert not problems, "browser console errors:\n" + "\n".join(problems)


@pytest.fixture
def ui(make_ui: Callable[[], UI]) -> UI:
    return make_ui()
