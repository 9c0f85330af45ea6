"""The simulator's main loop behind ``deepracing sim``: drivers, clocks, outputs.

Clocks:
  * free-run (expert, no --realtime): as fast as the CPU allows (headless evaluation, collection);
  * real time (``realtime=True``, the default for the joystick driver): frames on the wall clock
    at ``frame_rate``; a frame that finishes after its deadline is counted late, and when the loop
    falls more than a few frames behind it skips ahead rather than running fast;
  * lockstep (``lockstep=True``): with the joystick driver the world advances
    ``steps_per_command`` frames each time the joystick's ``sequence`` changes, then renders and
    publishes one screen frame, and waits for the next command — deterministic closed-loop
    evaluation through the real processes; with the expert it advances per expert decision.
Outputs per frame: the game's UDP datagrams (``udp``), the screen (``screen``, rendered every frame
in real time, once per command in lockstep), metrics; snapshots at the end.
"""

from __future__ import annotations

import contextlib
import json
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.errors import UsageError
from simulator.expert import ExpertConfig, ExpertDriver
from simulator.metrics import ClosedLoopMetrics
from simulator.udp import UdpSender
from simulator.world import LookConfig, SimConfig, Simulator


@dataclass
class RunOptions:
    track: str = "builtin"
    driver: str = "expert"  # expert | joystick
    laps: int = 1
    lockstep: bool = False
    realtime: bool | None = None  # None: real time for the joystick driver unless lockstep
    steps_per_command: int = 3
    metrics_json: str | None = None
    udp: tuple[str, int] | None = None
    packet_format: int = 2019
    screen: str | None = None
    screen_size: tuple[int, int] = (1280, 720)
    joystick: str | None = None
    snapshot: str | None = None
    seed: int = 0
    max_time_s: float | None = None  # simulated seconds (default: 300 s per lap)
    command_timeout_s: float = 30.0  # lockstep: give up when no command comes for this long
    progress: bool = True
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    frame_rate: float = 60.0
    look: LookConfig | None = None  # the driver's view (None: the plain look)
    # the screen shows each frame this many ms after its telemetry was sent, as a game's display
    # pipeline does: a known delay for `deepracing latency display`
    display_delay_ms: float = 0.0


class _DelayedScreen:
    """Show each frame ``delay_s`` of wall time after the loop drew it (a writer thread), so the delay
    stays what was asked when the loop runs late; frames keep their own simulation time."""

    def __init__(self, screen, delay_s: float):
        import queue
        import threading

        self.screen, self.delay_s = screen, delay_s
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._thread = threading.Thread(target=self._run, name="delayed-screen", daemon=True)
        self._thread.start()

    def write(self, image: np.ndarray, t: float) -> None:
        import queue

        with contextlib.suppress(queue.Full):  # the writer fell 64 frames behind: drop rather than stall the loop
            self._queue.put_nowait((time.monotonic() + self.delay_s, image.copy(), t))

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            due, image, t = item
            time.sleep(max(0.0, due - time.monotonic()))
            self.screen.write(image, t)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=2)
        self.screen.close()


@dataclass
class RunResult:
    report: dict
    frames: int
    wall_s: float
    late_frames: int = 0
    stopped_by_signal: bool = False
    path: list[tuple[float, float, float]] = field(default_factory=list)


class _Stop:
    """SIGINT/SIGTERM set a flag; the loop ends cleanly and outputs are still written."""

    def __init__(self) -> None:
        self.flag = False
        self._old: dict[int, object] = {}

    def __enter__(self) -> _Stop:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread: no handlers
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum: int, frame: object) -> None:
        self.flag = True

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]


