"""``deepracing calibrate``: one frame from the agent's source, the crop the model should see, side by side.

The crop comes from the model's training camera (checkpoint metadata, read without torch) and the
source's size and field of view (capture_agent.calibrate). The training view is a frame our
simulator renders with that camera (or a reference PNG), so the user compares like with like before
driving. Prints a JSON summary with the ``--roi`` to give the agent.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from capture_agent.calibrate import DEFAULT_SOURCE_HFOV_DEG
    from protocol.argtypes import positive_float

    p = subparsers.add_parser(
        "calibrate",
        help="write a PNG of the crop the model will see on the frame source, beside its training view",
        description="Grab one frame from the agent's frame source, derive the crop (--roi) that shows the model "
        "the field of view and aspect it was trained on, and write a PNG: the frame with the crop drawn, the "
        "model input it gives, and the training view. Prints the --roi for `deepracing agent` as JSON.",
    )
    p.add_argument(
        "--frame-source",
        default="sim:default",
        metavar="SPEC",
        help="sim:INSTANCE | screen[:MONITOR] | window:TITLE | video:PATH | images:DIR (default sim:default)",
    )
    p.add_argument("--screen-backend", choices=["auto", "mss", "dxcam"], default="auto", help="screen capture library")
    p.add_argument("--checkpoint", type=Path, help="the model's checkpoint (default the shipped one)")
    p.add_argument(
        "--source-hfov-deg",
        type=positive_float,
        default=DEFAULT_SOURCE_HFOV_DEG,
        help=f"the source's horizontal field of view in degrees (default {DEFAULT_SOURCE_HFOV_DEG:g}: the games' "
        "default cockpit camera as assumed in docs/game-host.md)",
    )
    pitch = p.add_mutually_exclusive_group()
    pitch.add_argument("--source-pitch-deg", type=float, help="the source camera's pitch, negative looks down "
                       "(default: the model's)")  # fmt: skip
    pitch.add_argument(
        "--source-horizon-row", type=float, metavar="ROW", help="or: the image row of the source's horizon"
    )
    p.add_argument("--reference", type=Path, metavar="PNG", help="training view to show instead of rendering one")
    p.add_argument("--out", type=Path, default=Path("calibrate.png"), help="the PNG to write (default calibrate.png)")
    p.add_argument("--timeout", type=positive_float, default=10.0, help="seconds to wait for a frame (default 10)")
    p.set_defaults(func=main)


def _checkpoint(path: Path | None) -> Path:
    if path is not None:
        return path
    from inference_server.config import default_checkpoint  # no torch: paths only

    return default_checkpoint()


def training_view(cam, seed: int = 0, supersample: int = 1):
    """A frame of our simulator's built-in circuit through the training camera, rendered as the checkpoint's
    data was (`deepracing collect --supersample`)."""
    from simulator.world import CameraConfig, SimConfig, Simulator

    camera = CameraConfig(
        fov_deg=cam.hfov_deg, pitch_deg=cam.pitch_deg, height_m=cam.eye_height_m or 1.0, width=cam.width,
        height=cam.height, supersample=supersample,
    )  # fmt: skip
    sim = Simulator(SimConfig(camera=camera), seed=seed)
    sim.reset(progress=120.0)
    return sim.render(cam.width, cam.height)


def calibrate(args: argparse.Namespace) -> dict:
    import math

    import cv2

    from capture_agent import calibrate as cal
    from capture_agent.resize import FrameProcessor
    from protocol.errors import UsageError

    ref = None
    if args.reference is not None:  # checked before any source opens
        import numpy as np

        if not args.reference.is_file():
            raise UsageError(f"no reference image at {args.reference}")
        ref = cv2.imdecode(np.fromfile(args.reference, np.uint8), cv2.IMREAD_COLOR)  # no OpenCV warning line
        if ref is None:
            raise UsageError(f"cannot read {args.reference} as an image")
    ckpt = _checkpoint(args.checkpoint)
    meta = cal.read_checkpoint_metadata(ckpt)
    model, notes = cal.model_camera(meta)
    frame = cal.grab_full_frame(args.frame_source, args.screen_backend, args.timeout)
    h_s, w_s = frame.shape[:2]
    src = cal.Camera(args.source_hfov_deg, model.pitch_deg, w_s, h_s)
    if args.source_pitch_deg is not None:
        src = cal.Camera(args.source_hfov_deg, args.source_pitch_deg, w_s, h_s)
    elif args.source_horizon_row is not None:
        deg = math.degrees(math.atan((args.source_horizon_row - h_s / 2) / src.fx))
        src = cal.Camera(args.source_hfov_deg, deg, w_s, h_s)
    else:
        notes.append(f"source pitch assumed the model's ({model.pitch_deg:g} deg): else --source-horizon-row")
    crop = cal.crop_for(model, src)
    model_input = FrameProcessor((model.width, model.height), crop.roi)(frame)
    if ref is not None:
        view = cv2.cvtColor(cv2.resize(ref, (model.width, model.height), interpolation=cv2.INTER_AREA),
                            cv2.COLOR_BGR2RGB)  # fmt: skip
    else:
        # the metadata as a dict (torch-free), so not ModelMetadata.render_supersample
        view = training_view(model, supersample=int((meta.get("extra") or {}).get("camera_supersample", 1)))
    lines = [
        f"checkpoint {ckpt.name}: hfov {model.hfov_deg:g} deg, pitch {model.pitch_deg:g} deg, "
        f"eye {model.eye_height_m:g} m",
        f"source {w_s}x{h_s}: hfov {src.hfov_deg:g} deg, pitch {src.pitch_deg:.2f} deg",
        f"--roi {crop.roi_text}",
        *notes,
    ]
    picture, layout = cal.compose(frame, crop.roi, model_input, view, lines)
    cal.write_png(args.out, picture)
    return {
        "png": str(args.out),
        "roi": crop.roi_text,
        "agent_flags": f"--frame-source {args.frame_source} --roi {crop.roi_text}",
        "crop_exact": [round(v, 2) + 0.0 for v in (crop.x, crop.y, crop.width, crop.height)],
        "aspect_error": round(cal.aspect_error(crop.roi.width, crop.roi.height, model.width, model.height), 5),
        "source": {
            "width": w_s,
            "height": h_s,
            "hfov_deg": src.hfov_deg,
            "vfov_deg": round(src.vfov_deg, 3),
            "pitch_deg": round(src.pitch_deg, 3),
        },
        "model": {
            "width": model.width,
            "height": model.height,
            "hfov_deg": model.hfov_deg,
            "vfov_deg": round(model.vfov_deg, 3),
            "pitch_deg": model.pitch_deg,
            "eye_height_m": model.eye_height_m,
            "checkpoint": str(ckpt),
        },
        "layout": layout,
        "notes": notes,
    }


def main(args: argparse.Namespace) -> int:
    summary = calibrate(args)
    for note in summary["notes"]:
        print(f"note: {note}", file=sys.stderr)
    print(json.dumps(summary))
    return 0
