"""What the demo hears on the bus while it drives, and how it shows it: live counters and latencies,
the capture → command-applied probe, the progress table (or plain lines) and their percentiles."""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from dataclasses import dataclass, field


def percentile(values, q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def p50_p99(values, unit: str = "frames") -> str:
    """'p50 … ms, p99 … ms over N frames', saying so where N is too few for a p99 (or none at all)."""
    n = len(values)
    if n == 0:
        return f"no {unit} measured"
    few = f" (only {n} {unit}: p99 is about their maximum)" if n < 100 else f" over {n} {unit}"
    return f"p50 {percentile(values, 50):.1f} ms, p99 {percentile(values, 99):.1f} ms{few}"


@dataclass
class LiveStats:
    """What the demo hears on the bus (it subscribes like any other tool)."""

    track: object | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    telemetry: object | None = None
    commands: deque = field(default_factory=lambda: deque(maxlen=20000))  # (t_s, safe)
    loop_ms: deque = field(default_factory=lambda: deque(maxlen=20000))  # capture → command sent, per frame
    model_ms: deque = field(default_factory=lambda: deque(maxlen=20000))
    stages: deque = field(default_factory=lambda: deque(maxlen=20000))  # Timing of each frame's first command
    predictions: deque = field(default_factory=lambda: deque(maxlen=20000))  # t_s
    seen_frames: set = field(default_factory=set)
    n_commands: int = 0
    n_safe: int = 0
    boundary_failures: int = 0
    outside: bool = False
    distance_m: float = 0.0  # odometer: path length driven, on or off the track
    progress_m: float = 0.0  # distance made good along the track's centre line
    outside_since: float = 0.0  # simulated time the car last left the track
    off_track_s: float = 0.0  # simulated seconds it has been off the track without coming back
    _last_s: float | None = None
    max_speed: float = 0.0
    # evaluate-closedloop's crash rule (more than crash_m outside for crash_s), so the two distances compare:
    # the demo itself drives on until --off-track-limit, gaining "progress" off the track
    crash_m: float = 8.0
    crash_s: float = 0.5
    crash_progress_m: float | None = None  # progress along the track when the car first crashed
    crash_time_s: float | None = None
    _far_since: float | None = None
    _last_pos: tuple | None = None
    _metrics: object | None = None
    probe: object | None = None

    def on_telemetry(self, t) -> None:
        with self.lock:
            self.telemetry = t
            self.max_speed = max(self.max_speed, t.speed)
            pos = (t.position.x, t.position.z)
            if self._last_pos is not None:
                step = ((pos[0] - self._last_pos[0]) ** 2 + (pos[1] - self._last_pos[1]) ** 2) ** 0.5
                if step < 50:  # a teleport (reset) is not distance driven
                    self.distance_m += step
            self._last_pos = pos
            if self._metrics is not None:
                import numpy as np

                out = self._metrics.update(t.session_time, np.array(pos), np.array([t.forward.x, t.forward.z]))
                if out > 0 and not self.outside:
                    self.boundary_failures += 1
                    self.outside_since = t.session_time
                self.outside = out > 0
                self.off_track_s = t.session_time - self.outside_since if self.outside else 0.0
                s_now = float(self.track.progress(np.array([pos]))[0])
                if self._last_s is not None:
                    ds = s_now - self._last_s
                    length = self.track.length
                    ds = ds - length if ds > length / 2 else ds + length if ds < -length / 2 else ds
                    self.progress_m += ds
                self._last_s = s_now
                if out > self.crash_m:
                    self._far_since = t.session_time if self._far_since is None else self._far_since
                    if self.crash_time_s is None and t.session_time - self._far_since > self.crash_s:
                        self.crash_time_s, self.crash_progress_m = t.session_time, self.progress_m
                else:
                    self._far_since = None

    def on_command(self, c) -> None:
        now = time.monotonic()
        with self.lock:
            self.n_commands += 1
            self.n_safe += int(c.safe)
            self.commands.append((now, c.safe))
            if c.source_frame_id is not None and c.source_frame_id not in self.seen_frames and not c.safe:
                self.seen_frames.add(c.source_frame_id)
                if len(self.seen_frames) > 50000:
                    self.seen_frames.clear()
                if c.timing.total_ms is not None:
                    self.loop_ms.append(c.timing.total_ms)
                if c.timing.model_ms is not None:
                    self.model_ms.append(c.timing.model_ms)
                self.stages.append(c.timing)

    def on_prediction(self, _p) -> None:
        with self.lock:
            self.predictions.append(time.monotonic())

    def rate(self, q: deque, window_s: float = 2.0, key=lambda x: x) -> float:
        now = time.monotonic()
        return sum(1 for x in q if now - key(x) <= window_s) / window_s


class AppliedProbe:
    """Measures frame capture → command *applied*: the moment the agent wrote the command into the
    simulator's virtual joystick (``VirtualJoystick.write_time_ns``, same host clock).

    For each command that carries a new frame (non-safe), a worker thread briefly polls the joystick
    block (read-only seqlock) for the first write at or after the command's publish time whose
    values match it (the agent's default calibration is the identity), and records
    ``write_time_ns − capture_time_ns``.
    """

    def __init__(self, instance: str, max_wait_s: float = 0.05):
        import queue

        self.instance = instance
        self.max_wait_ns = int(max_wait_s * 1e9)
        self.applied_ms: deque = deque(maxlen=100000)
        self.unmatched = 0
        self._q: queue.Queue = queue.Queue(maxsize=256)
        self._stop = threading.Event()
        self._joy = None
        self._seen: set = set()
        self._thread = threading.Thread(target=self._run, name="applied-probe", daemon=True)
        self._thread.start()

    def on_command(self, c) -> None:
        if c.safe or c.source_frame_id is None or c.capture_time_ns is None or c.source_frame_id in self._seen:
            return
        self._seen.add(c.source_frame_id)
        if len(self._seen) > 100000:
            self._seen.clear()
        with contextlib.suppress(Exception):
            self._q.put_nowait(c)

    def _attach(self) -> bool:
        if self._joy is None:
            from protocol.shm import VirtualJoystick

            try:
                self._joy = VirtualJoystick(self.instance)
            except (FileNotFoundError, ValueError):
                return False
        return True

    def _run(self) -> None:
        import queue

        while not self._stop.is_set():
            try:
                c = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            if not self._attach():
                continue
            deadline = c.publish_time_ns + self.max_wait_ns
            found = False
            while time.monotonic_ns() < deadline and not self._stop.is_set():
                try:
                    st = self._joy.read()
                except (TimeoutError, TypeError):
                    break
                if st.write_time_ns >= c.publish_time_ns and abs(st.steer - c.steer) < 1e-6:
                    self.applied_ms.append((st.write_time_ns - c.capture_time_ns) / 1e6)
                    found = True
                    break
                time.sleep(0.0001)
            self.unmatched += int(not found)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        if self._joy is not None:
            with contextlib.suppress(Exception):
                self._joy.close()


def subscribe(session, car: str, stats: LiveStats, probe: AppliedProbe | None = None) -> list:
    """The demo's subscribers to the car's telemetry, commands and predictions, feeding ``stats`` (and ``probe``)."""
    from protocol import keys
    from protocol.messages import Command, Prediction, Telemetry

    def guarded(cls, fn):
        def cb(sample):
            with contextlib.suppress(ValueError):
                fn(cls.from_bytes(sample.payload.to_bytes()))

        return cb

    def on_command(c) -> None:
        stats.on_command(c)
        if probe is not None:
            probe.on_command(c)

    return [
        session.declare_subscriber(keys.telemetry(car), guarded(Telemetry, stats.on_telemetry)),
        session.declare_subscriber(keys.command(car), guarded(Command, on_command)),
        session.declare_subscriber(keys.prediction(car), guarded(Prediction, stats.on_prediction)),
    ]


def progress_rows(stats: LiveStats, args, elapsed: float) -> list[tuple[str, str]]:
    with stats.lock:
        t = stats.telemetry
        loop = list(stats.loop_ms)[-600:]
        cmd_rate = stats.rate(stats.commands, key=lambda x: x[0])
        pred_rate = stats.rate(stats.predictions)
        safe_recent = sum(1 for ts, safe in stats.commands if time.monotonic() - ts <= 2.0 and safe)
        bf, dist, prog = stats.boundary_failures, stats.distance_m, stats.progress_m
    applied = list(stats.probe.applied_ms)[-600:] if stats.probe is not None else []
    lap = f"{(t.lap if t else 0)} / {args.laps}" + (f"  ({t.lap_distance:.0f} m into the lap)" if t else "")
    return [
        ("elapsed", f"{elapsed:.1f} s"),
        ("lap", lap),
        ("speed", f"{t.speed * 3.6:.0f} km/h" if t else "-"),
        ("distance", f"{prog:.0f} m along the track ({dist:.0f} m driven)"),
        ("boundary failures", str(bf)),
        ("loop rate", f"{pred_rate:.1f} predictions/s, {cmd_rate:.1f} commands/s ({safe_recent / 2:.1f}/s safe)"),
        ("capture → command", f"{p50_p99(loop)} (the last ones)"),
        ("capture → command applied", f"{p50_p99(applied)} (joystick written by the agent)"),
    ]


def progress_text(stats: LiveStats, args, elapsed: float) -> str:
    return " | ".join(f"{k} {v}" for k, v in progress_rows(stats, args, elapsed))


def progress_table(stats: LiveStats, args, elapsed: float):
    from rich.table import Table

    table = Table(title="DeepRacing demo", show_header=False, min_width=70)
    for k, v in progress_rows(stats, args, elapsed):
        table.add_row(k, v)
    return table


class Printer:
    """rich Live table on a terminal, plain lines otherwise (or with --plain)."""

    def __init__(self, plain: bool):
        from rich.console import Console

        self.console = Console()
        self.plain = plain or not self.console.is_terminal
        self.live = None

    def line(self, text: str) -> None:
        if self.plain:
            from rich.text import Text

            print(Text.from_markup(text).plain, flush=True)
        else:
            self.console.print(text)

    def progress(self, renderable) -> None:
        if self.plain:
            return
        if self.live is None:
            from rich.live import Live

            self.live = Live(renderable, console=self.console, refresh_per_second=4, transient=False)
            self.live.start()
        else:
            self.live.update(renderable)

    def stop(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None
