"""Latency tools: the paper's joystick ramp test and the clock-sync report.

Ramp test (paper §5): ramp the steering at a fixed rate through a joystick backend, record the
game's telemetry steering against the agent clock, fit a line to the linear part, and report
where it crosses zero relative to the ramp's start — the x-intercept is the joystick → game →
telemetry lag. Each repeat ramps one way from centre; repeats alternate left and right.

Clock report: listen to the game's telemetry for a while (optionally sending a capture to the
port in real time) and report the online clock sync's fit: slope, intercept, r², residuals.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from capture_agent.joystick.base import JoystickBackend
from protocol.clock import ClockReport, ClockSync
from protocol.clock_now import now_ns


@dataclass
class RampResult:
    direction: int  # +1 left, -1 right
    lag_ms: float  # x-intercept of telemetry steer vs time, from the ramp start
    gain: float  # telemetry slope / commanded slope (steering calibration)
    r2: float
    samples: int


@dataclass
class RampReport:
    rate_per_s: float
    amplitude: float
    repeats: list[RampResult] = field(default_factory=list)
    lag_ms: float | None = None  # median over repeats
    lag_ms_spread: float | None = None  # max - min over repeats
    telemetry_samples: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


class SteerRecorder:
    """Collect (receive ns, steer +1 = left) of the player car from CAR_TELEMETRY packets."""

    def __init__(self) -> None:
        self.t: list[int] = []
        self.steer: list[float] = []
        self._lock = threading.Lock()

    def on_packet(self, t: int, pkt) -> None:
        from protocol import f1

        if pkt.packet_id != f1.PacketId.CAR_TELEMETRY:
            return
        idx = pkt.player_car_index
        if idx >= pkt.layout.num_cars:
            return
        s = -float(pkt["car_telemetry_data", idx, "steer"])  # game: +1 = right
        with self._lock:
            self.t.append(t)
            self.steer.append(s)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return np.array(self.t, np.int64), np.array(self.steer, np.float64)


class DelayedBackend(JoystickBackend):
    """Apply every write ``delay_ms`` later (a known injected lag for checking the ramp test)."""

    name = "delayed"

    def __init__(self, backend: JoystickBackend, delay_ms: float):
        import collections

        self.backend, self.delay_ns = backend, int(delay_ms * 1e6)
        self._queue: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="delayed-joystick", daemon=True)
        self._thread.start()

    def apply(self, steer: float, throttle: float, brake: float, new_step: bool = True) -> None:
        with self._cv:
            self._queue.append((now_ns() + self.delay_ns, steer, throttle, brake, new_step))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                due, *args = self._queue[0]
            left = due - now_ns()
            if left > 0:
                time.sleep(left / 1e9)
                continue
            with self._cv:
                self._queue.popleft()
            self.backend.apply(*args)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2)
        self.backend.close()


def _hold(backend: JoystickBackend, steer: float, seconds: float, period_s: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        backend.apply(steer, 0.0, 0.0)
        time.sleep(period_s)


def fit_ramp(
    t_ns: np.ndarray, steer: np.ndarray, t0_ns: int, direction: int, rate: float, amplitude: float, end_ns: int
):
    """Fit steer = a + b·(t − t0) on the ramp's linear part; returns RampResult or None."""
    lo, hi = 0.1 * amplitude, 0.9 * amplitude
    m = (t_ns >= t0_ns) & (t_ns <= end_ns) & (direction * steer >= lo) & (direction * steer <= hi)
    if m.sum() < 4:
        return None
    x = (t_ns[m] - t0_ns) / 1e9
    y = direction * steer[m]
    b, a = np.polyfit(x, y, 1)
    pred = a + b * x
    ss = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float(((y - pred) ** 2).sum()) / ss if ss > 0 else 0.0
    return RampResult(direction, float(-a / b * 1e3), float(b / rate), r2, int(m.sum()))


