"""Inference-server benchmark through real processes: frames published over Zenoh → prediction received.

Starts ``deepracing server`` as a subprocess per model configuration (the paper's sizes, random
init unless a shipped checkpoint of that configuration exists), publishes frames at --rate Hz for
1 and --cars cars, and reports per-frame capture → prediction-received latency, the server's
model time and each car's prediction rate.

Baseline, measured in the same run: the same server, checkpoint and load on ``--accel eager``
(plain fp32 PyTorch, what a straightforward server runs; ``--baseline-accel``, ``--no-baseline``).
The printed ratios are baseline / ours. The paper's 61 ms control loop (GTX 1080Ti, the real game,
the whole loop rather than the server alone) is printed as context only.

    .venv/bin/python benchmarks/bench_server.py [--configs bezier bezier_no3d] [--seconds 8] [--cars 4]
        [--accel auto] [--baseline-accel eager] [--no-baseline]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.ports import free_port  # noqa: E402

PAPER_LOOP_MS = 61.0


def make_checkpoint(name: str, out: Path) -> Path:
    from inference_server.models.base import save_checkpoint
    from inference_server.models.registry import build_model, default_metadata

    path = out / f"{name}.pt"
    save_checkpoint(path, build_model(default_metadata(name)).eval())
    return path


def start_server(ckpt: Path, port: int, accel: str, threads: int) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "launcher.main",
        "server",
        "--checkpoint",
        str(ckpt),
        "--no-http",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--accel",
        accel,
        "--status-interval",
        "0",
        "--name",
        f"bench{port}",
    ]
    if threads:
        cmd += ["--threads", str(threads)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def open_session(port: int, proc: subprocess.Popen, timeout_s: float = 120.0):
    """A Zenoh session connected to the server's listener, retried until it listens: under load the
    server may take seconds to bind, and a connecting open() fails at once if nothing listens."""
    import zenoh

    from protocol.zenoh_config import ZenohSettings

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(zenoh.Config.from_json5(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"]).to_json5()))
        except zenoh.ZError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def wait_ready(session, name: str, proc: subprocess.Popen, timeout_s: float = 180) -> None:
    from protocol import keys

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {proc.stdout.read()}")
        if list(session.liveliness().get(keys.alive("server", name), timeout=0.5)):
            return
        time.sleep(0.2)
    raise TimeoutError("server not ready in time")


def run_cars(session, cars: int, rate_hz: float, seconds: float) -> dict:
    from protocol import keys
    from protocol.frame_codec import encode_frame
    from protocol.messages import FrameMeta, Prediction

    recv: dict[str, list[tuple[int, int, Prediction]]] = {f"car{i}": [] for i in range(cars)}
    lock = threading.Lock()

    def on_pred(sample):
        now = time.monotonic_ns()
        p = Prediction.from_bytes(sample.payload.to_bytes())
        with lock:
            recv[p.car_id].append((now, p.capture_time_ns, p))

    sub = session.declare_subscriber(keys.all_cars("prediction"), on_pred)
    pubs = {car: session.declare_publisher(keys.frame(car), express=True) for car in recv}
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (66, 200, 3), dtype=np.uint8) for _ in range(8)]
    period = 1.0 / rate_hz
    # separate agents are not in phase: car k publishes k/cars of a period after car 0 (a burst of all
    # cars at once from this one process, which shares the cores with the server, reached the server
    # split in two and gave two cars 37 Hz and two 22 Hz)
    slot = period / len(pubs)
    order = list(pubs.items())
    start = time.monotonic()
    sent = 0
    while time.monotonic() - start < seconds:
        i, k = divmod(sent, len(order))
        time.sleep(max(0.0, start + i * period + k * slot - time.monotonic()))
        car, pub = order[k]
        meta = FrameMeta(car_id=car, frame_id=i, capture_time_ns=time.monotonic_ns(), width=200, height=66)
        pub.put(encode_frame(meta, images[i % len(images)]))
        sent += 1
    i = sent // len(order)
    time.sleep(0.3)
    sub.undeclare()
    for p in pubs.values():
        p.undeclare()
    warm = 1.0  # ignore the first second (window filling, first-call effects)
    out = {}
    for car, rows in recv.items():
        rows = [r for r in rows if (r[1] - rows[0][1]) / 1e9 > warm] if rows else []
        lat = np.array([(now - cap) / 1e6 for now, cap, _ in rows])
        model = np.array([p.timing.model_ms for *_, p in rows])
        out[car] = {
            "n": len(rows),
            "rate_hz": len(rows) / max(seconds - warm, 1e-9),
            "lat": lat,
            "model": model,
            "sent": i,
        }
    return out


def measure(ckpt: Path, accel: str, threads: int, cars_list: list[int], rate: float, seconds: float) -> dict:
    """One server on ``accel``: per car count, latency p50/p99, model p50 and min per-car rate; its paths line."""
    port = free_port()
    proc = start_server(ckpt, port, accel, threads)
    out: dict = {"paths": ""}
    session = None
    try:
        session = open_session(port, proc)
        wait_ready(session, f"bench{port}", proc)
        for cars in cars_list:
            res = run_cars(session, cars, rate, seconds)
            lat = np.concatenate([r["lat"] for r in res.values()]) if res else np.array([])
            if lat.size == 0:
                out[cars] = None
                continue
            model = np.concatenate([r["model"] for r in res.values()])
            out[cars] = {
                "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)),
                "model_p50": float(np.nanpercentile(model.astype(float), 50)),
                "min_rate": min(r["rate_hz"] for r in res.values()),
                "n": int(lat.size),
            }
    finally:
        if session is not None:
            session.close()
        proc.send_signal(signal.SIGINT)
        try:
            text, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            text, _ = proc.communicate()
        for line in text.splitlines():
            if "paths tried" in line:
                out["paths"] = line.split(": ", 1)[1]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=["bezier", "bezier_no3d"])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--cars", type=int, default=4)
    ap.add_argument("--accel", default="auto")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument(
        "--baseline-accel",
        default="eager",
        help="the same-run baseline server's inference path (default eager: plain fp32 PyTorch)",
    )
    ap.add_argument("--no-baseline", action="store_true", help="skip the baseline server (halves the run time)")
    args = ap.parse_args()
    baseline = not args.no_baseline and args.accel != args.baseline_accel
    print(
        f"bench_server: {os.cpu_count()} CPU core(s); load average {os.getloadavg()[0]:.1f}; baseline: "
        + (f"the same server on --accel {args.baseline_accel}, in this run" if baseline else "none (--no-baseline)")
    )
    cars_list = sorted({1, args.cars})

    def line(r: dict | None) -> str:
        if r is None:
            return "no predictions"
        return (
            f"capture→prediction p50 {r['p50']:7.2f} ms p99 {r['p99']:7.2f} ms (model+encode p50 "
            f"{r['model_p50']:6.2f} ms); per-car rate min {r['min_rate']:5.1f} Hz of {args.rate:.0f}"
        )

    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            ckpt = make_checkpoint(name, Path(tmp))
            ours = measure(ckpt, args.accel, args.threads, cars_list, args.rate, args.seconds)
            base = (
                measure(ckpt, args.baseline_accel, args.threads, cars_list, args.rate, args.seconds)
                if baseline
                else None
            )
            print(f"{name}: ours --accel {args.accel}: {ours['paths'] or '(no paths line)'}")
            for cars in cars_list:
                o = ours.get(cars)
                print(f"  {name:12s} cars={cars} ours      {line(o)}")
                if base is None:
                    continue
                b = base.get(cars)
                print(f"  {name:12s} cars={cars} baseline  {line(b)}")
                if o and b:
                    print(
                        f"  {name:12s} cars={cars} speed-up over the baseline: latency p50 ×{b['p50'] / o['p50']:.2f}, "
                        f"p99 ×{b['p99'] / o['p99']:.2f}; min per-car rate ×{o['min_rate'] / max(b['min_rate'], 1e-9):.2f}"
                    )
            if base is not None:
                print(f"  baseline --accel {args.baseline_accel}: {base['paths'] or '(no paths line)'}")
    print(f"context, not a baseline: the paper's whole control loop {PAPER_LOOP_MS} ms (GTX 1080Ti, the real game)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
