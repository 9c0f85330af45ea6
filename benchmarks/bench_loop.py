"""Closed-loop latency through the real processes: frame capture → command applied by the agent.

For each model configuration it starts, on loopback, the simulator (joystick driver, realtime, its
screen the model's input size as in `deepracing demo` unless `--screen-size` says otherwise),
the capture agent, the inference server and the controller as separate processes joined by a
Zenoh router in this process, lets the controller drive from the server's predictions and
measures per frame:

* capture → command applied: the agent's ``VirtualJoystick`` write time (same host clock) minus the
  frame's capture time stamped by the agent (see ``launcher.demo.AppliedProbe``);
* capture → command sent (the command's ``timing.total_ms``) and the server's stages;
* capture → prediction published (the prediction's ``timing.total_ms``), which exists even where the
  controller follows none (a prediction older than its 100 ms age limit is not followed: a slow CPU
  then applies no command, and says so instead of printing a percentile of nothing);
* the loop rate (predictions per second).

Baseline, measured in the same run: the same loop with the server on eager fp32 PyTorch (what a
plain implementation runs; ``--baseline-accel``, ``--no-baseline``). The paper's 61 ms control loop
(GTX 1080Ti, the real game) is printed as context only: another machine and another loop.

Then 4 cars on one server: this process publishes 60 Hz frames for 4 cars (4 real simulators and
agents would not fit beside the server on a 2-core box) and reports each car's prediction rate.
In the loop the server runs with one intra-op thread (`--threads 1`: one core, as it shares the 2
cores with the other roles); for the 4 cars with its own choice (`--cars-threads 0`), as a server
box would. The inference path is its own `auto` choice.

    .venv/bin/python benchmarks/bench_loop.py [--configs bezier bezier_stream3d bezier_no3d] [--seconds 15]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

PAPER_LOOP_MS = 61.0
# frame → command applied (ms): p50, p99; bezier_stream3d: issue 15 on an AVX2-only 2-core CPU
TARGETS = {"bezier": (16.7, 25.0), "bezier_stream3d": (16.7, None), "bezier_no3d": (8.0, None)}


def checkpoint_for(name: str, out: Path) -> tuple[Path, str]:
    """The shipped checkpoint if it is this configuration, else a random-init one at the paper's size."""
    from inference_server.config import CHECKPOINT_DIR
    from inference_server.models.base import read_metadata, save_checkpoint
    from inference_server.models.registry import build_model, configuration_name, default_metadata

    for p in sorted(CHECKPOINT_DIR.glob("*.pt")):
        try:
            if configuration_name(read_metadata(p)) == name:
                return p, f"shipped {p.name}"
        except Exception:
            continue
    path = out / f"{name}.pt"
    save_checkpoint(path, build_model(default_metadata(name)).eval())
    return path, "random init (latency does not depend on the weights)"


