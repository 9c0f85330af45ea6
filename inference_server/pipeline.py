"""The serving step, independent of the transport: frames in → per-car windows → batched head → predictions.

One step takes everything that arrived since the last step (for every car at most C frames; the
transport already dropped older ones and counted them), pushes all new frames through the 2D
encoder in ONE batch, runs the head once for all cars whose window is ready (never waiting to fill a
batch) and hands each car's Prediction to ``publish``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from inference_server import outputs
from inference_server.config import ServerSettings
from inference_server.engine import Engine
from inference_server.metrics import ServerMetrics
from inference_server.sessions import SessionTable
from inference_server.window import InputError, to_rgb
from protocol.frame_codec import FrameDecodeError, decode_frame
from protocol.messages import FrameMeta, Prediction, Timing

log = logging.getLogger("deepracing.server")


@dataclass(slots=True)
class Arrival:
    car: str
    payload: bytes
    receive_ns: int


class RateLimitedLog:
    """At most one log line per ``every_s`` per key, so garbage input cannot flood the log."""

    def __init__(self, every_s: float = 5.0):
        self.every_s = every_s
        self._last: dict[str, float] = {}

    def warning(self, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= self.every_s:
            self._last[key] = now
            log.warning(msg, *args)


class Pipeline:
    def __init__(self, engine: Engine, settings: ServerSettings, metrics: ServerMetrics):
        self.engine = engine
        self.settings = settings
        self.metrics = metrics
        self.meta = engine.metadata
        self.sessions = SessionTable(engine.context, settings.idle_timeout_s)
        self.order = outputs.curve_order(self.meta)
        self.publishes_curves = self.order is not None
        # an uncalibrated checkpoint sends none: its predictions are the bytes of a server before the field
        self._speed_scale = None if self.meta.speed_scale == 1.0 else self.meta.speed_scale
        self._warn = RateLimitedLog()
        self._max_time_gap_ns = int(settings.max_time_gap_s * 1e9)

    def _ingest(self, arrivals: list[Arrival], stamps: dict[str, tuple[int, int]]) -> None:
        """Decode, preprocess and encode (one batch) the arrivals and push them into their cars' windows."""
        t_pick = time.monotonic_ns()
        good: list[tuple[Arrival, FrameMeta, np.ndarray]] = []
        for a in arrivals:
            try:
                frame = decode_frame(a.payload)
                img = to_rgb(frame, self.engine.shape, self.settings.resize)
            except (FrameDecodeError, InputError) as exc:
                code = getattr(exc, "code", "malformed_frame")
                self.drop(code)
                self._warn.warning(code, "car %s: dropped a frame: %s", a.car, exc)
                continue
            good.append((a, frame.meta, img))
        if not good:
            return
        x = self.engine.preprocess(np.stack([g[2] for g in good]))
        t_pre = time.monotonic_ns()
        feats = self.engine.encode(x)
        for i, (a, meta, _) in enumerate(good):
            s = self.sessions.get(a.car)
            if s.push(meta, x[i], feats[i], a.receive_ns, self.settings.max_frame_gap, self._max_time_gap_ns):
                self.metrics.window_resets.inc()
            self.metrics.frames_in.labels(a.car).inc()
            stamps[a.car] = (t_pick, t_pre)

    def drop(self, reason: str, n: int = 1) -> None:
        self.metrics.frames_dropped.labels(reason).inc(n)

    def step(
        self,
        arrivals: list[Arrival],
        publish: Callable[[str, Prediction], None],
        more: Callable[[], list[Arrival]] | None = None,
    ) -> int:
        """Process one batch of arrivals; returns the number of predictions published.

        ``more`` hands over what arrived while this step decoded and encoded: those frames join the
        same head batch. Cars that publish together arrive a fraction of a millisecond apart; without
        this, the first car's frame started the step alone and the others always rode in the next one
        (4 cars with the 3D model: two at 31 Hz, two at 19 Hz). Nothing waits for them."""
        stamps: dict[str, tuple[int, int]] = {}  # car → (picked up, preprocessed) for its timing
        self._ingest(arrivals, stamps)
        late = more() if more is not None else []
        if late:
            self._ingest(late, stamps)
        if not stamps:
            return 0
        ready = [s for s in self.sessions.sessions.values() if s.ready]
        self.metrics.cars.set(len(self.sessions))
        published = 0
        for start in range(0, len(ready), self.settings.max_batch):
            chunk = ready[start : start + self.settings.max_batch]
            windows = [s.window() for s in chunk]
            f = torch.stack([w[0] for w in windows])
            w = torch.stack([w[1] for w in windows])
            out = self.engine.head(f, w)
            t_model = time.monotonic_ns()
            self.metrics.batch.observe(len(chunk))
            cps = outputs.control_points(self.meta, out) if self.publishes_curves else None
            for j, s in enumerate(chunk):
                s.fresh = False
                if cps is None:
                    continue
                if not outputs.is_finite(cps[j]):
                    self.drop("non_finite_output")
                    self._warn.warning("nan", "car %s: the model produced non-finite output; not published", s.car_id)
                    continue
                meta, recv = s.last_meta, s.last_receive_ns
                t_pick, t_pre = stamps.get(s.car_id, (recv, recv))
                timing = Timing(
                    transport_ms=(recv - meta.capture_time_ns) / 1e6,
                    queue_ms=(t_pick - recv) / 1e6,
                    preprocess_ms=(t_pre - t_pick) / 1e6,
                    model_ms=(t_model - t_pre) / 1e6,
                )
                pred = Prediction(
                    car_id=s.car_id,
                    frame_id=meta.frame_id,
                    capture_time_ns=meta.capture_time_ns,
                    session_time=meta.session_time,
                    control_points=[(float(p[0]), float(p[1])) for p in cps[j]],
                    order=self.order,
                    horizon_s=self.meta.horizon_s,
                    model_id=self.meta.model_id or self.meta.architecture,
                    model_version=self.meta.version,
                    speed_scale=self._speed_scale,
                    steering=self.meta.steering,
                    timing=timing,
                )
                pred.publish_time_ns = time.monotonic_ns()
                pred.timing.total_ms = (pred.publish_time_ns - meta.capture_time_ns) / 1e6
                publish(s.car_id, pred)
                published += 1
                self.metrics.record_prediction(
                    s.car_id,
                    pred.timing.total_ms,
                    {
                        "transport": timing.transport_ms,
                        "queue": timing.queue_ms,
                        "preprocess": timing.preprocess_ms,
                        "model": timing.model_ms,
                    },
                    self.settings.deadline_ms,
                )
        return published

    def predict_images(self, images: np.ndarray, samples: int | None = None) -> dict:
        """Request–reply on a whole window (C, H, W, 3) uint8 → the response dict (no cache involved)."""
        c = self.engine.context
        if images.shape != (c, *self.engine.shape):
            raise InputError(f"window shape {images.shape}; expected {(c, *self.engine.shape)}", "wrong_shape")
        t0 = time.perf_counter()
        out = self.engine.predict_window(images[None])[0]
        model_ms = (time.perf_counter() - t0) * 1e3
        if not outputs.is_finite(out):
            raise InputError("the model produced non-finite output for this window", "non_finite_output")
        resp: dict = {
            "model_id": self.meta.model_id or self.meta.architecture,
            "model_version": self.meta.version,
            "speed_scale": self.meta.speed_scale,
            "steering": self.meta.steering or "pursuit",
            "output": self.meta.output,
            "horizon_s": self.meta.horizon_s,
            "order": self.order,
            "control_points": None,
            "trajectory": None,
            "waypoints": None,
            "controls": None,
            "timing": {"model_ms": model_ms},
        }
        if self.meta.output == "controls":
            resp["controls"] = {"steer": float(out[0]), "throttle": float(out[1])}
            return resp
        if self.meta.output == "waypoints":
            resp["waypoints"] = [(float(p[0]), float(p[1])) for p in out]
        cp = outputs.control_points(self.meta, out)
        resp["control_points"] = [(float(p[0]), float(p[1])) for p in cp]
        resp["trajectory"] = outputs.trajectory(cp, self.meta.horizon_s, samples or self.settings.trajectory_samples)
        return resp
