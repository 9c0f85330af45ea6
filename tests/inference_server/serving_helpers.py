"""Shared helpers for the serving tests: small real models, frames, Zenoh sessions (ports and waits: tests/net_helpers.py)."""

from __future__ import annotations

import time

import numpy as np
import torch

from inference_server.config import ServerSettings
from inference_server.models.registry import build_model, default_metadata
from protocol.frame_codec import encode_frame
from protocol.messages import FrameMeta
from protocol.zenoh_config import ZenohSettings

# a narrow 3D branch keeps the paper's structure but runs in milliseconds on a busy 2-core box
SMALL_3D = {"conv3d_width": 0.25, "conv3d_bottleneck": 8, "extra_calls": 4}


def small_model(name: str = "bezier", seed: int = 0, **overrides):
    torch.manual_seed(seed)
    extra = dict(SMALL_3D) if name in ("bezier", "bezier_no3d") else {"conv3d_width": 0.25, "conv3d_bottleneck": 8}
    meta = default_metadata(name, hidden_size=32, extra=extra, **overrides)
    return build_model(meta).eval()


def settings(port: int | None = None, **kw) -> ServerSettings:
    z = ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"]) if port else ZenohSettings()
    base = {
        "accel": "eager",
        "threads": 1,
        "warmup_iters": 1,
        "http": False,
        "status_interval_s": 0,
        "name": f"t{port or 0}",
    }
    base.update(kw)
    return ServerSettings(zenoh=z, **base)


def client_session(port: int):
    import zenoh

    cfg = ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])
    return zenoh.open(zenoh.Config.from_json5(cfg.to_json5()))


def frame_bytes(
    car: str, frame_id: int, h: int = 66, w: int = 200, seed: int | None = None, capture_ns: int | None = None
) -> tuple[bytes, np.ndarray]:
    rng = np.random.default_rng(frame_id if seed is None else seed)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    meta = FrameMeta(
        car_id=car, frame_id=frame_id, capture_time_ns=capture_ns or time.monotonic_ns(), width=w, height=h
    )
    return encode_frame(meta, img), img