def run_loop(
    name: str,
    ckpt: Path,
    seconds: float,
    warm_s: float,
    log_dir: Path,
    accel: str | None,
    screen: str | None,
    threads: int | None = None,
) -> dict:
    import zenoh

    from launcher.demo_roles import Role, model_screen_size, remove_shm, stop_roles
    from launcher.demo_stats import AppliedProbe, LiveStats, subscribe
    from launcher.ports import free_port
    from protocol import keys
    from protocol.messages import Prediction
    from protocol.zenoh_config import ZenohSettings

    inst = uuid.uuid4().hex[:12]
    screen_size = screen or model_screen_size(ckpt)
    ep = f"tcp/127.0.0.1:{free_port()}"
    udp = free_port(socket.SOCK_DGRAM)
    router = zenoh.open(zenoh.Config.from_json5(ZenohSettings(mode="router", listen=[ep]).to_json5()))
    car = "bench"
    server_name = f"bench-{inst[:6]}"
    direct = ["--listen", "tcp/127.0.0.1:0"]  # as in the demo: direct peer links, the router only for discovery
    argv = {
        "sim": [
            "sim",
            "--track",
            "builtin",
            "--driver",
            "joystick",
            "--laps",
            "1000",
            "--screen",
            inst,
            "--screen-size",
            screen_size,
            "--joystick",
            inst,
            "--udp",
            f"127.0.0.1:{udp}",
        ],
        "server": [
            "server",
            "--checkpoint",
            str(ckpt),
            "--no-http",
            "--name",
            server_name,
            "--connect",
            ep,
            *direct,
            "--status-interval",
            "0",
            *(["--accel", accel] if accel else []),
            *(["--threads", str(threads)] if threads else []),
        ],
        "agent": [
            "agent",
            "--car",
            car,
            "--frame-source",
            f"sim:{inst}",
            "--udp-port",
            str(udp),
            "--joystick",
            f"sim:{inst}",
            "--connect",
            ep,
            *direct,
        ],
        "controller": ["controller", "--car", car, "--connect", ep, *direct],
    }
    roles = {n: Role(n, a, log_dir / f"{name}-{n}.log") for n, a in argv.items()}
    stats = LiveStats()
    probe = AppliedProbe(inst)
    stats.probe = probe
    subs = subscribe(router, car, stats, probe)
    published: list = []  # each prediction's Timing (capture → published, the server's stages)

    def on_prediction(sample) -> None:
        with contextlib.suppress(ValueError):
            timing = Prediction.from_bytes(sample.payload.to_bytes()).timing
            if timing.total_ms is not None and len(published) < 200_000:
                published.append(timing)

    subs.append(router.declare_subscriber(keys.prediction(car), on_prediction))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    try:
        roles["server"].start(env)  # alone first: it times its inference paths at start-up
        wait_roles(router, roles, {"server": server_name})
        for n in ("sim", "agent", "controller"):
            roles[n].start(env)
        wait_roles(router, roles, {"agent": car, "controller": car})
        time.sleep(warm_s)
        with stats.lock:
            stats.loop_ms.clear()
            stats.model_ms.clear()
            stats.stages.clear()
        probe.applied_ms.clear()
        published.clear()
        n_pred0 = len(stats.predictions)
        t0 = time.monotonic()
        time.sleep(seconds)
        elapsed = time.monotonic() - t0
        with stats.lock:
            sent = np.array(stats.loop_ms)
            model = np.array(stats.model_ms)
            n_pred = len(stats.predictions) - n_pred0
            stages = list(stats.stages)
        applied = np.array(probe.applied_ms)
        preds = list(published)
        server_line = next((ln for ln in roles["server"].tail(40).splitlines() if "paths tried" in ln), "")
        names = ("transport_ms", "queue_ms", "preprocess_ms", "model_ms", "controller_ms")
        # the stages of the frames that reached a command; the server's stages of every prediction where none did
        source = stages or preds
        series = {n: np.array([getattr(t, n) for t in source if getattr(t, n) is not None]) for n in names}
        breakdown = {n: (pct(v, 50), pct(v, 99)) for n, v in series.items() if v.size}
        if not model.size:
            model = series["model_ms"]
        return {
            "breakdown": breakdown,
            "applied": applied,
            "published": np.array([t.total_ms for t in preds]),
            "sent": sent,
            "model": model,
            "rate": n_pred / elapsed,
            "unmatched": probe.unmatched,
            "server": server_line.split(": ", 1)[-1],
            "screen": screen_size,
        }
    finally:
        stop_roles([roles[n] for n in ("controller", "agent", "server", "sim")])
        for s in subs:
            s.undeclare()
        probe.close()
        router.close()
        remove_shm(inst)


def wait_roles(router, roles: dict, need: dict[str, str], timeout_s: float = 240.0) -> None:
    from launcher.demo_roles import role_alive

    deadline = time.monotonic() + timeout_s
    while need and time.monotonic() < deadline:
        for n, r in roles.items():
            if r.proc is not None and not r.alive():
                raise RuntimeError(f"{n} exited:\n{r.tail(30)}")
        for role, ident in list(need.items()):
            if role_alive(router, role, ident):
                del need[role]
        time.sleep(0.2)
    if need:
        raise RuntimeError(f"not ready: {sorted(need)}")


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def p50_p99(a: np.ndarray) -> str:
    """'p50 … ms  p99 … ms (n=…)', or why there is nothing to take a percentile of."""
    if a.size == 0:
        return "none (n=0)"
    few = " — fewer than 100 samples, p99 is their maximum" if a.size < 100 else ""
    return f"p50 {pct(a, 50):7.2f} ms  p99 {pct(a, 99):7.2f} ms  (n={a.size}{few})"


def ratio(ours: float, baseline: float) -> str:
    if not (np.isfinite(ours) and np.isfinite(baseline)) or ours <= 0:
        return "n/a"
    return f"×{baseline / ours:.2f}"


