"""The goal list against the network's reordering: an answer to a goal-list request made
before a change, delivered after it, must not put the old list back on screen."""

from __future__ import annotations

import json
from typing import Any

from tests.browser.conftest import UI

GOALS_URL = "**/api/goals"


def shown_ids(ui: UI) -> list[int]:
    ids: list[int] = ui.page.evaluate("window.capnav.ui.goals.map(g => g.id)")
    return ids


def test_a_stale_goal_list_does_not_undo_a_reorder(ui: UI) -> None:
    ui.daemon.drive_to_goals((0.3, 0.7))
    ui.login()
    ui.wait_state("goals")
    ui.page.wait_for_function("window.capnav.ui.goals.length === 2")
    ids = shown_ids(ui)

    # Hold back the answer to the next periodic refresh: fetched now, delivered later.
    stale: list[tuple[Any, Any]] = []
    later: list[Any] = []
    mode = {"hold": "first"}

    def route_goal_lists(route: Any) -> None:
        if route.request.method != "GET" or mode["hold"] == "none":
            route.continue_()
        elif mode["hold"] == "first" and not stale:
            stale.append((route, route.fetch()))
        elif mode["hold"] == "all":
            later.append(route)
        else:
            route.continue_()

    ui.page.route(GOALS_URL, route_goal_lists)
    for _ in range(50):
        if stale:
            break
        ui.page.wait_for_timeout(100)
    assert stale, "the page made no periodic goal-list request in 5 s"
    stale_route, stale_response = stale[0]
    assert [g["id"] for g in json.loads(stale_response.text())["goals"]] == ids

    # The reorder, and its follow-up refresh, go through while the old answer waits.
    ui.page.locator("#goal-list li").nth(1).get_by_role("button", name="Move up").click()
    ui.page.wait_for_function(
        "ids => JSON.stringify(window.capnav.ui.goals.map(g => g.id)) === JSON.stringify(ids)",
        arg=ids[::-1],
    )
    # From now on no newer answer arrives; then the old one does.
    mode["hold"] = "all"
    with ui.page.expect_request_finished(lambda r: r.url.endswith("/api/goals")):
        stale_route.fulfill(response=stale_response)
    ui.page.wait_for_timeout(300)  # the page parses and applies it within milliseconds
    assert shown_ids(ui) == ids[::-1]
    mode["hold"] = "none"
    for route in later:
        route.continue_()
    ui.page.unroute(GOALS_URL)
    code, body = ui.daemon.request("GET", "/api/goals")
    assert code == 200 and [g["id"] for g in body["goals"]] == ids[::-1]