def run(opts: RunOptions) -> RunResult:
    """Run the simulator as configured; returns the metrics report (also written to metrics_json)."""
    if opts.driver not in ("expert", "joystick"):
        raise UsageError(f"--driver must be expert or joystick, got {opts.driver!r}")
    if opts.driver == "joystick" and not opts.joystick:
        raise UsageError("--driver joystick needs --joystick INSTANCE (the shared-memory joystick to create)")
    if opts.laps < 1:
        raise UsageError("--laps must be ≥ 1")
    from protocol.shm import ScreenBuffer, VirtualJoystick

    look = {"look": opts.look} if opts.look is not None else {}
    sim = Simulator(SimConfig(track=opts.track, frame_rate=opts.frame_rate, **look), seed=opts.seed)
    vcfg = sim.config.vehicle
    expert = ExpertDriver(sim.track, vcfg, opts.expert) if opts.driver == "expert" else None
    # Laps from the start line, as the simulator's own counter: the car starts on the grid a few
    # decimetres from it, and counting from the first pose instead made the run stop on the sim's
    # count while the report's last lap was still that far short (Russia: lap 2 "not completed").
    metrics = ClosedLoopMetrics(sim.track, vcfg.length_m, vcfg.width_m, origin_s=0.0)
    realtime = opts.realtime if opts.realtime is not None else (opts.driver == "joystick" and not opts.lockstep)
    if opts.lockstep and realtime:
        raise UsageError("--lockstep and --realtime exclude each other")
    max_time = opts.max_time_s if opts.max_time_s is not None else 300.0 * opts.laps
    sw, sh = opts.screen_size
    screen = ScreenBuffer(opts.screen, sw, sh, 3, create=True) if opts.screen else None
    if screen is not None and opts.display_delay_ms > 0 and not opts.lockstep:
        screen = _DelayedScreen(screen, opts.display_delay_ms / 1e3)
    joy = VirtualJoystick(opts.joystick, create=True) if opts.joystick else None
    sender = UdpSender(*opts.udp) if opts.udp else None
    bar = _progress(opts)
    frames = late = 0
    path: list[tuple[float, float, float]] = []
    t_wall0 = time.perf_counter()
    stopped = False
    try:
        with _Stop() as stop:
            st = sim.state
            metrics.update(st.time, st.xz, yaw=st.yaw)  # the start (t = 0), so lap 1's time is the sim's
            last_seq = joy.read().sequence if joy else 0
            if screen is not None:
                screen.write(sim.render(sw, sh), st.time)
            next_deadline = time.perf_counter()
            last_cmd_wall = time.monotonic()
            # Stop when both counters have the laps (they agree: same origin, same progress).
            while not stop.flag and min(len(sim.lap_times), metrics.completed_laps) < opts.laps and sim.time < max_time:
                # 1. the command and how many frames it holds
                n_frames = 1
                if expert is not None:
                    cmd = expert.control(st)
                else:
                    js = joy.read()  # type: ignore[union-attr]
                    if opts.lockstep:
                        if js.sequence == last_seq:
                            if time.monotonic() - last_cmd_wall > opts.command_timeout_s:
                                raise TimeoutError(f"lockstep: no joystick command for {opts.command_timeout_s:.0f} s")
                            time.sleep(0.0002)
                            continue
                        last_seq, last_cmd_wall = js.sequence, time.monotonic()
                        n_frames = opts.steps_per_command
                    cmd = (js.steer, js.throttle, js.brake)
                # 2. advance, one frame at a time (UDP + metrics per frame)
                for _ in range(n_frames):
                    st = sim.step(*cmd)
                    frames += 1
                    metrics.update(st.time, st.xz, yaw=st.yaw)
                    if frames % 6 == 0:
                        path.append((float(st.position[0]), float(st.position[2]), st.speed))
                    if sender is not None:
                        sender.send(sim.telemetry_datagrams(opts.packet_format))
                    if screen is not None and not opts.lockstep:
                        screen.write(sim.render(sw, sh), st.time)
                if screen is not None and opts.lockstep:
                    screen.write(sim.render(sw, sh), st.time)
                if bar is not None and frames % 30 < n_frames:
                    bar.update(st)
                # 3. the clock
                if realtime:
                    next_deadline += sim.dt
                    now = time.perf_counter()
                    if now > next_deadline:
                        late += 1
                        if now - next_deadline > 5 * sim.dt:
                            next_deadline = now  # fell behind: skip ahead, don't run fast
                    else:
                        time.sleep(next_deadline - now)
            stopped = stop.flag
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - t_wall0
        if screen is not None:
            screen.close()
        if joy is not None:
            joy.close()
        if sender is not None:
            sender.close()
    laps = metrics.laps()
    # Report the laps asked for; a final partial lap only when the run ended before them.
    shown = [lap for lap in laps if lap.completed][: opts.laps]
    if len(shown) < opts.laps:
        shown += [lap for lap in laps if not lap.completed][:1]
    keys = (
        "completed",
        "lap_time_s",
        "boundary_failures",
        "bfs_m",
        "tbf_s",
        "dbf_m",
        "mean_raceline_distance_m",
        "max_raceline_distance_m",
    )
    report = {
        "track": sim.track.name,
        "track_source": sim.track.source,
        "track_length_m": sim.track.length,
        "raceline": sim.track.raceline_source,
        "driver": opts.driver,
        "seed": opts.seed,
        "mode": "lockstep" if opts.lockstep else ("realtime" if realtime else "free-run"),
        "laps": [{"lap": lap.lap, **{k: lap.to_dict()[k] for k in keys}} for lap in shown],
        "summary": {
            **metrics.summary(shown),
            "laps_requested": opts.laps,
            "sim_time_s": sim.time,
            "wall_time_s": wall,
            "realtime_factor": sim.time / wall if wall > 0 else None,
            "frames": frames,
            "late_frames": late,
            "stopped_by_signal": stopped,
        },
    }
    if opts.metrics_json:
        p = Path(opts.metrics_json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(report, indent=2))
    if opts.snapshot:
        write_snapshots(sim, Path(opts.snapshot), path, metrics)
    return RunResult(report, frames, wall, late, stopped, path)


