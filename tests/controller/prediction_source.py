"""A stand-in inference server process for the controller's fault tests (run as a script).

It does what the real server does on the wire — declares ``alive/server/<name>`` once ready and
publishes Prediction JSON for one car at a fixed rate — so a test can SIGKILL it (process death),
SIGSTOP it (a hung server whose token lingers) and start another one, in well under a second and
without a model. Each prediction's capture time is ``now - pipeline_ms``, like a real frame's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import zenoh

from protocol import bezier, keys
from protocol.messages import Prediction, Timing


def curve(kind: str, speed: float, horizon: float, order: int) -> list[tuple[float, float]]:
    t = bezier.uniform_t(100)
    s = speed * horizon * t
    if kind == "straight":
        pts = np.stack([s, np.zeros_like(s)], -1)
    elif kind == "bend":  # straight for 20 m, then tightening to the left
        pts = np.stack([s, np.where(s > 20.0, (s - 20.0) ** 2 / 200.0, 0.0)], -1)
    else:
        radius = 150.0
        sign = 1.0 if kind == "left" else -1.0
        pts = np.stack([radius * np.sin(s / radius), sign * radius * (1 - np.cos(s / radius))], -1)
    return [(float(x), float(y)) for x, y in bezier.fit(pts, order)]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--car", default="0")
    ap.add_argument("--name", default="fake")
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--curve", choices=["left", "right", "straight", "bend"], default="left")
    ap.add_argument("--speed", type=float, default=40.0, help="speed along the predicted curve (m/s)")
    ap.add_argument("--horizon", type=float, default=1.4)
    ap.add_argument("--order", type=int, default=7)
    ap.add_argument("--pipeline-ms", type=float, default=10.0)
    ap.add_argument("--delay", type=float, default=0.0, help="seconds alive before the first prediction")
    ap.add_argument("--max-seconds", type=float, default=120.0)
    ap.add_argument("--speed-scale", type=float, default=None, help="the checkpoint calibration to send (default none)")
    ap.add_argument("--steering", default=None, help="the checkpoint's steering law to send (default none)")
    a = ap.parse_args()
    cfg = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}, "connect": {"endpoints": [a.connect]}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    pub = session.declare_publisher(keys.prediction(a.car), express=True)
    token = session.liveliness().declare_token(keys.alive("server", a.name))
    cps = curve(a.curve, a.speed, a.horizon, a.order)
    print("ready", flush=True)
    t_end = time.monotonic() + a.max_seconds
    time.sleep(a.delay)
    frame, period = 0, 1.0 / a.rate
    next_t = time.monotonic()
    while time.monotonic() < t_end:
        now = time.monotonic_ns()
        pred = Prediction(
            car_id=a.car,
            frame_id=frame,
            capture_time_ns=now - int(a.pipeline_ms * 1e6),
            control_points=cps,
            order=a.order,
            horizon_s=a.horizon,
            model_id="fake",
            speed_scale=a.speed_scale,
            steering=a.steering,
            publish_time_ns=now,
            timing=Timing(transport_ms=1.0, model_ms=a.pipeline_ms - 1.0, total_ms=a.pipeline_ms),
        )
        pub.put(pred.to_bytes())
        frame += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    token.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
