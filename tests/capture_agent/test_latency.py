"""The paper's ramp test on a joystick → telemetry path with a known injected lag.

The path: the test creates a VirtualJoystick (as the simulator would); an echo process (a real
subprocess standing in for the game) reads it at 60 Hz and sends F1 2019 car-telemetry packets
carrying that steering, each ``LAG`` ms after it read it; the ramp test drives the joystick
through the sim backend, once without and once with the injection, and the difference of the two medians
must be the injected lag within 8 ms (what the box adds is in both, so load does not move the difference).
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


def _ramp(lag_ms: float):
    """The ramp test through a fresh joystick and an echo that sends each reading ``lag_ms`` after it."""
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
    return report


def test_ramp_test_reports_the_injected_lag() -> None:
    """The injected lag is what the ramp test adds to the path's own (the echo's 60 Hz sampling, the box's
    scheduling): the two are measured back to back and their difference must be the injection."""
    lag_ms = 40.0
    base, lagged = _ramp(0.0), _ramp(lag_ms)
    print(f"ramp lag: path alone {base.lag_ms:.2f} ms, with {lag_ms:g} ms injected {lagged.lag_ms:.2f} ms")
    assert lagged.lag_ms - base.lag_ms == pytest.approx(lag_ms, abs=8.0), (base, lagged)
    # one repeat may suffer a scheduling stall on a loaded box (a CPU hog beside it bent one ramp to a
    # gain of 0.89); the median may not, and most repeats are clean
    for report in (base, lagged):
        clean = [r for r in report.repeats if abs(r.lag_ms - report.lag_ms) < 25.0 and r.r2 > 0.98]
        assert len(clean) >= len(report.repeats) - 1, report
