"""``deepracing evaluate-openloop``, ``evaluate-closedloop``, ``evaluate-circuits``, ``evaluate-stretch``, ``evaluate-compare``."""

from __future__ import annotations

import sys
from pathlib import Path


def register(subparsers) -> None:
    from evaluation.circuits import DEFAULT_TRACKS
    from protocol.argtypes import nonneg_float, nonneg_int, positive_float, positive_int
    from simulator.cli import TRACK_HELP

    p = subparsers.add_parser(
        "evaluate-openloop", help="open-loop errors of checkpoints on a dataset's validation split"
    )
    p.add_argument("checkpoints", nargs="+", type=Path, help="checkpoints to compare (one table row each)")
    p.add_argument("--data", type=Path, required=True, help="dataset directory from `deepracing label`")
    p.add_argument(
        "--out", type=Path, default=Path("runs/eval-openloop"), help="report directory (default runs/eval-openloop)"
    )
    p.add_argument("--split", choices=("val", "train", "all"), default="val", help="which windows (default val)")
    p.add_argument("--limit", type=nonneg_int, default=0, help="at most this many windows (0 = all)")
    p.add_argument("--batch-size", type=positive_int, default=32, help="windows per model call (default 32)")
    p.add_argument("--no-plots", action="store_true", help="write the report without plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_openloop)

    p = subparsers.add_parser("evaluate-closedloop", help="drive the simulator with a model in lockstep (in-process)")
    p.add_argument(
        "checkpoint",
        type=Path,
        help="the model that drives: a trajectory model (pure pursuit follows its curve) or an end-to-end one (its controls apply)",
    )
    p.add_argument(
        "--track",
        default="builtin",
        help=TRACK_HELP,
    )
    p.add_argument("--laps", type=positive_int, default=1, help="laps per run (default 1)")
    p.add_argument("--max-seconds", type=positive_float, default=240.0, help="simulated time limit per run")
    p.add_argument("--runs", type=positive_int, default=1, help="runs from the same start (the paper: 5)")
    p.add_argument(
        "--frame-rate", type=positive_float, default=None, help="model frame rate (default: the checkpoint's)"
    )
    p.add_argument(
        "--gamma", type=positive_float, default=None, help="pure-pursuit lookahead γ (s; default the controller's)"
    )
    p.add_argument(
        "--speed-scale", type=positive_float, default=None,
        help="scale of the predicted curve's speed (default the checkpoint's calibration, 1.0 if it has none)",
    )  # fmt: skip
    p.add_argument(
        "--speed-reference", choices=["lookahead", "preview"], default=None,
        help="where the reference speed is read: lookahead (the paper's) or preview (default the controller's)",
    )  # fmt: skip
    p.add_argument(
        "--speed-preview", type=nonneg_float, default=None,
        help="preview time of the reference speed with --speed-reference preview (s; default the controller's)",
    )  # fmt: skip
    add_controller_arguments(p)
    p.add_argument("--min-lookahead", type=nonneg_float, default=6.0, help="shortest pure-pursuit lookahead (m)")
    p.add_argument(
        "--max-lookahead",
        type=positive_float,
        default=None,
        help="longest pure-pursuit lookahead (m; default the controller's)",
    )
    p.add_argument("--speed-law", choices=["bangbang", "pi"], default="bangbang", help="the controller's speed law")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs/eval-closedloop"),
        help="report directory: report.json, report.md, plots (default runs/eval-closedloop)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated session (default 0)")
    p.add_argument(
        "--looks", choices=["plain", "varied"], default="plain",
        help="the renderer's look: plain (the built-in one, default) or varied (palette, textures, lighting, cars)",
    )  # fmt: skip
    p.add_argument(
        "--look-seed", type=int, default=None, help="seed of the varied look (default: each run's simulator seed)"
    )
    add_supersample_argument(p)
    p.add_argument(
        "--threads", type=nonneg_int, default=1, help="torch threads (1: a batch-1 model gains little from more, and a "
        "busy machine makes multi-threaded ops stall)"
    )  # fmt: skip
    p.add_argument(
        "--until-failure", action="store_true",
        help="longevity (the paper's test): end each run at its first boundary failure and report the laps before "
        "it; with e.g. --laps 100 --max-seconds 10000",
    )  # fmt: skip
    _pilot_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_closedloop)

    p = subparsers.add_parser(
        "evaluate-circuits",
        help="evaluate-closedloop on several circuits, a row each: which it laps, how far it gets on the others",
    )
    p.add_argument("checkpoint", type=Path, help="the model that drives (as for evaluate-closedloop)")
    p.add_argument(
        "--tracks", nargs="+", default=list(DEFAULT_TRACKS), metavar="TRACK",
        help="the circuits, each as for --track of evaluate-closedloop (default: builtin and procedural:2001-2004)",
    )  # fmt: skip
    p.add_argument("--laps", type=positive_int, default=1, help="laps per run (default 1)")
    p.add_argument("--runs", type=positive_int, default=1, help="runs on each circuit (default 1)")
    p.add_argument(
        "--max-seconds", type=positive_float, default=200.0, help="simulated time limit per run (default 200)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated sessions (default 0)")
    p.add_argument("--looks", choices=["plain", "varied"], default="plain", help="the renderer's look (default plain)")
    add_supersample_argument(p)
    p.add_argument(
        "--speed-scale", type=positive_float, default=None,
        help="scale of the predicted curve's speed (default the checkpoint's calibration)",
    )  # fmt: skip
    add_controller_arguments(p)
    p.add_argument("--threads", type=nonneg_int, default=1, help="torch threads in each circuit's process (default 1)")
    p.add_argument("--jobs", type=positive_int, default=1, help="circuits driven side by side (default 1)")
    p.add_argument(
        "--out", type=Path, default=Path("runs/eval-circuits"),
        help="report directory: report.json, report.md, circuits.png, a folder per circuit (default runs/eval-circuits)",
    )  # fmt: skip
    _pilot_arguments(p)
    p.add_argument("--no-plots", action="store_true", help="write the report without the plot")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_circuits)

    p = subparsers.add_parser(
        "evaluate-stretch",
        help="open loop along the expert's own drive through a stretch of a lap: where a model misreads the view",
    )
    p.add_argument("checkpoint", type=Path, help="a trajectory model (Bézier or waypoint)")
    p.add_argument(
        "--track",
        default="builtin",
        help=TRACK_HELP,
    )
    p.add_argument(
        "--from", dest="from_m", type=nonneg_float, default=0.0, help="lap distance to start at (m; default 0)"
    )
    p.add_argument(
        "--to", dest="to_m", type=positive_float, default=None, help="lap distance to end at (m; default a lap on)"
    )
    p.add_argument(
        "--lead-in",
        type=nonneg_float,
        default=200.0,
        help="the expert drives this far before the stretch (m; default 200)",
    )
    p.add_argument("--looks", choices=["plain", "varied"], default="plain", help="the renderer's look (default plain)")
    add_supersample_argument(p)
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated session (default 0)")
    p.add_argument("--threads", type=nonneg_int, default=1, help="torch threads (default 1)")
    p.add_argument(
        "--out", type=Path, default=Path("runs/eval-stretch"), help="report directory (default runs/eval-stretch)"
    )
    p.add_argument("--no-plots", action="store_true", help="write the report without the plot")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_stretch)

    p = subparsers.add_parser(
        "evaluate-compare", help="the paper's closed-loop table beside ours, from a comparison run's reports"
    )
    p.add_argument(
        "runs", type=Path, help="the run directory of scripts/paper_comparison.sh (default there: runs/paper)"
    )
    p.add_argument("--out", type=Path, required=True, help="where comparison.md, comparison.json and plots go")
    p.add_argument("--no-plots", action="store_true", help="write the table without plots")
    p.set_defaults(func=_compare)


