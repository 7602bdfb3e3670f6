"""The daemon's compute worker: localization and the Navigator in ONE separate process.

Why a process: the Tracker (~1 ms a frame at 100 Hz) and the Navigator's step (an MPC solve
and a least-squares placement, 5-20 ms at 10-20 Hz) are pure-Python-heavy numerical work.
In threads of the daemon's process they hold the GIL for milliseconds at a time and starve
the event loop that runs the sensor, robot and safety loops (a missed arm watchdog, a sensor
loop at 62 Hz). Here the event loop only pickles a frame in and an estimate or a step out.

The worker has two channels (a pipe each), each served by one thread of the worker:

- localization: ``tracker`` (build from an :class:`ArrayModel`), ``hint``, ``update`` (one
  frame and the actuator reports at its sensors' instants → an :class:`Estimate`);
- navigator: ``new`` / ``restore`` (an examination's Navigator), ``call`` (a workflow method),
  ``step`` (→ a :class:`NavigatorStep`). Every navigator reply carries a :class:`NavView`,
  the Navigator's state as the workflow, the API and storage read it; the daemon keeps it in
  a :class:`RemoteNavigator`, which has the Navigator's interface.

Requests on a channel are answered in order. The event loop waits for replies without
blocking (``loop.add_reader`` on the pipe); a workflow call made from synchronous code
waits for its reply on the pipe (a few ms; the control step holds the Navigator's lock so
a workflow call never queues behind a step, except the safe stop's pause). The worker dies
with the daemon: :meth:`ComputeWorker.close`, and when the daemon's end of a pipe closes
(the daemon crashed) the worker exits. A worker that dies is reported through ``on_death``
(the station safe-stops with the reason).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.navigator import (
    Goal,
    GoalResult,
    NavigatorConfig,
    NavigatorPhase,
    NavigatorStep,
    WithdrawalMethod,
)
from algorithms.path import Path
from algorithms.teleop import JogCommand
from drivers.clock import perf_seconds

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
_WORKER_SWITCH_INTERVAL_S = 0.0005
"""The worker's GIL hand-over interval: the localization thread gets in between the
navigator thread's bytecodes within 0.5 ms (a frame every 10 ms)."""
SYNC_TIMEOUT_S = 5.0
"""Longest wait for a synchronous reply (a workflow call waits at most for a step in flight,
≤ 50 ms, and its own work: a path fit, a restore, well under a second); past it the worker
is taken for hung, killed, and reported dead."""
SLOW_SYNC_S = 0.05
"""A synchronous reply slower than this is logged (it held the event loop)."""
START_TIMEOUT_S = 60.0
"""Longest wait for the worker to come up (imports and the MPC build, on a loaded host)."""


class WorkerError(RuntimeError):
    """The compute worker is gone (crashed, killed, or closed); the message says how."""


@dataclass(frozen=True)
class NavView:
    """The Navigator's state after a request (what the daemon reads between requests)."""

    phase: NavigatorPhase
    paused: bool
    method: WithdrawalMethod | None
    current_visit: int | None
    visit_method: WithdrawalMethod | None
    visits: tuple[int, ...]
    goals: tuple[Goal, ...]
    results: tuple[GoalResult, ...]
    path_version: int
    path: Path | None
    """Sent only when ``path_version`` changed (else None)."""
    seq: int = 0
    """Counts the views the worker made: a view older than one already taken is stale (a
    step's reply can be taken after the reply of a workflow call made behind it)."""


