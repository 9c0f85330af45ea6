"""``deepracing controller``: turn one car's predictions + telemetry into joystick commands over Zenoh.

Imports zenoh only inside ``_run`` so ``deepracing --help`` stays fast; never imports torch.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from controller.config import ControllerSettings


def register(subparsers) -> None:
    from protocol.argtypes import nonneg_float, positive_float, positive_int
    from protocol.messages import STEERING_LAWS
    from protocol.zenoh_config import add_zenoh_arguments

    p = subparsers.add_parser(
        "controller",
        help="controller: Bézier predictions + telemetry → steering/throttle/brake commands (pure pursuit)",
        description="Subscribes deepracing/v1/<car>/prediction and /telemetry, publishes deepracing/v1/<car>/command; "
        "sends safe commands (steer 0, throttle 0, brake) while no server is alive, before the first prediction and "
        "when predictions go stale. Settings: defaults < --config FILE (TOML/JSON, a [controller] table is fine) "
        "< env DEEPRACING_CONTROLLER_* < flags.",
    )
    p.add_argument("--config", type=Path, help="TOML or JSON file with controller settings")
    p.add_argument("--car", help="car id (default 0)")
    p.add_argument("--gamma", type=float, help="lookahead = gamma · speed, seconds (default 0.6)")
    p.add_argument("--wheelbase", type=float, dest="wheelbase_m", help="metres (default 3.6)")
    p.add_argument("--min-lookahead", type=float, dest="min_lookahead_m", help="metres (default 6)")
    p.add_argument("--max-lookahead", type=float, dest="max_lookahead_m", help="metres (default 80)")
    p.add_argument(
        "--rear-axle-offset", type=float, dest="rear_axle_offset_m", help="rear axle behind the car's origin (1.7 m)"
    )
    p.add_argument(
        "--no-traction-cap",
        dest="traction_cap",
        action="store_false",
        default=None,
        help="full throttle even where cornering leaves no grip for it",
    )
    p.add_argument(
        "--no-brake-cap", dest="brake_cap", action="store_false", default=None, help="full brake even if it locks"
    )
    p.add_argument("--max-steer", type=float, dest="max_steer_rad", help="wheel angle (rad) of steer ±1 (0.35)")
    p.add_argument("--samples", type=positive_int, help="uniform samples of the predicted curve (default 60)")
    p.add_argument("--speed-law", choices=["bangbang", "pi"], help="bangbang (the paper's, default) or pi")
    p.add_argument(
        "--speed-scale",
        type=float,
        help="multiplies the curve's reference speed (default: the checkpoint's calibration, which the "
        "server sends with each prediction; 1.0 when it sends none)",
    )
    p.add_argument(
        "--speed-reference",
        choices=["lookahead", "preview"],
        help="where the reference speed is read: lookahead (the paper's: the steering lookahead point) or "
        "preview (--speed-preview seconds after the car's place on the curve)",
    )
    p.add_argument(
        "--speed-preview", type=float, dest="speed_preview_s", help="reference speed preview time, s (default 0.1)"
    )
    p.add_argument(
        "--pursuit-origin", type=float, dest="pursuit_origin_s",
        help="start the pursuit arc from the curve's pose this long ahead of the car's place on it, s "
        "(default 0: from the car, the paper's)",
    )  # fmt: skip
    p.add_argument(
        "--steering", choices=STEERING_LAWS,
        help="pursuit: the arc through the lookahead point (the paper's); curvature: steer for the curve's own "
        "curvature --curvature-preview seconds ahead (default: the checkpoint's, pursuit if it names none)",
    )  # fmt: skip
    p.add_argument(
        "--curvature-preview", type=float, dest="curvature_preview_s",
        help="with --steering curvature: where the curvature is read, s after the car's place (default 0.15)",
    )  # fmt: skip
    p.add_argument("--stale-ms", type=float, dest="stale_after_ms", help="prediction age limit (default 100 ms)")
    p.add_argument("--safe-brake", type=float, help="brake of the safe command (default 0.5)")
    p.add_argument(
        "--age-reference",
        choices=["auto", "capture", "receive"],
        help="a prediction's age: auto (default) = from frame capture on this host's clock, the game host's clock "
        "offset estimated from the telemetry's stamps (one host or several); capture = the capture stamp as it is "
        "(one host only); receive = from its arrival here",
    )
    p.add_argument(
        "--no-latency-compensation",
        dest="compensate_latency",
        action="store_false",
        default=None,
        help="follow the curve as predicted, without moving it by the car's motion since its frame",
    )
    p.add_argument(
        "--no-watch-server", dest="watch_server", action="store_false", default=None, help="do not require a server"
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        default=None,
        help="drive a lockstep simulator (deepracing sim --lockstep): exactly one command per prediction",
    )
    p.add_argument("--lockstep-idle-ms", type=float, help="lockstep: safe command after this long without one")
    p.add_argument(
        "--lockstep-telemetry-wait-ms",
        type=float,
        help="lockstep: wait this long for the telemetry of a prediction's frame (default 50)",
    )
    p.add_argument("--tick-hz", type=float, help="least command rate between predictions (default 60)")
    p.add_argument(
        "--status-interval", type=nonneg_float, dest="status_interval_s", help="seconds between status lines"
    )
    p.add_argument(
        "--duration", type=positive_float, help="stop after this many seconds (default: run until SIGINT/SIGTERM)"
    )
    p.add_argument("--print-config", action="store_true", help="print the merged settings as JSON and exit")
    p.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level (default INFO)",
    )
    add_zenoh_arguments(p)
    p.set_defaults(func=_run)


def _steering(settings: ControllerSettings) -> str:
    if settings.steering is None:
        return "the model's steering (pursuit if it names none)"
    if settings.steering == "curvature":
        return f"curvature steering {settings.curvature_preview_s:g} s ahead"
    return "pursuit steering"


def _speed_reference(settings: ControllerSettings) -> str:
    if settings.speed_reference == "lookahead":
        return "at the lookahead point"
    return f"{settings.speed_preview_s:g} s ahead"


def _speed_scale(settings: ControllerSettings) -> str:
    return "the model's speed scale" if settings.speed_scale is None else f"{settings.speed_scale:g}"


_FLAGS = (
    "car",
    "gamma",
    "wheelbase_m",
    "min_lookahead_m",
    "max_lookahead_m",
    "max_steer_rad",
    "rear_axle_offset_m",
    "traction_cap",
    "brake_cap",
    "samples",
    "speed_law",
    "speed_scale",
    "speed_reference",
    "speed_preview_s",
    "pursuit_origin_s",
    "steering",
    "curvature_preview_s",
    "stale_after_ms",
    "safe_brake",
    "age_reference",
    "compensate_latency",
    "watch_server",
    "tick_hz",
    "lockstep",
    "lockstep_idle_ms",
    "lockstep_telemetry_wait_ms",
    "status_interval_s",
)


def settings_from_args(args: argparse.Namespace):
    from controller.config import load_settings
    from protocol.zenoh_config import settings_if_given as zenoh_settings_if_given

    flags = {k: getattr(args, k, None) for k in _FLAGS}
    flags["zenoh"] = zenoh_settings_if_given(args)
    return load_settings(args.config, **flags)


def _run(args: argparse.Namespace) -> int:
    from protocol.errors import UsageError

    if args.duration is not None and args.duration <= 0:
        raise UsageError("--duration must be positive")
    settings = settings_from_args(args)
    if args.print_config:
        print(settings.model_dump_json(indent=2))
        return 0
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr
    )
    from controller.node import ControllerNode, open_session
    from protocol.session_renewal import RENEWAL_OPEN_MS
    from protocol.zenoh_config import ensure_ready

    ensure_ready(settings.zenoh)

    stop = threading.Event()

    def _stop(_sig, _frm):
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        session = open_session(settings)
    except Exception as exc:  # zenoh raises its own error type for unreachable endpoints
        raise UsageError(
            f"cannot open the Zenoh session ({settings.zenoh.mode}, connect={settings.zenoh.connect}): {exc}"
        ) from exc
    node = ControllerNode(settings, session, reopen=lambda: open_session(settings, RENEWAL_OPEN_MS))
    try:
        node.start()
        print(
            f"deepracing controller: car {settings.car}, {settings.speed_law} speed law on the speed "
            f"{_speed_reference(settings)} × {_speed_scale(settings)}, {_steering(settings)}, gamma {settings.gamma:g} s, "
            f"wheelbase {settings.wheelbase_m:g} m, stale after {settings.stale_after_ms:g} ms; Zenoh "
            f"{settings.zenoh.mode} listen={settings.zenoh.listen or '-'} connect={settings.zenoh.connect or '-'}",
            flush=True,
        )
        node.run(stop, args.duration)
    finally:
        node.close()
    st = node.stats
    print(
        f"deepracing controller: stopped after {st.commands} commands ({st.safe} safe), {st.predictions} predictions, "
        f"{st.telemetry} telemetry messages, {st.bad_messages} malformed, {st.errors} unfollowable"
        + (f", Zenoh sessions renewed: {node.renewals}" if node.renewals else "")
        + (
            f", {st.telemetry_waits} waited for their frame's telemetry ({st.telemetry_late} in vain)"
            if settings.lockstep
            else ""
        ),
        flush=True,
    )
    return 0
