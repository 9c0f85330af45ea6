"""``deepracing sim``: the game's stand-in as a process (headless; UDP, screen and joystick optional)."""

from __future__ import annotations

import argparse
import json
import sys

# Every command that takes --track (sim, collect, dagger, evaluate-*) names the same specs (simulator.track.load_track).
TRACK_HELP = (
    "built-in name (default builtin), procedural:SEED (a generated circuit), a TUMFTM CSV or a trackfile prefix"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    from protocol.argtypes import positive_float, positive_int

    p = subparsers.add_parser(
        "sim",
        help="run the simulator (the F1 game's stand-in): expert or joystick driver, UDP telemetry, screen",
        description="Run the simulator headless. Telemetry in the game's UDP format with --udp, the driver's "
        "view in shared memory with --screen, driven by the expert or by a shared-memory joystick.",
    )
    p.add_argument(
        "--track",
        default="builtin",
        help=TRACK_HELP,
    )
    p.add_argument(
        "--driver",
        choices=("expert", "joystick"),
        default="expert",
        help="who drives: the built-in expert (default) or a shared-memory joystick (--joystick)",
    )
    p.add_argument("--laps", type=positive_int, default=1, help="stop after this many completed laps")
    p.add_argument("--lockstep", action="store_true", help="advance a fixed number of frames per joystick command")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock (default for --driver joystick)")
    p.add_argument("--steps-per-command", type=positive_int, default=3, help="lockstep: frames (1/60 s) per command")
    p.add_argument("--metrics-json", metavar="FILE", help="write per-lap closed-loop metrics here")
    p.add_argument("--udp", metavar="HOST:PORT", help="send the game's UDP telemetry here (60 Hz)")
    p.add_argument(
        "--packet-format",
        type=int,
        default=2019,
        help="UDP packet format (game year): 2019 (default) to 2026, the F1 25 v1.20+ format with the 2026 cars",
    )
    p.add_argument("--screen", metavar="INSTANCE", help="create the shared-memory screen INSTANCE and draw into it")
    p.add_argument("--screen-size", default="1280x720", metavar="WxH", help="screen resolution (default 1280x720)")
    p.add_argument(
        "--joystick", metavar="INSTANCE", help="create the shared-memory joystick INSTANCE (driver joystick)"
    )
    p.add_argument(
        "--display-delay-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="show each screen frame this long after its telemetry, as a game's display does"
        " (default 0; not with --lockstep)",
    )
    p.add_argument("--snapshot", metavar="DIR", help="write driver's-view PNGs and a top-down map here at the end")
    p.add_argument("--seed", type=int, default=0, help="random seed of the session (default 0)")
    p.add_argument(
        "--looks",
        choices=("plain", "varied"),
        default="plain",
        help="driver's view: plain (the look the shipped model learned, default) or varied (palette, textures, "
        "lighting, other cars drawn from --look-seed)",
    )
    p.add_argument("--look-seed", type=int, default=None, help="seed of the varied look (default --seed)")
    p.add_argument(
        "--max-time", type=positive_float, default=None, help="simulated seconds before giving up (300 s per lap)"
    )
    p.add_argument(
        "--command-timeout", type=positive_float, default=30.0, help="lockstep: seconds to wait for a command"
    )
    p.add_argument("--speed-scale", type=float, default=1.0, help="expert: scale its speed profile")
    p.add_argument(
        "--lateral-offset", type=float, default=0.0, help="expert: follow the racing line shifted (m, +left)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from protocol.argtypes import parse_size
    from protocol.errors import UsageError
    from simulator.expert import ExpertConfig
    from simulator.runner import RunOptions, run
    from simulator.udp import parse_hostport

    if args.steps_per_command < 1:
        raise UsageError("--steps-per-command must be ≥ 1")
    try:
        expert = ExpertConfig(speed_scale=args.speed_scale, lateral_offset_m=args.lateral_offset)
    except ValueError as exc:
        raise UsageError(f"bad expert option: {exc.errors()[0]['msg'] if hasattr(exc, 'errors') else exc}") from exc
    try:
        screen_size = parse_size(args.screen_size, max_pixels=4096 * 4096)
    except ValueError as exc:
        raise UsageError(f"--screen-size: {exc}") from None
    from simulator.looks import session_look

    if args.look_seed is not None and args.looks == "plain":
        raise UsageError("--look-seed draws a varied look: add --looks varied")
    if not 0.0 <= args.display_delay_ms <= 500.0:
        raise UsageError(f"--display-delay-ms must be in 0..500, got {args.display_delay_ms:g}")
    if args.display_delay_ms and args.lockstep:
        raise UsageError("--display-delay-ms delays frames in wall time: not with --lockstep")
    look_seed = args.seed if args.look_seed is None else args.look_seed
    opts = RunOptions(
        look=session_look(args.looks, look_seed) if args.looks != "plain" else None,
        track=args.track,
        driver=args.driver,
        laps=args.laps,
        lockstep=args.lockstep,
        realtime=True if args.realtime else None,
        steps_per_command=args.steps_per_command,
        metrics_json=args.metrics_json,
        udp=parse_hostport(args.udp) if args.udp else None,
        packet_format=args.packet_format,
        screen=args.screen,
        screen_size=screen_size,
        display_delay_ms=args.display_delay_ms,
        joystick=args.joystick,
        snapshot=args.snapshot,
        seed=args.seed,
        max_time_s=args.max_time,
        command_timeout_s=args.command_timeout,
        progress=not args.no_progress and sys.stderr.isatty(),
        expert=expert,
    )
    if opts.udp:
        from protocol import f1
        from simulator.udp import TelemetryEncoder  # noqa: F401  (fail early on a bad format)

        if opts.packet_format not in f1.FORMATS:
            raise UsageError(f"--packet-format {opts.packet_format} not supported ({', '.join(map(str, f1.FORMATS))})")
    try:
        result = run(opts)
    except TimeoutError as exc:
        print(f"deepracing sim: {exc}", file=sys.stderr)
        return 1
    s = result.report["summary"]
    print(
        json.dumps(
            {
                "track": result.report["track"],
                "laps_completed": s["laps_completed"],
                "boundary_failures": s["boundary_failures"],
                "mean_lap_time_s": s["mean_lap_time_s"],
                "mean_raceline_distance_m": s["mean_raceline_distance_m"],
                "realtime_factor": s["realtime_factor"],
                "late_frames": s["late_frames"],
            }
        )
    )
    return 130 if result.stopped_by_signal else 0