def report(name: str, origin: str, r: dict, base: dict | None, base_accel: str) -> bool:
    """Print one configuration's loop; True where its targets are met."""
    a, pub = r["applied"], r["published"]
    p50, p99 = pct(a, 50), pct(a, 99)
    print(f"{name:12s} ({origin}); screen {r['screen']}; server {r['server']}")
    print(f"  capture → command applied      {p50_p99(a)}; unmatched {r['unmatched']}")
    if a.size == 0:
        print(
            "    no command applied: the controller follows no prediction older than its 100 ms age limit, "
            f"and these were {pct(pub, 50):.0f} ms old (p50) when published"
        )
    print(f"  capture → prediction published {p50_p99(pub)}; loop rate {r['rate']:.1f} Hz")
    model = f"{pct(r['model'], 50):.2f} ms" if r["model"].size else "none"
    print(f"  capture → command sent         {p50_p99(r['sent'])}; server model p50 {model}")
    print("  stage p50 / p99 (ms): " + ", ".join(f"{k[:-3]} {x:.2f} / {y:.2f}" for k, (x, y) in r["breakdown"].items()))
    if base is not None:
        ba, bp = base["applied"], base["published"]
        print(
            f"  baseline, same run: the server on {base_accel}: applied {p50_p99(ba)}; "
            f"published {p50_p99(bp)}; {base['rate']:.1f} Hz"
        )
        print(
            f"  speed-up over the baseline: applied p50 {ratio(p50, pct(ba, 50))}, p99 {ratio(p99, pct(ba, 99))}; "
            f"published p50 {ratio(pct(pub, 50), pct(bp, 50))}; loop rate ×{r['rate'] / max(base['rate'], 1e-9):.2f}"
        )
    print(f"  context, not a baseline: the paper's control loop {PAPER_LOOP_MS} ms (GTX 1080Ti, the real game)")
    ok, verdict = True, []
    target = TARGETS.get(name, (None, None))
    for label, value, limit in (("p50", p50, target[0]), ("p99", p99, target[1])):
        if limit is not None:
            met = bool(np.isfinite(value) and value <= limit)
            verdict.append(f"applied {label} ≤ {limit} ms: {'met' if met else 'MISSED'}")
            ok &= met
    if verdict:
        print("  targets: " + "; ".join(verdict))
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=["bezier", "bezier_stream3d", "bezier_no3d"])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--warm", type=float, default=3.0)
    ap.add_argument("--cars", type=int, default=4)
    ap.add_argument("--accel", default=None)
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="the server's intra-op threads (default 1: the server shares 2 cores with the simulator, agent and "
        "controller, where a second intra-op thread stalls at every barrier; 0 = the server's own choice)",
    )
    ap.add_argument(
        "--cars-threads",
        type=int,
        default=0,
        help="the 4-car server's intra-op threads (default 0 = its own choice: only this process shares its cores, "
        "and one thread per core lets it split the cars' batch between two cores)",
    )
    ap.add_argument(
        "--baseline-accel",
        default="eager",
        help="the server's inference path for the same-run baseline loop (default eager: plain fp32 PyTorch)",
    )
    ap.add_argument("--no-baseline", action="store_true", help="skip the baseline loop (halves the run time)")
    ap.add_argument("--skip-cars", action="store_true")
    ap.add_argument("--skip-loop", action="store_true", help="only the 4-car part")
    ap.add_argument(
        "--screen-size",
        help="simulator screen WxH (default: the model's input size, as `deepracing demo`; 1280x720 adds the "
        "agent's downscale and a bigger render to the loop)",
    )
    args = ap.parse_args()
    from inference_server.cpu_support import cpu_support

    print(
        f"bench_loop: {os.cpu_count()} CPU core(s), {cpu_support().describe()}, load average "
        f"{os.getloadavg()[0]:.1f}; baseline: the same loop on --accel {args.baseline_accel}, in this run"
    )
    ok = True
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        for name in [] if args.skip_loop else args.configs:
            ckpt, origin = checkpoint_for(name, Path(tmp))
            r = run_loop(name, ckpt, args.seconds, args.warm, Path(tmp), args.accel, args.screen_size, args.threads)
            base = None
            if not args.no_baseline and (args.accel or "auto") != args.baseline_accel:
                base = run_loop(
                    name, ckpt, args.seconds, args.warm, Path(tmp), args.baseline_accel, args.screen_size, args.threads
                )
            ok &= report(name, origin, r, base, args.baseline_accel)
        if not args.skip_cars:
            from bench_server import open_session, run_cars, start_server, wait_ready

            from launcher.ports import free_port

            for name in args.configs:
                ckpt, origin = checkpoint_for(name, Path(tmp))
                port = free_port()
                proc = start_server(ckpt, port, args.accel or "auto", args.cars_threads)
                sess = None
                try:
                    sess = open_session(port, proc)  # retried until the server listens
                    wait_ready(sess, f"bench{port}", proc)
                    res = run_cars(sess, args.cars, 60.0, min(args.seconds, 10.0))
                    rates = [v["rate_hz"] for v in res.values()]
                    lat = np.concatenate([v["lat"] for v in res.values()])
                    print(
                        f"{name:12s} {args.cars} cars on one server: per-car prediction rate min {min(rates):.1f} Hz,"
                        f" mean {np.mean(rates):.1f} Hz (target ≥ 30: {'met' if min(rates) >= 30 else 'MISSED'}); "
                        f"capture → prediction p50 {pct(lat, 50):.2f} ms p99 {pct(lat, 99):.2f} ms"
                    )
                    ok &= min(rates) >= 30
                finally:
                    if sess is not None:
                        sess.close()
                    proc.terminate()
                    proc.wait(timeout=15)
    print("all targets met" if ok else "some targets missed (see above)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
