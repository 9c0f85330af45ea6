"""Capture-agent benchmark: the agent as a real process against a 60 Hz screen + game telemetry.

    .venv/bin/python benchmarks/bench_agent.py [--seconds 600] [--source sim|synthetic] [--quick]
        [--peer-seconds S] [--no-peer]

1. micro (in this process, same run): the 1280×720 → 200×66 downscale — cv2 INTER_AREA directly
   (the baseline: what a competent peer calls) vs our fast area plan; image ring insert vs the
   baseline a peer writes, a preallocated numpy ring with per-slot stamps (the paper's 707 µs insert,
   another machine and another buffer, is printed as context only); frame encode.
2. end to end (real processes): the simulator (``deepracing sim --driver expert --realtime
   --screen … --udp …``; or, with ``--source synthetic``, a 60 Hz ScreenBuffer writer plus the real
   F1 25 capture looped into the UDP port) → ``deepracing agent --record`` → a Zenoh subscriber
   here. At the end the agent gets SIGINT, prints its final counters and closes the recording,
   which is read back and reconciled:
   * telemetry datagrams lost between the socket and the recording (must be 0),
   * frames dropped (source frames the agent missed + recording drops; must be ≤ 0.1 %),
   * ring-buffer insert p99 inside the agent (≤ 20 µs), capture → publish p99 (≤ 2 ms).
   Baseline for capture → publish, against the same screen in the same run (for --peer-seconds,
   after the agent): a competent peer's capture process — poll the screen's frame counter, copy the
   frame (``ScreenBuffer.read``), ``cv2.resize`` INTER_AREA to 200×66, store it in a numpy ring,
   ``encode_frame`` and put it through a default Zenoh publisher (FIFO, no express) to the same
   subscriber here — timed from the same capture stamp (the new counter seen) to the put returning.
Every ratio printed is to a baseline measured in this run; targets are stated as targets.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_server import open_session  # noqa: E402  (retried until the process listens)

from launcher.ports import free_port  # noqa: E402

CAPTURE = ROOT / ".." / "shared" / "data" / "captures" / "f1-25-catalunya.pcap"
PAPER_INSERT_US = 707.0
TARGET_C2P_MS = 2.0
TARGET_INSERT_US = 20.0
TARGET_FRAME_DROP = 0.001

PEER = r"""
import json, sys, time
import cv2
import numpy as np
import zenoh
from protocol import keys
from protocol.frame_codec import encode_frame
from protocol.messages import FrameMeta
from protocol.shm import ScreenBuffer
from protocol.zenoh_config import ZenohSettings
inst, port, seconds, threads = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
if threads:
    cv2.setNumThreads(threads)
buf = ScreenBuffer(inst)
conf = ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"]).to_json5()
session = zenoh.open(zenoh.Config.from_json5(conf))
pub = session.declare_publisher(keys.frame("0"))  # the defaults: FIFO, congestion control DROP, batching
ring = np.zeros((16, 66, 200, 3), np.uint8)
stamps = np.zeros(16, np.int64)
print("ready", flush=True)
time.sleep(1.0)  # let the subscriber connect
lat, n, skipped, last = [], 0, 0, buf.frame_counter
t_end = time.monotonic() + seconds
while time.monotonic() < t_end and len(lat) < 200_000:
    counter = buf.frame_counter
    if counter == last:
        time.sleep(0.0005)
        continue
    t_cap = time.monotonic_ns()
    shot = buf.read()
    skipped += max(0, shot.frame_counter - last - 1) if last else 0
    last = shot.frame_counter
    small = cv2.resize(shot.image, (200, 66), interpolation=cv2.INTER_AREA)
    ring[n % 16] = small
    stamps[n % 16] = t_cap
    meta = FrameMeta(car_id="0", frame_id=n, capture_time_ns=t_cap, width=200, height=66)
    pub.put(encode_frame(meta, small))
    lat.append(time.monotonic_ns() - t_cap)
    n += 1
