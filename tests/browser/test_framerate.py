"""The UI stays responsive with telemetry at 30 Hz: its frame rate is measured and recorded
(test-artifacts/ui-framerate.json, for BENCHMARKS.md)."""

from __future__ import annotations

import json

from tests.browser.conftest import ARTIFACTS, UI

MEASURE_MS = 4000
# The view must at least keep up with the telemetry it shows (30 Hz); a headless Chromium
# refreshes at 60 Hz, so a UI that keeps up renders between 30 and 60 frames per second.
MIN_FPS = 30.0
# The subscription asks for 30 Hz; the daemon decimates its broadcast tick to it, so the
# rate seen may be a little lower but not below two thirds of it.
MIN_TELEMETRY_HZ = 20.0


def test_frame_rate_with_telemetry_at_30_hz(ui: UI) -> None:
    ui.login()
    ui.wait_enabled("calibrate")
    ui.action_button("calibrate").click()
    ui.wait_enabled("start_insertion")
    # Measure while the capsule moves, so the 3-D view and the plots redraw all the time.
    ui.action_button("start_insertion").click()
    ui.wait_state("insertion")
    ui.page.wait_for_timeout(500)
    result = ui.page.evaluate(
        """ms => new Promise((resolve) => {
            const s = window.capnav.stats;
            const t0 = performance.now();
            const tel0 = s.telemetry, render0 = s.renderMs, frames0 = s.frames;
            s.renderMax = 0;
            let frames = 0, worst = 0, last = t0;
            function tick(now) {
                frames += 1;
                worst = Math.max(worst, now - last);
                last = now;
                if (now - t0 < ms) requestAnimationFrame(tick);
                else {
                    const seconds = (now - t0) / 1000;
                    resolve({
                        seconds,
                        fps: frames / seconds,
                        worst_frame_interval_ms: worst,
                        telemetry_hz: (s.telemetry - tel0) / seconds,
                        render_ms_mean: (s.renderMs - render0) / Math.max(1, s.frames - frames0),
                        render_ms_max: s.renderMax,
                        trail_points: window.capnav.view.trail.length,
                    });
                }
            }
            requestAnimationFrame(tick);
        })""",
        MEASURE_MS,
    )
    result["subscribed_hz"] = 30
    result["browser"] = ui.page.context.browser.version if ui.page.context.browser else None
    ARTIFACTS.mkdir(exist_ok=True)
    out = ARTIFACTS / "ui-framerate.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"UI frame rate: {json.dumps(result)} -> {out}")
    assert result["telemetry_hz"] >= MIN_TELEMETRY_HZ, result
    assert result["fps"] >= MIN_FPS, result
    ui.page.locator("#estop").click()
    ui.wait_state("estop")
