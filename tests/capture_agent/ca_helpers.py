"""Helpers for the capture-agent tests: a screen writer standing in for the simulator, a game
telemetry sender in a real subprocess, free ports, Zenoh sessions with explicit endpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / ".." / "shared"
CATALUNYA = SHARED / "data" / "captures" / "f1-25-catalunya.pcap"
PYTHON = sys.executable


def zenoh_session(connect: list[str] | None = None, listen: list[str] | None = None):
    import zenoh

    from protocol.zenoh_config import ZenohSettings

    cfg = ZenohSettings(connect=connect or [], listen=listen or [])
    return zenoh.open(zenoh.Config.from_json5(cfg.to_json5()))


def stamp(image: np.ndarray, counter: int) -> None:
    """Write a frame counter into an image so a receiver can check which frame it got."""
    image[:, :, 0] = counter % 256
    image[:, :, 1] = (counter // 256) % 256


def read_stamp(image: np.ndarray) -> int:
    return int(np.median(image[:, :, 0])) + 256 * int(np.median(image[:, :, 1]))


class ScreenWriter:
    """A 60 Hz 'simulator screen' in shared memory (protocol.shm.ScreenBuffer) from a thread."""

    def __init__(self, instance: str, width: int = 1280, height: int = 720, rate_hz: float = 60.0):
        from protocol.shm import ScreenBuffer

        self.buf = ScreenBuffer(instance, width, height, create=True)
        self.rate_hz = rate_hz
        self.written = 0
        self._stop = threading.Event()
        self._img = np.zeros((height, width, 3), np.uint8)
        _y, x = np.mgrid[0:height, 0:width]
        self._img[:, :, 2] = (x * 255 // width).astype(np.uint8)
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> ScreenWriter:
        self._thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        t_next = time.monotonic()
        while not self._stop.is_set():
            stamp(self._img, self.written + 1)
            self.buf.write(self._img, sim_time=self.written * period)
            self.written += 1
            t_next += period
            left = t_next - time.monotonic()
            if left > 0:
                time.sleep(left)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)

    def close(self) -> None:
        self.stop()
        self.buf.close()


def start_sender(
    port: int, seconds: float, path: Path = CATALUNYA, loops: int = 1, lateness_list: bool = False
) -> subprocess.Popen:
    """Send the capture to 127.0.0.1:port in real time from a real subprocess (like the game)."""
    cmd = [PYTHON, "-m", "capture_agent.telemetry.replay", str(path), "--port", str(port), "--loops", str(loops)]
    if lateness_list:
        cmd.append("--lateness-list")
    if seconds > 0:
        cmd += ["--seconds", str(seconds)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def sender_result(proc: subprocess.Popen, timeout: float) -> dict:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"sender failed: {out}"
    return json.loads(out.strip().splitlines()[-1])
