"""``deepracing predict``: ask a running server what it would drive for a window of images or a video.

Prints the control points and the sampled curve (or the server's JSON with ``--json``) and can draw
the predicted path over the window's last frame (``--png``): projected into the driver's view with
a pinhole camera, and in a top-down panel beside it. The camera is the one ``/v1/models`` reports
(:func:`camera_from_model_info`) where a server does; otherwise the simulator's default
driver's-eye camera (:data:`DEFAULT_CAMERA`), which is what the shipped model was trained on. Through
:mod:`protocol.predict_client`: no torch, no server code.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from protocol.argtypes import size_arg
from protocol.errors import UsageError

VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg"}

# the simulator CameraConfig defaults: the view the agent squashes whole (no ROI) to 200x66
DEFAULT_CAMERA: dict[str, float] = {
    "fov_deg": 80.0,  # horizontal field of view of the full view
    "height_m": 1.0,  # eye above the ground
    "pitch_deg": -2.0,  # negative looks down
    "forward_m": -0.4,  # eye ahead of the car's origin (the ego frame's origin)
    "aspect": 1280 / 720,  # width / height of the full view before it was resized
}


# the checkpoint metadata's names (training/collect.py records them in ``extra``) → DEFAULT_CAMERA's
_METADATA_CAMERA = {"camera_hfov_deg": "fov_deg", "camera_pitch_deg": "pitch_deg", "camera_height_m": "height_m"}


def camera_from_model_info(info: dict[str, Any]) -> dict[str, float] | None:
    """The camera a ``/v1/models`` entry reports: a ``camera`` object (DEFAULT_CAMERA's keys) or the
    checkpoint metadata's ``camera_*`` values (top level or in ``extra``); None when it reports none."""
    cam = info.get("camera")
    if isinstance(cam, dict):
        return {k: float(v) for k, v in cam.items() if k in DEFAULT_CAMERA}
    for where in (info, info.get("extra") or {}):
        found = {_METADATA_CAMERA[k]: float(v) for k, v in where.items() if k in _METADATA_CAMERA}
        if found:
            return found
    return None


def project_to_image(points: np.ndarray, width: int, height: int, camera: dict[str, float] | None = None) -> np.ndarray:
    """Ego-frame ground points (x forward, y left, z = 0) → (u, v) pixels of a ``width`` x ``height`` view.

    Rows behind or almost at the eye (depth ≤ 0.5 m) are NaN. The image is taken to be the whole
    camera view resized (the agent's default), so the focal length scales with each axis.
    """
    cam = {**DEFAULT_CAMERA, **(camera or {})}
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    fw, rt, up = pts[:, 0] - cam["forward_m"], -pts[:, 1], -cam["height_m"]
    th = math.radians(cam["pitch_deg"])
    depth = fw * math.cos(th) + up * math.sin(th)
    vert = -fw * math.sin(th) + up * math.cos(th)
    f_n = 0.5 / math.tan(math.radians(cam["fov_deg"]) / 2)  # focal length per unit of view width
    d = np.where(depth > 0.5, depth, np.nan)
    u = (0.5 + f_n * rt / d) * width
    v = (0.5 - f_n * cam["aspect"] * vert / d) * height
    return np.column_stack([u, v])


def draw_png(path: Path, frame: np.ndarray, result, camera: dict[str, float] | None) -> tuple[int, int]:
    """The last frame (enlarged to ≥ 800 px wide) with the path drawn in, and a top-down panel; returns (w, h)."""
    import cv2

    scale = max(1, math.ceil(800 / frame.shape[1]))
    view = cv2.resize(frame[..., ::-1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    h, w = view.shape[:2]
    side = max(h, 240)
    panel = np.full((side, side, 3), 32, np.uint8)
    if result.control_points is not None:
        curve = result.sample(100)[:, 1:]
        uv = project_to_image(curve, w, h, camera)
        ok = np.isfinite(uv).all(axis=1)
        if ok.sum() >= 2:
            cv2.polylines(view, [np.round(uv[ok] * 16).astype(np.int32)], False, (0, 255, 0), 2, cv2.LINE_AA, 4)
        for u, v in project_to_image(result.control_points, w, h, camera):
            if np.isfinite(u) and np.isfinite(v) and -w < u < 2 * w and -h < v < 2 * h:
                cv2.circle(view, (round(u), round(v)), 3, (0, 215, 255), -1, cv2.LINE_AA)
        # top-down: x forward is up, y left is left, the car at the bottom centre; 10 m grid
        reach = max(10.0, float(np.abs(np.vstack([curve, result.control_points])).max()) * 1.1)
        px = (side - 20) / reach

        def top(p: np.ndarray) -> np.ndarray:
            return np.column_stack([side / 2 - p[:, 1] * px, side - 10 - p[:, 0] * px])

        for m in np.arange(10.0, reach + 1e-9, 10.0):
            y = round(side - 10 - m * px)
            cv2.line(panel, (0, y), (side, y), (70, 70, 70), 1)
            cv2.putText(panel, f"{m:.0f} m", (4, y - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (150, 150, 150), 1)
        cv2.polylines(panel, [np.round(top(curve) * 16).astype(np.int32)], False, (0, 255, 0), 2, cv2.LINE_AA, 4)
        for u, v in top(result.control_points):
            cv2.circle(panel, (round(u), round(v)), 3, (0, 215, 255), -1, cv2.LINE_AA)
        cv2.circle(panel, (side // 2, side - 10), 5, (255, 255, 255), -1)
    label = f"{result.model_id} ({result.output}, {result.horizon_s:g} s)"
    if result.output == "controls" and result.raw.get("controls"):
        c = result.raw["controls"]
        label += f" steer {c['steer']:+.3f} throttle {c['throttle']:+.3f}"
    cv2.putText(view, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    canvas = np.zeros((max(h, side), w + side, 3), np.uint8)
    canvas[:h, :w], canvas[:side, w:] = view, panel
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), canvas):
        raise UsageError(f"{path}: cannot write a PNG there")
    return canvas.shape[1], canvas.shape[0]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "predict",
        help="query a running server for the predicted path of a window of images or a video",
        description="Sends C images (oldest first) or C consecutive frames of a video to a server's "
        "POST /v1/predict (--http) or its Zenoh queryable deepracing/v1/<car>/predict (--zenoh) and prints "
        "the Bézier control points (ego frame: x forward, y left, metres) and the sampled curve.",
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--http", metavar="URL", help="the server's HTTP API, e.g. http://127.0.0.1:8080 or https://…")
    where.add_argument("--zenoh", metavar="ENDPOINT", help="a server's or router's endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--car", default="0", help="car id of the query over Zenoh (deepracing/v1/<car>/predict; default 0)")
    p.add_argument(
        "--token",
        default=os.environ.get("DEEPRACING_SERVER_TOKEN"),
        help="the server's --token (or DEEPRACING_SERVER_TOKEN)",
    )
    p.add_argument("--ca", type=Path, metavar="PEM", help="CA that signed the server's certificate (https://, tls/)")
    p.add_argument("--cert", type=Path, metavar="PEM", help="this host's certificate for Zenoh mutual TLS")
    p.add_argument("--key", type=Path, metavar="PEM", help="this host's private key for Zenoh mutual TLS")
    p.add_argument(
        "inputs", nargs="+", metavar="FILES|VIDEO", help="the model's C image files oldest first, or one video file"
    )
    p.add_argument(
        "--at", type=int, metavar="N", help="with a video: the window ends at frame N (default: the first full window)"
    )
    p.add_argument("--context", type=int, default=5, help="over Zenoh: the model's window length C (default 5)")
    p.add_argument(
        "--size", type=size_arg, default=(200, 66), help="over Zenoh: the model's image size WxH (default 200x66)"
    )
    p.add_argument("--samples", type=int, help="over HTTP: points on the returned curve (default: the server's)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the answer (default 30)")
    p.add_argument("--png", type=Path, metavar="OUT", help="write the path drawn over the last frame to this PNG")
    p.add_argument("--json", action="store_true", help="print the server's JSON answer instead of text")
    p.set_defaults(func=_run)


def _inputs(args, context: int) -> list[np.ndarray]:
    from protocol.predict_client import PredictError, load_images, read_video

    paths = [Path(x) for x in args.inputs]
    if len(paths) == 1 and paths[0].suffix.lower() in VIDEO_SUFFIXES:
        return read_video(paths[0], context, args.at)
    if args.at is not None:
        raise UsageError("--at picks a window of a video; with image files the window is the files themselves")
    images = load_images(paths)
    if len(images) != context:
        raise PredictError(f"got {len(images)} image(s); the model needs a window of {context}, oldest first")
    return images


def _model_info(client) -> dict[str, Any]:
    models = client.models()
    if not models:
        raise UsageError("the server hosts no model")
    return models[0]


def _print_text(result, via: str, round_trip_ms: float) -> None:
    print(f"model {result.model_id} v{result.model_version} ({result.output}) via {via}")
    if result.control_points is not None:
        pts = " ".join(f"({x:.2f}, {y:.2f})" for x, y in result.control_points)
        print(f"control points (order {result.order}; x forward, y left, m): {pts}")
        traj = result.trajectory
        if traj is not None and len(traj):
            mid = traj[len(traj) // 2]
            print(
                f"curve: {len(traj)} samples over {result.horizon_s:g} s; at t={mid[0]:.2f} s ({mid[1]:.2f}, {mid[2]:.2f}) m;"
                f" end t={traj[-1][0]:.2f} s ({traj[-1][1]:.2f}, {traj[-1][2]:.2f}) m"
            )
    if result.raw.get("controls"):
        c = result.raw["controls"]
        print(f"controls: steer {c['steer']:+.4f} throttle {c['throttle']:+.4f}")
    model_ms = result.raw.get("timing", {}).get("model_ms")
    print(f"round trip {round_trip_ms:.1f} ms" + (f" (model {model_ms:.1f} ms)" if model_ms is not None else ""))


def _run(args: argparse.Namespace) -> int:
    from protocol.predict_client import HttpPredictClient, ZenohPredictClient, fit_images

    if args.samples is not None and not 2 <= args.samples <= 1000:
        raise UsageError("--samples must be between 2 and 1000")
    if args.context < 1:
        raise UsageError("--context must be at least 1")
    camera = None
    if args.http:
        if args.cert is not None or args.key is not None:
            raise UsageError("--cert/--key are for Zenoh mutual TLS; HTTPS needs only --ca")
        client = HttpPredictClient(args.http, token=args.token, ca=args.ca, timeout_s=args.timeout)
        info = _model_info(client)
        context, size = int(info["context_length"]), (int(info["image_width"]), int(info["image_height"]))
        camera = camera_from_model_info(info)
        via = args.http
    else:
        if args.samples is not None:
            raise UsageError("--samples is for --http (over Zenoh the server samples the curve as configured)")
        context, size = args.context, args.size
        via = f"{args.zenoh} (car {args.car})"
    frames = _inputs(args, context)  # before any Zenoh session opens: a bad file costs nothing
    window = fit_images(frames, *size)
    t0 = time.perf_counter()
    if args.http:
        result = client.predict(window, args.samples)
    else:
        with ZenohPredictClient(
            args.zenoh, args.car, args.token, ca=args.ca, cert=args.cert, key=args.key, timeout_s=args.timeout
        ) as zc:
            result = zc.predict(window)
    round_trip_ms = (time.perf_counter() - t0) * 1e3
    if args.json:
        json.dump(result.raw, sys.stdout)
        print()
    else:
        _print_text(result, via, round_trip_ms)
    if args.png is not None:
        w, h = draw_png(args.png, frames[-1], result, camera)
        used = "the model's camera" if camera else "the simulator's default camera"
        print(f"wrote {args.png} ({w}x{h}; path projected with {used})", file=sys.stderr if args.json else sys.stdout)
    return 0
