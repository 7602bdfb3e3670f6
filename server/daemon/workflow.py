"""The examination's state machine, as the operator sees it, over the Navigator's phases.

States: ``idle`` (not calibrated) → ``ready`` → ``insertion`` (pausable) → ``path`` →
``goals`` → ``withdrawal`` (goal by goal, pausable, revisits) → ``complete``, and
``end_examination`` from path, goals or complete back to ``ready``; ``fault`` and
``estop`` are latched over any of them and need ``acknowledge``. Every action is judged here,
with the reason it is not allowed now; the station does the I/O around the transitions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from algorithms.navigator import NavigatorPhase
from server.daemon.compute import RemoteNavigator

ACTIONS: tuple[str, ...] = (
    "calibrate",
    "register",
    "start_insertion",
    "pause",
    "resume",
    "finish_insertion",
    "generate_path",
    "start_withdrawal",
    "set_method",
    "confirm_goal",
    "abort",
    "acknowledge",
    "reset",
    "end_examination",
)
"""The workflow actions (POST /api/workflow/{action})."""
GOAL_EDITS = ("add_goal", "rename_goal", "delete_goal", "order_goals")
STATES = ("idle", "ready", "insertion", "path", "goals", "withdrawal", "complete", "fault", "estop")


class IllegalActionError(Exception):
    """An action the current state does not allow; the message is the reason (HTTP 409)."""


@dataclass(frozen=True)
class Latch:
    kind: str
    """"fault" or "estop"."""
    reason: str
    since_t_s: float


@dataclass
class GoalEntry:
    id: int
    s: float
    name: str


class Workflow:
    """The state, the Navigator and the goal list (with stable ids) of one examination."""

    def __init__(self) -> None:
        self.calibrated = False
        self.navigator: RemoteNavigator | None = None
        self.latch: Latch | None = None
        self.examination_id: int | None = None
        self.goal_entries: list[GoalEntry] = []
        self._next_goal_id = 0
        self.visit_goal_ids: list[int] = []
        """Goal ids of the running withdrawal's visits (the Navigator's indices, frozen)."""
        self.busy: str | None = None
        """An action in progress (calibrate) that blocks the others."""

    # ------------------------------------------------------------------ state
    @property
    def phase_state(self) -> str:
        """The state without the latch."""
        if not self.calibrated:
            return "idle"
        if self.navigator is None or self.navigator.phase is NavigatorPhase.IDLE:
            return "ready"
        return self.navigator.phase.value

    @property
    def state(self) -> str:
        return self.latch.kind if self.latch is not None else self.phase_state

    @property
    def paused(self) -> bool:
        return bool(self.navigator is not None and self.navigator.paused)

    @property
    def moving(self) -> bool:
        """A phase that commands motion runs (and is not paused or latched)."""
        return (
            self.latch is None
            and self.phase_state in ("insertion", "withdrawal")
            and not self.paused
        )

    # ------------------------------------------------------------------ rules
    def why_not(self, action: str, params: dict[str, Any] | None = None) -> str | None:
        """The reason ``action`` is not allowed now, or None."""
        state = self.state
        phase = self.phase_state
        if action == "acknowledge":
            return None if self.latch is not None else f"nothing to acknowledge in state {state}"
        if action in ("abort", "estop"):
            return None
        if self.latch is not None:
            return f"{action}: the station is in {state} ({self.latch.reason}); acknowledge first"
        if self.busy is not None:
            return f"{action}: {self.busy} is in progress"
        nav = self.navigator
        rules: dict[str, tuple[tuple[str, ...], str]] = {
            "calibrate": (("idle", "ready"), "calibrate before an examination or after it"),
            "register": (
                ("ready",),
                "register needs state ready (the background captured, no examination)",
            ),
            "start_insertion": (("ready",), "start_insertion needs state ready"),
            "pause": (("insertion", "withdrawal"), "pause needs insertion or withdrawal"),
            "resume": (("insertion", "withdrawal"), "resume needs insertion or withdrawal"),
            "finish_insertion": (("insertion",), "finish_insertion needs state insertion"),
            "generate_path": (("path",), "generate_path needs state path"),
            "start_withdrawal": (("goals", "complete"), "start_withdrawal needs goals or complete"),
            "set_method": (("goals", "withdrawal", "complete"), "set_method needs a path"),
            "confirm_goal": (("withdrawal",), "confirm_goal needs state withdrawal"),
            "reset": (("complete",), "reset needs state complete"),
            "end_examination": (
                ("path", "goals", "complete"),
                "end_examination needs the insertion finished and nothing running (abort first)",
            ),
            "add_goal": (("goals", "complete"), "goals can be edited in goals or complete"),
            "rename_goal": (("goals", "complete", "withdrawal"), "goals need a path"),
            "delete_goal": (("goals", "complete"), "goals can be edited in goals or complete"),
            "order_goals": (("goals", "complete"), "goals can be edited in goals or complete"),
            "jog": (("withdrawal",), "jog needs a tele-operated withdrawal"),
        }
        if action not in rules:
            return f"unknown action {action!r}"
        states, text = rules[action]
        if phase not in states:
            return f"{text} (state is {phase})"
        if action == "pause" and self.paused:
            return "pause: already paused"
        if action == "resume" and not self.paused:
            return "resume: not paused"
        if action == "start_withdrawal" and not self.goal_entries:
            return "start_withdrawal: no goals set (POST /api/goals)"
        # The running visit's method, not the one set for the visits to come: after
        # set_method teleop during a TF visit, TF drives until that visit ends.
        running = None if nav is None else nav.visit_method
        if action == "confirm_goal" and running != "teleop":
            return "confirm_goal: only a tele-operated visit is confirmed by hand"
        if action == "jog":
            if running is not None and running != "teleop":
                coming = nav is not None and nav.method == "teleop"
                then = "; tele-operation starts with the next visit" if coming else ""
                return f"jog: the running visit is driven by {running.value}{then}"
            if running is None and (nav is None or nav.method != "teleop"):
                return "jog: the withdrawal method is not teleop"
        return None

    def require(self, action: str, params: dict[str, Any] | None = None) -> None:
        reason = self.why_not(action, params)
        if reason is not None:
            raise IllegalActionError(reason)

    def actions(self) -> list[dict[str, Any]]:
        out = []
        for action in ACTIONS:
            reason = self.why_not(action)
            out.append({"action": action, "allowed": reason is None, "reason": reason or ""})
        return out

    # ------------------------------------------------------------------ goals
    def add_goal(self, s: float, name: str | None) -> GoalEntry:
        entry = GoalEntry(self._next_goal_id, float(s), name or f"goal {self._next_goal_id + 1}")
        self._next_goal_id += 1
        self.goal_entries.append(entry)
        self._push_goals()
        return entry

    def find_goal(self, goal_id: int) -> GoalEntry:
        for entry in self.goal_entries:
            if entry.id == goal_id:
                return entry
        raise KeyError(goal_id)

    def delete_goal(self, goal_id: int) -> None:
        self.goal_entries.remove(self.find_goal(goal_id))
        self._push_goals()

    def order_goals(self, ids: list[int]) -> None:
        have = sorted(e.id for e in self.goal_entries)
        if sorted(ids) != have:
            raise ValueError(f"ids: expected a permutation of {have}, got {ids}")
        by_id = {e.id: e for e in self.goal_entries}
        self.goal_entries = [by_id[i] for i in ids]
        self._push_goals()

    def rename_goal(self, goal_id: int, name: str) -> GoalEntry:
        entry = self.find_goal(goal_id)
        entry.name = name
        if self.phase_state != "withdrawal":
            self._push_goals()
        return entry

    def load_goals(self, goals: list[dict[str, Any]]) -> None:
        """Goals restored from storage, with their ids."""
        self.goal_entries = [GoalEntry(int(g["id"]), float(g["s"]), str(g["name"])) for g in goals]
        self._next_goal_id = 1 + max((e.id for e in self.goal_entries), default=-1)

    def _push_goals(self) -> None:
        nav = self.navigator
        if nav is not None and nav.path is not None:
            nav.set_goals([e.s for e in self.goal_entries], [e.name for e in self.goal_entries])

    def goals_view(self) -> list[dict[str, Any]]:
        nav = self.navigator
        out = []
        for entry in self.goal_entries:
            point = (
                [float(x) for x in np.asarray(nav.path.point(entry.s))]
                if nav is not None and nav.path is not None
                else None
            )
            out.append({"id": entry.id, "s": entry.s, "point_m": point, "name": entry.name})
        return out

    def results_view(self) -> list[dict[str, Any]]:
        nav = self.navigator
        if nav is None:
            return []
        out = []
        for result in nav.results:
            index = result.goal_index
            goal_id = (
                self.visit_goal_ids[result.visit]
                if result.visit < len(self.visit_goal_ids)
                else index
            )
            out.append(
                {
                    "visit": result.visit,
                    "goal_id": goal_id,
                    "method": result.method,
                    "reached": result.reached,
                    "reason": result.reason,
                    "error_m": result.error_m,
                    "speed_m_s": result.speed_m_s,
                    "distance_m": result.distance_m,
                    # The time the visit ran (a physician's pauses left out), so that
                    # distance / duration is the speed.
                    "duration_s": result.ended_t_s - result.started_t_s - result.paused_s,
                    "paused_s": result.paused_s,
                    "tracking_error_m": result.tracking_error_m,
                    "final_position_m": [float(x) for x in result.final_position_m],
                }
            )
        return out
