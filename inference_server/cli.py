"""``deepracing server``: host a model, serve predictions over Zenoh and HTTP.

Imports torch/zenoh/uvicorn only inside ``_run`` so ``deepracing --help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path


def register(subparsers) -> None:
    from typing import get_args

    from inference_server.config import Accel
    from protocol.argtypes import nonneg_float, nonneg_int, port, positive_float, positive_int
    from protocol.zenoh_config import add_zenoh_arguments

    p = subparsers.add_parser(
        "server",
        help="inference server: frames over Zenoh → Bézier predictions (+ HTTP API)",
        description="Hosts a driving model; subscribes deepracing/v1/*/frame, publishes deepracing/v1/<car>/prediction, "
        "answers deepracing/v1/<car>/predict queries and serves an HTTP API. Settings: defaults < --config FILE "
        "(TOML/JSON) < env DEEPRACING_SERVER_* < flags.",
    )
    p.add_argument("--config", type=Path, help="TOML or JSON file with server settings (a [server] table is fine)")
    p.add_argument("--checkpoint", type=Path, help="model checkpoint (default: the shipped one)")
    p.add_argument("--name", help="server name for its liveliness token (default server0)")
    p.add_argument("--device", help="auto | cpu | cuda | cuda:N (default auto)")
    p.add_argument(
        "--accel",
        choices=list(get_args(Accel)),
        help="inference path (default auto: fastest path matching eager fp32)",
    )
    p.add_argument("--threads", type=nonneg_int, help="torch intra-op threads (default 0 = min(cores, 4))")
    p.add_argument(
        "--warmup-iters", type=nonneg_int, help="windows run through the model before declaring ready (default 5)"
    )
    p.add_argument(
        "--shard",
        choices=["auto", "all"],
        help="auto (default): with several servers alive, serve only the cars rendezvous hashing gives this one "
        "(by --name; a car moves within the 1 s lease when its server leaves); all: serve every car",
    )
    p.add_argument("--max-batch", type=positive_int, help="most cars in one batched model call (default 16)")
    p.add_argument(
        "--idle-timeout",
        type=positive_float,
        dest="idle_timeout_s",
        help="seconds a silent car keeps its frame window (default 2)",
    )
    p.add_argument(
        "--max-frame-gap",
        type=positive_int,
        help="a frame-id jump above this restarts the car's window (default 1: any dropped frame)",
    )
    p.add_argument(
        "--deadline-ms",
        type=positive_float,
        help="capture → prediction budget; later predictions count as deadline misses (default 16.7)",
    )
    p.add_argument("--resize", action="store_true", default=None, help="resize frames of another size")
    p.add_argument("--http-host", help="HTTP bind address (default 127.0.0.1)")
    p.add_argument("--http-port", type=port, help="HTTP port (default 8080; 0 = any free port)")
    p.add_argument("--no-http", dest="http", action="store_false", default=None, help="no HTTP API")
    p.add_argument(
        "--token",
        help="require 'Authorization: Bearer TOKEN' on /v1/* and /metrics, and TOKEN on Zenoh predict queries "
        "(required when HTTP or Zenoh reaches beyond loopback; or DEEPRACING_SERVER_TOKEN)",
    )
    p.add_argument("--tls-cert", type=Path, help="serve HTTPS with this certificate (PEM; with --tls-key)")
    p.add_argument("--tls-key", type=Path, help="the HTTPS certificate's private key (PEM)")
    p.add_argument(
        "--max-body-bytes",
        type=positive_int,
        help="largest HTTP request body; larger ones get 413 (default 8 MiB, at least 1024)",
    )
    p.add_argument(
        "--status-interval",
        type=nonneg_float,
        dest="status_interval_s",
        help="seconds between status lines (default 5; 0 = none)",
    )
    p.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level (default INFO)",
    )
    add_zenoh_arguments(p)
    p.set_defaults(func=_run)


_FLAGS = (
    "checkpoint",
    "name",
    "device",
    "accel",
    "threads",
    "warmup_iters",
    "max_batch",
    "shard",
    "idle_timeout_s",
    "max_frame_gap",
    "deadline_ms",
    "resize",
    "http_host",
    "http_port",
    "http",
    "token",
    "tls_cert",
    "tls_key",
    "max_body_bytes",
    "status_interval_s",
)


def settings_from_args(args: argparse.Namespace):
    from inference_server.config import load_settings
    from protocol.zenoh_config import settings_if_given as zenoh_settings_if_given

    flags = {k: getattr(args, k, None) for k in _FLAGS}
    flags["zenoh"] = zenoh_settings_if_given(args)
    return load_settings(args.config, **flags)


def _run(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr
    )
    settings = settings_from_args(args)
    from inference_server.config import HTTP_PORT_HINT
    from protocol.argtypes import ensure_tcp_port_free
    from protocol.zenoh_config import ensure_ready

    # the ports first, before even importing torch: a taken one is an error now, not after seconds
    # of loading and timing the model (open_http probes again, for callers other than this CLI)
    if settings.http:
        ensure_tcp_port_free(settings.http_host, settings.http_port, "--http-port", HTTP_PORT_HINT)
    ensure_ready(settings.zenoh)
    settings.check_exposure()  # a token beyond loopback, before anything listens
    from inference_server.service import InferenceService

    service = InferenceService(settings, load=False)

    def _term(_sig, _frm):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    try:
        service.open_http()  # listening from the start: /healthz answers, /readyz says 503 until ready
        if service.http:
            print(
                f"deepracing server: HTTP {service.http.scheme}://{settings.http_host}:{service.http.port} "
                "(/readyz: 503 until ready)",
                flush=True,
            )
        service.open_session()  # a Zenoh port taken since the probe, or nothing at --connect (client): now
        print(f"deepracing server: loading {settings.checkpoint or 'the shipped checkpoint'} …", flush=True)
        service.load()
        m, e = service.engine.metadata, service.engine
        print(
            f"deepracing server: model {m.model_id or m.architecture} v{m.version} ({m.architecture}"
            f"{' + 3D conv' if m.use_3d else ''}, output {m.output}, C={m.context_length}) from {service.checkpoint}",
            flush=True,
        )
        print(
            f"deepracing server: {e.accel} on {e.device}, {e.threads} thread(s); paths tried (ms/frame): "
            f"{e.describe()['candidates_ms']}; rejected: {e.rejected or 'none'}",
            flush=True,
        )
        if not service.pipeline.publishes_curves:
            print(
                "deepracing server: this is an end-to-end (controls) model: no curve to publish on Zenoh; "
                "use POST /v1/predict",
                flush=True,
            )
        service.start()
        http = f"{service.http.scheme}://{settings.http_host}:{service.http.port}" if service.http else "off"
        print(
            f"deepracing server: ready (warm-up {service.warmup_ms:.1f} ms/window) — HTTP {http}, "
            f"Zenoh {settings.zenoh.effective_mode} listen={settings.zenoh.listen or '-'} connect={settings.zenoh.connect or '-'}",
            flush=True,
        )
        service.run_forever(lambda s: print(s, flush=True))
    except KeyboardInterrupt:
        pass
    finally:
        service.stop()
        if service.node is not None and service.node.renewal is not None:
            print(f"deepracing server: Zenoh sessions renewed: {service.renewals}", flush=True)
    return 0
