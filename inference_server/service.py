"""The server process: model + engine + pipeline, the Zenoh node, the HTTP thread, the status line.

Start-up order matters: HTTP listening (the CLI opens it first, so /readyz answers 503 rather than
nothing) → load → build and pick the inference path → warm up → subscribe and serve → only then
declare the liveliness token (readiness), so a controller never sees a server that would answer
its first frames seconds late.

A client of a router (a session this service opened, client mode) renews its Zenoh session when the
link dies (:class:`inference_server.zenoh_node.ZenohNode`, ``protocol.session_renewal``); the count
is in the status line and in ``deepracing_server_zenoh_renewals`` on /metrics.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from inference_server.config import HTTP_PORT_HINT, ServerSettings, default_checkpoint
from inference_server.engine import Engine
from inference_server.metrics import ServerMetrics
from inference_server.models.base import DrivingModel
from inference_server.pipeline import Pipeline

log = logging.getLogger("deepracing.server")


def load_model(path: Path) -> DrivingModel:
    """The checkpoint's model on the CPU; a missing or foreign file is a one-line UsageError."""
    from protocol.errors import UsageError

    if not path.exists():
        raise UsageError(f"checkpoint {path} does not exist")
    from inference_server.models.registry import load_checkpoint

    return load_checkpoint(path, map_location="cpu")  # CheckpointError (a UsageError) for a foreign file


class InferenceService:
    """One server: ``open_http`` (optional, first) → ``load`` → ``start`` → ``run_forever`` → ``stop``.

    ``load=False`` defers the model so the CLI can listen on HTTP first: /healthz answers and
    /readyz says 503 while the model loads and warms up, instead of nothing listening at all.
    """

    def __init__(
        self,
        settings: ServerSettings,
        model: DrivingModel | None = None,
        checkpoint: Path | None = None,
        *,
        load: bool = True,
    ):
        self.settings = settings
        self.checkpoint = checkpoint
        self.metrics = ServerMetrics()
        self.engine: Engine | None = None
        self.pipeline: Pipeline | None = None
        self.phase = "loading"  # → "warming up" → "ready" (what /readyz says)
        self.ready = False
        self.warmup_ms = 0.0
        self.build_s = 0.0
        self.session = None
        self.node = None
        self.http = None
        self._model = model
        self._stop = threading.Event()
        self._owns_session = False
        if load:
            self.load()

    def open_http(self) -> None:
        """Start the HTTP API now (no-op when off or already listening); the port is checked first."""
        if not self.settings.http or self.http is not None:
            return
        from inference_server.http_api import BodyLimit, HttpServer, build_app
        from protocol.argtypes import ensure_tcp_port_free

        s = self.settings
        s.check_exposure()  # before binding anything
        ensure_tcp_port_free(s.http_host, s.http_port, "--http-port", HTTP_PORT_HINT)
        app = BodyLimit(build_app(self), s.max_body_bytes)
        self.http = HttpServer(app, s.http_host, s.http_port, s.tls_cert, s.tls_key)
        self.http.start()

    def open_session(self) -> None:
        """Open this server's own Zenoh session (no-op when open); the CLI does it before loading the model."""
        if self.session is not None:
            return
        self.settings.check_exposure()
        import zenoh

        try:
            self.session = zenoh.open(zenoh.Config.from_json5(self.settings.zenoh.to_json5()))
        except Exception as exc:  # e.g. the listen port is taken, or nothing listens at --connect in client mode
            from protocol.errors import UsageError

            z = self.settings.zenoh
            raise UsageError(
                f"cannot open the Zenoh session (mode {z.mode}, listen {z.listen or '-'}, connect "
                f"{z.connect or '-'}): {exc}"
            ) from exc
        self._owns_session = True

    def load(self) -> None:
        """Load the model (unless one was given), build and time the inference paths, make the pipeline."""
        model, self._model = self._model, None
        if model is None:
            self.checkpoint = self.checkpoint or self.settings.checkpoint or default_checkpoint()
            model = load_model(Path(self.checkpoint))
        t0 = time.perf_counter()
        s = self.settings
        self.engine = Engine(model, s.device, s.accel, s.threads, s.interop_threads)
        self.build_s = time.perf_counter() - t0
        self.pipeline = Pipeline(self.engine, s, self.metrics)

    def start(self, session=None) -> None:
        """Warm up, start HTTP and Zenoh, then declare readiness. ``session``: an open zenoh session to reuse."""
        from inference_server.zenoh_node import ZenohNode

        if self.engine is None:
            self.load()
        self.phase = "warming up"
        self.warmup_ms = self.engine.warmup(self.settings.warmup_iters)
        self.open_http()
        if session is not None:
            self.session = session
        else:
            self.open_session()
        s = self.settings
        self.node = ZenohNode(self.pipeline, self.session, s.name, s.token, s.shard, reopen=self._reopen())
        self.node.start()
        if self.node.renewal is not None:
            from prometheus_client import Gauge

            Gauge(
                "deepracing_server_zenoh_renewals",
                "Zenoh sessions opened afresh after the link to the router died",
                registry=self.metrics.registry,
            ).set_function(lambda: self.node.renewals if self.node is not None else 0)
        self.ready = True
        self.phase = "ready"
        self.metrics.ready.set(1)
        self.node.declare_ready()

    def _reopen(self):
        """How the node opens a fresh session like this one: only for a client session of the service's own."""
        from protocol.session_renewal import fresh_session_opener

        return fresh_session_opener(self.settings.zenoh) if self._owns_session else None

    @property
    def renewals(self) -> int:
        """Zenoh sessions opened afresh after the link to the router died (0 without renewal)."""
        return 0 if self.node is None else self.node.renewals

    def status_line(self) -> str:
        r = self.metrics.rolling(max(self.settings.status_interval_s, 1.0))
        drops = sum(s.get() for s in _samples(self.metrics.frames_dropped))
        if self.engine is None or self.pipeline is None:
            return f"server {self.settings.name}: {self.phase}"
        shard = ""
        if self.node is not None and self.node.shard.mode == "auto":
            n = len(self.node.shard.live())
            shard = f" (sharded over {n} live server(s); {self.node.not_owned} frame(s) of others' cars skipped)"
        return (
            f"server {self.settings.name}: {len(self.pipeline.sessions)} car(s){shard}, {r['rate_hz']:.1f} pred/s, "
            f"p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms (capture→publish), dropped {int(drops)}, "
            f"deadline misses {int(self.metrics.registry.get_sample_value('deepracing_server_deadline_misses_total') or 0)}, "
            f"{self.engine.accel} on {self.engine.device}"
            + (f", Zenoh session renewed {self.renewals} time(s)" if self.renewals else "")
        )

    def run_forever(self, print_fn=print) -> None:
        interval = self.settings.status_interval_s
        while not self._stop.wait(interval if interval > 0 else 1.0):
            if interval > 0:
                print_fn(self.status_line())

    def stop(self) -> None:
        self._stop.set()
        self.ready = False
        if self.node:
            self.node.stop()
        if self.http:
            self.http.stop()
        session = self.node.session if self.node is not None else self.session  # a renewal's, if any
        if self._owns_session and session is not None:
            session.close()
        self.session = None


class _Value:
    def __init__(self, v: float):
        self.v = v

    def get(self) -> float:
        return self.v


def _samples(counter) -> list[_Value]:
    return [_Value(s.value) for m in counter.collect() for s in m.samples if s.name.endswith("_total")]
