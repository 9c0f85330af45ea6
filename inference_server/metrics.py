"""Prometheus metrics (one registry per server, so several servers can live in one test process) and
the rolling figures behind the status line."""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_MS_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.004,
    0.006,
    0.008,
    0.010,
    0.0125,
    0.015,
    0.0167,
    0.020,
    0.025,
    0.033,
    0.050,
    0.075,
    0.1,
    0.25,
    0.5,
    1.0,
)


class ServerMetrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        p = "deepracing_server_"
        self.frames_in = Counter(p + "frames_received", "frames received over Zenoh", ["car"], registry=r)
        self.frames_dropped = Counter(
            p + "frames_dropped", "frames not used (stale = superseded, malformed, ...)", ["reason"], registry=r
        )
        self.predictions = Counter(p + "predictions_published", "predictions published", ["car"], registry=r)
        self.deadline_misses = Counter(
            p + "deadline_misses", "predictions published later than the deadline after capture", registry=r
        )
        self.window_resets = Counter(p + "window_resets", "windows reset by a frame-id or time gap", registry=r)
        self.queries = Counter(p + "queries", "request-reply predictions", ["via", "outcome"], registry=r)
        self.latency = Histogram(
            p + "latency_seconds", "capture → prediction published", buckets=_MS_BUCKETS, registry=r
        )
        self.stage = Histogram(p + "stage_seconds", "time per stage", ["stage"], buckets=_MS_BUCKETS, registry=r)
        self.batch = Histogram(p + "batch_size", "cars per head batch", buckets=(1, 2, 4, 8, 16, 32, 64), registry=r)
        self.cars = Gauge(p + "cars", "cars with a live session", registry=r)
        self.ready = Gauge(p + "ready", "1 once warm-up is done", registry=r)
        self._lock = threading.Lock()
        self._recent: deque[tuple[float, float]] = deque(maxlen=4096)  # (monotonic s, latency ms)

    def record_prediction(self, car: str, latency_ms: float, stages: dict[str, float | None], deadline_ms: float):
        self.predictions.labels(car).inc()
        self.latency.observe(latency_ms / 1e3)
        for k, v in stages.items():
            if v is not None:
                self.stage.labels(k).observe(max(v, 0.0) / 1e3)
        if latency_ms > deadline_ms:
            self.deadline_misses.inc()
        with self._lock:
            self._recent.append((time.monotonic(), latency_ms))

    def rolling(self, window_s: float = 5.0) -> dict[str, float]:
        """Rate (predictions/s) and p50/p99 latency over the last ``window_s`` seconds."""
        now = time.monotonic()
        with self._lock:
            lat = [ms for t, ms in self._recent if now - t <= window_s]
        if not lat:
            return {"rate_hz": 0.0, "p50_ms": float("nan"), "p99_ms": float("nan")}
        a = np.asarray(lat)
        return {
            "rate_hz": len(a) / window_s,
            "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)),
        }
