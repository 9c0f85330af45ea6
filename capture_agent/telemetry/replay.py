"""Captured game telemetry (pcap/pcapng via protocol.f1.read_capture), replayed in real time.

Two ways in: :class:`CaptureFeeder` feeds the agent's pipeline in-process (``--replay-capture``),
stamping each datagram with the agent clock when it is due; :func:`send_capture` sends it to a
UDP port as the game would (tests, benchmarks, latency tools). Pacing sleeps until ≈ 1 ms before
a datagram is due and spins the rest, so the send times follow the capture to ≈ 0.1 ms.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from protocol.clock_now import now_ns

SPIN_NS = 1_000_000


def _wait_until(deadline_ns: int) -> None:
    while True:
        left = deadline_ns - now_ns()
        if left <= 0:
            return
        if left > SPIN_NS:
            time.sleep((left - SPIN_NS) / 1e9)


def load_capture(
    path: str | Path, seconds: float | None = None, pace: str = "session", skip_zero_session_time: bool = True
) -> list[tuple[float, bytes]]:
    """(time s, payload) of a capture in send order, optionally only its first ``seconds``.

    ``pace="session"`` (default) orders and times datagrams by their own session time, which is
    when the game sent them — capture files may hold the packet types one after another and
    time stamps that say nothing (ours do). Datagrams at session time 0 (before the session
    clock runs) carry no timing and are skipped unless ``skip_zero_session_time`` is False;
    undecodable ones keep the time of the datagram before them. ``pace="capture"`` uses the
    capture's own time stamps and order.
    """
    from protocol import f1

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no capture file at {p}")
    if pace not in ("session", "capture"):
        raise ValueError(f"pace {pace!r} is not 'session' or 'capture'")
    items: list[tuple[float, int, bytes]] = []
    last = 0.0
    for i, (ts, payload) in enumerate(f1.read_capture(p)):
        data = bytes(payload)
        if pace == "capture":
            items.append((ts, i, data))
            continue
        pkt = f1.decode(data)
        t = float(pkt.session_time) if pkt.ok else last
        if pkt.ok and t == 0.0 and skip_zero_session_time:
            continue
        last = t
        items.append((t, i, data))
    items.sort(key=lambda x: (x[0], x[1]))
    if not items:
        return []
    t0 = items[0][0]
    return [(t, d) for t, _, d in items if seconds is None or t - t0 <= seconds]


def paced(
    datagrams: Iterable[tuple[float, bytes]], speed: float = 1.0, stop: threading.Event | None = None
) -> Iterator[tuple[int, bytes]]:
    """Yield (due monotonic ns, payload) at the capture's pace (``speed`` × real time; 0 = no waiting)."""
    start = now_ns()
    t0 = None
    for ts, payload in datagrams:
        if stop is not None and stop.is_set():
            return
        if t0 is None:
            t0 = ts
        due = start + int((ts - t0) / speed * 1e9) if speed > 0 else now_ns()
        if speed > 0:
            _wait_until(due)
        yield due, payload


def raise_priority() -> str:
    """Make this process a precise clock source: SCHED_FIFO if allowed, else nice −10, else nothing.

    For test/benchmark senders standing in for the game, whose send times are the reference a
    clock sync is judged against; on a loaded machine an ordinary process wakes up milliseconds
    late. Returns what it got.
    """
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return "SCHED_FIFO"
    except (AttributeError, OSError):
        pass
    try:
        os.nice(-10)
        return "nice -10"
    except (AttributeError, OSError):
        return "normal"


def send_capture(
    datagrams: Iterable[tuple[float, bytes]],
    host: str,
    port: int,
    speed: float = 1.0,
    stop: threading.Event | None = None,
) -> tuple[list[int], list[int]]:
    """Send datagrams to host:port at the capture's pace; returns (send times ns, lateness ns).

    The lateness (send time − due time) tells a clock-sync check how good its reference was: a
    sender the OS or hypervisor descheduled sends late, and no receiver can fit that away.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
    sent: list[int] = []
    late: list[int] = []
    try:
        for due, payload in paced(datagrams, speed, stop):
            sock.sendto(payload, (host, port))
            now = now_ns()
            sent.append(now)
            late.append(now - due)
    finally:
        sock.close()
    return sent, late


class CaptureFeeder:
    """Feed a capture into a sink ``(receive_time_ns, payload)`` from a thread, in real time or faster."""

    def __init__(self, path: str | Path, sink: Callable[[int, bytes], None], speed: float = 1.0, loop: bool = False):
        self.datagrams = load_capture(path)
        if not self.datagrams:
            from protocol.errors import UsageError

            raise UsageError(f"{path} holds no UDP datagrams")
        self.sink, self.speed, self.loop = sink, speed, loop
        self.fed = 0
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="capture-feeder", daemon=True)

    def start(self) -> CaptureFeeder:
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                for _due, payload in paced(self.datagrams, self.speed, self._stop):
                    self.sink(now_ns(), payload)
                    self.fed += 1
                if not self.loop:
                    return
        finally:
            self.done.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():  # an agent whose start failed never started it
            self._thread.join(timeout=2.0)


def _lateness_ms(late_ns: list[int]) -> dict[str, float]:
    import numpy as np

    if not late_ns:
        return {}
    ms = np.asarray(late_ns) / 1e6
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


def main(argv: list[str] | None = None) -> int:
    """``python -m capture_agent.telemetry.replay PCAP --port P``: play a capture to a UDP port like the game."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m capture_agent.telemetry.replay", description=main.__doc__)
    p.add_argument("capture", type=Path, help="a pcap/pcapng capture of the game's UDP telemetry")
    p.add_argument("--host", default="127.0.0.1", help="where to send (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=20777, help="UDP port to send to (default 20777, the game's)")
    p.add_argument("--seconds", type=float, help="only the first seconds of the capture")
    p.add_argument("--speed", type=float, default=1.0, help="1 = real time, 0 = as fast as possible")
    p.add_argument("--loops", type=int, default=1, help="send the capture this many times (default 1)")
    p.add_argument(
        "--pace", choices=["session", "capture"], default="session",
        help="pace by the packets' session time (default; as the game sent them) or by the capture's own stamps",
    )  # fmt: skip
    p.add_argument("--normal-priority", action="store_true", help="do not try SCHED_FIFO / nice −10")
    p.add_argument("--lateness-list", action="store_true", help="also print every datagram's send lateness (µs)")
    args = p.parse_args(argv)
    data = load_capture(args.capture, args.seconds, pace=args.pace)
    priority = "normal" if args.normal_priority else raise_priority()
    sent: list[int] = []
    late: list[int] = []
    stop = threading.Event()
    import signal

    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    for _ in range(args.loops):
        if stop.is_set():
            break
        s, lt = send_capture(data, args.host, args.port, args.speed, stop)
        sent += s
        late += lt
    out = {
        "sent": len(sent),
        "priority": priority,
        "first_ns": sent[0] if sent else None,
        "last_ns": sent[-1] if sent else None,
        "late_ms": _lateness_ms(late),
    }
    if args.lateness_list:
        out["late_us"] = [x // 1000 for x in late]
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
