"""Per-prediction cost of the in-process closed loop (``evaluate-closedloop``, ``dagger``): the
model on the whole C-frame window every frame (the baseline, as before 2026-12-17) against
``evaluation.closedloop.FeatureWindow``, which encodes each frame once. Same model, same frames,
same thread count, measured in the same run; the outputs are checked to agree.
Run: .venv/bin/python benchmarks/bench_closedloop_window.py [--model NAME|CKPT] [--frames N] [--threads T]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from evaluation.closedloop import FeatureWindow
from inference_server.models.registry import build_model, default_metadata, load_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="bezier_no3d", help="a configuration name (random weights) or a checkpoint")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    path = Path(args.model)
    model = load_checkpoint(path) if path.is_file() else build_model(default_metadata(args.model)).eval()
    md = model.metadata
    c = md.context_length
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (args.frames, md.image_height, md.image_width, 3), dtype=np.uint8)
    whole_ms, cached_ms, worst = [], [], 0.0
    window, seen = FeatureWindow(model, c), []
    for image in images:
        seen = [*seen, image][-c:]
        x = torch.from_numpy(np.stack([seen[0]] * (c - len(seen)) + seen)[None])
        t0 = time.perf_counter()
        with torch.no_grad():
            want = model(model.normalise(x))[0].numpy()
        t1 = time.perf_counter()
        window.add(image)
        got = window.predict()
        t2 = time.perf_counter()
        whole_ms.append((t1 - t0) * 1e3)
        cached_ms.append((t2 - t1) * 1e3)
        worst = max(worst, float(np.abs(got - want).max()))
    skip = min(10, args.frames // 4)  # warm-up
    a, b = statistics.median(whole_ms[skip:]), statistics.median(cached_ms[skip:])
    print(f"model {args.model} (C = {c}), {args.frames} frames, {args.threads} thread(s)")
    print(f"  whole window per prediction (baseline): p50 {a:.1f} ms")
    print(f"  FeatureWindow per prediction:           p50 {b:.1f} ms")
    print(f"  speed-up {a / b:.2f}x; largest output difference {worst:.2e}")


if __name__ == "__main__":
    main()