# ---------------------------------------------------------------------- worker side
class _WorkerState:
    def __init__(self, navigator_config: NavigatorConfig) -> None:
        from algorithms.mpc import RobustMPC

        self.config = navigator_config
        # Built once here, before the first request is served: ~1 s of symbolic work that
        # would otherwise land in the first TF visit's step.
        self.mpc = RobustMPC(navigator_config.mpc_config())
        self.tracker: Any = None
        self.navigator: Any = None
        self.path_version = 0
        self._path_id: int | None = None
        self.seq = 0

    def view(self, force_path: bool = False) -> NavView | None:
        nav = self.navigator
        if nav is None:
            return None
        path = nav.path
        changed = (None if path is None else id(path)) != self._path_id
        if changed:
            self._path_id = None if path is None else id(path)
            self.path_version += 1
        self.seq += 1
        return NavView(
            phase=nav.phase,
            paused=nav.paused,
            method=nav.method,
            current_visit=nav.current_visit,
            visit_method=nav.visit_method,
            visits=nav.visits,
            goals=nav.goals,
            results=nav.results,
            path_version=self.path_version,
            path=path if (changed or force_path) else None,
            seq=self.seq,
        )

    def _configure(self, config: NavigatorConfig) -> None:
        """The station's configuration for the next Navigator (a registration may have
        changed the actuator's |m| since the worker started); the MPC is rebuilt only if
        the one it asks for is another."""
        if config.mpc_config() != self.mpc.config:
            from algorithms.mpc import RobustMPC

            self.mpc = RobustMPC(config.mpc_config())
        self.config = config

    def navigate(self, op: str, args: tuple[Any, ...]) -> Any:
        from algorithms.navigator import Navigator

        if op == "step":
            return self.navigator.step(*args)
        if op == "new":
            start_direction, config = args
            self._configure(config)
            self.navigator = Navigator(start_direction, self.config, self.mpc)
            return None
        if op == "restore":
            snapshot, start_direction, config = args
            self._configure(config)
            self.navigator = Navigator.restore(snapshot, start_direction, self.config, self.mpc)
            return None
        if op == "call":
            name, call_args = args
            if self.navigator is None:
                raise WorkerError(f"{name}: no Navigator in the worker")
            return getattr(self.navigator, name)(*call_args)
        if op == "ping":
            return os.getpid()
        if op == "crash":  # for the tests: a worker that dies
            os._exit(3)
        raise ValueError(f"unknown navigator request {op!r}")

    def localize(self, op: str, args: tuple[Any, ...]) -> Any:
        if op == "update":
            if self.tracker is None:
                raise ValueError("localization: no tracker (calibrate first)")
            return self.tracker.update(*args)
        if op == "tracker":
            from algorithms.localization import Tracker

            model, direction = args
            self.tracker = Tracker(model)
            self.tracker.hint_direction(direction)
            return None
        if op == "hint":
            if self.tracker is not None:
                self.tracker.hint_direction(args[0])
            return None
        raise ValueError(f"unknown localization request {op!r}")


def _reply_error(error: BaseException) -> tuple[str, Any]:
    import pickle

    try:
        pickle.dumps(error)
    except Exception:  # noqa: BLE001 - any exception must reach the daemon as something
        return ("error", RuntimeError(f"{type(error).__name__}: {error}"))
    return ("error", error)


def _serve(conn: Connection, handle: Callable[[str, tuple[Any, ...]], Any], after: Any) -> None:
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            os._exit(0)  # the daemon is gone: so is its worker
        if request is None:
            os._exit(0)
        op, args = request
        try:
            result = handle(op, args)
            reply: tuple[str, Any] = ("ok", (result, after(op)))
        except Exception as error:  # noqa: BLE001 - reported to the daemon, not fatal here
            reply = _reply_error(error)
            if op in ("call", "new", "restore", "step"):
                reply = (reply[0], (reply[1], after(op)))
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            os._exit(0)


def worker_main(loc: Connection, nav: Connection, navigator_config: NavigatorConfig) -> None:
    """The worker process's entry point (module level, for the spawn/forkserver start)."""
    # Its life is its pipes': it ends when the daemon closes them or dies. A Ctrl-C in the
    # terminal (SIGINT to the whole process group) or a service manager's SIGTERM to the
    # group is the daemon's to handle; taken here, the worker died first and the daemon,
    # shutting down in order, reported it as a fault.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.setswitchinterval(_WORKER_SWITCH_INTERVAL_S)
    state = _WorkerState(navigator_config)
    thread = threading.Thread(
        target=_serve, args=(loc, state.localize, lambda op: None), daemon=True
    )
    thread.start()
    _serve(nav, state.navigate, lambda op: state.view(force_path=op in ("new", "restore")))


