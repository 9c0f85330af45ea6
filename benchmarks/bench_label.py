"""Labelling speed: a 10-minute 60 Hz simulator recording (made with `deepracing collect`) → dataset.

The requirement is under one minute here. The label math (future positions and velocities in the
ego frame, controls, speed, degree-7 Bézier fit) is timed against two labellers a competent peer
writes with scipy, on the same segment and frames in the same run, each computing the same arrays:
* per frame (the reference implementation's shape): per frame one spline call for its whole
  horizon (60 times at once, positions and velocities), one Slerp call, one lstsq fit;
* whole segment: one spline call for every frame's horizon, one Slerp call for every frame, one
  lstsq call with every frame's trajectory as a right-hand side.
Run: .venv/bin/python benchmarks/bench_label.py [--minutes 10] [--keep DIR] [--frames 300]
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
from training.label import ego_rotations, label, split_segments, telemetry_arrays


def label_math(recording: Path, frames: int, horizon: float = 1.4, k: int = 60) -> dict[str, float]:
    """Seconds per frame of ours (training.label.label_segment + one batched fit) and of the two peers."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Slerp

    from protocol.recording import open_recording
    from training.label import label_segment

    rec = open_recording(recording)
    seg = max(split_segments(telemetry_arrays(rec)), key=lambda s: len(s.t))
    dts = np.linspace(0.0, horizon, k)
    A = np.asarray(bezier.bernstein_matrix(k, 7))

    def per_frame(times: np.ndarray) -> np.ndarray:
        spline = CubicSpline(seg.t, seg.position, axis=0)
        slerp = Slerp(seg.t, ego_rotations(seg.forward, seg.right))
        out = np.empty((len(times), 8, 2))
        for j, t in enumerate(times):
            r = slerp([t]).as_matrix()[0][:, :2]
            fut = spline(t + dts)  # the whole horizon in one call
            pos = (fut - spline(t)) @ r
            _vel = spline(t + dts, 1) @ r
            _ctrl = [np.interp(t, seg.t, seg.controls[:, c]) for c in range(3)]
            _speed = np.linalg.norm(spline(t, 1))
            out[j] = np.linalg.lstsq(A, pos, rcond=None)[0]
        return out

    def whole_segment(times: np.ndarray) -> np.ndarray:
        spline = CubicSpline(seg.t, seg.position, axis=0)
        axes = Slerp(seg.t, ego_rotations(seg.forward, seg.right))(times).as_matrix()[:, :, :2]
        tt = (times[:, None] + dts[None, :]).ravel()
        rel = spline(tt).reshape(len(times), k, 3) - spline(times)[:, None, :]
        pos = np.einsum("nkd,nde->nke", rel, axes)
        _vel = np.einsum("nkd,nde->nke", spline(tt, 1).reshape(len(times), k, 3), axes)
        _ctrl = np.stack([np.interp(times, seg.t, seg.controls[:, c]) for c in range(3)], axis=1)
        _speed = np.linalg.norm(spline(times, 1), axis=1)
        rhs = pos.transpose(1, 0, 2).reshape(k, -1)
        return np.linalg.lstsq(A, rhs, rcond=None)[0].reshape(8, len(times), 2).transpose(1, 0, 2)

    def ours(times: np.ndarray) -> np.ndarray:
        out = label_segment(seg.t, seg.position, seg.forward, seg.right, seg.controls, times, horizon, k)
        return bezier.fit(out["positions"].astype(np.float64), 7)

    few = np.linspace(seg.t[0], seg.t[-1] - horizon, frames)
    many = np.linspace(seg.t[0], seg.t[-1] - horizon, min(len(seg.t) // 2, 20000))
    # the same control points from all three (the rotation interpolators differ slightly: Slerp vs RotationSpline)
    diff = max(np.abs(per_frame(few[:50]) - ours(few[:50])).max(), np.abs(whole_segment(few) - ours(few)).max())

    def per_frame_s(fn, times: np.ndarray, repeat: int = 3) -> float:
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn(times)
            best = min(best, time.perf_counter() - t0)
        return best / len(times)

    return {
        "ours": per_frame_s(ours, many),
        "whole_segment": per_frame_s(whole_segment, many),
        "per_frame": per_frame_s(per_frame, few, 1),
        "frames_many": len(many),
        "frames_few": frames,
        "max_diff_m": float(diff),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--keep", type=Path, default=Path("runs/bench/label"), help="reuse/keep the recording here")
    ap.add_argument("--frames", type=int, default=300, help="frames timed through the per-frame peer")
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
        m = label_math(recs[0], args.frames)
        print(f"label: {n} labelled frames of a {args.minutes:g}-minute 60 Hz recording in {wall:.1f} s "
              f"({n / wall:.0f} frames/s; requirement < 60 s for 10 min)")  # fmt: skip
        o, w, f = m["ours"], m["whole_segment"], m["per_frame"]
        print(f"label math per frame (same segment, same run; control points agree within {m['max_diff_m']:.1e} m):")
        print(f"  ours (label_segment + 1 batched fit)       {o * 1e6:9.2f} µs/frame  ({m['frames_many']} frames)")
        print(f"  peer, whole segment (1 spline/Slerp/lstsq)  {w * 1e6:9.2f} µs/frame  → ours ×{w / o:.2f}")
        print(f"  peer, per frame (horizon in 1 spline call)  {f * 1e6:9.2f} µs/frame  → ours ×{f / o:.1f} "
              f"({m['frames_few']} frames)")  # fmt: skip
        print(
            f"whole recording: the label math takes {o * n:.2f} s of the {wall:.1f} s (whole-segment peer {w * n:.2f} s, "
            f"per-frame peer {f * n:.1f} s); the rest is reading the MCAP file and resizing frames"
        )
    finally:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