def ramp_test(
    backend: JoystickBackend,
    steer_samples: SteerRecorder,
    rate_per_s: float = 1.0,
    amplitude: float = 0.8,
    repeats: int = 4,
    settle_s: float = 0.5,
    period_s: float = 0.001,
    progress=None,
) -> RampReport:
    """Drive ``backend`` through ramps while ``steer_samples`` collects the telemetry."""
    if not 0 < amplitude <= 1.0 or rate_per_s <= 0:
        raise ValueError("amplitude must be in (0, 1] and rate > 0")
    report = RampReport(rate_per_s, amplitude)
    plan: list[tuple[int, int, int]] = []
    for k in range(repeats):
        direction = 1 if k % 2 == 0 else -1
        _hold(backend, 0.0, settle_s, period_s)
        t0 = now_ns()
        while True:
            now = now_ns()
            v = rate_per_s * (now - t0) / 1e9
            if v >= amplitude:
                break
            backend.apply(direction * v, 0.0, 0.0)
            time.sleep(period_s)
        end = now_ns()
        _hold(backend, direction * amplitude, 0.25, period_s)
        plan.append((t0, direction, end))
        if progress is not None:
            progress(k + 1, repeats)
    _hold(backend, 0.0, settle_s, period_s)
    t_ns, steer = steer_samples.arrays()
    report.telemetry_samples = int(t_ns.size)
    for t0, direction, end in plan:
        # telemetry of the ramp may arrive up to the lag after the last write: allow 0.5 s
        r = fit_ramp(t_ns, steer, t0, direction, rate_per_s, amplitude, end + int(0.5e9))
        if r is not None:
            report.repeats.append(r)
    if report.repeats:
        lags = [r.lag_ms for r in report.repeats]
        report.lag_ms = float(np.median(lags))
        report.lag_ms_spread = float(max(lags) - min(lags))
    return report


def clock_report(
    port: int = 20777,
    host: str = "0.0.0.0",
    seconds: float = 20.0,
    send_capture: str | Path | None = None,
    capture_seconds: float | None = None,
    sync: ClockSync | None = None,
    progress=None,
) -> tuple[ClockReport | None, dict]:
    """Listen on UDP for ``seconds`` (or until a sent capture ends) and report the clock fit."""
    from capture_agent.telemetry.pipeline import TelemetryPipeline
    from capture_agent.telemetry.udp import UdpListener

    sync = sync or ClockSync(window_s=3600.0, max_points=200_000, refit_every=256)
    pipeline = TelemetryPipeline(clock=sync).start()
    listener = UdpListener(pipeline.submit, host, port).start()
    info: dict = {"port": listener.port}
    proc = None
    sent: dict = {"sent": 0}
    try:
        if send_capture is not None:
            import json
            import subprocess
            import sys

            cmd = [
                sys.executable,
                "-m",
                "capture_agent.telemetry.replay",
                str(send_capture),
                "--port",
                str(listener.port),
            ]
            if capture_seconds is not None:
                cmd += ["--seconds", str(capture_seconds)]
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # with a sender: until it has sent everything (bounded); without: for ``seconds``
        end = time.monotonic() + (seconds if proc is None else max(seconds, 3600.0))
        while time.monotonic() < end and (proc is None or proc.poll() is None):
            time.sleep(0.1)
            if progress is not None:
                progress(listener.received)
        if proc is not None:
            out, err = proc.communicate(timeout=30)
            if proc.returncode != 0:
                raise RuntimeError(
                    f"capture sender failed: {err.strip().splitlines()[-1] if err.strip() else proc.returncode}"
                )
            sent = json.loads(out.strip().splitlines()[-1])
        time.sleep(0.1)
        pipeline.drain(5.0)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        drops = listener.kernel_drops()
        listener.stop()
        pipeline.stop()
    info.update(
        received=listener.received,
        sent=sent.get("sent", 0),
        sender_priority=sent.get("priority"),
        sender_late_ms=sent.get("late_ms", {}),
        decoded=pipeline.decoded,
        garbage=pipeline.garbage,
        kernel_drops=drops,
    )
    return sync.report(), info


# ---- display delay: telemetry → screen, from a recording ----


@dataclass
class DisplayDelayReport:
    """What ``measure_display_delay`` found; ``display_delay_ms`` is the value for ``--display-delay-ms``."""

    display_delay_ms: float | None  # median over the moves; None: no move seen on both sides
    suggested_flag_ms: float | None  # the median rounded to 0.5 ms, at least 0: the --display-delay-ms to give
    spread_ms: float | None  # max − min over the moves
    moves: list[float] = field(default_factory=list)  # per move: first changed frame − first moved telemetry, ms
    moves_without_frame: int = 0  # telemetry moves no frame followed within max_delay_ms
    telemetry_samples: int = 0
    frames: int = 0
    recorded_display_delay_ms: float = 0.0  # what the recording's agent applied to its stamps (not used here)

    def as_dict(self) -> dict:
        return asdict(self)


