"""Render cost of the varied looks against the plain look, per frame, on the same states.

    .venv/bin/python benchmarks/bench_looks.py [--track builtin] [--seeds 6] [--frames 240]

States from an expert drive (every 6th frame); for each state every renderer draws it in turn (the
plain look, then the varied look of each seed), so load hits them alike. CPU time (process_time),
median per renderer; the ratio is the mean of the varied medians over the plain median. Target
(issue 15): < 1.3 at 200×66.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from simulator.expert import ExpertDriver
from simulator.looks import varied_look
from simulator.render import CameraConfig, LookConfig, Renderer
from simulator.world import SimConfig, Simulator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="builtin", help="track to drive (default builtin)")
    ap.add_argument("--seeds", type=int, default=6, help="varied looks 0..N-1 (default 6)")
    ap.add_argument("--frames", type=int, default=240, help="states rendered at 200×66 (a third at 1280×720)")
    args = ap.parse_args()

    sim = Simulator(SimConfig(track=args.track), seed=1)
    ex = ExpertDriver(sim.track, sim.config.vehicle)
    st, states = sim.state, []
    for _ in range(args.frames):
        st = sim.step(*ex.control(st), frames=6)
        states.append(st)
    out = {}
    for w, h in ((200, 66), (1280, 720)):
        cam = CameraConfig(width=w, height=h)
        rs = {"plain": Renderer(sim.track, cam, LookConfig(), seed=1)}
        rs |= {f"varied{s}": Renderer(sim.track, cam, varied_look(s), seed=1) for s in range(args.seeds)}
        ms: dict[str, list[float]] = {k: [] for k in rs}
        for state in states if w < 400 else states[::3]:
            for k, r in rs.items():
                t0 = time.process_time()
                r.render(state)
                ms[k].append((time.process_time() - t0) * 1e3)
        med = {k: float(np.median(v)) for k, v in ms.items()}
        var = [med[f"varied{s}"] for s in range(args.seeds)]
        out[f"{w}x{h}"] = {
            "plain_ms": round(med["plain"], 3),
            "varied_mean_ms": round(float(np.mean(var)), 3),
            "varied_max_ms": round(max(var), 3),
            "varied_over_plain": round(float(np.mean(var)) / med["plain"], 3),
        }
        r = out[f"{w}x{h}"]
        print(
            f"{w}×{h}: plain {r['plain_ms']:.2f} ms, varied mean {r['varied_mean_ms']:.2f} ms "
            f"(max {r['varied_max_ms']:.2f}) = {r['varied_over_plain']:.2f}× plain"
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
