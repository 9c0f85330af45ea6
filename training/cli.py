"""``deepracing collect | label | dagger | train | export`` (heavy imports happen inside the handlers)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

from evaluation.cli import add_controller_arguments, add_supersample_argument, controller_knobs
from protocol.argtypes import (
    nonneg_float,
    nonneg_int,
    positive_float,
    positive_int,
    size_arg,
    supersample_factor,
    unit_float,
)
from protocol.errors import UsageError
from protocol.messages import STEERING_LAWS
from simulator.cli import TRACK_HELP

MODELS = ("pilotnet", "cnn_lstm", "waypoint", "waypoint_no3d", "bezier", "bezier_no3d", "bezier_stream3d")


def _session_arguments(p, sessions: int, speed_min: float) -> None:
    """What `collect` and `dagger` sessions vary alike (training.collect.draw_session_look)."""
    p.add_argument(
        "--track",
        default="builtin",
        help=TRACK_HELP,
    )
    p.add_argument(
        "--sessions", type=positive_int, default=sessions, help="number of sessions (each a different variation)"
    )
    p.add_argument("--seconds", type=positive_float, default=60.0, help="simulated seconds per session")
    p.add_argument("--seed", type=int, default=0, help="random seed: the sessions' variations (default 0)")
    p.add_argument("--speed-min", type=positive_float, default=speed_min, help="smallest expert speed scale")
    p.add_argument("--speed-max", type=positive_float, default=1.0, help="largest expert speed scale")
    p.add_argument("--colour-jitter", type=nonneg_float, default=0.15, help="renderer colour variation (0..0.5)")
    p.add_argument(
        "--looks",
        choices=("plain", "varied"),
        default="plain",
        help="plain: the built-in look (default); varied: a new look per session from its seed "
        "(palette, textures, lighting, other cars; recorded in the metadata)",
    )


def register(subparsers) -> None:
    p = subparsers.add_parser("collect", help="drive the simulator with the expert and record training sessions")
    p.add_argument("--out", type=Path, default=Path("runs/recordings"), help="directory for the .mcap sessions")
    _session_arguments(p, sessions=8, speed_min=0.8)
    p.add_argument("--frame-rate", type=positive_float, default=30.0, help="recorded frames per simulated second")
    add_supersample_argument(p, default="1: the renderer's own pixels")
    p.add_argument("--size", type=size_arg, default=(200, 66), help="frame size WIDTHxHEIGHT (model size)")
    p.add_argument("--encoding", choices=("raw", "jpeg"), default="raw", help="how frames are stored (default raw RGB)")
    p.add_argument(
        "--max-offset", type=nonneg_float, default=2.0, help="largest lateral offset of the followed line (m)"
    )
    p.add_argument(
        "--perturb-every",
        type=nonneg_float,
        default=6.0,
        help="mean seconds between recovery perturbations (0 = none)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_collect)

    p = subparsers.add_parser("label", help="recordings (.mcap) → a labelled training dataset")
    p.add_argument("recordings", nargs="+", type=Path, help=".mcap files or directories of them")
    p.add_argument("--out", type=Path, required=True, help="dataset directory to write")
    p.add_argument("--horizon", type=positive_float, default=1.4, help="label horizon in seconds")
    p.add_argument("--points", type=positive_int, default=60, help="label samples over the horizon")
    p.add_argument("--order", type=positive_int, default=7, help="Bézier order of the fitted labels")
    p.add_argument("--size", type=size_arg, default=(200, 66), help="model image size WIDTHxHEIGHT")
    p.add_argument("--val-fraction", type=unit_float, default=0.2, help="share of recordings held out")
    p.add_argument("--val", nargs="*", default=None, help="names of the recordings to hold out")
    p.add_argument("--max-slip", type=positive_float, default=20.0, help="drop frames sliding more than this (degrees)")
    p.add_argument(
        "--retime-speed", type=positive_float, default=None, metavar="SCALE",
        help="label each expert recording as if driven at this speed scale instead of its own (its "
        "speed_scale metadata): the labels of a session at 0.9 read at 1.0 describe the full-pace path",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_label)

    p = subparsers.add_parser(
        "train", help="train one of the model configurations (the paper's six and our streaming one)"
    )
    p.add_argument(
        "model",
        choices=MODELS,
        help="the paper's six configurations, or bezier_stream3d (ours: a streaming causal 3D branch)",
    )
    p.add_argument(
        "--data", type=Path, nargs="+", required=True, help="dataset directories (`deepracing label`, `dagger`)"
    )
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/train/MODEL)")
    p.add_argument("--epochs", type=positive_int, default=10, help="passes over the training windows (default 10)")
    p.add_argument("--batch-size", type=positive_int, default=32, help="windows per optimizer step (default 32)")
    p.add_argument("--lr", type=positive_float, default=2e-3, help="peak learning rate (default 2e-3)")
    p.add_argument("--weight-decay", type=nonneg_float, default=1e-4, help="weight decay (default 1e-4)")
    p.add_argument("--optimizer", choices=("adamw", "sgd"), default="adamw", help="optimizer (default adamw)")
    p.add_argument(
        "--schedule",
        choices=("onecycle", "cosine", "constant"),
        default="onecycle",
        help="learning-rate schedule (default onecycle)",
    )
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast (CPU or CUDA)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--threads", type=nonneg_int, default=0, help="torch intra-op threads (0 = torch's default)")
    p.add_argument("--seed", type=int, default=0, help="random seed: initial weights, sampling (default 0)")
    p.add_argument("--mirror", type=unit_float, default=0.5, help="probability of a mirrored sample")
    p.add_argument("--jitter", type=unit_float, default=0.2, help="colour jitter strength")
    p.add_argument(
        "--corner-weight", type=nonneg_float, default=0.0, metavar="W",
        help="draw windows that end in a sharp corner (label > 10 m to the side) 1 + W times as often "
        "(default 0: uniform; evaluate-openloop's sharp-corner turn shows what it buys)",
    )  # fmt: skip
    p.add_argument(
        "--max-steps", type=nonneg_int, default=0, help="stop after this many optimizer steps (0 = no limit)"
    )
    p.add_argument("--train-limit", type=nonneg_int, default=0, help="training windows per epoch (0 = all)")
    p.add_argument("--val-limit", type=nonneg_int, default=2000, help="validate on at most this many windows (0 = all)")
    p.add_argument("--order", type=positive_int, default=None, help="Bézier order")
    p.add_argument("--hidden-size", type=positive_int, default=None, help="LSTM hidden size (default the model's)")
    p.add_argument("--extra-calls", type=positive_int, default=None, help="p, the LSTM calls after the context")
    p.add_argument("--conv3d-width", type=positive_float, default=None, help="width multiplier of the 3D branch")
    p.add_argument(
        "--num-waypoints", type=positive_int, default=None, help="waypoint models: predicted points (default 20)"
    )
    p.add_argument("--dropout", type=unit_float, default=0.0, help="dropout before the heads, below 1 (default 0)")
    p.add_argument("--model-id", default=None, help="model id stored in the checkpoint (default the configuration)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument(
        "--checkpoint-minutes",
        type=nonneg_float,
        default=10.0,
        help="also save OUT/last.pt this often within an epoch, for --resume (default 10; 0: at epoch ends only)",
    )
    p.add_argument("--init", type=Path, default=None, help="fine-tune from this checkpoint's weights (fresh schedule)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)

    p = subparsers.add_parser(
        "dagger",
        help="the model drives the simulator, the expert labels every frame → a dataset (DAgger)",
        description="Frames from the states the model drives into, each labelled with the path the expert "
        "would drive from there (a fork of the simulated world). Train on it together with the expert data.",
    )
    p.add_argument("checkpoint", type=Path, help="the policy that drives (a waypoint or Bézier model)")
    p.add_argument("--out", type=Path, required=True, help="dataset directory to write")
    _session_arguments(p, sessions=4, speed_min=0.85)
    p.add_argument("--expert-share", type=unit_float, default=0.0, help="share of 1-s blocks the expert drives (β)")
    p.add_argument(
        "--takeover", type=nonneg_float, default=0.5, help="m outside the limits at which the expert takes over"
    )
    p.add_argument("--val-sessions", type=nonneg_int, default=1, help="sessions held out for validation")
    p.add_argument(
        "--label-speed",
        choices=("current", "expert"),
        default="current",
        help="the labels' pace: the expert driving on from the car's own speed (current, default) or from "
        "the expert's target speed at that point (expert: a slow model still learns the expert's pace)",
    )
    p.add_argument(
        "--label-margin",
        type=nonneg_float,
        default=0.0,
        help="m further inside the limits than the racing line for the expert's line (labels, takeovers; "
        "default 0): room for the model's own path error",
    )
    add_controller_arguments(p)  # the pilot's controller: --pursuit-origin, --steering, --curvature-preview
    add_supersample_argument(p, default="the pilot checkpoint's, 1 if it names none")
    p.add_argument(
        "--start-between",
        type=nonneg_float,
        nargs=2,
        metavar=("FROM_M", "TO_M"),
        default=None,
        help="start every session between these distances along the lap, at the expert's speed there "
        "(default: anywhere, at 40 m/s): more data where the model is weak",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_dagger)

    p = subparsers.add_parser("export", help="checkpoint → TorchScript / ONNX with metadata")
    p.add_argument("checkpoint", type=Path, help="the checkpoint to export")
    p.add_argument("--out", type=Path, default=None, help="directory (default: beside the checkpoint)")
    p.add_argument(
        "--format",
        nargs="+",
        choices=("torchscript", "onnx"),
        default=["torchscript", "onnx"],
        help="what to write (default both)",
    )
    p.add_argument("--half", action="store_true", help="also write a float16-weight checkpoint copy")
    p.add_argument(
        "--speed-scale", type=positive_float, default=None, metavar="K",
        help="set the checkpoint's speed calibration in every file written: the controller multiplies the "
        "curve's speed by K unless told otherwise (default: keep the checkpoint's, 1.0 if it has none)",
    )  # fmt: skip
    p.add_argument(
        "--steering", choices=STEERING_LAWS, default=None,
        help="name the controller's steering law this model was trained through in every file written: the "
        "controller uses it unless told otherwise (default: keep the checkpoint's, pursuit if it names none)",
    )  # fmt: skip
    p.add_argument(
        "--model-id", default=None, metavar="ID",
        help="rename the model in every file written (what the server reports; default: keep the checkpoint's)",
    )  # fmt: skip
    p.add_argument(
        "--supersample", type=supersample_factor, default=None, metavar="K",
        help="name the render this model was trained on (collect/dagger --supersample K) in every file written: "
        "evaluation and DAgger render that way unless told otherwise (default: keep the checkpoint's, 1 if none)",
    )  # fmt: skip
    p.set_defaults(func=_export)


def _recordings(paths: list[Path]) -> list[Path]:
    """The .mcap files named or held by ``paths``, each checked now (not after the progress bar starts)."""
    from protocol.recording import check_mcap

    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise UsageError(f"{p} holds no .mcap recordings")
            out.extend(found)
        elif p.is_file():
            out.append(check_mcap(p))
        else:
            raise UsageError(f"recording {p} does not exist")
    return out


def _collect(args) -> int:
    from training.collect import CollectConfig, collect

    cfg = CollectConfig(
        out=args.out, track=args.track, sessions=args.sessions, seconds=args.seconds, frame_rate=args.frame_rate,
        width=args.size[0], height=args.size[1], encoding=args.encoding, seed=args.seed, max_offset_m=args.max_offset,
        speed_min=args.speed_min, speed_max=args.speed_max, perturb_every_s=args.perturb_every,
        colour_jitter=args.colour_jitter, looks=args.looks, supersample=args.supersample or 1,
        progress=not args.no_progress,
    )  # fmt: skip
    summary = collect(cfg)
    print(json.dumps(summary, indent=2))
    return 0


def _label(args) -> int:
    from training.label import label

    if args.horizon <= 0 or args.points < 2 or args.order < 1:
        raise UsageError("--horizon must be > 0, --points >= 2, --order >= 1")
    manifest = label(
        _recordings(args.recordings), args.out, horizon_s=args.horizon, num_points=args.points, order=args.order,
        image_size=(args.size[1], args.size[0]), val_fraction=args.val_fraction, val_recordings=args.val,
        progress=not args.no_progress, max_slip_deg=args.max_slip, retime_speed=args.retime_speed,
    )  # fmt: skip
    print(f"dataset {args.out}: {manifest['num_frames']} frames, {manifest['counts']}")
    return 0


def _train(args) -> int:
    from training.train import TrainConfig, train

    cfg = TrainConfig(
        model=args.model, data=args.data, out=args.out or Path("runs/train") / args.model, epochs=args.epochs,
        batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay, optimizer=args.optimizer,
        schedule=args.schedule, bf16=args.bf16, device=args.device, threads=args.threads, seed=args.seed,
        mirror=args.mirror, jitter=args.jitter, corner_weight=args.corner_weight, max_steps=args.max_steps, train_limit=args.train_limit,
        val_limit=args.val_limit, resume=args.resume, checkpoint_minutes=args.checkpoint_minutes, order=args.order, hidden_size=args.hidden_size,
        extra_calls=args.extra_calls, conv3d_width=args.conv3d_width, num_waypoints=args.num_waypoints,
        dropout=args.dropout, model_id=args.model_id, init=args.init, progress=not args.no_progress,
        command=shlex.join(["deepracing", *sys.argv[1:]]),
    )  # fmt: skip
    summary = train(cfg)
    summary.pop("history", None)
    print(json.dumps(summary, indent=2))
    return 0


def _dagger(args) -> int:
    from training.dagger import DaggerConfig, dagger

    cfg = DaggerConfig(
        checkpoint=args.checkpoint, out=args.out, track=args.track, sessions=args.sessions, seconds=args.seconds,
        seed=args.seed, speed_min=args.speed_min, speed_max=args.speed_max, expert_share=args.expert_share,
        takeover_m=args.takeover, val_sessions=args.val_sessions, colour_jitter=args.colour_jitter,
        looks=args.looks, supersample=args.supersample, label_speed=args.label_speed,
        label_margin_m=args.label_margin, **controller_knobs(args),
        start_m=tuple(args.start_between) if args.start_between else None, progress=not args.no_progress,
    )  # fmt: skip
    manifest = dagger(cfg)
    rows = manifest["recording_metadata"]
    for r in rows:
        print(
            f"session {r['session']}: {r['frames']} frames, model drove {r['model_frames']}, "
            f"{r['takeovers']} takeovers, {r['resets']} resets"
        )
    print(f"dataset {args.out}: {manifest['num_frames']} frames, {manifest['counts']}")
    return 0


def _export(args) -> int:
    from training.export import export

    out = args.out or args.checkpoint.parent
    result = export(
        args.checkpoint,
        out,
        list(args.format),
        half=args.half,
        speed_scale=args.speed_scale,
        steering=args.steering,
        model_id=args.model_id,
        supersample=args.supersample,
    )
    print(json.dumps(result, indent=2))
    return 0
