"""A whole examination through the browser, as a physician does it.

Log in; start insertion and watch the capsule move in the 3-D view; finish, generate the path
and see it drawn; pick two goals by clicking on the path (one in the free 3-D view, one in the
top view); start withdrawal and see both goals reached with their results; then find the
examination in the history and download its recording.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

from tests.browser.conftest import INSERTION_DONE_X_M, INSERTION_TIMEOUT_S, OBSERVER_TOKEN, UI

PICK_S = (0.3, 0.7)
PICK_RADIUS_PX = 14
"""view3d.js's PICK_RADIUS_PX: a click this close to the drawn path adds a goal on it."""
ODOMETER_STEP_M = 0.005
"""view3d.js's ODOMETER_STEP_M: the distance readout's resolution."""


def capsule_position(ui: UI) -> list[float] | None:
    value: list[float] | None = ui.page.evaluate(
        "window.capnav.view.capsule && window.capnav.view.capsule.position"
    )
    return value


def point_on_path(path: dict[str, Any], s: float) -> list[float]:
    """The path point at fraction ``s``, interpolated between its samples."""
    samples = path["s"]
    points = path["points_m"]
    for i in range(1, len(samples)):
        if samples[i] >= s:
            t = (s - samples[i - 1]) / (samples[i] - samples[i - 1])
            a, b = points[i - 1], points[i]
            return [a[k] + t * (b[k] - a[k]) for k in range(3)]
    return list(points[-1])


def click_world_point(ui: UI, p: list[float], clicks: int = 1) -> dict[str, float]:
    """A real mouse click (``clicks`` 2: a double click) on the canvas where the view draws
    world point ``p``; returns the canvas position clicked (CSS px)."""
    box = ui.page.locator("#view3d").bounding_box()
    assert box is not None
    xy: dict[str, float] = ui.page.evaluate("p => window.capnav.view.screenOf(p)", p)
    assert xy is not None, "the point is behind the camera"
    assert 0 <= xy["x"] <= box["width"] and 0 <= xy["y"] <= box["height"], "point off screen"
    ui.page.mouse.click(box["x"] + xy["x"], box["y"] + xy["y"], click_count=clicks)
    return xy


def add_goal_by_click(ui: UI, path: dict[str, Any], s: float, clicks: int = 1) -> dict[str, Any]:
    """Clicks on the path at ``s``; checks that the new goal lies on the path, where the
    physician clicked (within the pick radius on screen). A double click adds one goal."""
    before = ui.page.evaluate("window.capnav.ui.goals.length")
    clicked = click_world_point(ui, point_on_path(path, s), clicks)
    ui.page.wait_for_function("n => window.capnav.ui.goals.length === n + 1", arg=before)
    if clicks > 1:
        ui.page.wait_for_timeout(1000)  # a second goal would be in the list by now
        assert ui.page.evaluate("window.capnav.ui.goals.length") == before + 1
        code, listed = ui.daemon.request("GET", "/api/goals")
        assert code == 200 and len(listed["goals"]) == before + 1, listed
    goal: dict[str, Any] = ui.page.evaluate(
        "window.capnav.ui.goals[window.capnav.ui.goals.length - 1]"
    )
    shown = ui.page.evaluate("p => window.capnav.view.screenOf(p)", goal["point_m"])
    assert math.dist((shown["x"], shown["y"]), (clicked["x"], clicked["y"])) <= PICK_RADIUS_PX + 1
    # Snapped onto the path: no farther from its samples than their spacing.
    points = path["points_m"]
    spacing = max(math.dist(a, b) for a, b in itertools.pairwise(points))
    assert min(math.dist(goal["point_m"], p) for p in points) <= spacing, goal
    return goal


def trail_length(ui: UI) -> float:
    value: float = ui.page.evaluate("window.capnav.view.trailLength()")
    return value


