"""Scale-out: per-car prediction rate for 4 cars with 1 server, then with 2 sharing them (same run).

A Zenoh router in this process; ``deepracing server --shard auto`` subprocesses (clients of the
router, names ``sa``/``sb``) on one checkpoint at the paper's size (random init: the rate does not
depend on the weights). This process publishes 60 Hz frames for ``car0``..``car3`` (rendezvous
hashing splits them 2/2 over ``sa``/``sb``) and counts each car's predictions. First ``sa`` alone
serves all four (the baseline, measured in this run), then ``sb`` joins and takes its two. The
ratio printed is 2 servers / 1 server of the minimum per-car rate. On this 2-core box both servers
share the same cores (with the publisher and everyone else's jobs), so the ratio shows what a
second process on the same cores buys; on separate GPU boxes each server brings its own device.

    .venv/bin/python benchmarks/bench_scaleout.py [--config bezier] [--seconds 8] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_server import make_checkpoint, run_cars  # noqa: E402

from launcher.ports import free_port  # noqa: E402


def start(name: str, ckpt: Path, port: int, accel: str, threads: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "launcher.main", "server", "--checkpoint", str(ckpt), "--name", name]
    cmd += ["--connect", f"tcp/127.0.0.1:{port}", "--no-http", "--status-interval", "0", "--accel", accel]
    cmd += ["--threads", str(threads), "--shard", "auto"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_alive(router, names: set[str], procs: list[subprocess.Popen], timeout_s: float = 240) -> None:
    from protocol import keys

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"server exited: {p.stdout.read()}")
        alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in router.liveliness().get(keys.alive_pattern("server"))}
        if names <= alive:
            time.sleep(1.0)  # each has heard of the others
            return
        time.sleep(0.3)
    raise TimeoutError(f"servers {names} not alive in time")


def summary(res: dict) -> dict:
    rates = [r["rate_hz"] for r in res.values()]
    lat = np.concatenate([r["lat"] for r in res.values()]) if res else np.array([])
    return {
        "rates": rates,
        "min": min(rates),
        "mean": float(np.mean(rates)),
        "p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
    }


def main() -> int:
    import zenoh

    from inference_server.sharding import assign
    from protocol.zenoh_config import ZenohSettings

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="bezier", help="model configuration (default bezier: with the 3D conv)")
    ap.add_argument("--seconds", type=float, default=8.0, help="publishing time per measurement (default 8)")
    ap.add_argument("--rate", type=float, default=60.0, help="frames per second per car (default 60)")
    ap.add_argument("--threads", type=int, default=1, help="each server's intra-op threads (default 1)")
    ap.add_argument("--accel", default="auto", help="each server's inference path (default auto)")
    args = ap.parse_args()
    cars = [f"car{i}" for i in range(4)]
    print(
        f"bench_scaleout: {os.cpu_count()} CPU core(s), load average {os.getloadavg()[0]:.1f}; {args.config}, "
        f"4 cars at {args.rate:.0f} Hz, --threads {args.threads} per server; split over sa/sb: {assign(cars, ['sa', 'sb'])}"
    )
    port = free_port()
    router = zenoh.open(
        zenoh.Config.from_json5(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"]).to_json5())
    )
    procs: list[subprocess.Popen] = []
    out = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            ckpt = make_checkpoint(args.config, Path(tmp))
            for n, names in ((1, ["sa"]), (2, ["sa", "sb"])):
                for name in names[len(procs) :]:
                    procs.append(start(name, ckpt, port, args.accel, args.threads))
                wait_alive(router, set(names), procs)
                out[n] = summary(run_cars(router, 4, args.rate, args.seconds))
                r = out[n]
                print(
                    f"  {n} server(s): per-car rate min {r['min']:5.1f} Hz mean {r['mean']:5.1f} Hz "
                    f"({', '.join(f'{x:.1f}' for x in r['rates'])}); capture→prediction p50 {r['p50']:.2f} ms "
                    f"p99 {r['p99']:.2f} ms"
                )
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        router.close()
    ratio = out[2]["min"] / max(out[1]["min"], 1e-9)
    print(
        f"  ratio 2 servers / 1 server: min per-car rate ×{ratio:.2f}, mean ×{out[2]['mean'] / max(out[1]['mean'], 1e-9):.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
