"""The agent: one frame source, telemetry (UDP and/or a capture), publishing, recording, joystick.

Threads: the capture loop (the caller's, usually the main thread); the UDP receiver; the
telemetry pipeline; the recording writer; the deadman; Zenoh's own. Every frame is stamped with
``protocol.clock_now.now_ns()`` at grab, carries the clock sync's estimate of the game session time,
enters the ring buffer, is published (DROP, express) and recorded.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from capture_agent.config import AgentSettings
from capture_agent.ring import FrameRing
from capture_agent.sched import helper_threads
from capture_agent.stats import LatencyStats
from protocol.clock import ClockSync
from protocol.clock_now import now_ns
from protocol.frame_codec import FramePacker
from protocol.messages import Command, FrameMeta


def set_process_priority(level: str) -> str:
    """``high``: ask the OS to schedule the agent ahead of ordinary work (a game host runs it beside
    a game that wants every core). Linux/macOS nice −10 (needs the right), Windows HIGH_PRIORITY_CLASS."""
    if level != "high":
        return "normal"
    if sys.platform == "win32":
        import ctypes

        k32 = ctypes.windll.kernel32  # type: ignore[attr-defined]
        ok = k32.SetPriorityClass(k32.GetCurrentProcess(), 0x80)
        return "high" if ok else "normal (SetPriorityClass refused)"
    import os

    try:
        os.nice(-10)
        return "nice -10"
    except OSError as exc:
        return f"normal ({exc.strerror})"


class Agent:
    def __init__(self, settings: AgentSettings, log: Callable[[str], None] | None = None):
        # Several threads share the GIL; the default 5 ms switch interval would let the telemetry
        # thread hold the capture loop for milliseconds. 0.5 ms keeps capture→publish tight.
        if sys.getswitchinterval() > settings.gil_switch_interval_s:
            sys.setswitchinterval(settings.gil_switch_interval_s)
        self.priority = set_process_priority(settings.process_priority)
        self.settings = settings
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.clock = ClockSync()
        self.stop_event = threading.Event()
        w, h = settings.size
        self.ring = FrameRing(settings.ring_capacity, (h, w, 3))
        self.capture_to_publish = LatencyStats()
        self.insert_ns = LatencyStats()
        self.frames = 0
        self.frame_errors = 0
        self.recorder = None
        self.publisher = None
        self.pipeline = None
        self.listener = None
        self.feeder = None
        self.source = None
        self.applier = None
        self._frame_packer: FramePacker | None = None
        self._display_delay_s = settings.display_delay_ms / 1e3
        self.helper_threads = "normal"  # what start() could do: "batch" where the helpers are SCHED_BATCH
        self._started = False

    # ---- lifecycle ----
    def start(self) -> Agent:
        """Open everything; on failure close what was opened and re-raise.

        What can fail for a user's reason (Zenoh, the UDP port, the capture file, the pad, the frame
        source) opens first and the recording last, so a start that fails leaves an earlier recording at
        the same path untouched; nothing flows (no datagram is read) before the recorder is in place.
        """
        s = self.settings
        try:
            # every thread started here (recording writer, Zenoh, telemetry, UDP, deadman) is a
            # helper: SCHED_BATCH, so that waking up it never preempts the capture loop (sched.py)
            with helper_threads(s.helper_threads) as self.helper_threads:
                from capture_agent.publish import AgentPublisher
                from capture_agent.telemetry.pipeline import TelemetryPipeline

                self.publisher = AgentPublisher(s.zenoh, s.car)
                self.pipeline = TelemetryPipeline(
                    s.car, self.clock, self.publisher, None, s.publish_raw, all_cars=s.all_cars
                )
                if s.udp_port is not None:
                    from capture_agent.telemetry.udp import UdpListener

                    self.listener = UdpListener(self.pipeline.submit, s.udp_host, s.udp_port, s.udp_rcvbuf)  # binds
                if s.replay_capture is not None:
                    from capture_agent.telemetry.replay import CaptureFeeder

                    self.feeder = CaptureFeeder(s.replay_capture, self.pipeline.submit, s.replay_speed, loop=s.loop)
                if s.joystick != "none":
                    from capture_agent.joystick import open_backend
                    from capture_agent.joystick.deadman import CommandApplier

                    own_clock = bool(s.frame_source and s.frame_source != "none")  # it stamps the frames
                    self.applier = CommandApplier(open_backend(s.joystick), s.calibration, s.deadman, own_clock)
                if s.frame_source and s.frame_source != "none":
                    self.source = self._open_source()
                if s.record is not None:
                    from protocol.recording import RecordingWriter

                    self.recorder = RecordingWriter(
                        s.record,
                        car_id=s.car,
                        metadata={
                            "frame_source": str(s.frame_source),
                            "frame_size": s.frame_size,
                            "encoding": s.encoding,
                            "display_delay_ms": s.display_delay_ms,  # already applied to stamped frames
                        },
                        max_queue=s.record_queue,
                        chunk_size=s.record_chunk_kb * 1024,
                        compression=s.record_compression,
                    )
                    self.pipeline.recorder = self.recorder
                self.pipeline.start()
                if self.listener is not None:
                    self.listener.start()
                if self.feeder is not None:
                    self.feeder.start()
                self.publisher.on_command(self._on_command, on_error=self.log)
        except BaseException:
            self.close()
            raise
        self._started = True
        return self

    def _open_source(self):
        import cv2

        from capture_agent.resize import FrameProcessor
        from capture_agent.sources import open_source

        s = self.settings
        if s.resize_threads:
            cv2.setNumThreads(s.resize_threads)
        processor = FrameProcessor(s.size, s.roi_box, s.resize)
        if not s.allow_aspect_mismatch:
            processor.on_uncropped_size = self._warn_squeezed
        return open_source(s.frame_source, processor, s.rate_hz, loop=s.loop, screen_backend=s.screen_backend)

    def _warn_squeezed(self, width: int, height: int) -> None:
        """Without a ROI the whole source is resized to the model input: warn (once per source size)
        when that squeezes its aspect by more than calibrate's tolerance. A warning, not an error:
        a test or demo source may be any size; a game frame wants a ROI."""
        from capture_agent.calibrate import ASPECT_TOLERANCE, aspect_error

        mw, mh = self.settings.size
        err = aspect_error(width, height, mw, mh)
        if abs(err) > ASPECT_TOLERANCE:
            self.log(
                f"warning: no --roi: the {width}x{height} source (aspect {width / height:.2f}) is squeezed into the "
                f"model input {mw}x{mh} ({mw / mh:.2f}, {err:+.0%}), a view the model was not trained on; take the "
                "crop from `deepracing calibrate` and pass it as --roi (--allow-aspect-mismatch silences this)"
            )

    def _on_command(self, cmd: Command, t: int) -> None:
        if cmd.car_id != self.settings.car:
            return
        if self.applier is not None:
            self.applier.command(cmd, t)
        if self.recorder is not None:
            self.recorder.write_command(cmd, t)

    # ---- the capture loop ----
    def step(self, timeout_s: float = 0.2) -> bool:
        """Grab, stamp, buffer, publish and record one frame; False if none came in time."""
        if self.source is None:
            self.stop_event.wait(timeout_s)
            return False
        slot = self.ring.reserve()  # the source shrinks straight into the ring (zero-copy insert)
        f = self.source.read(timeout_s, out=slot)
        if f is None:
            return False
        s = self.settings
        frame_id, t_cap = self.frames, f.capture_time_ns
        session_time = self._session_time(f)
        t0 = time.perf_counter_ns()
        if f.image is slot:
            self.ring.commit(frame_id, t_cap, session_time)
        else:  # a source that could not write into the slot
            self.ring.insert(f.image, frame_id, t_cap, session_time)
        self.insert_ns.add(time.perf_counter_ns() - t0)
        if s.encoding == "jpeg":
            import cv2

            ok, jpg = cv2.imencode(
                ".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, s.jpeg_quality]
            )
            if not ok:
                self.frame_errors += 1
                return False
            payload: Any = jpg.tobytes()
        else:
            payload = f.image
        # packed without a FrameMeta: validating one here cost p50 30 / p99 110 µs of capture → publish
        self.publisher.frame_payload(self._packer(f.image).pack(frame_id, t_cap, session_time, payload))
        self.capture_to_publish.add(now_ns() - t_cap)
        if self.recorder is not None:
            h, w = f.image.shape[:2]
            meta = FrameMeta(
                car_id=s.car,
                frame_id=frame_id,
                capture_time_ns=t_cap,
                session_time=session_time,
                width=w,
                height=h,
                encoding=s.encoding,
            )
            self.recorder.write_frame(
                meta, payload if isinstance(payload, bytes) else np.ascontiguousarray(payload).tobytes()
            )
        self.frames += 1
        return True

    def _packer(self, image: np.ndarray) -> FramePacker:
        """The frame packer for this image size (sources keep one size; rebuilt if it changes)."""
        h, w = image.shape[:2]
        p = self._frame_packer
        if p is None or (p.meta.height, p.meta.width) != (h, w):
            p = self._frame_packer = FramePacker(self.settings.car, w, h, encoding=self.settings.encoding)
        return p

    def _session_time(self, f) -> float | None:
        """The game session time of a frame: the source's own stamp where it has one (the simulator's
        screen carries the exact simulation time of the frame it shows), else the clock sync's estimate.

        The estimate assumes the game runs on the wall clock; a lockstep simulator does not (it waits
        for each command), so there only the stamp lets the controller pair a prediction with the
        telemetry of the same frame."""
        if f.source_time is not None:
            return float(f.source_time)
        t = self.clock.estimate(f.capture_time_ns)
        # the screen shows a frame one to three game frames after the game simulated it (and sent
        # its telemetry): shift the grab's session time back by the measured display delay
        return None if t is None else t - self._display_delay_s

    def run(self, seconds: float | None = None, max_frames: int | None = None) -> None:
        """Capture until stopped (signal, ``stop()``, a finished file source, or the limits)."""
        if not self._started:
            self.start()
        end = None if seconds is None else time.monotonic() + seconds
        next_status = time.monotonic() + (self.settings.status_interval_s or float("inf"))
        while not self.stop_event.is_set():
            self.step(0.2)
            now = time.monotonic()
            if now >= next_status:
                self.log(self.status_line())
                next_status = now + self.settings.status_interval_s
            if end is not None and now >= end:
                break
            if max_frames is not None and self.frames >= max_frames:
                break
            if self.source is not None and self.source.eof:
                self.log(f"frame source {self.settings.frame_source} finished")
                break

    def stop(self) -> None:
        self.stop_event.set()

    # ---- status ----
    def status(self) -> dict[str, Any]:
        p = self.pipeline
        rep = self.clock.report() if self.clock.ready else None
        return {
            "frames": self.frames,
            "frames_skipped": getattr(self.source, "skipped", 0),
            "datagrams": self.listener.received if self.listener else 0,
            "fed": self.feeder.fed if self.feeder else 0,
            "decoded": p.decoded if p else 0,
            "garbage": p.garbage if p else 0,
            "telemetry": p.telemetry_count if p else 0,
            "kernel_drops": self.listener.kernel_drops() if self.listener else None,
            "recording": self.recorder.stats.as_dict() if self.recorder else None,
            "commands": self.applier.applied if self.applier else 0,
            "deadman_trips": self.applier.trips if self.applier else 0,
            "commands_dropped_stale": self.applier.dropped_stale if self.applier else 0,
            "commands_dropped_reordered": self.applier.dropped_reordered if self.applier else 0,
            "sync_slope": rep.slope if rep else None,
            "sync_residual_p99_ms": rep.residual_ms.get("p99") if rep else None,
            "sync_steps": rep.steps if rep else 0,
            "capture_to_publish_ms": self.capture_to_publish.percentiles_ms(),
            "ring_insert_ms": self.insert_ns.percentiles_ms(),
        }

    def status_line(self) -> str:
        st = self.status()
        parts = [f"frames {st['frames']} (skipped {st['frames_skipped']})"]
        parts.append(f"datagrams {st['datagrams'] + st['fed']} garbage {st['garbage']} telemetry {st['telemetry']}")
        rec = st["recording"]
        if rec:
            written = sum(c["written"] for c in rec.values())
            dropped = sum(c["dropped"] for c in rec.values())
            parts.append(f"rec {written} dropped {dropped}")
        parts.append("sync slope " + (f"{st['sync_slope']:.6f}" if st["sync_slope"] is not None else "-"))
        c2p = st["capture_to_publish_ms"].get("p99")
        if c2p is not None:
            parts.append(f"capture→publish p99 {c2p:.2f} ms")
        return " | ".join(parts)

    def close(self) -> dict[str, Any]:
        """Stop in dependency order; the recording is closed last so it holds everything received.

        Every step runs even if an earlier one fails (a failure is logged), so the Zenoh session
        and the recording are always closed.
        """
        self.stop_event.set()
        final: dict[str, Any] = {}

        def _step(what: str, fn: Callable[[], Any]) -> None:
            try:
                fn()
            except Exception as exc:
                self.log(f"error while closing {what}: {exc!r}")

        if self.source is not None:
            _step("frame source", self.source.close)
        if self.feeder is not None:
            _step("capture feeder", self.feeder.stop)
        if self.listener is not None:
            _step("UDP listener", self.listener.stop)
        if self.pipeline is not None:
            _step("telemetry pipeline", lambda: (self.pipeline.drain(5.0), self.pipeline.stop()))
        if self.applier is not None:
            _step("joystick", self.applier.close)
        if self._started:
            _step("status", lambda: final.update(self.status()))
        if self.publisher is not None:
            _step("zenoh", self.publisher.close)
            self.publisher = None
        if self.recorder is not None:
            rec = self.recorder
            self.recorder = None
            _step("recording", lambda: final.update(recording=rec.close().as_dict()))
        return final