def add_controller_arguments(p) -> None:
    """The steering flags every command that drives through the controller takes."""
    from protocol.argtypes import nonneg_float
    from protocol.messages import STEERING_LAWS

    p.add_argument(
        "--pursuit-origin", type=nonneg_float, default=None,
        help="start the pursuit arc this long along the curve, from its own pose there (s; 0 = from the car, "
        "the paper's; default the controller's)",
    )  # fmt: skip
    p.add_argument(
        "--steering", choices=STEERING_LAWS, default=None,
        help="pursuit: the arc through the lookahead point (the paper's); curvature: steer for the curve's own "
        "curvature --curvature-preview seconds ahead (docs/controller.md; default: the checkpoint's, pursuit if "
        "it names none)",
    )  # fmt: skip
    p.add_argument(
        "--curvature-preview", type=nonneg_float, default=None,
        help="with --steering curvature: where the curvature is read, s after the car's place (default 0.15)",
    )  # fmt: skip


def add_supersample_argument(p, default: str = "the checkpoint's, 1 if it names none") -> None:
    """``--supersample K``: the renderer draws K× larger and area-downscales, as a capture agent shrinks the game's
    frame (a far line thinner than a pixel blends into it instead of filling it)."""
    from protocol.argtypes import supersample_factor

    p.add_argument(
        "--supersample", type=supersample_factor, default=None, metavar="K",
        help=f"render K× larger and area-downscale to the model's size, as a capture agent shrinks the game's "
        f"frame (1-4; default {default})",
    )  # fmt: skip


