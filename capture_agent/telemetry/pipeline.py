"""Decode, sync, publish and record every datagram, off the receive thread.

The listener (or a capture feeder) calls :meth:`TelemetryPipeline.submit`, which only appends to
an unbounded SimpleQueue; the pipeline thread decodes with protocol.f1, feeds the clock sync and
the ego tracker, and hands raw datagrams, Telemetry and counts to the publisher and recorder.
Garbage (anything protocol.f1 rejects) is counted by kind and goes no further.
"""

from __future__ import annotations

import queue
import threading
from collections import Counter
from collections.abc import Callable
from typing import Protocol

from protocol.clock import ClockSync
from protocol.messages import Telemetry


class TelemetryOutput(Protocol):
    def raw(self, receive_time_ns: int, payload: bytes) -> None: ...
    def telemetry(self, t: Telemetry) -> None: ...


class RecorderLike(Protocol):
    def write_datagram(self, receive_time_ns: int, payload: bytes) -> bool: ...
    def write_telemetry(self, t: Telemetry) -> bool: ...


_STOP = (0, b"")


def all_cars_telemetry(pkt, receive_time_ns: int, car_id: str) -> list[Telemetry]:
    """Pose and velocity of every car in a motion packet, as Telemetry for ``<car>-<index>``.

    Other cars have no car-telemetry/lap state here (speed is |velocity|), which is what tools
    that draw the field need. Cars at the origin (empty grid slots) are skipped.
    """
    from protocol.f1.ego import motion_telemetry

    out = []
    for i in range(pkt.layout.num_cars):
        if (
            pkt["car_motion_data", i, "world_position_x"] == 0.0
            and pkt["car_motion_data", i, "world_position_z"] == 0.0
        ):
            continue
        t = motion_telemetry(pkt, i, receive_time_ns, f"{car_id}-{i:02d}")
        if t is not None:
            out.append(t)
    return out


class TelemetryPipeline:
    """One thread turning (receive time, datagram) into Telemetry for the player car."""

    def __init__(
        self,
        car_id: str = "0",
        clock: ClockSync | None = None,
        output: TelemetryOutput | None = None,
        recorder: RecorderLike | None = None,
        publish_raw: bool = True,
        all_cars: bool = False,
    ):
        from protocol import f1

        self._f1 = f1
        self.car_id = car_id
        self.clock = clock if clock is not None else ClockSync()
        self.output, self.recorder, self.publish_raw = output, recorder, publish_raw
        self.all_cars = all_cars
        self.all_cars_count = 0
        self.tracker = f1.EgoTracker(car_id)
        self.listeners: list[Callable[[Telemetry], None]] = []
        self.packet_listeners: list[Callable[[int, object], None]] = []
        self.submitted = 0
        self.decoded = 0
        self.garbage = 0
        self.rejections: Counter[str] = Counter()
        self.by_packet: Counter[int] = Counter()
        self.telemetry_count = 0
        self.recorded = 0
        self.latest: Telemetry | None = None
        self.errors = 0
        self._queue: queue.SimpleQueue[tuple[int, bytes]] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="telemetry-pipeline", daemon=True)
        self._idle = threading.Event()

    def submit(self, receive_time_ns: int, payload: bytes) -> None:
        """Called from the receive thread: never blocks, never drops."""
        self.submitted += 1
        self._queue.put((receive_time_ns, payload))

    def start(self) -> TelemetryPipeline:
        self._thread.start()
        return self

    @property
    def backlog(self) -> int:
        return self._queue.qsize()

    def process(self, t: int, payload: bytes) -> None:
        """Handle one datagram (the pipeline thread calls this; tests may call it directly)."""
        pkt = self._f1.decode(payload)
        if not getattr(pkt, "ok", False) or isinstance(pkt, self._f1.Rejection):
            self.garbage += 1
            self.rejections[str(getattr(pkt, "kind", "unknown"))] += 1
            return
        self.decoded += 1
        self.by_packet[pkt.packet_id] += 1
        if self.recorder is not None and self.recorder.write_datagram(t, payload):
            self.recorded += 1
        if self.output is not None and self.publish_raw:
            self.output.raw(t, payload)
        self.clock.add(t, float(pkt.session_time), int(pkt.session_uid))
        for cb in self.packet_listeners:
            cb(t, pkt)
        if self.all_cars and self.output is not None and pkt.packet_id == self._f1.PacketId.MOTION:
            for other in all_cars_telemetry(pkt, t, self.car_id):
                self.output.telemetry(other)
                self.all_cars_count += 1
        tel = self.tracker.feed(pkt, t)
        if tel is not None:
            self.telemetry_count += 1
            self.latest = tel
            if self.output is not None:
                self.output.telemetry(tel)
            if self.recorder is not None:
                self.recorder.write_telemetry(tel)
            for cb in self.listeners:
                cb(tel)

    def _run(self) -> None:
        get = self._queue.get
        while True:
            if self._queue.empty():
                self._idle.set()
            item = get()
            self._idle.clear()
            if item is _STOP:
                self._idle.set()
                return
            try:
                self.process(*item)
            except Exception:  # a bug downstream must not kill telemetry for the session; count it
                self.errors += 1

    def drain(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything submitted so far is processed."""
        import time

        if not self._thread.is_alive():  # never started (a failed agent start) or stopped: nothing in flight
            return self._queue.empty()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._queue.empty() and self._idle.is_set():
                return True
            time.sleep(0.005)
        return False

    def stop(self) -> None:
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join(timeout=5.0)
