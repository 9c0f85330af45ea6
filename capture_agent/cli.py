"""``deepracing agent | record | replay | latency``: the capture agent's commands.

Heavy imports (cv2, zenoh, mcap) happen inside the command functions so ``--help`` stays fast
and nothing here pulls in torch.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from protocol.clock_now import now_ns
from protocol.errors import UsageError


def _agent_arguments(p: argparse.ArgumentParser) -> None:
    from protocol.argtypes import nonneg_float, port, positive_float, positive_int, unit_float
    from protocol.zenoh_config import add_zenoh_arguments

    p.add_argument("--config", type=Path, metavar="FILE", help="TOML or JSON settings (below env and flags)")
    p.add_argument("--car", help="car id (default 0)")
    p.add_argument(
        "--frame-source",
        metavar="SPEC",
        help="sim:INSTANCE | screen[:MONITOR] | window:TITLE | video:PATH | images:DIR | none (default sim:default)",
    )
    p.add_argument("--frame-size", metavar="WxH", help="model input size (default 200x66)")
    p.add_argument("--roi", metavar="X,Y,W,H", help="crop this region of the source before resizing")
    p.add_argument(
        "--allow-aspect-mismatch",
        action="store_true",
        default=None,
        help="accept a --roi of another aspect than the model input",
    )
    enc = p.add_mutually_exclusive_group()
    enc.add_argument("--jpeg", dest="encoding", action="store_const", const="jpeg", help="publish/record JPEG frames")
    enc.add_argument("--raw", dest="encoding", action="store_const", const="raw", help="raw RGB frames (default)")
    p.add_argument("--jpeg-quality", type=int, help="JPEG quality 10–100 with --jpeg (default 90)")
    p.add_argument(
        "--rate", dest="rate_hz", type=positive_float, metavar="HZ", help="max frame rate (default: every frame)"
    )
    p.add_argument("--resize", choices=["fast", "area", "linear"], help="downscale method (default fast area-quality)")
    p.add_argument("--loop", action="store_true", default=None, help="loop video/image sources and captures")
    p.add_argument(
        "--screen-backend",
        choices=["auto", "mss", "dxcam"],
        help="screen capture library (default auto)",
    )
    p.add_argument(
        "--display-delay-ms",
        type=nonneg_float,
        metavar="MS",
        help="the game's frame → screen delay, subtracted from frames' session times (default 0; docs/game-host.md)",
    )
    p.add_argument("--udp-host", help="address to receive telemetry on (default 0.0.0.0)")
    p.add_argument("--udp-port", type=port, help="game telemetry port (default 20777; 0 = any free port)")
    p.add_argument("--no-udp", action="store_true", help="do not listen for UDP telemetry")
    p.add_argument("--replay-capture", type=Path, metavar="PCAP", help="feed a pcap/pcapng capture as telemetry")
    p.add_argument(
        "--replay-speed", type=nonneg_float, help="capture speed: 1 real time (default), 0 as fast as possible"
    )
    p.add_argument("--all-cars", action="store_true", default=None, help="publish every car's pose too")
    p.add_argument("--record", type=Path, metavar="FILE", help="record the session to an MCAP file")
    p.add_argument("--joystick", metavar="SPEC", help="none | sim:INSTANCE | vjoy[:ID] | vigem | uinput (default none)")
    p.add_argument("--deadman-ms", type=positive_float, help="no command for this long → safe output (default 200)")
    p.add_argument("--safe-brake", type=unit_float, help="brake applied by the deadman (default 0.5)")
    p.add_argument(
        "--command-max-age-ms",
        type=nonneg_float,
        help="drop a command whose frame was captured longer ago than this (default 500; 0 = never, for a "
        "lockstep simulator)",
    )
    p.add_argument("--steer-left-scale", type=float, help="steering calibration for left turns")
    p.add_argument("--steer-right-scale", type=float, help="steering calibration for right turns")
    p.add_argument(
        "--status-interval", dest="status_interval_s", type=nonneg_float, metavar="S", help="status line period"
    )
    p.add_argument("--priority", dest="process_priority", choices=["normal", "high"], help="process priority")
    p.add_argument(
        "--helper-threads",
        choices=["batch", "normal"],
        help="scheduling of the agent's helper threads (default batch: they never preempt the capture loop; Linux)",
    )
    p.add_argument("--seconds", type=positive_float, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--max-frames", type=positive_int, help="stop after this many frames")
    add_zenoh_arguments(p)


_PLAIN = (
    "car",
    "frame_source",
    "frame_size",
    "roi",
    "allow_aspect_mismatch",
    "encoding",
    "jpeg_quality",
    "rate_hz",
    "resize",
    "loop",
    "screen_backend",
    "display_delay_ms",
    "udp_host",
    "udp_port",
    "replay_capture",
    "replay_speed",
    "record",
    "joystick",
    "status_interval_s",
    "process_priority",
    "helper_threads",
    "all_cars",
)


def settings_from_args(args: argparse.Namespace):
    """defaults < --config file < DEEPRACING_AGENT_* env < flags given on the command line."""
    from capture_agent.config import load_settings

    overrides: dict[str, Any] = {k: getattr(args, k) for k in _PLAIN if getattr(args, k, None) is not None}
    if getattr(args, "no_udp", False):
        overrides["udp_port"] = None
    deadman = {
        k: v
        for k, v in (
            ("timeout_ms", args.deadman_ms),
            ("safe_brake", args.safe_brake),
            ("max_command_age_ms", args.command_max_age_ms),
        )
        if v is not None
    }
    calib = {
        k: v
        for k, v in (("left_scale", args.steer_left_scale), ("right_scale", args.steer_right_scale))
        if v is not None
    }
    # nested tables: only the given keys; the settings sources deep-merge them over env and file
    if deadman:
        overrides["deadman"] = deadman
    if calib:
        overrides["calibration"] = calib
    zenoh = {}
    if args.mode != "peer":
        zenoh["mode"] = args.mode
    if args.connect:
        zenoh["connect"] = args.connect
    if args.listen:
        zenoh["listen"] = args.listen
    if args.multicast_scouting:
        zenoh["multicast_scouting"] = True
    from protocol.zenoh_config import tls_args

    if tls := tls_args(args):
        zenoh["tls"] = tls
    if zenoh:
        overrides["zenoh"] = zenoh
    return load_settings(args.config, overrides)


def _run_agent(settings, seconds: float | None, max_frames: int | None) -> int:
    from capture_agent.agent import Agent
    from protocol.zenoh_config import ensure_ready

    ensure_ready(settings.zenoh)

    agent = Agent(settings)

    def _stop(signum, _frame) -> None:
        agent.log(f"signal {signal.Signals(signum).name}: stopping")
        agent.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        agent.start()
        src = agent.source.describe() if agent.source else "no frame source"
        udp = f"UDP {agent.listener.host}:{agent.listener.port}" if agent.listener else "no UDP"
        agent.log(
            f"agent car {settings.car}: {src}; {udp}"
            + (f"; capture {settings.replay_capture}" if settings.replay_capture else "")
            + (f"; recording {settings.record}" if settings.record else "")
            + f"; joystick {settings.joystick}; priority {agent.priority}; helper threads {agent.helper_threads}"
        )
        agent.run(seconds=seconds, max_frames=max_frames)
    finally:
        final = agent.close()
        for s, h in old.items():
            signal.signal(s, h)
    agent.log("final: " + json.dumps(final, default=str))
    if settings.record:
        agent.log(f"recording closed: {settings.record}")
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    return _run_agent(settings_from_args(args), args.seconds, args.max_frames)


def cmd_record(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    out = args.output or settings.record or Path("recordings") / time.strftime("session-%Y%m%d-%H%M%S.mcap")
    settings = settings.model_copy(update={"record": Path(out)})
    return _run_agent(settings, args.seconds, args.max_frames)


def cmd_replay(args: argparse.Namespace) -> int:
    """Republish a recording on Zenoh, paced by its log times (or as fast as possible)."""
    import zenoh

    from protocol import keys
    from protocol.frame_codec import encode_frame
    from protocol.recording import datagram_wire, open_recording
    from protocol.zenoh_config import ensure_ready
    from protocol.zenoh_config import settings_from_args as zenoh_settings

    rec = open_recording(args.file)
    car = keys.check_car_id(args.car or rec.car_id)
    speed = 0.0 if args.fast else args.speed
    if speed < 0:
        raise UsageError("--speed must be ≥ 0")
    kinds = ["frame", "datagram", "telemetry"] + (["command"] if args.commands else [])
    total = None
    if rec.stats:
        total = sum(int(rec.stats.get(f"{c}.written", 0)) for c in ("frame", "telemetry/raw", "telemetry", "command"))
    zs = zenoh_settings(args)
    ensure_ready(zs)
    session = zenoh.open(zenoh.Config.from_json5(zs.to_json5()))
    congestion = zenoh.CongestionControl.BLOCK if args.lossless else zenoh.CongestionControl.DROP
    live = {"congestion_control": congestion, "express": True}
    pubs = {
        "frame": session.declare_publisher(keys.frame(car), **live),
        "telemetry": session.declare_publisher(keys.telemetry(car), **live),
        "datagram": session.declare_publisher(keys.telemetry_raw(car), **live),
        "command": session.declare_publisher(keys.command(car)),
    }
    token = session.liveliness().declare_token(keys.alive("agent", car))
    stopped = {"flag": False}

    def _stop(*_: object) -> None:
        stopped["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    counts = dict.fromkeys(kinds, 0)
    try:
        from tqdm import tqdm

        while True:
            t_first = None
            start = now_ns()
            bar = tqdm(total=total, unit="msg", desc=f"replay {Path(args.file).name}", disable=args.quiet)
            for kind, t, value in rec.events(tuple(kinds)):
                if stopped["flag"]:
                    break
                if t_first is None:
                    t_first = t
                if speed > 0:
                    due = start + int((t - t_first) / speed)
                    left = due - now_ns()
                    if left > 0:
                        time.sleep(left / 1e9)
                now = now_ns()
                if kind == "frame":
                    meta, data = value
                    meta = meta.model_copy(
                        update={"car_id": car, **({} if args.keep_times else {"capture_time_ns": now})}
                    )
                    pubs["frame"].put(encode_frame(meta, data))
                elif kind == "datagram":
                    pubs["datagram"].put(datagram_wire(t if args.keep_times else now, value))
                elif kind == "telemetry":
                    upd = {"car_id": car, **({} if args.keep_times else {"receive_time_ns": now})}
                    pubs["telemetry"].put(value.model_copy(update=upd).to_bytes())
                elif kind == "command":
                    pubs["command"].put(value.model_copy(update={"car_id": car}).to_bytes())
                counts[kind] += 1
                bar.update()
            bar.close()
            if not args.loop or stopped["flag"]:
                break
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        token.undeclare()
        session.close()
    if rec.complete is False:
        print(f"note: {args.file} has no footer (cut short); replayed up to its last complete chunk", file=sys.stderr)
    print(json.dumps({"replayed": counts, "car": car}))
    return 0


def _write_report(out: dict, json_path: Path | None, failure: str | None) -> None:
    """Keep the report on disk even when the measurement failed: it says why (sample counts) better than a line."""
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2))
    if failure is not None:
        print(json.dumps(out), file=sys.stderr)
        raise UsageError(failure)


def cmd_latency_ramp(args: argparse.Namespace) -> int:
    from capture_agent.joystick import open_backend
    from capture_agent.latency import SteerRecorder, ramp_test
    from capture_agent.telemetry.pipeline import TelemetryPipeline
    from capture_agent.telemetry.udp import UdpListener

    if args.joystick == "none":
        raise UsageError("the ramp test needs a joystick backend: --joystick sim:INSTANCE | vjoy | vigem | uinput")
    backend = open_backend(args.joystick)
    if args.inject_delay_ms:
        from capture_agent.latency import DelayedBackend

        backend = DelayedBackend(backend, args.inject_delay_ms)
    recorder = SteerRecorder()
    pipeline = TelemetryPipeline()
    pipeline.packet_listeners.append(recorder.on_packet)
    pipeline.start()
    listener = UdpListener(pipeline.submit, args.udp_host, args.udp_port).start()
    print(f"ramp test: {args.joystick} → telemetry on UDP {listener.port}", file=sys.stderr)
    try:
        report = ramp_test(
            backend,
            recorder,
            rate_per_s=args.rate,
            amplitude=args.amplitude,
            repeats=args.repeats,
            progress=lambda k, n: print(f"  ramp {k}/{n}", file=sys.stderr),
        )
    finally:
        listener.stop()
        pipeline.stop()
        backend.apply(0.0, 0.0, 0.0)
        backend.close()
    _write_report(
        report.as_dict(),
        args.json,
        failure=None
        if report.lag_ms is not None
        else f"no usable telemetry steering came back ({report.telemetry_samples} samples): is the game/simulator "
        f"sending to UDP port {listener.port} and reading {args.joystick}?",
    )
    for r in report.repeats:
        side = "left" if r.direction > 0 else "right"
        print(f"  {side:5s} lag {r.lag_ms:7.2f} ms  gain {r.gain:.3f}  r² {r.r2:.5f}  n={r.samples}")
    print(f"joystick → telemetry lag {report.lag_ms:.2f} ms (spread {report.lag_ms_spread:.2f} ms; paper 26.79 ms)")
    return 0


def cmd_latency_display(args: argparse.Namespace) -> int:
    from capture_agent.latency import measure_display_delay
    from protocol.recording import RecordingError

    if not args.recording.is_file():
        raise UsageError(f"recording {args.recording} does not exist")
    try:
        report = measure_display_delay(args.recording, max_delay_ms=args.max_delay_ms)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    _write_report(
        report.as_dict(),
        args.json,
        failure=None
        if report.display_delay_ms is not None
        else f"no steering move with a frame change after it in {args.recording} ({report.telemetry_samples} "
        f"telemetry samples, {report.frames} frames): record the wheel (--roi) while moving the steering",
    )
    print(f"  moves (ms): {' '.join(f'{m:.1f}' for m in report.moves)}")
    print(
        f"telemetry → screen {report.display_delay_ms:.1f} ms (median of {len(report.moves)}, spread "
        f"{report.spread_ms:.1f} ms): suggested --display-delay-ms {report.suggested_flag_ms:g}"
    )
    return 0


def cmd_latency_clock(args: argparse.Namespace) -> int:
    from capture_agent.latency import clock_report

    if args.send_capture is not None:  # a bad file fails here, not in the sender process after binding
        from protocol.f1.capture import read_capture

        read_capture(args.send_capture)  # FileNotFoundError / CaptureError: one line from launcher.main

    rep, info = clock_report(
        port=args.udp_port,
        host=args.udp_host,
        seconds=args.seconds,
        send_capture=args.send_capture,
        capture_seconds=args.seconds if args.capture_seconds is None else args.capture_seconds,
        progress=None,
    )
    if rep is None:
        raise UsageError(f"too little telemetry on UDP {info['port']} ({info['received']} datagrams) to fit a clock")
    _write_report({**rep.as_dict(), **info}, args.json, failure=None)
    r = rep.residual_ms
    ri = rep.inlier_residual_ms
    print(f"datagrams {info['received']} ({info['garbage']} garbage), fit samples {rep.n} ({rep.inliers} inliers)")
    print(f"slope {rep.slope:.8f} (|1 - slope| = {abs(1 - rep.slope):.2e}; paper 0.99999)  r² {rep.r2:.8f}")
    print(f"intercept {rep.intercept:.6f} s  envelope offset {rep.envelope_offset_ms:.3f} ms")
    print(f"|residual| ms all: p50 {r['p50']:.3f} p90 {r['p90']:.3f} p99 {r['p99']:.3f} max {r['max']:.3f}")
    print(f"|residual| ms inliers: p50 {ri['p50']:.3f} p90 {ri['p90']:.3f} p99 {ri['p99']:.3f} max {ri['max']:.3f}")
    if late := info.get("sender_late_ms"):
        print(
            f"sender ({info['sender_priority']}) sent late by ms: p50 {late['p50']:.3f} p99 {late['p99']:.3f} "
            f"max {late['max']:.3f} (a late send is a residual no fit can remove)"
        )
    return 0


def register(subparsers) -> None:
    a = subparsers.add_parser(
        "agent",
        help="capture frames + telemetry, publish on Zenoh, apply joystick commands",
        description="The capture agent. Settings: defaults < --config < DEEPRACING_AGENT_* env < flags.",
    )
    _agent_arguments(a)
    a.set_defaults(func=cmd_agent)

    r = subparsers.add_parser("record", help="run the agent with recording to MCAP on", description=cmd_record.__doc__)
    r.add_argument("output", nargs="?", type=Path, help="MCAP file (default recordings/session-<time>.mcap)")
    _agent_arguments(r)
    r.set_defaults(func=cmd_record)

    from protocol.argtypes import nonneg_float, port, positive_float, positive_int, unit_float
    from protocol.zenoh_config import add_zenoh_arguments

    p = subparsers.add_parser("replay", help="republish a recording on Zenoh", description=cmd_replay.__doc__)
    p.add_argument("file", type=Path, help="an MCAP recording")
    p.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--speed", type=nonneg_float, default=1.0, help="time factor (default 1 = real time)")
    p.add_argument("--car", help="publish as this car id (default: the recording's)")
    p.add_argument("--commands", action="store_true", help="also republish recorded commands")
    p.add_argument("--keep-times", action="store_true", help="keep recorded time stamps (default: stamp now)")
    p.add_argument("--loop", action="store_true", help="start again from the beginning at the end (until Ctrl-C)")
    p.add_argument(
        "--lossless", action="store_true",
        help="never drop a message when a subscriber falls behind: the replay waits for it instead (default: drop, "
        "as the live agent does, so a slow consumer sees the newest frame)",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_replay)

    lat = subparsers.add_parser("latency", help="joystick ramp test, display delay and clock-sync report")
    lsub = lat.add_subparsers(dest="latency_command", metavar="TEST")
    ramp = lsub.add_parser("ramp", help="the paper's joystick → telemetry ramp test")
    ramp.add_argument("--joystick", required=True, metavar="SPEC", help="sim:INSTANCE | vjoy[:ID] | vigem | uinput")
    ramp.add_argument("--udp-host", default="0.0.0.0", help="address to receive the telemetry on (default 0.0.0.0)")
    ramp.add_argument("--udp-port", type=port, default=20777, help="telemetry UDP port (default 20777, the game's)")
    ramp.add_argument("--rate", type=positive_float, default=1.0, help="steering ramp rate (full scale per second)")
    ramp.add_argument("--amplitude", type=unit_float, default=0.8, help="largest steer of the ramps, 0–1 (default 0.8)")
    ramp.add_argument("--repeats", type=positive_int, default=4, help="ramps per direction (default 4)")
    ramp.add_argument(
        "--inject-delay-ms", type=nonneg_float, default=0.0, help="add a known lag (checks the test itself)"
    )
    ramp.add_argument("--json", type=Path, help="write the report here")
    ramp.set_defaults(func=cmd_latency_ramp)
    clock = lsub.add_parser("clock", help="clock-sync report (slope, intercept, r², residuals)")
    clock.add_argument("--udp-host", default="0.0.0.0", help="address to receive the telemetry on (default 0.0.0.0)")
    clock.add_argument("--udp-port", type=port, default=20777, help="telemetry UDP port (default 20777; 0 = any)")
    clock.add_argument(
        "--seconds", type=positive_float, default=20.0,
        help="how long to listen (default 20); with --send-capture also how much of it is sent, unless --capture-seconds",
    )  # fmt: skip
    clock.add_argument("--send-capture", type=Path, metavar="PCAP", help="send this capture to the port in real time")
    clock.add_argument("--capture-seconds", type=positive_float, help="send only the first seconds of the capture")
    clock.add_argument("--json", type=Path, help="write the report here")
    clock.set_defaults(func=cmd_latency_clock)

    disp = lsub.add_parser(
        "display",
        help="display delay (telemetry → screen) from a recording of steering moves, car standing still",
    )
    disp.add_argument("recording", type=Path, help="MCAP from `deepracing record` (frames and telemetry)")
    disp.add_argument(
        "--max-delay-ms", type=positive_float, default=250.0, help="longest delay to look for (default 250)"
    )
    disp.add_argument("--json", type=Path, help="write the report here")
    disp.set_defaults(func=cmd_latency_display)

    def _latency_help(args: argparse.Namespace) -> int:
        lat.print_help()
        return 2

    lat.set_defaults(func=_latency_help)