class _Bar:
    def __init__(self, laps: int):
        from tqdm import tqdm

        self.t = tqdm(total=laps, unit="lap", desc="sim", dynamic_ncols=True, mininterval=0.5)
        self.done = 0

    def update(self, st) -> None:  # type: ignore[no-untyped-def]
        n = len(st.lap_times)
        if n > self.done:
            self.t.update(n - self.done)
            self.done = n
        self.t.set_postfix_str(
            f"lap {st.lap} {st.lap_distance:6.0f} m {st.speed * 3.6:5.0f} km/h t={st.time:6.1f}s", refresh=False
        )

    def close(self) -> None:
        self.t.close()


def _progress(opts: RunOptions) -> _Bar | None:
    return _Bar(opts.laps) if opts.progress else None


def write_snapshots(
    sim: Simulator, out: Path, path: list[tuple[float, float, float]], metrics: ClosedLoopMetrics
) -> list[Path]:
    """Driver's view PNGs (1280×720 and 200×66) of the current state and a top-down map with the
    driven path coloured by speed (matplotlib Agg)."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for w, h in ((1280, 720), (200, 66)):
        p = out / f"view_{w}x{h}.png"
        cv2.imwrite(str(p), cv2.cvtColor(sim.render(w, h), cv2.COLOR_RGB2BGR))
        written.append(p)
    tr = sim.track
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    for lim in (tr.left_limit, tr.right_limit):
        closed = np.vstack([lim, lim[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="0.2", lw=0.8)
    rl = np.vstack([tr.raceline.xy, tr.raceline.xy[:1]])
    ax.plot(rl[:, 0], rl[:, 1], color="tab:blue", lw=0.6, ls="--", label="racing line")
    if path:
        pa = np.asarray(path)
        sc = ax.scatter(pa[:, 0], pa[:, 1], c=pa[:, 2] * 3.6, s=1.5, cmap="plasma", label="driven path")
        fig.colorbar(sc, ax=ax, shrink=0.6, label="speed (km/h)")
    sx, sz = tr.centre.xy[0]
    ax.plot([sx], [sz], marker="s", color="green", ms=6, label="start/finish")
    ax.set_aspect("equal")
    ax.invert_yaxis()  # the game's frame seen from above: x right, z down the page
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world z (m)")
    summ = metrics.summary()
    ax.set_title(
        f"{tr.name}: {summ['laps_completed']} laps, {summ['boundary_failures']} boundary failures, "
        f"mean |d| to racing line {summ['mean_raceline_distance_m']:.2f} m",
        fontsize=8,
    )
    ax.legend(loc="best", fontsize=7)
    p = out / "map.png"
    fig.savefig(p, bbox_inches="tight")
    plt.close(fig)
    written.append(p)
    return written
