"""``capnav replay``: a daemon's recording holds what localization needs (the raw frames, the
actuator reports and, in its metadata, the array, the background and the noise), so the
offline localizer follows the capsule as the daemon did."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.cli import main
from server.daemon.recorder import read_recording
from tests.daemon.harness import OPERATOR, act, config, running, until


@pytest.mark.asyncio
async def test_replaying_a_recording_follows_the_capsule_as_the_daemon_did(tmp_path: Path) -> None:
    async with running(config(tmp_path)) as (client, station):
        sim = station.devices.sim
        assert sim is not None
        # The world's truth at every physics step (its own history keeps only the last 2 s).
        truth_t: list[float] = []
        truth_p: list[tuple[float, ...]] = []
        record = sim.world._record

        def keep(t_s: float, capsule: tuple[float, ...], pose: Any) -> None:
            truth_t.append(t_s)
            truth_p.append(capsule[:3])
            record(t_s, capsule, pose)

        sim.world._record = keep  # type: ignore[method-assign]
        await client.post("/api/lease", headers=OPERATOR)
        assert (await act(client, "calibrate")).status_code == 200
        assert (await act(client, "start_insertion")).status_code == 200
        nav = station.workflow.navigator
        assert nav is not None
        await until(lambda: len(nav.insertion_samples()[0]) >= 30, 20.0, "3 s of insertion")
        assert (await act(client, "abort")).status_code == 200
        assert station.recorder is not None
        recording = station.recorder.path
    # The daemon has stopped: the file is finished.
    live = {
        round(m.data["t_s"], 4): np.asarray(m.data["position_m"], float)
        for m in read_recording(recording, {"/capsule/estimate"})
        if m.data["status"] in ("tracking", "initialised", "reinitialised")
        and m.data["position_m"] is not None
    }
    out = tmp_path / "replay.json"
    assert main(["replay", str(recording), "--json", str(out)]) == 0
    frames = json.loads(out.read_text(encoding="utf-8"))["frames"]
    assert len(frames) >= len(live) > 100
    pairs = [
        (f["t_s"], np.asarray(f["position_m"], float), live[round(f["t_s"], 4)])
        for f in frames
        if f["position_m"] is not None and round(f["t_s"], 4) in live
    ]
    assert len(pairs) > 0.8 * len(live)
    # Judged against the simulated world's truth, the independent reference: the replay
    # localizes as well as the daemon did. Their histories differ (the daemon skips a frame now
    # and then, which moves the warm starts and the online calibration), so the two estimates
    # scatter about the truth apart from each other: 0.05-0.24 mm median on an idle host, and
    # 1.2 mm once under the whole suite, each ~0.9 mm from the truth. A wrong background or
    # noise in the metadata puts the replay tens of mm off.
    settled = pairs[len(pairs) // 4 :]
    times, centres = np.array(truth_t), np.array(truth_p)
    assert times[0] < settled[0][0] and settled[-1][0] < times[-1]
    truth = [
        np.array([np.interp(t, times, centres[:, k]) for k in range(3)]) for t, _, _ in settled
    ]
    replayed = np.array(
        [np.linalg.norm(a - p) for (_, a, _), p in zip(settled, truth, strict=True)]
    )
    daemon = np.array([np.linalg.norm(b - p) for (_, _, b), p in zip(settled, truth, strict=True)])
    assert float(np.median(replayed)) < float(np.median(daemon)) + 0.5e-3, (
        np.median(replayed),
        np.median(daemon),
    )