def steer_moves(t_ns: np.ndarray, steer: np.ndarray, rest_s: float = 0.3, eps: float = 0.02) -> list[int]:
    """Indices of the telemetry samples at which the steering starts to move after resting ≥ ``rest_s``."""
    out, rest_since = [], 0
    for i in range(1, len(steer)):
        if abs(steer[i] - steer[i - 1]) <= eps:
            continue
        if t_ns[i - 1] - t_ns[rest_since] >= rest_s * 1e9:
            out.append(i)
        rest_since = i
    return out


def _steer_samples(rec) -> list[tuple[int, float]]:
    """(receive ns, steer +1 = left) from the recording's raw CAR_TELEMETRY datagrams, else from its
    Telemetry channel. The datagrams first: a Telemetry message is emitted per motion packet and the
    game sends car telemetry after motion, so its steering is a frame stale (protocol.f1.ego)."""
    from protocol import f1

    steer = SteerRecorder()
    for t, payload in rec.datagrams():
        pkt = f1.decode(payload)
        if not isinstance(pkt, f1.Rejection):
            steer.on_packet(t, pkt)
    t_ns, values = steer.arrays()
    if len(t_ns):
        return sorted(zip(t_ns.tolist(), values.tolist(), strict=True))
    return sorted((t.receive_time_ns, t.steer) for t in rec.telemetry())


def measure_display_delay(
    path: str | Path,
    max_delay_ms: float = 250.0,
    pixel_step: int = 16,
    min_pixels: int = 4,
    rest_frames: int = 6,
    lead_ms: float = 50.0,
) -> DisplayDelayReport:
    """Display delay from a recording of steering moves made with the car standing still.

    Per move: the agent-clock receive time of the first car-telemetry datagram in which the
    player's steering left its resting value, and the capture time of the first later frame that differs from the
    frames grabbed before it (≥ ``min_pixels`` pixels changed by ≥ ``pixel_step`` grey levels:
    the steering wheel turned) — from each of the last ``rest_frames`` frames before it, so that
    a view that flickers between a few images while at rest does not count. The difference is telemetry → screen → grab, which is what the
    agent subtracts. Both times are on the agent's clock, so the frames' stamped session times,
    and the ``--display-delay-ms`` they were recorded with, do not enter. Record with a ``--roi``
    around the steering wheel where the HUD or scenery moves on its own.
    """
    from protocol.recording import decode_image, open_recording

    rec = open_recording(path)
    tel = _steer_samples(rec)
    rep = DisplayDelayReport(None, None, None, telemetry_samples=len(tel))
    rep.recorded_display_delay_ms = float(rec.metadata.get("display_delay_ms") or 0.0)
    cap, grey = [], []
    for meta, data in rec.encoded_frames():
        img = decode_image(meta, data)
        cap.append(meta.capture_time_ns)
        grey.append(img.astype(np.int16).sum(axis=2) // 3 if img.ndim == 3 else img.astype(np.int16))
    rep.frames = len(cap)
    if len(tel) < 4 or len(cap) < 2:
        return rep
    t_ns = np.array([t[0] for t in tel], np.int64)
    steer = np.array([t[1] for t in tel], np.float64)
    cap_ns = np.array(cap, np.int64)
    order = np.argsort(cap_ns, kind="stable")
    cap_ns, grey = cap_ns[order], [grey[i] for i in order]
    for i in steer_moves(t_ns, steer):
        t_tel = int(t_ns[i])
        # the last frame grabbed well before the move arrived (a screen may show a frame before its
        # telemetry arrives, so the delay may come out negative)
        ref = int(np.searchsorted(cap_ns, t_tel - int(lead_ms * 1e6))) - 1
        if ref < 0:
            continue
        found = None
        refs = range(max(0, ref - rest_frames + 1), ref + 1)
        for j in range(ref + 1, len(cap_ns)):
            if cap_ns[j] - t_tel > max_delay_ms * 1e6:
                break
            if all(int((np.abs(grey[j] - grey[k]) >= pixel_step).sum()) >= min_pixels for k in refs):
                found = j
                break
        if found is None:
            rep.moves_without_frame += 1
        else:
            rep.moves.append(round((int(cap_ns[found]) - t_tel) / 1e6, 3))
    if rep.moves:
        rep.display_delay_ms = float(np.median(rep.moves))
        rep.suggested_flag_ms = max(0.0, round(rep.display_delay_ms * 2) / 2)
        rep.spread_ms = float(max(rep.moves) - min(rep.moves))
    return rep