def test_whole_examination(ui: UI, make_ui: Callable[[], UI]) -> None:
    ui.login()
    ui.screenshot("01-idle")
    # The method the station moves the capsule with, named in the header.
    actuation = ui.page.locator("#actuation")
    ui.page.wait_for_function("document.getElementById('actuation').textContent === 'RRMA'")
    assert "rocked" in (actuation.get_attribute("title") or "")
    assert ui.page.locator('#steps li.current[data-step="insertion"]').count() == 1
    # Idle: calibrate first (the background capture); start is disabled until then.
    start = ui.action_button("start_insertion")
    assert start.is_disabled()
    assert "ready" in (start.get_attribute("title") or "")
    ui.wait_enabled("calibrate")
    ui.action_button("calibrate").click()
    ui.wait_enabled("start_insertion")
    # Disabled buttons say why.
    finish = ui.action_button("finish_insertion")
    assert finish.is_disabled()
    assert finish.get_attribute("title")

    # Insertion: the capsule moves along the tube, the trail grows.
    start.click()
    ui.wait_state("insertion")
    ui.page.wait_for_function("window.capnav.view.capsule !== null")
    first = capsule_position(ui)
    assert first is not None
    ui.wait_sustained(
        "x0 => window.capnav.view.capsule.position[0] > x0 + 0.01",
        arg=first[0],
        hold_s=0.5,
        timeout_s=INSERTION_TIMEOUT_S,
    )
    ui.screenshot("02-insertion")
    assert ui.page.evaluate("window.capnav.view.trail.length") > 5
    # A second physician opening the page now sees the trail from the insertion's start
    # (the daemon's recorded positions), not from when the page opened.
    late = make_ui()
    late.login(OBSERVER_TOKEN)
    code, recorded = ui.daemon.request("GET", "/api/insertion")
    assert code == 200 and len(recorded["points_m"]) == len(recorded["t_s"]) > 5
    # Live points may come first; the recorded ones are put in front of them once fetched.
    late.page.wait_for_function(
        "p => { const t = window.capnav.view.trail[0];"
        " return t !== undefined && t.every((x, i) => x === p[i]); }",
        arg=recorded["points_m"][0],
        timeout=10000,
    )
    assert trail_length(late) >= 0.01 - ODOMETER_STEP_M  # the capsule has come 10 mm
    late.page.close()
    # Pause and resume. Held still, the capsule's estimate jitters by a millimetre or so;
    # the distance travelled must not count that as motion.
    ui.wait_enabled("pause")
    ui.action_button("pause").click()
    ui.page.wait_for_function("window.capnav.ui.status.paused === true")
    assert ui.page.locator("#state-pill").inner_text() == "INSERTION (PAUSED)"
    ui.page.wait_for_timeout(500)  # the capsule comes to rest
    travelled = trail_length(ui)
    ui.page.wait_for_timeout(3000)
    assert trail_length(ui) - travelled < ODOMETER_STEP_M
    ui.wait_enabled("resume")
    ui.action_button("resume").click()
    ui.page.wait_for_function("window.capnav.ui.status.paused === false")
    # Near the far end, finish.
    ui.wait_sustained(
        "x => window.capnav.view.capsule.position[0] > x",
        arg=INSERTION_DONE_X_M,
        hold_s=1.0,
        timeout_s=INSERTION_TIMEOUT_S,
    )
    ui.wait_enabled("finish_insertion")
    ui.action_button("finish_insertion").click()
    ui.wait_state("path", "goals")
    if ui.state() == "path":
        ui.wait_enabled("generate_path")
        ui.action_button("generate_path").click()
    ui.wait_state("goals")
    ui.page.wait_for_function("window.capnav.ui.pathLoaded === true")
    path = ui.page.evaluate(
        "(v => v.path && {points_m: v.path.points, s: v.path.s})(window.capnav.view)"
    )
    assert path is not None and len(path["points_m"]) >= 200
    # The distance travelled is the insertion's length, not the estimate's zig-zag across the
    # lumen (summed raw, it read 2.6-2.8x the path fitted to the same positions). It counts
    # in whole steps, so it may fall short by one; 20 % either way is the smoothing's margin.
    length = sum(math.dist(a, b) for a, b in itertools.pairwise(path["points_m"]))
    travelled = trail_length(ui)
    assert 0.8 * length - ODOMETER_STEP_M <= travelled <= 1.2 * length, (travelled, length)
    # The view draws the daemon's path (its quality is the path algorithm's tests' business).
    code, daemon_path = ui.daemon.request("GET", "/api/path")
    assert code == 200
    assert path["points_m"] == daemon_path["points_m"] and path["s"] == daemon_path["s"]
    # The view framed it: both its ends are on screen.
    box = ui.page.locator("#view3d").bounding_box()
    assert box is not None
    for end in (path["points_m"][0], path["points_m"][-1]):
        xy = ui.page.evaluate("p => window.capnav.view.screenOf(p)", end)
        assert 0 < xy["x"] < box["width"] and 0 < xy["y"] < box["height"]
    assert ui.page.locator('#steps li.current[data-step="goals"]').count() == 1
    ui.screenshot("03-path")

    # Goals: one click in the 3-D view, one in the top view; each snaps onto the path.
    add_goal_by_click(ui, path, PICK_S[0])
    ui.page.locator("#view-top").click()
    add_goal_by_click(ui, path, PICK_S[1])
    goals = ui.page.evaluate("window.capnav.ui.goals")
    assert ui.page.locator("#goal-list li").count() == 2
    # A third goal, by a double click (one goal, not two), deleted again; the list can be
    # reordered (and is put back).
    add_goal_by_click(ui, path, 0.5, clicks=2)
    ui.page.locator("#goal-list li").nth(2).get_by_role("button", name="Delete").click()
    ui.page.wait_for_function("window.capnav.ui.goals.length === 2")
    ids = [g["id"] for g in goals]
    ui.page.locator("#goal-list li").nth(1).get_by_role("button", name="Move up").click()
    ui.page.wait_for_function(
        "ids => JSON.stringify(window.capnav.ui.goals.map(g => g.id)) === JSON.stringify(ids)",
        arg=ids[::-1],
    )
    ui.page.locator("#goal-list li").nth(0).get_by_role("button", name="Move down").click()
    ui.page.wait_for_function(
        "ids => JSON.stringify(window.capnav.ui.goals.map(g => g.id)) === JSON.stringify(ids)",
        arg=ids,
    )
    # Rename the second goal in the list.
    name = ui.page.locator("#goal-list li").nth(1).locator("input.goal-name")
    name.fill("polyp")
    name.press("Enter")
    ui.page.wait_for_function("window.capnav.ui.goals[1].name === 'polyp'")
    ui.page.locator("#view-3d").click()
    ui.screenshot("04-goals")

    # Withdrawal by trajectory following: both goals reached, with accuracy and time.
    ui.page.locator("#method").select_option("tf")
    # Visit each goal once, in the list's order (the default would revisit the first).
    ui.page.locator("#visits").fill("1, 2")
    ui.wait_enabled("start_withdrawal")
    ui.action_button("start_withdrawal").click()
    ui.wait_state("withdrawal", "complete")
    ui.page.locator("#progress tbody tr").first.wait_for()
    ui.screenshot("05-withdrawal")
    ui.wait_state("complete", timeout_s=90)
    # One row per visit, with the daemon's own result for it.
    visits = ui.daemon.status()["visits"]  # goal ids in visiting order
    assert visits == [g["id"] for g in goals], visits
    code, body = ui.daemon.request("GET", "/api/results")
    assert code == 200
    results = sorted(body["results"], key=lambda r: r["visit"])
    assert [r["visit"] for r in results] == list(range(len(visits)))
    ui.page.wait_for_function(
        "n => window.capnav.ui.results.length === n", arg=len(visits), timeout=10000
    )
    rows = ui.page.locator("#progress tbody tr")
    assert rows.count() == len(visits)
    for i, result in enumerate(results):
        cells = rows.nth(i).locator("td").all_inner_texts()
        goal_number = [g["id"] for g in goals].index(visits[i]) + 1
        assert cells[1].startswith(str(goal_number))
        if result["reached"]:
            assert cells[2] == "reached"
        else:
            assert cells[2] == f"failed: {result['reason']}"
        assert cells[3] == f"{result['error_m'] * 1000:.1f} mm"
        assert cells[5] == f"{result['duration_s']:.1f} s"
    # The goals in the 3-D view carry the outcome of their last visit.
    shown = ui.page.evaluate("window.capnav.view.goals.map(g => [g.id, g.status])")
    last = {r["goal_id"]: ("reached" if r["reached"] else "failed") for r in results}
    assert dict(shown) == last
    reached = sum(r["reached"] for r in results)
    print(f"TF withdrawal: {reached} of {len(results)} visits reached: {results}")
    assert ui.page.locator('#steps li.done[data-step="withdrawal"]').count() == 1
    ui.screenshot("06-results")

    # History: the examination is listed; its recording downloads as an MCAP file.
    ui.page.locator('#tabs .tab[data-tab="history"]').click()
    row = ui.page.locator("#history-table tbody tr[data-exam-id]").first
    row.wait_for()
    # Its details read in mm and s, one row per visit (they were the raw JSON, in metres).
    row.get_by_role("button", name="Details").click()
    detail = ui.page.locator("#history-detail")
    detail.wait_for(state="visible")
    shown_results = detail.locator("table").nth(1).locator("tbody tr")
    assert shown_results.count() == len(results)
    for i, result in enumerate(results):
        cells = shown_results.nth(i).locator("td").all_inner_texts()
        assert cells[0] == str(result["visit"] + 1)
        assert cells[4] == f"{result['error_m'] * 1000:.1f} mm"
        assert cells[6] == f"{result['duration_s']:.1f} s"
    ui.screenshot("07-history")
    with ui.page.expect_download() as download_info:
        row.locator("button.download").click()
    download = download_info.value
    path_on_disk = download.path()
    assert path_on_disk is not None
    with open(path_on_disk, "rb") as f:
        assert f.read(8) == b"\x89MCAP0\r\n"

    # The physician ends the examination: the station is ready for the next patient, the view
    # is cleared, and the ended examination stays in the history.
    ui.page.locator('#tabs .tab[data-tab="exam"]').click()
    exam_id = ui.daemon.status()["examination_id"]
    ui.wait_enabled("end_examination")
    # It cannot be undone: the page asks first, and nothing happens when the answer is no.
    ui.page.once("dialog", lambda dialog: dialog.dismiss())
    ui.action_button("end_examination").click()
    ui.page.wait_for_timeout(500)
    assert ui.daemon.status()["examination_id"] == exam_id
    ui.page.once("dialog", lambda dialog: dialog.accept())
    ui.action_button("end_examination").click()
    ui.wait_state("ready")
    ui.page.wait_for_function("window.capnav.view.path === null")
    assert trail_length(ui) == 0  # the examination's trail is gone (the live one restarts)
    assert ui.page.evaluate("window.capnav.ui.goals.length") == 0
    assert ui.page.locator('#steps li.current[data-step="insertion"]').count() == 1
    assert ui.daemon.status()["examination_id"] is None
    code, ended = ui.daemon.request("GET", f"/api/examinations/{exam_id}")
    assert code == 200 and ended["state"] == "ended" and ended["ended"], ended
    ui.wait_enabled("start_insertion")