# ---------------------------------------------------------------------- daemon side
class _Channel:
    """One pipe to the worker: ordered requests, replies matched in order."""

    def __init__(self, name: str, conn: Connection, on_eof: Callable[[str], None]) -> None:
        self.name = name
        self.conn = conn
        self.pending: collections.deque[asyncio.Future[Any] | None] = collections.deque()
        self.on_eof = on_eof
        self.dead: str | None = None

    def send(self, request: tuple[str, tuple[Any, ...]]) -> None:
        if self.dead is not None:
            raise WorkerError(self.dead)
        try:
            self.conn.send(request)
        except (BrokenPipeError, OSError) as error:
            self.on_eof(f"{self.name}: the worker's pipe broke ({error})")
            raise WorkerError(self.dead or "compute worker gone") from error

    def readable(self) -> None:
        """The event loop's reader: dispatch every reply that has arrived."""
        while self.dead is None:
            try:
                if not self.conn.poll(0):
                    return
                reply = self.conn.recv()
            except (EOFError, OSError):
                self.on_eof(f"{self.name}: the worker closed its pipe")
                return
            self._dispatch(reply)

    def _dispatch(self, reply: Any) -> Any:
        future = self.pending.popleft() if self.pending else None
        if future is not None and not future.done():
            future.set_result(reply)
        return reply

    def wait_sync(self, timeout_s: float) -> Any:
        """Block until the reply to the request sent last (earlier replies dispatched)."""
        self.pending.append(None)
        mine = len(self.pending)
        deadline = perf_seconds() + timeout_s
        while True:
            remaining = deadline - perf_seconds()
            try:
                ready = remaining > 0 and self.conn.poll(remaining)
                if not ready:
                    self.on_eof(f"{self.name}: no reply within {timeout_s:.0f} s")
                    raise WorkerError(self.dead or "compute worker hung")
                reply = self.conn.recv()
            except (EOFError, OSError) as error:
                self.on_eof(f"{self.name}: the worker closed its pipe")
                raise WorkerError(self.dead or "compute worker gone") from error
            mine -= 1
            if mine == 0:
                self.pending.popleft()
                return reply
            self._dispatch(reply)

    def fail(self, reason: str) -> None:
        self.dead = reason
        while self.pending:
            future = self.pending.popleft()
            if future is not None and not future.done():
                future.set_exception(WorkerError(reason))


