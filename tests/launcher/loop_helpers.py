"""Helpers for the real-process loop tests: a Zenoh router in the test, role processes, a frame feeder."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from launcher.demo_roles import Role
from launcher.ports import free_port
from protocol import keys
from protocol.frame_codec import encode_frame
from protocol.messages import Command, FrameMeta, Telemetry, Vec3

REPO = Path(__file__).resolve().parents[2]


def open_router():
    import zenoh

    from protocol.zenoh_config import ZenohSettings

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    return zenoh.open(zenoh.Config.from_json5(ZenohSettings(mode="router", listen=[ep]).to_json5())), ep


def start_role(name: str, argv: list[str], log_dir: Path) -> Role:
    import os

    r = Role(name, argv, log_dir / f"{name}-{time.monotonic_ns()}.log")
    r.start(dict(os.environ, PYTHONUNBUFFERED="1"))
    return r


def wait_alive(session, role: str, name: str, proc: Role, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not proc.alive():
            raise AssertionError(f"{role} exited early:\n{proc.tail(30)}")
        if list(session.liveliness().get(keys.alive(role, name), timeout=0.3)):
            return
        time.sleep(0.1)
    raise AssertionError(f"{role} {name} not alive after {timeout_s} s:\n{proc.tail(30)}")


class Feeder:
    """Plays the agent: frames + telemetry at ``rate_hz`` for one car (bounded by ``max_s``)."""

    def __init__(self, session, car: str, rate_hz: float = 60.0, max_s: float = 120.0):
        self.session, self.car, self.rate_hz, self.max_s = session, car, rate_hz, max_s
        self._stop = threading.Event()
        self._frame_pub = session.declare_publisher(keys.frame(car), express=True)
        self._tel_pub = session.declare_publisher(keys.telemetry(car), express=True)
        self._thread = threading.Thread(target=self._run, daemon=True)
        rng = np.random.default_rng(1)
        self._images = [rng.integers(0, 256, (66, 200, 3), dtype=np.uint8) for _ in range(4)]

    def start(self) -> Feeder:
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        i = 0
        while not self._stop.is_set() and time.monotonic() - t0 < self.max_s:
            now = time.monotonic_ns()
            meta = FrameMeta(car_id=self.car, frame_id=i, capture_time_ns=now, width=200, height=66)
            self._frame_pub.put(encode_frame(meta, self._images[i % 4]))
            tel = Telemetry(
                car_id=self.car,
                receive_time_ns=now,
                session_time=i / self.rate_hz,
                speed=20.0,
                position=Vec3(x=20.0 * i / self.rate_hz),
                velocity=Vec3(x=20.0),
                forward=Vec3(x=1.0),
                right=Vec3(z=-1.0),
            )
            self._tel_pub.put(tel.to_bytes())
            i += 1
            time.sleep(max(0.0, t0 + i / self.rate_hz - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


class CommandLog:
    def __init__(self, session, car: str):
        self.items: list[tuple[int, Command]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.command(car), self._on)

    def _on(self, sample) -> None:
        c = Command.from_bytes(sample.payload.to_bytes())
        with self._lock:
            self.items.append((time.monotonic_ns(), c))

    def since(self, t_ns: int) -> list[tuple[int, Command]]:
        with self._lock:
            return [x for x in self.items if x[0] >= t_ns]

    def close(self) -> None:
        self._sub.undeclare()