def controller_knobs(args) -> dict:
    """The steering flags that were given, as ClosedLoopConfig / CircuitsConfig / DaggerConfig fields."""
    given = (
        ("pursuit_origin_s", args.pursuit_origin),
        ("steering", args.steering),
        ("curvature_preview_s", args.curvature_preview),
    )
    return {k: v for k, v in given if v is not None}


def _pilot_arguments(p) -> None:
    from protocol.argtypes import nonneg_float

    p.add_argument(
        "--pilot", choices=["model", "expert"], default="model",
        help="model (default): the checkpoint drives; expert: the expert's own trajectory, shaped as the "
        "checkpoint's output, goes where its prediction would (a perfect model: the controller's ceiling)",
    )  # fmt: skip
    p.add_argument(
        "--expert-margin", type=nonneg_float, default=1.0,
        help="with --pilot expert: the expert's racing line kept this far inside the limits (m; default 1.0, "
        "as the shipped model's DAgger labels)",
    )  # fmt: skip


def _openloop(args) -> int:
    from evaluation.openloop import evaluate_openloop, markdown_table

    report = evaluate_openloop(
        args.checkpoints, args.data, args.out, split=args.split, limit=args.limit, batch_size=args.batch_size,
        plots=not args.no_plots, progress=not args.no_progress,
    )  # fmt: skip
    print(markdown_table(report["rows"]))
    print(f"report: {args.out / 'report.md'}")
    return 0


def _closedloop(args) -> int:
    import json

    from evaluation.closedloop import ClosedLoopConfig, evaluate_closedloop

    knobs = {
        k: v
        for k, v in (
            ("gamma_s", args.gamma),
            ("speed_scale", args.speed_scale),
            ("speed_reference", args.speed_reference),
            ("speed_preview_s", args.speed_preview),
            ("max_lookahead_m", args.max_lookahead),
        )
        if v is not None
    }
    cfg = ClosedLoopConfig(
        **knobs, **controller_knobs(args), checkpoint=args.checkpoint, track=args.track, laps=args.laps, max_seconds=args.max_seconds, runs=args.runs,
        frame_rate=args.frame_rate, out=args.out, seed=args.seed,
        min_lookahead_m=args.min_lookahead, speed_law=args.speed_law,
        threads=args.threads, looks=args.looks, look_seed=args.look_seed, supersample=args.supersample,
        until_failure=args.until_failure,
        pilot=args.pilot, expert_margin_m=args.expert_margin, progress=not args.no_progress,
    )  # fmt: skip
    report = evaluate_closedloop(cfg)
    print(json.dumps(report["summary"], indent=2))
    return 0


def _circuits(args) -> int:
    from evaluation.circuits import CircuitsConfig, evaluate_circuits, markdown_table

    cfg = CircuitsConfig(
        checkpoint=args.checkpoint, tracks=args.tracks, laps=args.laps, runs=args.runs, max_seconds=args.max_seconds,
        seed=args.seed, looks=args.looks, supersample=args.supersample, speed_scale=args.speed_scale,
        threads=args.threads, jobs=args.jobs,
        pilot=args.pilot, expert_margin_m=args.expert_margin, out=args.out, plots=not args.no_plots,
        progress=not args.no_progress,
        **controller_knobs(args),
    )  # fmt: skip
    report = evaluate_circuits(cfg)
    print(markdown_table(report["circuits"]))
    print(f"report: {args.out / 'report.json'}")
    failed = report["summary"]["failed"]
    if failed:
        print(f"deepracing evaluate-circuits: {len(failed)} circuit(s) not evaluated: {', '.join(failed)} "
              f"(see their log.txt under {args.out})", file=sys.stderr)  # fmt: skip
        return 1
    return 0


def _stretch(args) -> int:
    import json

    from evaluation.stretch import StretchConfig, evaluate_stretch

    cfg = StretchConfig(
        checkpoint=args.checkpoint, track=args.track, from_m=args.from_m, to_m=args.to_m, lead_in_m=args.lead_in,
        looks=args.looks, supersample=args.supersample, seed=args.seed, threads=args.threads, out=args.out,
        plots=not args.no_plots,
        progress=not args.no_progress,
    )  # fmt: skip
    report = evaluate_stretch(cfg)
    print(json.dumps(report["summary"], indent=2))
    print(f"report: {args.out / 'report.json'}")
    return 0


def _compare(args) -> int:
    from evaluation.comparison import write_comparison
    from protocol.errors import UsageError

    if not args.runs.is_dir():
        raise UsageError(f"{args.runs} is not a directory (run scripts/paper_comparison.sh first)")
    report = write_comparison(args.runs, args.out, make_plots=not args.no_plots)
    print((args.out / "comparison.md").read_text())
    done = sum(r["status"] == "done" for r in report["results"])
    print(f"{done} of {len(report['results'])} configurations evaluated; report: {args.out / 'comparison.md'}")
    return 0
