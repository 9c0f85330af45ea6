"""`deepracing latency display` measures a known display delay: the simulator shows each screen frame
``--display-delay-ms`` after its telemetry, `deepracing record` records its screen and telemetry
while the test steps the simulator's steering with the car standing still, and the tool's median
move delay follows the injected delay. Real processes, real UDP on loopback, real shared memory."""

from __future__ import annotations

import json
import random
import subprocess
import time

import pytest

from protocol.recording import open_recording
from protocol.shm import VirtualJoystick
from tests.launcher.cli_helpers import CLI, assert_usage_error, run_cli

STEPS = (0.8, 0.0, -0.8, 0.0) * 3  # 12 moves from rest, 0.55 s apart


def _measure(tmp_path, injected_ms: float, agent_delay_ms: float) -> dict:
    port, inst = 21000 + random.randrange(4000), f"ddt{random.randrange(10**6)}"
    sim = subprocess.Popen(
        [*CLI, "sim", "--driver", "joystick", "--joystick", inst, "--screen", inst, "--screen-size", "200x66",
         "--udp", f"127.0.0.1:{port}", "--realtime", "--display-delay-ms", str(injected_ms), "--max-time", "60",
         "--no-progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    rec_path = tmp_path / f"step{injected_ms:g}.mcap"
    rec = None
    try:
        joy = None
        for _ in range(200):  # the simulator creates the joystick at start (bounded: 20 s)
            try:
                joy = VirtualJoystick(inst)
                break
            except (FileNotFoundError, ValueError):
                assert sim.poll() is None, sim.stderr.read()
                time.sleep(0.1)
        assert joy is not None
        joy.write(0.0, 0.0, 1.0)  # standing still, brake on
        time.sleep(1.0)  # the screen exists by now
        rec = subprocess.Popen(
            [*CLI, "record", str(rec_path), "--frame-source", f"sim:{inst}", "--udp-port", str(port),
             "--seconds", str(2.5 + 0.55 * len(STEPS) + 1.0), "--status-interval", "0",
             "--display-delay-ms", str(agent_delay_ms)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        time.sleep(2.5)
        for steer in STEPS:
            joy.write(steer, 0.0, 1.0)
            time.sleep(0.55)
        _, err = rec.communicate(timeout=60)
        assert rec.returncode == 0, err
        joy.close()
    finally:
        for p in (rec, sim):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(10)
    assert open_recording(rec_path).metadata["display_delay_ms"] == str(float(agent_delay_ms))
    out = tmp_path / f"display{injected_ms:g}.json"
    r = run_cli("latency", "display", str(rec_path), "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "suggested --display-delay-ms" in r.stdout
    return json.loads(out.read_text())


@pytest.mark.timeout(240)
def test_latency_display_measures_the_injected_delay(tmp_path):
    base = _measure(tmp_path, 0.0, 0.0)
    delayed = _measure(tmp_path, 33.0, 33.0)  # the agent's own offset is recorded but not used by the tool
    for rep in (base, delayed):
        assert len(rep["moves"]) >= 8 and rep["moves_without_frame"] <= 2, rep
    assert delayed["recorded_display_delay_ms"] == 33.0
    # with nothing injected: the simulator's render and the agent's grab after the datagram (measured 4.6 ms)
    # what the box adds (render + grab: 4.6 ms measured quiet) grows under load; the injected delay is the
    # difference, whatever the box: asserted, not the absolute values (printed)
    print(
        f"display delay measured: {base['display_delay_ms']} ms with none injected, {delayed['display_delay_ms']} ms with 33"
    )
    # the injected 33 ms comes back, on top of that (measured 39.0 ms), and over the base within 8 ms
    assert abs(delayed["display_delay_ms"] - base["display_delay_ms"] - 33.0) <= 10.0, (base, delayed)
    assert delayed["suggested_flag_ms"] == max(0.0, round(delayed["display_delay_ms"] * 2) / 2)


def test_latency_display_and_sim_mistakes(tmp_path):
    assert_usage_error(run_cli("latency", "display", str(tmp_path / "none.mcap")), "does not exist")
    assert_usage_error(run_cli("sim", "--display-delay-ms", "900", "--max-time", "1"), "--display-delay-ms", "0..500")
    assert_usage_error(run_cli("sim", "--display-delay-ms", "33", "--lockstep"), "--display-delay-ms", "--lockstep")
