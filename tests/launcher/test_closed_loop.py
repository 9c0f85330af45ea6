"""THE closed-loop test: real processes on loopback — simulator (joystick driver, lockstep), agent,
server (the shipped checkpoint) and controller, started by `deepracing demo` — and the controller
drives the simulated car from the server's predictions through the agent's joystick backend for a
lap-length segment of the built-in circuit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from inference_server.config import CHECKPOINT_DIR


def _shipped() -> Path | None:
    from inference_server.config import default_checkpoint
    from protocol.errors import UsageError

    try:
        return default_checkpoint()
    except UsageError:
        return None


@pytest.mark.timeout(600)
def test_controller_drives_a_lap_length_from_the_servers_predictions(tmp_path):
    ckpt = _shipped()
    if ckpt is None:
        pytest.skip(f"no trained checkpoint shipped in {CHECKPOINT_DIR} yet: the closed loop needs a model that drives")
    from simulator.track import load_track

    lap_m = load_track("builtin").length
    report, metrics = tmp_path / "report.json", tmp_path / "metrics.json"
    cmd = [
        sys.executable,
        "-m",
        "launcher.main",
        "demo",
        "--lockstep",
        "--laps",
        "1",
        "--plain",
        "--checkpoint",
        str(ckpt),
        "--metrics-json",
        str(metrics),
        "--report-json",
        str(report),
        "--log-dir",
        str(tmp_path / "logs"),
        "--duration",
        "420",
        "--off-track-limit",
        "0",
        "--extra",
        "sim:--max-time=200",  # simulated seconds: enough for a lap's length at the car's speed
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=560)
    print(proc.stdout[-3000:])
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    r = json.loads(report.read_text())
    sim = r["simulator_metrics"] or {}
    # driven by predictions: most commands are not fail-safe ones, and each measured frame has a latency
    assert r["commands"] > 300 and r["safe_commands"] < 0.2 * r["commands"], r
    assert r["frames_measured"] > 300
    # a lap-length segment driven by the loop: the car covered at least a lap's length under the model's
    # commands (or completed the lap). How well it keeps to the track is the model's closed-loop quality
    # (evaluation's job); here the predictions must at least make the car follow the circuit for a while,
    # which wrong frames (colour order, normalisation, window order) would not.
    summary = sim.get("summary", {})
    print(
        f"lap {lap_m:.0f} m: driven {r['distance_m']:.0f} m, along the track {summary.get('distance_m', 0):.0f} m, "
        f"boundary failures {summary.get('boundary_failures')}, laps completed {summary.get('laps_completed')}"
    )
    assert summary.get("laps_completed", 0) >= 1 or r["distance_m"] >= lap_m, (summary, r["distance_m"], lap_m)
    assert summary.get("distance_m", 0.0) >= 300.0, summary
    assert r["capture_to_command_applied_ms"]["p50"] > 0