a = np.array(lat) / 1e6
q = dict(zip(("p50", "p90", "p99"), np.percentile(a, [50, 90, 99]).tolist())) if a.size else {}
print(json.dumps({"frames": n, "skipped": skipped, "capture_to_publish_ms": {**q, "max": float(a.max()) if a.size else None}}))
session.close()
"""

WRITER = r"""
import sys, time
import numpy as np
from protocol.shm import ScreenBuffer
inst, w, h, seconds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
buf = ScreenBuffer(inst, w, h, create=True)
y, x = np.mgrid[0:h, 0:w]
img = np.stack([(x * 255 // w), (y * 255 // h), ((x + y) % 64) * 4], -1).astype(np.uint8)
period = 1 / 60
t0 = time.monotonic(); n = 0
stop = []
import signal
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
print("ready", flush=True)
while time.monotonic() - t0 < seconds and not stop:
    img[:8, :8, 0] = n % 256
    buf.write(img, sim_time=n * period)
    n += 1
    left = t0 + n * period - time.monotonic()
    if left > 0:
        time.sleep(left)
print(n, flush=True)
buf.close()
"""


def pct(v, qs=(50, 99)) -> list[float]:
    return [float(x) for x in np.percentile(np.asarray(v), qs)]


def micro(n: int) -> dict:
    import cv2

    from capture_agent.config import AgentSettings
    from capture_agent.resize import AreaResizer
    from capture_agent.ring import FrameRing
    from protocol.frame_codec import encode_frame
    from protocol.messages import FrameMeta

    if threads := AgentSettings().resize_threads:  # resize with as many threads as the agent does
        cv2.setNumThreads(threads)
    rng = np.random.default_rng(0)
    h, w = 720, 1280
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 // w, y * 255 // h, ((x + y) % 64) * 4], -1).astype(np.uint8)
    img = np.clip(img.astype(int) + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
    fast = AreaResizer((w, h), (200, 66))

    def timed(fn, k=n):
        ts = []
        for _ in range(k):
            t = time.perf_counter_ns()
            fn()
            ts.append(time.perf_counter_ns() - t)
        return ts

    base = timed(lambda: cv2.resize(img, (200, 66), interpolation=cv2.INTER_AREA), max(50, n // 10))
    ours = timed(lambda: fast(img))
    ref = cv2.resize(img, (200, 66), interpolation=cv2.INTER_AREA)
    diff = np.abs(fast(img).astype(int) - ref.astype(int))
    ring = FrameRing(16, (66, 200, 3))
    small = fast(img)
    # the baseline a peer writes: a preallocated numpy ring of images with per-slot stamps
    p_img = np.zeros((16, 66, 200, 3), np.uint8)
    p_meta = np.zeros((16, 3), np.float64)
    k = [0]

    def peer_insert(image: np.ndarray) -> None:
        slot = k[0] % 16
        p_img[slot] = image
        p_meta[slot] = (1, 2, 0.5)
        k[0] += 1

    ins = timed(lambda: ring.insert(small, 1, 2, 0.5), n * 10)  # copying insert, warm cache
    peer_warm = timed(lambda: peer_insert(small), n * 10)
    cold, commit, peer_cold = [], [], []
    for _ in range(n):  # as in the agent: right after a full-size resize (cache cold)
        s2 = fast(img)
        t = time.perf_counter_ns()
        ring.insert(s2, 1, 2, 0.5)
        cold.append(time.perf_counter_ns() - t)
        s3 = cv2.resize(img, (200, 66), interpolation=cv2.INTER_AREA)
        t = time.perf_counter_ns()
        peer_insert(s3)
        peer_cold.append(time.perf_counter_ns() - t)
        fast(img, ring.reserve())  # zero-copy: resize into the slot, then commit
        t = time.perf_counter_ns()
        ring.commit(1, 2, 0.5)
        commit.append(time.perf_counter_ns() - t)
    meta = FrameMeta(frame_id=1, capture_time_ns=1, width=200, height=66)
    enc = timed(lambda: encode_frame(meta, small), n)
    return {
        "resize_inter_area_us": [v / 1e3 for v in pct(base)],
        "resize_fast_us": [v / 1e3 for v in pct(ours)],
        "resize_fast_vs_area_mean_abs_diff": float(diff.mean()),
        "resize_fast_vs_area_max_abs_diff": int(diff.max()),
        "ring_insert_us": [v / 1e3 for v in pct(ins)],
        "peer_ring_insert_us": [v / 1e3 for v in pct(peer_warm)],
        "peer_ring_insert_after_resize_us": [v / 1e3 for v in pct(peer_cold)],
        "ring_insert_after_resize_us": [v / 1e3 for v in pct(cold)],
        "ring_commit_us": [v / 1e3 for v in pct(commit)],
        "encode_frame_us": [v / 1e3 for v in pct(enc)],
        "plan": fast.describe(),
    }


def run_peer(inst: str, seconds: float, env: dict) -> dict:
    """The baseline capture process (PEER) against screen ``inst`` for ``seconds``, its frames to a subscriber here."""
    from capture_agent.config import AgentSettings
    from protocol import keys
    from protocol.frame_codec import decode_frame

    port = free_port()
    threads = AgentSettings().resize_threads or 0  # resize with as many threads as the agent does
    proc = subprocess.Popen(
        [sys.executable, "-c", PEER, inst, str(port), str(seconds), str(threads)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    ages: list[int] = []
    try:
        if proc.stdout.readline().strip() != "ready":
            raise SystemExit("the baseline capture process failed:\n" + proc.stderr.read())
        session = open_session(port, proc)

        def on_frame(sample) -> None:
            if len(ages) < 200_000:
                ages.append(time.monotonic_ns() - decode_frame(sample.payload.to_bytes()).meta.capture_time_ns)

        sub = session.declare_subscriber(keys.frame("0"), on_frame)
        out, err = proc.communicate(timeout=seconds + 60)
        sub.undeclare()
        session.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = out.strip().splitlines()
    if proc.returncode != 0 or not lines:
        raise SystemExit("the baseline capture process failed:\n" + err[-2000:])
    res = json.loads(lines[-1])
    res["subscriber_frame_age_ms"] = [v / 1e6 for v in pct(ages, (50, 99))] if ages else None
    res["frames_received_by_subscriber"] = len(ages)
    return res


def end_to_end(
    seconds: float, source: str, width: int, height: int, priority: str = "normal", peer_seconds: float = 0.0
) -> dict:
    """The agent end to end (see the module doc); every process it started is killed if it fails."""
    started: list[subprocess.Popen] = []
    try:
        return _end_to_end(seconds, source, width, height, priority, peer_seconds, started)
    finally:
        for p in started:
            if p.poll() is None:
                p.kill()
                p.wait()


def _end_to_end(
    seconds: float, source: str, width: int, height: int, priority: str, peer_seconds: float, started: list
) -> dict:
    from protocol import keys
    from protocol.frame_codec import decode_frame
    from protocol.recording import open_recording

    inst = "bench" + uuid.uuid4().hex[:8]
    udp, zport = free_port(socket.SOCK_DGRAM), free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-agent-"))
    rec_path = tmp / "bench.mcap"
    py = sys.executable
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    feeders: list[subprocess.Popen] = []
    sent_info: dict = {}
    if source == "sim":
        sim = subprocess.Popen(
            [py, "-m", "launcher.main", "sim", "--driver", "expert", "--realtime", "--screen", inst,
             "--screen-size", f"{width}x{height}", "--udp", f"127.0.0.1:{udp}", "--laps", "1000",
             "--max-time", str(seconds + 60 + peer_seconds), "--no-progress"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        feeders.append(sim)
        started.append(sim)
    else:
        writer = subprocess.Popen(
            [py, "-c", WRITER, inst, str(width), str(height), str(seconds + 30 + peer_seconds)],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        started.append(writer)
        assert writer.stdout.readline().strip() == "ready"
        feeders.append(writer)
        if not CAPTURE.is_file():
            raise SystemExit(f"synthetic source needs {CAPTURE}")
    # wait for the screen to exist
    from protocol.shm import ScreenBuffer

    deadline = time.monotonic() + 60
    screen = None
    while screen is None and time.monotonic() < deadline:
        try:
            screen = ScreenBuffer(inst)
        except FileNotFoundError:
            time.sleep(0.1)
    if screen is None:
        raise SystemExit("the screen never appeared: " + (feeders[0].stderr.read() if feeders[0].stderr else ""))

    agent = subprocess.Popen(
        [py, "-m", "launcher.main", "agent", "--frame-source", f"sim:{inst}", "--udp-host", "127.0.0.1",
         "--udp-port", str(udp), "--record", str(rec_path), "--listen", f"tcp/127.0.0.1:{zport}",
         "--status-interval", "30", "--priority", priority],
        stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    started.append(agent)
    log: list[str] = []
    threading.Thread(target=lambda: log.extend(iter(agent.stderr.readline, "")), daemon=True).start()
    session = open_session(zport, agent)
    ages: list[int] = []
    got = {"frames": 0}

    def on_frame(sample) -> None:
        f = decode_frame(sample.payload.to_bytes())
        ages.append(time.monotonic_ns() - f.meta.capture_time_ns)
        got["frames"] += 1

    sub = session.declare_subscriber(keys.frame("0"), on_frame)
    sender = None
    if source == "synthetic":
        loops = int(seconds // 19) + 2
        sender = subprocess.Popen(
            [py, "-m", "capture_agent.telemetry.replay", str(CAPTURE), "--port", str(udp), "--loops", str(loops)],
            stdout=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        started.append(sender)
    from tqdm import tqdm

    counter0 = screen.frame_counter
    t_start = time.monotonic()
    with tqdm(total=int(seconds), unit="s", desc=f"agent vs {source}", disable=None) as bar:
        while (el := time.monotonic() - t_start) < seconds:
            time.sleep(1.0)
            bar.n = int(el)
            bar.set_postfix(frames=got["frames"])
            bar.refresh()
            if agent.poll() is not None:
                break
    counter1 = screen.frame_counter
    if sender is not None:
        sender.send_signal(signal.SIGINT)
    agent.send_signal(signal.SIGINT)
    agent.wait(60)
    time.sleep(0.3)
    sub.undeclare()
    session.close()
    if sender is not None:
        try:
            out, _ = sender.communicate(timeout=10)
            sent_info = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        except (subprocess.TimeoutExpired, json.JSONDecodeError, IndexError):
            sender.kill()
    peer = run_peer(inst, peer_seconds, env) if peer_seconds > 0 else None
    for p in feeders:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
    screen.close()
    finals = [line for line in log if line.startswith("final: ")]
    if agent.returncode != 0 or not finals:
        raise SystemExit("agent failed:\n" + "".join(log[-20:]))
    final = json.loads(finals[-1][len("final: ") :])
    rec = open_recording(rec_path)
    counts = rec.counts()
    rec_frames = counts.get("frame", 0)
    rec_dgrams = counts.get("telemetry/raw", 0)
    rec_path.unlink()
    tmp.rmdir()
    source_frames = final["frames"] + final["frames_skipped"]
    return {
        "seconds": seconds,
        "source": source,
        "screen_frames_during_run": counter1 - counter0,
        "agent_frames": final["frames"],
        "frames_skipped_at_source": final["frames_skipped"],
        "frames_recorded": rec_frames,
        "frames_recording_dropped": final["recording"]["frame"]["dropped"],
        "frame_drop_ratio": (final["frames_skipped"] + final["recording"]["frame"]["dropped"]) / max(1, source_frames),
        "frames_received_by_subscriber": got["frames"],
        "datagrams_sent": sent_info.get("sent"),
        "datagrams_received": final["datagrams"],
        "kernel_drops": final["kernel_drops"],
        "datagrams_garbage": final["garbage"],
        "datagrams_decoded": final["decoded"],
        "datagrams_recorded": rec_dgrams,
        "datagrams_lost_socket_to_recording": final["decoded"] - rec_dgrams,
        "ring_insert_ms": final["ring_insert_ms"],
        "capture_to_publish_ms": final["capture_to_publish_ms"],
        "subscriber_frame_age_ms": [v / 1e6 for v in pct(ages, (50, 99))] if ages else None,
        "sync_slope": final["sync_slope"],
        "sync_residual_p99_ms": final["sync_residual_p99_ms"],
        "sync_steps": final.get("sync_steps", 0),
        "peer": peer,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=600.0, help="end-to-end duration (default 10 minutes)")
    ap.add_argument("--source", choices=["sim", "synthetic"], default="sim")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--quick", action="store_true", help="30 s end to end, fewer micro repeats")
    ap.add_argument("--agent-priority", choices=["normal", "high"], default="normal", help="the agent's --priority")
    ap.add_argument(
        "--peer-seconds",
        type=float,
        default=None,
        help="the baseline capture process's duration, after the agent's (default: the agent's, at most 60 s)",
    )
    ap.add_argument("--no-peer", action="store_true", help="skip the capture → publish baseline")
    ap.add_argument("--json", type=Path, help="write all figures here")
    args = ap.parse_args()
    seconds = 30.0 if args.quick else args.seconds
    peer_seconds = 0.0 if args.no_peer else min(seconds, 60.0) if args.peer_seconds is None else args.peer_seconds

    m = micro(300 if args.quick else 2000)
    print("== micro (this process) ==")
    print(f"downscale 1280x720 → 200x66, plan: {m['plan']}")
    b, o = m["resize_inter_area_us"], m["resize_fast_us"]
    print(f"  cv2 INTER_AREA (baseline)  p50 {b[0]:8.1f} µs  p99 {b[1]:8.1f} µs")
    print(f"  fast area plan (ours)      p50 {o[0]:8.1f} µs  p99 {o[1]:8.1f} µs   ×{b[0] / o[0]:.1f} faster (p50)")
    print(
        f"  quality vs INTER_AREA: mean |Δ| {m['resize_fast_vs_area_mean_abs_diff']:.2f}, max {m['resize_fast_vs_area_max_abs_diff']} grey levels"
    )
    r, pw = m["ring_insert_us"], m["peer_ring_insert_us"]
    print("ring insert 66x200x3, warm cache:")
    print(f"  numpy ring (baseline)     p50 {pw[0]:8.2f} µs  p99 {pw[1]:8.2f} µs")
    print(
        f"  FrameRing.insert (copy)   p50 {r[0]:8.2f} µs  p99 {r[1]:8.2f} µs   ×{pw[0] / r[0]:.2f} (p50), ×{pw[1] / r[1]:.2f} (p99)"
    )
    pc, r = m["peer_ring_insert_after_resize_us"], m["ring_insert_after_resize_us"]
    print("ring insert right after a resize (cache-cold slot), as in a capture loop:")
    print(f"  numpy ring (baseline)     p50 {pc[0]:8.2f} µs  p99 {pc[1]:8.2f} µs")
    print(
        f"  FrameRing.insert (copy)   p50 {r[0]:8.2f} µs  p99 {r[1]:8.2f} µs   ×{pc[0] / r[0]:.2f} (p50), ×{pc[1] / r[1]:.2f} (p99)"
    )
    r = m["ring_commit_us"]
    print(
        f"  zero-copy commit (agent)  p50 {r[0]:8.2f} µs  p99 {r[1]:8.2f} µs   ×{pc[0] / r[0]:.1f} (p50), ×{pc[1] / r[1]:.1f} (p99)"
    )
    print(f"  context, not a baseline: the paper's image buffer insert {PAPER_INSERT_US:.0f} µs (GTX 1080Ti host)")
    e = m["encode_frame_us"]
    print(f"frame_codec encode          p50 {e[0]:8.2f} µs  p99 {e[1]:8.2f} µs")

    r2 = end_to_end(seconds, args.source, args.width, args.height, args.agent_priority, peer_seconds)
    print(
        f"== end to end: {r2['source']} {args.width}x{args.height} @60 Hz for {seconds:.0f} s, agent priority {args.agent_priority} =="
    )
    print(
        f"frames: screen wrote {r2['screen_frames_during_run']}, agent captured {r2['agent_frames']}, "
        f"skipped {r2['frames_skipped_at_source']}, recorded {r2['frames_recorded']} "
        f"(recording dropped {r2['frames_recording_dropped']}), subscriber got {r2['frames_received_by_subscriber']}"
    )
    drop = r2["frame_drop_ratio"]
    print(
        f"  frame drop ratio {drop * 100:.3f} %  (target ≤ {TARGET_FRAME_DROP * 100:.1f} %: {'PASS' if drop <= TARGET_FRAME_DROP else 'FAIL'})"
    )
    lost = r2["datagrams_lost_socket_to_recording"]
    print(
        f"datagrams: sent {r2['datagrams_sent']}, socket got {r2['datagrams_received']} (kernel drops {r2['kernel_drops']}), "
        f"decoded {r2['datagrams_decoded']}, garbage {r2['datagrams_garbage']}, recorded {r2['datagrams_recorded']}"
    )
    print(f"  lost between socket and recording: {lost}  (target 0: {'PASS' if lost == 0 else 'FAIL'})")
    ins = r2["ring_insert_ms"]
    ins99 = ins.get("p99", float("nan")) * 1e3
    print(
        f"ring insert (zero-copy commit) in the agent: p50 {ins.get('p50', float('nan')) * 1e3:.2f} µs  p99 {ins99:.2f} µs  "
        f"(target ≤ {TARGET_INSERT_US:.0f} µs: {'PASS' if ins99 <= TARGET_INSERT_US else 'FAIL'}; context: the paper's {PAPER_INSERT_US:.0f} µs)"
    )
    c = r2["capture_to_publish_ms"]
    print(
        f"capture → publish: p50 {c.get('p50', float('nan')):.3f} ms  p90 {c.get('p90', float('nan')):.3f} ms  "
        f"p99 {c.get('p99', float('nan')):.3f} ms  max {c.get('max', float('nan')):.2f} ms  "
        f"(target ≤ {TARGET_C2P_MS:.0f} ms p99: {'PASS' if c.get('p99', 1e9) <= TARGET_C2P_MS else 'FAIL'})"
    )
    if r2["subscriber_frame_age_ms"]:
        a = r2["subscriber_frame_age_ms"]
        print(f"frame age at the Zenoh subscriber: p50 {a[0]:.3f} ms  p99 {a[1]:.3f} ms")
    if (peer := r2["peer"]) is not None:
        pc = peer["capture_to_publish_ms"]
        print(
            f"capture → publish baseline, same screen, this run ({peer_seconds:.0f} s after the agent; copy + INTER_AREA + numpy ring + "
            f"default Zenoh publisher): p50 {pc.get('p50', float('nan')):.3f} ms  p90 {pc.get('p90', float('nan')):.3f} ms  "
            f"p99 {pc.get('p99', float('nan')):.3f} ms  max {pc.get('max') or float('nan'):.2f} ms; "
            f"{peer['frames']} frames, {peer['skipped']} skipped"
        )
        print(
            f"capture → publish speed-up over the baseline: p50 ×{pc.get('p50', float('nan')) / c.get('p50', float('nan')):.2f}, "
            f"p99 ×{pc.get('p99', float('nan')) / c.get('p99', float('nan')):.2f}"
        )
        if peer["subscriber_frame_age_ms"]:
            a = peer["subscriber_frame_age_ms"]
            print(f"baseline frame age at the Zenoh subscriber: p50 {a[0]:.3f} ms  p99 {a[1]:.3f} ms")
    if r2["sync_slope"] is not None:
        print(
            f"clock sync: slope {r2['sync_slope']:.7f}, residual p99 {r2['sync_residual_p99_ms']:.3f} ms, "
            f"{r2['sync_steps']} step(s) of the game clock absorbed"
        )
    if args.json:
        args.json.write_text(json.dumps({"micro": m, "end_to_end": r2}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
