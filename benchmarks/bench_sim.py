"""Simulator benchmark: lockstep headless speed with 200×66 rendering, and real-time mode at 60 Hz
rendering 1280×720 into the shared-memory screen (late frames).

    .venv/bin/python benchmarks/bench_sim.py [--track builtin] [--seconds 60] [--realtime-seconds 20]

Targets (issue 3): lockstep ≥ 10× real time with 200×66 rendering; real time ≤ 1 % late frames at
1280×720. Baseline in the same run: physics + expert only (no rendering), so the ratio shows what
rendering costs. Numbers on a shared machine are noisy; rerun on a quiet one.
"""

from __future__ import annotations

import argparse
import json
import socket
import time
import uuid

import numpy as np

from simulator.expert import ExpertDriver
from simulator.runner import RunOptions, run
from simulator.world import SimConfig, Simulator


def _lockstep(track: str, seconds: float, render: tuple[int, int] | None, frames_per_step: int) -> dict:
    """Expert in lockstep: every step holds its command ``frames_per_step`` frames, then renders one
    frame (what a model would see), as ``deepracing sim --lockstep`` does."""
    sim = Simulator(SimConfig(track=track), seed=0)
    ex = ExpertDriver(sim.track, sim.config.vehicle)
    st = sim.state
    if render:
        sim.render(*render)  # build the renderer outside the timing
    render_ms = []
    c0 = time.process_time()
    t0 = time.perf_counter()
    while sim.time < seconds:
        st = sim.step(*ex.control(st), frames=frames_per_step)
        if render:
            r0 = time.perf_counter()
            sim.render(*render)
            render_ms.append((time.perf_counter() - r0) * 1e3)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    # CPU time too: on a shared machine the wall clock mostly measures the neighbours.
    out = {
        "sim_s": sim.time,
        "wall_s": wall,
        "x_realtime": sim.time / wall,
        "cpu_s": cpu,
        "x_realtime_cpu": sim.time / cpu,
    }
    if render_ms:
        out["render_ms_p50"] = float(np.percentile(render_ms, 50))
        out["render_ms_p99"] = float(np.percentile(render_ms, 99))
    return out


def _render_times(track: str, size: tuple[int, int], n: int = 200) -> dict:
    sim = Simulator(SimConfig(track=track), seed=0)
    ex = ExpertDriver(sim.track, sim.config.vehicle)
    st = sim.state
    sim.render(*size)
    ms = []
    for _ in range(n):
        st = sim.step(*ex.control(st), frames=3)
        r0 = time.perf_counter()
        sim.render(*size)
        ms.append((time.perf_counter() - r0) * 1e3)
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def _realtime(track: str, seconds: float) -> dict:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    inst = "bench-" + uuid.uuid4().hex[:8]
    res = run(
        RunOptions(
            track=track,
            driver="expert",
            laps=1000,
            realtime=True,
            max_time_s=seconds,
            screen=inst,
            screen_size=(1280, 720),
            udp=("127.0.0.1", sock.getsockname()[1]),
            progress=False,
        )
    )
    sock.close()
    s = res.report["summary"]
    return {
        "frames": s["frames"],
        "late_frames": s["late_frames"],
        "late_pct": 100.0 * s["late_frames"] / max(1, s["frames"]),
        "wall_s": s["wall_time_s"],
        "sim_s": s["sim_time_s"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="builtin")
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per lockstep run")
    ap.add_argument("--realtime-seconds", type=float, default=20.0)
    args = ap.parse_args()

    base = _lockstep(args.track, args.seconds, None, 1)
    every = _lockstep(args.track, args.seconds, (200, 66), 1)
    step3 = _lockstep(args.track, args.seconds, (200, 66), 3)
    r_small = _render_times(args.track, (200, 66))
    r_big = _render_times(args.track, (1280, 720))
    rt = _realtime(args.track, args.realtime_seconds)
    print(f"track {args.track}")
    for name, r in (
        ("baseline  physics + expert, no rendering          ", base),
        ("lockstep  200×66 rendered every 60 Hz frame        ", every),
        ("lockstep  3 frames per command, 200×66 per command ", step3),
    ):
        print(
            f"{name}: {r['x_realtime']:6.1f}× real time by the wall clock, {r['x_realtime_cpu']:6.1f}× per CPU second "
            f"({r['x_realtime_cpu'] / base['x_realtime_cpu']:.2f} of baseline; target ≥ 10×)"
        )
    print(f"render    200×66   p50 {r_small['p50_ms']:.2f} ms  p99 {r_small['p99_ms']:.2f} ms")
    print(f"render    1280×720 p50 {r_big['p50_ms']:.2f} ms  p99 {r_big['p99_ms']:.2f} ms (budget 16.7 ms at 60 Hz)")
    print(
        f"realtime  60 Hz, 1280×720 to shm + UDP, {rt['wall_s']:.1f} s: {rt['late_frames']} late of {rt['frames']} "
        f"frames = {rt['late_pct']:.2f} % (target ≤ 1 %); sim/wall = {rt['sim_s'] / rt['wall_s']:.3f}"
    )
    print(
        json.dumps(
            {
                "baseline": base,
                "lockstep_every_frame": every,
                "lockstep_3": step3,
                "render_200x66": r_small,
                "render_1280x720": r_big,
                "realtime": rt,
            }
        )
    )


if __name__ == "__main__":
    main()
