"""The paper's ramp test on a joystick → telemetry path with a known injected lag.

The path: the test creates a VirtualJoystick (as the simulator would); an echo process (a real
subprocess standing in for the game) reads it at 60 Hz and sends F1 2019 car-telemetry packets
carrying that steering, each ``LAG`` ms after it read it; the ramp test drives the joystick
through the sim backend and must report the lag within 5 ms (the median of its repeats; the echo
raises its priority and the listener takes the kernel's arrival stamps, so load barely moves it).
"""

from __future__ import annotations

import subprocess
import sys
import uuid

import numpy as np
import pytest

from capture_agent.joystick import open_backend
from capture_agent.latency import SteerRecorder, fit_ramp, ramp_test
from capture_agent.telemetry.pipeline import TelemetryPipeline
from capture_agent.telemetry.udp import UdpListener
from protocol.shm import VirtualJoystick

ECHO = r"""
import collections, socket, sys, time
from protocol import f1
from protocol.shm import VirtualJoystick
from capture_agent.telemetry.replay import raise_priority
inst, port, lag_ms, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
raise_priority()
joy = VirtualJoystick(inst)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
rec = f1.new_packet(2019, f1.PacketId.CAR_TELEMETRY)
pending = collections.deque()
t0 = time.monotonic_ns(); tick = t0; period = int(1e9 / 60); lag = int(lag_ms * 1e6)
frame = 0
print("ready", flush=True)
while time.monotonic_ns() - t0 < seconds * 1e9:
    now = time.monotonic_ns()
    if now >= tick:
        pending.append((tick + lag, joy.read().steer))
        tick += period
    while pending and pending[0][0] <= now:
        _, steer = pending.popleft()
        frame += 1
        rec["header"]["frame_identifier"] = frame
        rec["header"]["session_time"] = (now - t0) / 1e9
        rec["car_telemetry_data"][0]["steer"] = -steer  # the game's sign: +1 = right
        sock.sendto(f1.encode(rec), ("127.0.0.1", port))
    nxt = min(tick, pending[0][0]) if pending else tick
    left = nxt - time.monotonic_ns()
    if left > 300_000:
        time.sleep((left - 200_000) / 1e9)
"""


def test_fit_ramp_recovers_a_synthetic_lag() -> None:
    t0 = 10**12
    t = t0 + np.arange(0, 2_000_000_000, 16_666_667, dtype=np.int64)
    lag = 0.0321
    steer = np.clip(0.5 * ((t - t0) / 1e9 - lag), 0, 0.8)
    r = fit_ramp(t, steer, t0, +1, 0.5, 0.8, int(t[-1]))
    assert r.lag_ms == pytest.approx(32.1, abs=0.01) and r.gain == pytest.approx(1.0)


@pytest.mark.parametrize("lag_ms", [40.0])
def test_ramp_test_reports_the_injected_lag(lag_ms: float) -> None:
    inst = uuid.uuid4().hex[:10]
    with VirtualJoystick(inst, create=True):
        rec = SteerRecorder()
        pipe = TelemetryPipeline()
        pipe.packet_listeners.append(rec.on_packet)
        pipe.start()
        listener = UdpListener(pipe.submit, "127.0.0.1", 0).start()
        echo = subprocess.Popen(
            [sys.executable, "-c", ECHO, inst, str(listener.port), str(lag_ms), "12"], stdout=subprocess.PIPE, text=True
        )
        try:
            assert echo.stdout.readline().strip() == "ready"
            backend = open_backend(f"sim:{inst}")
            report = ramp_test(backend, rec, rate_per_s=1.0, amplitude=0.8, repeats=4, settle_s=0.3)
            backend.close()
        finally:
            echo.kill()
            echo.wait(5)
            listener.stop()
            pipe.stop()
    assert len(report.repeats) == 4, report
    assert {r.direction for r in report.repeats} == {1, -1}
    assert report.lag_ms == pytest.approx(lag_ms, abs=5.0), report
    # one repeat may suffer a scheduling stall on a loaded box (a CPU hog beside it bent one ramp to a
    # gain of 0.89); the median may not, and most repeats are clean
    clean = [r for r in report.repeats if r.lag_ms == pytest.approx(lag_ms, abs=25.0) and r.r2 > 0.98]
    assert len(clean) >= len(report.repeats) - 1, report
    assert float(np.median([r.gain for r in report.repeats])) == pytest.approx(1.0, abs=0.05), report
    assert sum(r.gain == pytest.approx(1.0, abs=0.1) for r in report.repeats) >= len(report.repeats) - 1, report


def test_ramp_cli_against_the_real_simulator_with_an_injected_lag(tmp_path) -> None:
    """`deepracing latency ramp` → the simulator's joystick → its UDP telemetry, run twice against one
    simulator: without and with 30 ms injected. The path's own lag grows on a loaded box (scheduling
    adds to it), so the injected lag is judged as the difference of the two runs, and the run with it
    is never below it."""
    import json
    import socket

    from tests.net_helpers import free_port

    inst = uuid.uuid4().hex[:10]
    port = free_port(socket.SOCK_DGRAM)
    sim = subprocess.Popen(
        [sys.executable, "-m", "launcher.main", "sim", "--driver", "joystick", "--joystick", inst,
         "--udp", f"127.0.0.1:{port}", "--max-time", "120", "--no-progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    reports, outs = {}, {}
    try:
        for inject in (0, 30):
            out_json = tmp_path / f"ramp{inject}.json"
            out = subprocess.run(
                [sys.executable, "-m", "launcher.main", "latency", "ramp", "--joystick", f"sim:{inst}",
                 "--udp-host", "127.0.0.1", "--udp-port", str(port), "--repeats", "4",
                 "--inject-delay-ms", str(inject), "--json", str(out_json)],
                capture_output=True, text=True, timeout=120,
            )  # fmt: skip
            assert out.returncode == 0, out.stderr + out.stdout
            reports[inject], outs[inject] = json.loads(out_json.read_text()), out
    finally:
        sim.kill()
        sim.wait(10)
    assert all(len(r["repeats"]) == 4 for r in reports.values())
    base, report = reports[0]["lag_ms"], reports[30]["lag_ms"]
    print(f"ramp through the simulator: {base:.1f} ms, with 30 ms injected {report:.1f} ms")
    assert base >= -2.0 and report >= 30.0 - 2.0
    assert report - base == pytest.approx(30.0, abs=5.0), reports
    out = outs[30]
    assert "joystick → telemetry lag" in out.stdout
