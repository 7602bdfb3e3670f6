"""Every command the daemon accepts, defined once: REST routes and WebSocket ``action``
messages both call :func:`execute`, so validation, roles, the lease, the state machine's
409s and the audit log are the same on both transports.

An operation is a pydantic model for its parameters (unknown keys rejected: 422 with the
reason), a role, whether it needs the control lease, and a handler. :func:`execute` returns
an :class:`OpResult` (status 200, 403, 404, 409 or 422 and a detail) and audits who asked
what, when, and the outcome.
"""

from __future__ import annotations

import asyncio
import logging
import math
import sqlite3
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    field_validator,
)

from algorithms.navigator import NavigationError, WithdrawalMethod
from drivers.errors import DriverError
from server.daemon.auth import LeaseError, Principal
from server.daemon.compute import WorkerError
from server.daemon.registration import DEFAULT_HEIGHTS_M
from server.daemon.station import Station
from server.daemon.workflow import ACTIONS, GOAL_EDITS, IllegalActionError

log = logging.getLogger(__name__)


class Params(BaseModel):
    model_config = ConfigDict(extra="forbid")


class NoParams(Params):
    pass


class CalibrateParams(Params):
    frames: int = Field(default=50, ge=10, le=1000)
    actuator: Literal["parked", "removed"] = "parked"
    """Where the arm-held magnet is (hardware): parked (its modelled field is subtracted) or
    taken off the arm."""


class RegisterParams(Params):
    patient_and_capsule_away: StrictBool
    """The operator's confirmation: the arm carries the magnet over the whole array. JSON
    true itself: a confirmation is not coerced from 1 or "yes"."""
    frames_per_pose: int = Field(default=10, ge=1, le=200)
    heights_m: list[Annotated[float, Field(gt=0.0, le=0.6)]] = Field(
        default=list(DEFAULT_HEIGHTS_M), min_length=1, max_length=5
    )
    """Magnet-centre heights of the pose layers above the array, m."""


@dataclass(frozen=True)
class UnreadableBody:
    """A request body that is not JSON: refused (422) in its turn, after the role, the lease
    and the state, as any other bad body."""

    reason: str


_MIN_HORIZONTAL = 0.1
"""Least horizontal share of a start direction: within ~6 degrees of vertical there is no
forward lead to place the actuator with."""


