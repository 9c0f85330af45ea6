"""Labelling speed: a 10-minute 60 Hz simulator recording (made with `deepracing collect`) → dataset.

The requirement is under one minute here. The baseline measured in the same run is a per-frame
(unvectorised) labeller — one spline evaluation, one slerp and one Bézier fit per frame — timed on
a slice of the same frames and scaled to the whole recording.
Run: .venv/bin/python benchmarks/bench_label.py [--minutes 10] [--keep DIR]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from protocol import bezier
from training.collect import CollectConfig, collect
from training.label import _telemetry_arrays, label, split_segments


def per_frame_baseline(recording: Path, frames: int, horizon: float = 1.4, k: int = 60) -> tuple[float, float]:
    """Seconds per frame of a straightforward loop labeller (per-frame spline/slerp/fit calls), and of
    the vectorised label math (training.label.label_segment + one batched fit) on the same segment."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, Slerp

    from protocol.recording import open_recording
    from training.label import label_segment

    rec = open_recording(recording)
    seg = max(split_segments(_telemetry_arrays(rec)), key=lambda s: len(s.t))
    spline = CubicSpline(seg.t, seg.position, axis=0)
    f = seg.forward
    left = -seg.right
    up = np.cross(f, left)
    slerp = Slerp(seg.t, Rotation.from_matrix(np.stack([f, left, up], axis=2)))
    times = np.linspace(seg.t[0], seg.t[-1] - horizon, frames)
    t0 = time.perf_counter()
    for t in times:
        r = slerp([t]).as_matrix()[0]
        fut = np.array([spline(t + dt) for dt in np.linspace(0, horizon, k)])
        rel = fut - spline(t)
        pos = np.stack([rel @ r[:, 0], rel @ r[:, 1]], -1)
        bezier.fit(pos, 7)
    loop = (time.perf_counter() - t0) / frames
    many = np.linspace(seg.t[0], seg.t[-1] - horizon, min(len(seg.t) // 2, 20000))
    t0 = time.perf_counter()
    out = label_segment(seg.t, seg.position, seg.forward, seg.right, seg.controls, many, horizon, k)
    bezier.fit(out["positions"].astype(np.float64), 7)
    return loop, (time.perf_counter() - t0) / len(many)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--keep", type=Path, default=Path("runs/bench/label"), help="reuse/keep the recording here")
    args = ap.parse_args()
    rec_dir = args.keep / f"rec-{args.minutes:g}min"
    recs = sorted(rec_dir.glob("*.mcap"))
    if not recs:
        t = time.perf_counter()
        collect(CollectConfig(out=rec_dir, sessions=1, seconds=args.minutes * 60, frame_rate=60.0, seed=42,
                              perturb_every_s=20.0, progress=False))  # fmt: skip
        print(f"collect: {args.minutes:g} min at 60 Hz in {time.perf_counter() - t:.1f} s")
        recs = sorted(rec_dir.glob("*.mcap"))
    out = Path(tempfile.mkdtemp(prefix="bench_label_"))
    try:
        t = time.perf_counter()
        manifest = label(recs, out / "ds", progress=False, val_fraction=0)
        wall = time.perf_counter() - t
        n = manifest["num_frames"]
        base, vec = per_frame_baseline(recs[0], 300)
        print(f"label: {n} labelled frames of a {args.minutes:g}-minute 60 Hz recording in {wall:.1f} s "
              f"({n / wall:.0f} frames/s; requirement < 60 s for 10 min)")  # fmt: skip
        print(f"label math: per-frame loop (baseline) {base * 1e3:.3f} ms/frame, vectorised {vec * 1e3:.4f} ms/frame "
              f"→ {base / vec:.0f}× (the rest of the wall time is reading the MCAP file)")  # fmt: skip
        print(
            f"whole recording: baseline math alone would take {base * n:.1f} s, the full vectorised label {wall:.1f} s"
        )
    finally:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
