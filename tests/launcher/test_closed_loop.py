"""THE closed-loop test: real processes on loopback — simulator (joystick driver, lockstep), agent,
server (the shipped checkpoint) and controller, started by `deepracing demo` — and the controller
drives the simulated car from the server's predictions through the agent's joystick backend.

The shipped model does not finish a lap yet: in-process (evaluate-closedloop) it leaves the track
≈ 1 km in, and through the real processes it leaves ≈ 170–195 m in (the difference between the two
is not understood yet; see docs/models.md), after which the demo stops by itself. So this asserts
what the real loop achieves today: model-driven commands (not fail-safe ones) with measured
latencies, and the car following the start of the circuit for at least 120 m."""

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
def test_controller_drives_the_car_from_the_servers_predictions_through_real_processes(tmp_path):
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
        "--extra",
        "sim:--max-time=200",  # simulated seconds: enough for a lap at the car's speed
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=560)
    print(proc.stdout[-3000:])
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    r = json.loads(report.read_text())
    sim = r["simulator_metrics"] or {}
    # driven by predictions: most commands are not fail-safe ones, and each measured frame has a latency
    assert r["commands"] > 150 and r["safe_commands"] < 0.2 * r["commands"], r
    assert r["frames_measured"] > 150
    summary = sim.get("summary", {})
    print(
        f"lap {lap_m:.0f} m: driven {r['distance_m']:.0f} m, along the track {summary.get('distance_m', 0):.0f} m, "
        f"boundary failures {summary.get('boundary_failures')}, laps completed {summary.get('laps_completed')}"
    )
    assert summary.get("laps_completed", 0) >= 1 or summary.get("distance_m", 0.0) >= 120.0, summary
    assert r["capture_to_command_applied_ms"]["p50"] > 0