class StartInsertionParams(Params):
    start_direction: tuple[float, float, float] | None = None
    """The lumen's direction at the entry; default: the station's."""

    @field_validator("start_direction")
    @classmethod
    def _nonzero(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not (all(math.isfinite(x) for x in v) and math.hypot(*v) > 1e-9):
            raise ValueError("must be a finite, nonzero 3-vector")
        if v is not None and math.hypot(v[0], v[1]) < _MIN_HORIZONTAL * math.hypot(*v):
            # The actuator leads the capsule along the heading's horizontal part (ref §6).
            raise ValueError("must not point straight up or down (within 6 degrees)")
        return v


MethodName = Literal["tf", "backward-ap", "teleop"]


class StartWithdrawalParams(Params):
    method: MethodName = "tf"
    visits: list[int] | None = Field(default=None, min_length=1, max_length=100)
    """Goal ids in visiting order (a goal may appear twice); default: in order, then the
    first again."""


class SetMethodParams(Params):
    method: MethodName


class AddGoalParams(Params):
    s: float | None = Field(default=None, ge=0.0, le=1.0)
    point_m: tuple[float, float, float] | None = None
    name: str | None = Field(default=None, max_length=80)

    @field_validator("point_m")
    @classmethod
    def _finite(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite")
        return v


class RenameGoalParams(Params):
    id: int
    name: str = Field(min_length=1, max_length=80)


class GoalIdParams(Params):
    id: int


class OrderGoalsParams(Params):
    ids: list[int] = Field(max_length=100)


class JogParams(Params):
    direction: Literal["forward", "backward", "left", "right", "up", "down"]
    speed_m_s: float = Field(default=0.002, gt=0.0, le=0.005)
    duration_s: float = Field(default=0.25, gt=0.0, le=0.5)


@dataclass(frozen=True)
class OpResult:
    status: int
    detail: str = ""
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == 200


Handler = Callable[[Station, Principal, Any], Awaitable[dict[str, Any]]]


@dataclass(frozen=True)
class Operation:
    name: str
    params: type[Params]
    handler: Handler
    operator: bool = True
    """Needs the operator role (else any authenticated user)."""
    lease: bool = True
    """Needs the control lease."""
    workflow: bool = False
    """Served as POST /api/workflow/{name}."""
    audit: bool = True


class RefusedError(Exception):
    """A handler's refusal with its HTTP status."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


# ---------------------------------------------------------------------- handlers
async def _calibrate(station: Station, who: Principal, p: CalibrateParams) -> dict[str, Any]:
    station.workflow.require("calibrate")
    station.workflow.busy = "calibrate"
    try:
        result = await station.calibrate(p.frames, p.actuator)
    except ValueError as error:
        raise RefusedError(409, str(error)) from error
    finally:
        station.workflow.busy = None
    station.event("calibrated", f"background from {p.frames} frames")
    return result


async def _register(station: Station, who: Principal, p: RegisterParams) -> dict[str, Any]:
    station.workflow.require("register")
    if not p.patient_and_capsule_away:
        raise RefusedError(
            409,
            "register: the arm carries the magnet over the whole array; send "
            "patient_and_capsule_away: true once the patient and the capsule are away",
        )
    try:
        return station.start_registration(p.frames_per_pose, tuple(p.heights_m))
    except ValueError as error:
        raise RefusedError(409, f"register: {error}") from error


async def _start_insertion(
    station: Station, who: Principal, p: StartInsertionParams
) -> dict[str, Any]:
    station.workflow.require("start_insertion")
    direction = (
        np.asarray(p.start_direction, float) if p.start_direction else station.start_direction
    )
    async with station.nav_lock:
        station.workflow.require("start_insertion")  # again: a fault may have latched meanwhile
        navigator = station.new_examination(direction)
        navigator.start_insertion(station.clock.now())
    station._save()
    station.event("insertion-started", f"examination {station.workflow.examination_id}")
    return {"examination_id": station.workflow.examination_id}


def _nav_call(name: str) -> Handler:
    async def handler(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
        station.workflow.require(name)
        nav = station.workflow.navigator
        assert nav is not None
        stopping = None
        if name in ("pause", "finish_insertion"):
            # Hold where the arm is, whatever a step is computing; the magnet stops turning
            # too (a speed command, CRMA's, would otherwise spin on through the pause).
            station.halt_commands()
            stopping = asyncio.ensure_future(
                station._stop_device("rotator", station.devices.rotator.stop)
            )
        # The lock is taken before anything is awaited: a control step that started while
        # the motor's stop was awaited would have computed with the Navigator not yet paused
        # and re-armed both devices after the stop.
        async with station.nav_lock:
            # Checked again: a fault may have latched while this waited for a step.
            station.workflow.require(name)
            getattr(nav, name)(station.clock.now())
        if stopping is not None:
            await stopping
        station._save()
        station.event(name, f"by {who.name}")
        return {}

    return handler


async def _generate_path(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    station.workflow.require("generate_path")
    nav = station.workflow.navigator
    assert nav is not None
    async with station.nav_lock:
        station.workflow.require("generate_path")
        await nav.call_async("generate_path")
    path = nav.path
    assert path is not None
    station._save()
    station.event("path", f"path of {path.length_m * 1e3:.1f} mm")
    return {"length_m": path.length_m}


async def _start_withdrawal(
    station: Station, who: Principal, p: StartWithdrawalParams
) -> dict[str, Any]:
    wf = station.workflow
    wf.require("start_withdrawal")
    nav = wf.navigator
    assert nav is not None
    indices = None
    if p.visits is not None:
        ids = [e.id for e in wf.goal_entries]
        unknown = [i for i in p.visits if i not in ids]
        if unknown:
            raise RefusedError(422, f"visits: no goal with id {unknown[0]} (have {ids})")
        indices = [ids.index(i) for i in p.visits]
    async with station.nav_lock:
        wf.require("start_withdrawal")
        station.note_new_results_list()  # this withdrawal's results go after the earlier ones
        nav.start_withdrawal(station.clock.now(), p.method, indices)
    wf.visit_goal_ids = [wf.goal_entries[i].id for i in nav.visits]
    station.mark_examination_running()
    station._save()
    station.event("withdrawal-started", f"method {p.method}, visits {wf.visit_goal_ids}")
    return {"visits": wf.visit_goal_ids, "method": p.method}


async def _set_method(station: Station, who: Principal, p: SetMethodParams) -> dict[str, Any]:
    station.workflow.require("set_method")
    nav = station.workflow.navigator
    assert nav is not None
    async with station.nav_lock:
        station.workflow.require("set_method")
        nav.set_method(WithdrawalMethod(p.method))
    station._save()
    station.event("method", p.method)
    return {"method": p.method}


async def _abort(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    nav = station.workflow.navigator
    station.halt_commands()
    # Both stops are tried even if one fails (a failure is logged, and the device's watchdog
    # then has it); the Navigator is aborted regardless, under the lock taken before anything
    # is awaited (see _nav_call).
    stopping = asyncio.ensure_future(station.stop_devices())
    if nav is not None:
        async with station.nav_lock:
            try:
                nav.abort(station.clock.now())
            except WorkerError as error:
                # The devices stop all the same; acknowledging restores the examination.
                log.warning("abort: the Navigator did not answer: %s", error)
    await stopping
    station._save()
    station.event("aborted", f"by {who.name}; state {station.workflow.state}")
    return {"state": station.workflow.state}


async def _acknowledge(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    station.workflow.require("acknowledge")
    await station.acknowledge()
    return {"state": station.workflow.state}


async def _reset(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    wf = station.workflow
    wf.require("reset")
    async with station.nav_lock:
        wf.require("reset")
        wf._push_goals()
    station._save()
    station.event("reset", "back to goals")
    return {"state": wf.state}


async def _end_examination(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    wf = station.workflow
    wf.require("end_examination")
    exam = wf.examination_id
    async with station.nav_lock:
        wf.require("end_examination")
        await station.end_examination()
    station.event("examination-ended", f"examination {exam} by {who.name}")
    return {"examination_id": exam, "state": wf.state}


async def _add_goal(station: Station, who: Principal, p: AddGoalParams) -> dict[str, Any]:
    wf = station.workflow
    wf.require("add_goal")
    nav = wf.navigator
    assert nav is not None
    if (p.s is None) == (p.point_m is None):
        raise RefusedError(422, "give either s (in [0, 1]) or point_m (snapped to the path)")
    s = p.s if p.s is not None else nav.snap(np.asarray(p.point_m, float))
    async with station.nav_lock:
        wf.require("add_goal")  # again, now that no step or other command runs
        entry = wf.add_goal(s, p.name)
    station._save()
    station.event("goal-added", f"{entry.name} at s={entry.s:.3f}")
    return next(g for g in wf.goals_view() if g["id"] == entry.id)


async def _rename_goal(station: Station, who: Principal, p: RenameGoalParams) -> dict[str, Any]:
    wf = station.workflow
    wf.require("rename_goal")
    try:
        async with station.nav_lock:
            wf.require("rename_goal")
            wf.rename_goal(p.id, p.name)
    except KeyError as error:
        raise RefusedError(404, f"no goal with id {p.id}") from error
    station._save()
    return next(g for g in wf.goals_view() if g["id"] == p.id)


async def _delete_goal(station: Station, who: Principal, p: GoalIdParams) -> dict[str, Any]:
    wf = station.workflow
    wf.require("delete_goal")
    try:
        async with station.nav_lock:
            wf.require("delete_goal")
            wf.delete_goal(p.id)
    except KeyError as error:
        raise RefusedError(404, f"no goal with id {p.id}") from error
    station._save()
    return {"goals": wf.goals_view()}


async def _order_goals(station: Station, who: Principal, p: OrderGoalsParams) -> dict[str, Any]:
    wf = station.workflow
    wf.require("order_goals")
    try:
        async with station.nav_lock:
            wf.require("order_goals")
            wf.order_goals(p.ids)
    except ValueError as error:
        raise RefusedError(422, str(error)) from error
    station._save()
    return {"goals": wf.goals_view()}


async def _confirm_goal(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    station.workflow.require("confirm_goal")
    nav = station.workflow.navigator
    assert nav is not None
    async with station.nav_lock:
        station.workflow.require("confirm_goal")
        nav.confirm_goal(station.clock.now())
    station._save()
    return {}


async def _jog(station: Station, who: Principal, p: JogParams) -> dict[str, Any]:
    station.workflow.require("jog")
    async with station.nav_lock:
        station.workflow.require("jog")  # a fault may have latched behind the step
        accepted = station.submit_jog(p.direction, p.speed_m_s, p.duration_s)
    return {"accepted": accepted}


async def _estop(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    await station.safe_stop("estop", f"e-stop by {who.name}")
    return {"state": station.workflow.state, **station.stop_timings}


async def _lease_acquire(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    return station.lease.acquire(who)


async def _lease_release(station: Station, who: Principal, p: NoParams) -> dict[str, Any]:
    station.lease.release(who)
    return {}


OPERATIONS: dict[str, Operation] = {
    op.name: op
    for op in (
        Operation("calibrate", CalibrateParams, _calibrate, workflow=True),
        Operation("register", RegisterParams, _register, workflow=True),
        Operation("start_insertion", StartInsertionParams, _start_insertion, workflow=True),
        Operation("pause", NoParams, _nav_call("pause"), workflow=True),
        Operation("resume", NoParams, _nav_call("resume"), workflow=True),
        Operation("finish_insertion", NoParams, _nav_call("finish_insertion"), workflow=True),
        Operation("generate_path", NoParams, _generate_path, workflow=True),
        Operation("start_withdrawal", StartWithdrawalParams, _start_withdrawal, workflow=True),
        Operation("set_method", SetMethodParams, _set_method, workflow=True),
        Operation("confirm_goal", NoParams, _confirm_goal, workflow=True),
        Operation("abort", NoParams, _abort, workflow=True),
        Operation("acknowledge", NoParams, _acknowledge, workflow=True),
        Operation("reset", NoParams, _reset, workflow=True),
        Operation("end_examination", NoParams, _end_examination, workflow=True),
        Operation("add_goal", AddGoalParams, _add_goal),
        Operation("rename_goal", RenameGoalParams, _rename_goal),
        Operation("delete_goal", GoalIdParams, _delete_goal),
        Operation("order_goals", OrderGoalsParams, _order_goals),
        Operation("jog", JogParams, _jog, audit=False),
        Operation("estop", NoParams, _estop, operator=False, lease=False),
        Operation("lease_acquire", NoParams, _lease_acquire, lease=False),
        Operation("lease_release", NoParams, _lease_release, lease=False),
    )
}


_STATE_RULED = frozenset((*ACTIONS, *GOAL_EDITS, "jog"))


def _audited(raw: Any) -> Any:
    return "(not JSON)" if isinstance(raw, UnreadableBody) else raw


def validation_reason(error: ValidationError) -> str:
    """One line naming each bad field and what is wrong with it."""
    parts = []
    for item in error.errors():
        where = ".".join(str(x) for x in item["loc"]) or "body"
        parts.append(f"{where}: {item['msg']}")
    return "; ".join(parts)


async def execute(
    station: Station, principal: Principal, name: str, raw: Any, audit: bool = True
) -> OpResult:
    """Run operation ``name`` with the JSON parameters ``raw`` for ``principal``."""
    op = OPERATIONS.get(name)
    if op is None:
        return OpResult(404, f"unknown operation {name!r} (known: {', '.join(OPERATIONS)})")
    result = await _execute(station, principal, op, raw)
    if audit and op.audit and station.storage is not None:
        try:
            station.storage.audit(
                principal.name,
                principal.role,
                name,
                raw if isinstance(raw, dict) else {"body": _audited(raw)},
                result.status,
                result.detail or "ok",
            )
        except sqlite3.Error as error:
            # The command happened (an e-stop above all): its answer is not withheld.
            log.error("audit: %s by %s not logged: %s", name, principal.name, error)
    return result


async def _execute(station: Station, principal: Principal, op: Operation, raw: Any) -> OpResult:
    if op.operator and not principal.may_command:
        return OpResult(403, f"{op.name}: the {principal.role} role may not command")
    try:
        if op.lease:
            station.lease.check(principal)
    except LeaseError as error:
        return OpResult(409, str(error))
    # Not allowed now is 409 whatever the body says; then the body must be right (422).
    if op.name in _STATE_RULED:
        reason = station.workflow.why_not(op.name)
        if reason is not None:
            return OpResult(409, reason)
    if op.name == "estop":
        # A stop is carried out whatever came with it: a stray key or a broken body must not
        # keep the magnet turning. What was ignored is said in the answer.
        ignored = _ignored_body(raw)
        result = await _run_handler(station, principal, op, NoParams())
        if ignored is not None and result.ok:
            result.data["ignored"] = ignored
        return result
    if raw is None:
        raw = {}
    if isinstance(raw, UnreadableBody):
        return OpResult(422, raw.reason)
    if not isinstance(raw, dict):
        return OpResult(422, f"body: expected a JSON object, got {type(raw).__name__}")
    try:
        params = op.params.model_validate(raw)
    except ValidationError as error:
        return OpResult(422, validation_reason(error))
    return await _run_handler(station, principal, op, params)


def _ignored_body(raw: Any) -> str | None:
    """What an e-stop's body held that an e-stop does not take, or None."""
    if raw is None or raw == {}:
        return None
    if isinstance(raw, UnreadableBody):
        return raw.reason
    return f"an e-stop takes no parameters, got {raw!r:.200}"


async def _run_handler(
    station: Station, principal: Principal, op: Operation, params: Any
) -> OpResult:
    try:
        data = await op.handler(station, principal, params)
    except LeaseError as error:
        return OpResult(409, str(error))
    except RefusedError as error:
        return OpResult(error.status, error.detail)
    except (IllegalActionError, NavigationError) as error:
        return OpResult(409, str(error))
    except WorkerError as error:
        # The compute worker died under the operation: the station is safe-stopping.
        return OpResult(409, str(error))
    except (DriverError, TimeoutError) as error:
        # A device did not do what the operation needed (its watchdog takes over from here).
        return OpResult(503, f"{op.name}: {str(error) or 'timed out'}")
    except (sqlite3.Error, OSError) as error:
        # The database or the disk refused (a recording that cannot be created).
        return OpResult(503, f"{op.name}: storage: {error}")
    except ValueError as error:
        # A value the operation's own checks let through but an algorithm refused.
        return OpResult(422, str(error))
    return OpResult(200, "", data)