class ComputeWorker:
    """The compute process, seen from the daemon's event loop.

    Parameters
    ----------
    navigator_config : NavigatorConfig
    on_death : callable, optional
        Called (in the event loop) with the reason when the worker dies unasked.
    """

    def __init__(
        self,
        navigator_config: NavigatorConfig,
        on_death: Callable[[str], None] | None = None,
    ) -> None:
        self.navigator_config = navigator_config
        self.on_death = on_death
        self.process: Any = None
        self._loc: _Channel | None = None
        self._nav: _Channel | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.dead: str | None = "not started"
        self._closing = False

    @staticmethod
    def _context() -> Any:
        methods = multiprocessing.get_all_start_methods()
        if "forkserver" in methods:
            ctx = multiprocessing.get_context("forkserver")
            # The fork server imports the numerical stack once; each station's worker is a
            # cheap fork of it (the tests start a station per test).
            ctx.set_forkserver_preload(
                [
                    "server.daemon.compute",
                    "algorithms.navigator",
                    "algorithms.mpc",
                    "algorithms.trajectory_following",
                    "algorithms.localization",
                ]
            )
            return ctx
        return multiprocessing.get_context("spawn")

    async def start(self) -> None:
        """Start the process and wait until it serves (its MPC built)."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        ctx = self._context()
        loc_parent, loc_child = ctx.Pipe()
        nav_parent, nav_child = ctx.Pipe()
        process = ctx.Process(
            target=worker_main,
            args=(loc_child, nav_child, self.navigator_config),
            name="capnav-compute",
            daemon=True,
        )
        with _without_main():
            process.start()
        # Our copies of the worker's ends: closed, so the worker's death reads as EOF.
        loc_child.close()
        nav_child.close()
        self.process = process
        self._loc = _Channel("localization", loc_parent, self._died)
        self._nav = _Channel("navigator", nav_parent, self._died)
        self.dead = None
        self._closing = False
        for conn, channel in ((loc_parent, self._loc), (nav_parent, self._nav)):
            loop.add_reader(conn.fileno(), channel.readable)
            # uvloop's add_reader makes the pipe non-blocking; Connection.recv/send expect a
            # blocking one: a reply over a pipe buffer (a long insertion's snapshot) then
            # failed half-read with EAGAIN and read as the worker's death. The reader is only
            # told of readiness; it does the reads itself.
            os.set_blocking(conn.fileno(), True)
        await asyncio.wait_for(self.navigate("ping"), START_TIMEOUT_S)
        log.info("compute worker %s started", process.pid)

    @property
    def alive(self) -> bool:
        return self.dead is None

    def abandon(self, reason: str) -> None:
        """Give up on a worker that does not answer: it is killed and reported dead (the
        station safe-stops; acknowledging starts a new one). Without this, the next
        synchronous call (the safe stop's snapshot) would wait behind it, the event loop
        held, for its full timeout."""
        self._died(reason)

    def _died(self, reason: str) -> None:
        if self.dead is not None:
            return
        code = None if self.process is None else self.process.exitcode
        if code is None and self.process is not None:
            with contextlib.suppress(Exception):
                self.process.join(0.2)
                if self.process.exitcode is None:  # hung, not dead: end it
                    self.process.kill()
                    self.process.join(1.0)
                code = self.process.exitcode
        full = f"compute worker died ({reason}; exit code {code})"
        self.dead = full
        self._unwatch()
        for channel in (self._loc, self._nav):
            if channel is not None:
                channel.fail(full)
        if not self._closing:
            log.error("%s", full)
            if self.on_death is not None:
                self.on_death(full)

    def _unwatch(self) -> None:
        if self._loop is None:
            return
        for channel in (self._loc, self._nav):
            if channel is not None:
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(channel.conn.fileno())

    def _enqueue(
        self, channel: _Channel | None, op: str, args: tuple[Any, ...]
    ) -> asyncio.Future[Any]:
        """Send a request; the future its reply will resolve (replies come in order)."""
        if channel is None or self.dead is not None:
            raise WorkerError(self.dead or "compute worker not started")
        assert self._loop is not None
        future: asyncio.Future[Any] = self._loop.create_future()
        channel.send((op, args))
        channel.pending.append(future)
        return future

    async def _request(self, channel: _Channel | None, op: str, args: tuple[Any, ...]) -> Any:
        return await self._enqueue(channel, op, args)

    def _request_sync(self, channel: _Channel | None, op: str, args: tuple[Any, ...]) -> Any:
        if channel is None or self.dead is not None:
            raise WorkerError(self.dead or "compute worker not started")
        channel.send((op, args))
        t0 = perf_seconds()
        reply = channel.wait_sync(SYNC_TIMEOUT_S)
        took = perf_seconds() - t0
        if took > SLOW_SYNC_S:
            log.warning(
                "compute worker: %s %s held the event loop %.0f ms", channel.name, op, took * 1e3
            )
        return reply

    # -- localization
    async def localize(self, op: str, *args: Any) -> Any:
        status, payload = await self._request(self._loc, op, args)
        if status == "error":
            raise payload
        return payload[0]

    def post_localize(self, op: str, *args: Any) -> None:
        """Send a localization request without waiting (ordered before later frames): the
        Tracker's rebuild and hints, which would otherwise wait behind a frame in flight
        (an acquisition after a calibration takes ~100 ms) with the event loop held."""
        self._post(self._loc, op, args, None)

    def post_navigate(
        self, op: str, args: tuple[Any, ...], on_view: Callable[[NavView | None], None]
    ) -> None:
        """Send a navigator request without waiting; ``on_view`` gets the state after it."""
        self._post(self._nav, op, args, on_view)

    def _post(
        self,
        channel: _Channel | None,
        op: str,
        args: tuple[Any, ...],
        on_view: Callable[[NavView | None], None] | None,
    ) -> None:
        future = self._enqueue(channel, op, args)
        assert channel is not None
        name = channel.name

        def done(f: asyncio.Future[Any]) -> None:
            if f.cancelled() or f.exception() is not None:
                return  # the worker's death is reported by itself
            status, payload = f.result()
            if status == "error":
                error = payload[0] if isinstance(payload, tuple) else payload
                log.warning("compute worker: %s %s failed: %s", name, op, error)
                payload = payload if isinstance(payload, tuple) else (None, None)
            if on_view is not None:
                on_view(payload[1])

        future.add_done_callback(done)

    def localize_sync(self, op: str, *args: Any) -> Any:
        status, payload = self._request_sync(self._loc, op, args)
        if status == "error":
            raise payload
        return payload[0]

    # -- navigator
    async def navigate(self, op: str, *args: Any) -> tuple[Any, NavView | None]:
        return _unpack(await self._request(self._nav, op, args))

    def navigate_sync(self, op: str, *args: Any) -> tuple[Any, NavView | None]:
        return _unpack(self._request_sync(self._nav, op, args))

    async def close(self) -> None:
        """Ask the worker to exit, then make sure it has (terminate, kill)."""
        self._closing = True
        process = self.process
        self._unwatch()
        for channel in (self._loc, self._nav):
            if channel is not None:
                with contextlib.suppress(Exception):
                    channel.conn.send(None)
                channel.fail("compute worker closed")
                with contextlib.suppress(Exception):
                    channel.conn.close()
        if self.dead is None:
            self.dead = "compute worker closed"
        if process is None:
            return
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, process.join, 2.0)
        if process.exitcode is None:
            process.terminate()
            await loop.run_in_executor(None, process.join, 2.0)
        if process.exitcode is None:
            process.kill()
            await loop.run_in_executor(None, process.join, 2.0)
        with contextlib.suppress(Exception):
            process.close()
        self.process = None


@contextlib.contextmanager
def _without_main() -> Any:
    """Hide ``__main__`` from the start of the worker: a spawn or forkserver child otherwise
    re-imports the daemon's main script (a console script, ``python -c``, a benchmark),
    which need not be safe to import. The worker needs nothing from it."""
    import types

    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main


def _unpack(reply: tuple[str, Any]) -> tuple[Any, NavView | None]:
    status, payload = reply
    if status == "error":
        if isinstance(payload, tuple):
            error, view = payload
            error.view = view  # the state after the refused call
            raise error
        raise payload
    result, view = payload
    return result, view


# ---------------------------------------------------------------------- the mirror
class RemoteNavigator:
    """The Navigator in the worker, with the Navigator's interface (the workflow's view).

    Properties are read from the last :class:`NavView`; workflow methods are forwarded and
    wait for the reply (NavigationError and ValueError come back as raised in the worker);
    :meth:`step_async` is the control loop's non-blocking step.
    """

    def __init__(self, worker: ComputeWorker, view: NavView | None) -> None:
        self.worker = worker
        self._path: Path | None = None
        self._path_version = -1
        self._view: NavView | None = None
        if view is not None:
            self._take(view)

    @classmethod
    def new(
        cls, worker: ComputeWorker, start_direction: ArrayLike, config: NavigatorConfig
    ) -> RemoteNavigator:
        _, view = worker.navigate_sync("new", np.asarray(start_direction, float), config)
        return cls(worker, view)

    @classmethod
    def restore(
        cls,
        worker: ComputeWorker,
        snapshot: dict[str, Any],
        start_direction: ArrayLike,
        config: NavigatorConfig,
    ) -> RemoteNavigator:
        _, view = worker.navigate_sync(
            "restore", snapshot, np.asarray(start_direction, float), config
        )
        return cls(worker, view)

    def _take(self, view: NavView | None) -> None:
        if view is None or (self._view is not None and view.seq <= self._view.seq):
            return
        if view.path_version != self._path_version:
            self._path = view.path
            self._path_version = view.path_version
        self._view = view

    def _call(self, name: str, *args: Any) -> Any:
        try:
            result, view = self.worker.navigate_sync("call", name, args)
        except Exception as error:
            self._take(getattr(error, "view", None))
            raise
        self._take(view)
        return result

    @property
    def _v(self) -> NavView:
        if self._view is None:
            raise WorkerError("no Navigator state from the worker")
        return self._view

    # -- properties
    @property
    def phase(self) -> NavigatorPhase:
        return self._v.phase

    @property
    def paused(self) -> bool:
        return self._v.paused

    @property
    def path(self) -> Path | None:
        return self._path

    @property
    def goals(self) -> tuple[Goal, ...]:
        return self._v.goals

    @property
    def visits(self) -> tuple[int, ...]:
        return self._v.visits

    @property
    def results(self) -> tuple[GoalResult, ...]:
        return self._v.results

    @property
    def method(self) -> WithdrawalMethod | None:
        return self._v.method

    @property
    def current_visit(self) -> int | None:
        return self._v.current_visit

    @property
    def visit_method(self) -> WithdrawalMethod | None:
        return self._v.visit_method

    # -- workflow
    def insertion_samples(self) -> tuple[FloatArray, FloatArray]:
        result: tuple[FloatArray, FloatArray] = self._call("insertion_samples")
        return result

    def recorded_insertion(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        result: tuple[FloatArray, FloatArray, FloatArray] = self._call("recorded_insertion")
        return result

    async def recorded_insertion_async(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        result: tuple[FloatArray, FloatArray, FloatArray] = await self.call_async(
            "recorded_insertion"
        )
        return result

    def start_insertion(self, t_s: float) -> None:
        self._call("start_insertion", t_s)

    def pause(self, t_s: float) -> None:
        self._call("pause", t_s)

    def resume(self, t_s: float) -> None:
        self._call("resume", t_s)

    def finish_insertion(self, t_s: float) -> None:
        self._call("finish_insertion", t_s)

    def generate_path(self) -> Path:
        self._call("generate_path")
        assert self._path is not None
        return self._path

    def snap(self, point_m: ArrayLike) -> float:
        return float(self._call("snap", np.asarray(point_m, float)))

    def set_goals(self, goals_s: Sequence[float], names: Sequence[str] | None = None) -> None:
        self._call("set_goals", list(goals_s), None if names is None else list(names))

    def start_withdrawal(
        self, t_s: float, method: WithdrawalMethod | str, visits: Sequence[int] | None = None
    ) -> None:
        self._call("start_withdrawal", t_s, method, None if visits is None else list(visits))

    def set_method(self, method: WithdrawalMethod | str) -> None:
        self._call("set_method", method)

    def submit_jog(self, cmd: JogCommand) -> bool:
        return bool(self._call("submit_jog", cmd))

    def confirm_goal(self, t_s: float) -> None:
        self._call("confirm_goal", t_s)

    def abort(self, t_s: float) -> None:
        self._call("abort", t_s)

    def snapshot(self) -> dict[str, Any]:
        result: dict[str, Any] = self._call("snapshot")
        return result

    def post(self, name: str, *args: Any) -> None:
        """Forward a workflow call without waiting for it (the safe stop's pause: the worker
        may be in an MPC solve); the state follows when the reply comes."""
        self.worker.post_navigate("call", (name, args), self._take)

    async def call_async(self, name: str, *args: Any) -> Any:
        """Forward a workflow call and wait for it without holding the event loop."""
        try:
            result, view = await self.worker.navigate("call", name, args)
        except Exception as error:
            self._take(getattr(error, "view", None))
            raise
        self._take(view)
        return result

    async def step_async(
        self, t_s: float, estimate: Any, actuator_center_m: FloatArray | None
    ) -> NavigatorStep:
        try:
            step, view = await self.worker.navigate("step", t_s, estimate, actuator_center_m)
        except Exception as error:
            self._take(getattr(error, "view", None))
            raise
        self._take(view)
        result: NavigatorStep = step
        return result
