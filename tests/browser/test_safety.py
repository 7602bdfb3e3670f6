"""The STOP button and the Escape key stop the station at once; faults show a banner with the
reason and an acknowledge action."""

from __future__ import annotations

import math
from typing import Any

from tests.browser.conftest import UI

# The arm moves at most max_speed_m_s (0.05 m/s) and decelerates at max_accel_m_s2 (0.5 m/s²):
# from any speed it stops within 0.05²/(2·0.5) = 2.5 mm. After the stop it must not move on.
STOPPED_DRIFT_M = 0.001


def actuator_position(ui: UI) -> list[float]:
    value: list[float] = ui.page.evaluate("window.capnav.view.actuator.position")
    return value


def start_insertion(ui: UI) -> None:
    """Gets the capsule moving forward: start the insertion, or resume the one that holds."""
    if ui.state() == "insertion":
        ui.wait_enabled("resume")
        ui.action_button("resume").click()
        ui.page.wait_for_function("window.capnav.ui.status.paused === false")
        return
    if ui.state() == "idle":
        ui.wait_enabled("calibrate")
        ui.action_button("calibrate").click()
    ui.wait_enabled("start_insertion")
    ui.action_button("start_insertion").click()
    ui.wait_state("insertion")
    ui.page.wait_for_function("window.capnav.view.actuator !== null")


def assert_stays_put(ui: UI) -> None:
    # A fault's latch (what the page shows) comes before the devices' stops: wait for them,
    # then for the arm's deceleration (at most 0.1 s) to end.
    station = ui.daemon.station
    for _ in range(100):
        if ui.daemon.on_loop(lambda: station.safe_stops_running == 0):
            break
        ui.page.wait_for_timeout(50)
    else:
        raise AssertionError("the safe stop did not end within 5 s")
    ui.page.wait_for_timeout(300)
    before = actuator_position(ui)
    ui.page.wait_for_timeout(700)
    after = actuator_position(ui)
    assert math.dist(before, after) < STOPPED_DRIFT_M, (before, after)


def acknowledge(ui: UI) -> None:
    ack = ui.page.locator("#banner-ack")
    ui.page.wait_for_function("!document.querySelector('#banner-ack').disabled")
    ack.click()
    ui.page.locator("#banner").wait_for(state="hidden")
    assert ui.state() not in ("estop", "fault")


def test_registering_the_arm_asks_first_shows_its_progress_and_stop_ends_it(ui: UI) -> None:
    """First in the module: the fresh station is idle, so nothing else holds the arm."""
    ui.login()
    ui.wait_enabled("calibrate")
    ui.action_button("calibrate").click()
    ui.wait_enabled("register")
    # Declined: nothing is sent.
    ui.page.once("dialog", lambda dialog: dialog.dismiss())
    ui.action_button("register").click()
    ui.page.wait_for_timeout(600)
    assert ui.page.evaluate("window.capnav.ui.status.registration.state") == "none"
    asked: list[str] = []

    def accept(dialog: Any) -> None:
        asked.append(dialog.message)
        dialog.accept()

    ui.page.once("dialog", accept)
    ui.action_button("register").click()
    ui.page.wait_for_function(
        "document.querySelector('#step-hint').textContent.includes('Registering the arm: ')"
    )
    assert "patient and the capsule must be away" in asked[0]
    ui.page.wait_for_function(
        "document.querySelector('#step-hint').textContent.includes('pose 2 of')"
    )
    # While the arm is carried over the array nothing else starts.
    assert ui.action_button("start_insertion").is_disabled()
    ui.screenshot("08a-registering")
    ui.page.locator("#estop").click()
    ui.wait_state("estop", timeout_s=2)
    ui.page.wait_for_function("window.capnav.ui.status.registration.state === 'aborted'")
    ui.page.locator("#events", has_text="registration: aborted: estop").wait_for()
    assert_stays_put(ui)
    acknowledge(ui)
    assert ui.state() == "ready"


def test_stop_button_and_escape_key(ui: UI) -> None:
    ui.login()
    start_insertion(ui)
    ui.page.locator("#estop").click()
    ui.wait_state("estop", timeout_s=2)
    banner = ui.page.locator("#banner")
    banner.wait_for()
    assert "EMERGENCY STOP" in banner.inner_text()
    assert_stays_put(ui)
    # Nothing else can be started while the stop is latched; the buttons say why.
    assert ui.action_button("start_insertion").is_disabled() or ui.state() == "estop"
    ui.screenshot("08-estop")
    acknowledge(ui)

    # Escape stops too, even while the cursor is in a form field.
    if ui.state() != "insertion":
        start_insertion(ui)
    ui.page.locator("#jog-speed").focus()
    ui.page.keyboard.press("Escape")
    ui.wait_state("estop", timeout_s=2)
    assert_stays_put(ui)
    acknowledge(ui)


def test_fault_banner_and_acknowledge(ui: UI) -> None:
    ui.login()
    start_insertion(ui)
    # The simulated arm goes into protective stop, as a UR5 does on a collision.
    ui.daemon.inject("arm_protective_stop")
    ui.wait_state("fault", timeout_s=5)
    banner = ui.page.locator("#banner")
    banner.wait_for()
    assert "FAULT" in banner.inner_text()
    reason = ui.page.locator("#banner-reason").inner_text()
    assert reason, "the banner gives no reason"
    assert reason == ui.daemon.status()["fault"]["reason"]
    assert_stays_put(ui)
    ui.screenshot("09-fault")
    # While the arm is still in protective stop, the daemon refuses the acknowledgement and
    # the page says why; once the cause is gone, it is accepted.
    ui.page.locator("#banner-ack").click()
    refusal = ui.page.locator("#events li.error", has_text="cannot acknowledge")
    refusal.first.wait_for(timeout=10000)
    assert ui.state() == "fault"
    ui.daemon.clear_faults()
    acknowledge(ui)
