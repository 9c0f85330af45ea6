"""``deepracing label``: recordings (MCAP) → a labelled dataset (see training.dataset for the format).

Per frame, as the paper: its session time (FrameMeta.session_time when the agent stamped it, else an
offline robust clock fit of the recorded (receive time, session time) pairs — protocol.clock's
regression, shifted onto the least-delayed samples, minus the recording's display delay: see
``display_delay_s``); the ego pose at that time from a cubic spline
of positions and a rotation spline of orientations over session time; the poses over the next
``horizon_s`` seconds (by time, not packet count) at K uniform times, expressed in the ego frame at
the frame's time (x forward, y left: built from the forward and right vectors, left = −right, so
the game's handedness never enters); velocities in that frame; steering/throttle/brake at the
frame's time; and the least-squares Bézier fit of each label (protocol.bezier.fit). Everything is
vectorised over frames: one spline per telemetry segment, evaluated at all N×K times at once.

``retime_speed``: ``collect`` draws the expert's speed scale per session (0.8–1.0), so a model
learns to drive at about 0.9 of the expert's pace. The expert's profile at scale s is the full
profile times s along the same line, so the path it would have driven at scale S is the recorded
one sampled at S/s of the time: the labels span ``horizon_s · S/s`` of the recording and the
velocities are scaled by S/s. The frames are unchanged; what the model learns is where the car
would be at the target pace.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.errors import UsageError

GAP_S = 0.25  # a telemetry gap longer than this splits a recording into segments
# A jump of the car's position faster than this (+ JUMP_SLACK_M) also splits: the game puts the car on
# track (the real F1 25 capture jumps 185 m between two packets 48 ms apart at its start), and a
# spline through a jump rings for metres on both sides of it.
JUMP_SPEED_M_S = 150.0
JUMP_SLACK_M = 10.0


@dataclass
class PoseTrack:
    """Ego telemetry of one recording as arrays (sorted by session time, duplicates removed)."""

    t: np.ndarray  # (M,) session time s
    receive_ns: np.ndarray  # (M,) agent clock
    position: np.ndarray  # (M, 3) world
    forward: np.ndarray  # (M, 3) unit
    right: np.ndarray  # (M, 3) unit
    controls: np.ndarray  # (M, 3) steer (+left), throttle, brake
    session_uid: np.ndarray  # (M,)


def telemetry_arrays(rec) -> PoseTrack | None:
    """The ego pose track of a recording from its telemetry channel, or None where it has none."""
    rows = []
    for t in rec.telemetry():
        p, f, r = t.position, t.forward, t.right
        rows.append(
            (t.session_time, t.receive_time_ns, p.x, p.y, p.z, f.x, f.y, f.z, r.x, r.y, r.z,
             t.steer, t.throttle, t.brake, t.session_uid)
        )  # fmt: skip
    if not rows:
        return None
    a = np.array(rows, dtype=np.float64)
    recv = np.array([r[1] for r in rows], dtype=np.int64)
    uid = np.array([r[14] for r in rows], dtype=np.uint64)
    return PoseTrack(a[:, 0], recv, a[:, 2:5], a[:, 5:8], a[:, 8:11], a[:, 11:14], uid)


def _datagram_arrays(rec) -> PoseTrack | None:
    """Fallback for recordings without a telemetry channel: decode the game's motion packets."""
    try:
        from protocol import f1
        from protocol.f1.ego import EgoTracker
    except ImportError:
        return None
    tracker = EgoTracker()
    rows = []
    for recv, payload in rec.datagrams():
        pkt = f1.decode(payload)
        if isinstance(pkt, f1.Rejection):
            continue
        t = tracker.feed(pkt, recv)
        if t is None:
            continue
        p, f, r = t.position, t.forward, t.right
        rows.append((t.session_time, recv, p.x, p.y, p.z, f.x, f.y, f.z, r.x, r.y, r.z, t.steer, t.throttle, t.brake))
    if not rows:
        return None
    a = np.array(rows, dtype=np.float64)
    return PoseTrack(
        a[:, 0], a[:, 1].astype(np.int64), a[:, 2:5], a[:, 5:8], a[:, 8:11], a[:, 11:14], np.zeros(len(a), np.uint64)
    )


def _subset(track: PoseTrack, idx) -> PoseTrack:
    return PoseTrack(*(getattr(track, f)[idx] for f in PoseTrack.__dataclass_fields__))


def split_segments(track: PoseTrack) -> list[PoseTrack]:
    """Continuous runs in receive order (a reset, a new session or a gap ends one), each sorted by
    session time with the game's repeated session times removed."""
    order = np.argsort(track.receive_ns, kind="stable")
    tr = _subset(track, order)
    dt = np.diff(tr.t)
    jump = np.linalg.norm(np.diff(tr.position, axis=0), axis=1) > JUMP_SPEED_M_S * np.abs(dt) + JUMP_SLACK_M
    cut = np.flatnonzero((dt < -1e-6) | (dt > GAP_S) | jump | (tr.session_uid[1:] != tr.session_uid[:-1])) + 1
    bounds = np.concatenate([[0], cut, [len(tr.t)]])
    out = []
    for a, b in itertools.pairwise(bounds):
        seg = _subset(tr, slice(int(a), int(b)))
        o = np.argsort(seg.t, kind="stable")
        keep = np.ones(len(o), bool)
        keep[1:] = np.diff(seg.t[o]) > 1e-9  # the game repeats a session time across packets of one frame
        seg = _subset(seg, o[keep])
        if len(seg.t) >= 4:
            out.append(seg)
    return out


def clock_fit(track: PoseTrack) -> tuple[int, float, float]:
    """(reference ns, a, b): session_time ≈ a + b·(agent_ns − ref)/1e9 for one segment.

    protocol.clock's robust regression, then shifted onto the least-delayed samples (network delay
    only ever adds to receive times), as ClockSync's envelope mode does online.
    """
    from protocol.clock import robust_fit

    ref = int(track.receive_ns.min())
    x = (track.receive_ns - ref) / 1e9
    if x[-1] - x[0] < 0.05:
        return ref, float(np.max(track.t - x)), 1.0
    a, b, mask = robust_fit(x, track.t)
    a += float(np.quantile(track.t[mask] - (a + b * x[mask]), 0.9))
    return ref, a, b


def ego_rotations(forward: np.ndarray, right: np.ndarray):
    """Proper rotations whose columns are ego x (forward), ego y (left), and their cross product."""
    from scipy.spatial.transform import Rotation

    f = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    left = -right
    left = left - f * np.sum(left * f, axis=1, keepdims=True)  # re-orthogonalise quantised vectors
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    up = np.cross(f, left)
    return Rotation.from_matrix(np.stack([f, left, up], axis=2))


def label_segment(
    t: np.ndarray, pos: np.ndarray, fwd: np.ndarray, right: np.ndarray, controls: np.ndarray,
    frame_t: np.ndarray, horizon_s: float, num_points: int, time_scale: float = 1.0,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Labels for frames (times ``frame_t``, all inside [t0, t_end − horizon · time_scale]) from one
    continuous segment; ``time_scale`` > 1 reads the recording as driven that much faster."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import RotationSpline

    spline = CubicSpline(t, pos, axis=0)
    rots = RotationSpline(t, ego_rotations(fwd, right))
    ego = rots(frame_t).as_matrix()  # (N, 3, 3) columns: forward, left, up (world)
    axes = ego[:, :, :2]  # (N, 3, 2)
    times = frame_t[:, None] + np.linspace(0.0, horizon_s * time_scale, num_points)[None, :]  # (N, K)
    p = spline(times.ravel()).reshape(*times.shape, 3)
    v = spline(times.ravel(), 1).reshape(*times.shape, 3) * time_scale
    p0 = spline(frame_t)
    rel = p - p0[:, None, :]
    positions = np.einsum("nkd,nde->nke", rel, axes)
    velocities = np.einsum("nkd,nde->nke", v, axes)
    ctrl = np.stack([np.interp(frame_t, t, controls[:, j]) for j in range(3)], axis=1)
    speed = np.linalg.norm(spline(frame_t, 1), axis=1) * time_scale
    return {"positions": positions, "velocities": velocities, "controls": ctrl, "speed": speed}


def _resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    if img.shape[:2] == (h, w):
        return img
    import cv2

    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def display_delay_s(metadata: dict[str, str], path: Path | str = "recording") -> float:
    """The recording's display delay (``display_delay_ms`` metadata, written by ``deepracing record``
    and ``agent --record``; 0 where absent) in seconds.

    The agent subtracts it from every frame time it estimates from the clock sync, so a stamped
    frame is used as stamped. Frames that carry no session time (grabbed before the clock sync
    converged) get theirs from the labeller's clock fit, which is the grab's session time: the
    labeller subtracts the delay from those. Frames from ``sim:`` carry the simulator's exact time
    and are never shifted."""
    raw = metadata.get("display_delay_ms")
    if raw in (None, "", "None"):
        return 0.0
    try:
        value = float(raw)
    except ValueError:
        raise UsageError(f"{path}: display_delay_ms metadata {raw!r} is not a number") from None
    if not 0.0 <= value <= 500.0:
        raise UsageError(f"{path}: display_delay_ms metadata {value} is outside 0..500 ms")
    return value / 1e3


def retime_factor(metadata: dict[str, str], retime_speed: float | None, path: Path | str = "recording") -> float:
    """How much faster than recorded the labels are read (1 without ``retime_speed``)."""
    if retime_speed is None:
        return 1.0
    raw = metadata.get("speed_scale")
    try:
        recorded = float(raw)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise UsageError(
            f"{path}: --retime-speed needs the expert's speed_scale in the recording's metadata "
            f"(written by deepracing collect), found {raw!r}"
        ) from None
    if not recorded > 0:
        raise UsageError(f"{path}: speed_scale metadata {recorded} is not positive")
    return retime_speed / recorded


def label_recording(
    path: Path, horizon_s: float, num_points: int, image_size: tuple[int, int], max_slip_deg: float = 20.0,
    retime_speed: float | None = None,
) -> dict:  # fmt: skip
    """One recording → frames (N, H, W, 3) and label arrays for its frames whose horizon is covered."""
    from protocol.recording import RecordingError, open_recording

    try:
        rec = open_recording(path)
        track = telemetry_arrays(rec) or _datagram_arrays(rec)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    if track is None:
        raise UsageError(f"{path}: no telemetry or decodable motion packets to label from")
    h, w = image_size
    metas, images = [], []
    for meta, data in rec.encoded_frames():
        metas.append((meta.capture_time_ns, np.nan if meta.session_time is None else meta.session_time, meta.frame_id))
        images.append((meta, data))
    if not images:
        raise UsageError(f"{path}: no frames")
    delay_s = display_delay_s(rec.metadata, path)
    scale = retime_factor(rec.metadata, retime_speed, path)
    span_s = horizon_s * scale  # of the recording
    capture_ns = np.array([x[0] for x in metas], dtype=np.int64)
    stamped = np.array([x[1] for x in metas], dtype=np.float64)
    fids = np.array([x[2] for x in metas], dtype=np.int64)
    ft_all = np.full(len(metas), np.nan)

    keep_idx, parts, seg_ids = [], [], []
    for si, seg in enumerate(split_segments(track)):
        # the frames captured while this segment's telemetry was arriving
        lo, hi = seg.receive_ns.min() - 50_000_000, seg.receive_ns.max()
        inside = np.flatnonzero((capture_ns >= lo) & (capture_ns <= hi))
        if len(inside) == 0:
            continue
        ref, a, b = clock_fit(seg)
        # a stamped frame's time is already shifted by the agent; a fitted one is the grab's session
        # time, so the display delay is subtracted here (once, in either case)
        fitted = a + b * (capture_ns[inside] - ref) / 1e9 - delay_s
        ft = np.where(np.isfinite(stamped[inside]), stamped[inside], fitted)
        ok = (ft >= seg.t[0]) & (ft <= seg.t[-1] - span_s)
        sel, ft = inside[ok], ft[ok]
        if len(sel) == 0:
            continue
        ft_all[sel] = ft
        parts.append(
            label_segment(seg.t, seg.position, seg.forward, seg.right, seg.controls, ft, horizon_s, num_points, scale)
        )
        keep_idx.append(sel)
        seg_ids.append(np.full(len(sel), si, np.int32))
    if not keep_idx:
        raise UsageError(f"{path}: no frame has {span_s:g} s of telemetry after it")
    idx = np.concatenate(keep_idx)
    out = {k: np.concatenate([p[k] for p in parts]).astype(np.float32) for k in parts[0]}
    # a car sliding sideways (a spin after a bad recovery) is no example to learn from
    v0 = out["velocities"][:, 0]
    slip = np.degrees(np.arctan2(np.abs(v0[:, 1]), v0[:, 0]))
    ok = (slip <= max_slip_deg) | (out["speed"] < 3.0)
    idx = idx[ok]
    out = {k: v[ok] for k, v in out.items()}
    seg_ids = [np.concatenate(seg_ids)[ok]]
    dropped_slip = int((~ok).sum())
    from protocol.recording import decode_image

    frames = np.empty((len(idx), h, w, 3), np.uint8)
    for j, i in enumerate(idx):
        meta, data = images[i]
        frames[j] = _resize(decode_image(meta, data), h, w)
    # a frame-id jump (dropped frames) also breaks the window contiguity
    fid = fids[idx]
    seg = np.concatenate(seg_ids)
    brk = np.concatenate([[0], np.cumsum((np.diff(fid) != 1) | (np.diff(seg) != 0))]).astype(np.int32)
    out.update(
        frames=frames,
        session_time=ft_all[idx],
        capture_ns=capture_ns[idx],
        segment_local=brk,
        metadata=dict(rec.metadata),
        dropped_slip=dropped_slip,
    )
    return out


CAMERA_KEYS = ("camera_hfov_deg", "camera_pitch_deg", "camera_height_m", "camera_supersample")


def shared_camera(metadata: list[dict]) -> dict[str, float]:
    """The rendering camera (``camera_*`` recording metadata) if every recording names the same one."""
    out = {}
    for key in CAMERA_KEYS:
        values = {m.get(key) for m in metadata}
        if len(values) == 1 and None not in values:
            try:
                out[key] = float(values.pop())
            except ValueError:
                continue
    return out


def label(
    recordings: list[Path],
    out_dir: Path,
    horizon_s: float = 1.4,
    num_points: int = 60,
    order: int = 7,
    image_size: tuple[int, int] = (66, 200),
    val_fraction: float = 0.2,
    val_recordings: list[str] | None = None,
    progress: bool = True,
    max_slip_deg: float = 20.0,
    retime_speed: float | None = None,
) -> dict:
    """Label every recording and write one dataset; returns its manifest."""
    from protocol import bezier
    from training.dataset import write_dataset

    if not recordings:
        raise UsageError("no recordings to label")
    for p in recordings:
        if not p.is_file():
            raise UsageError(f"recording {p} does not exist")
    it = recordings
    if progress:
        from tqdm import tqdm

        it = tqdm(recordings, desc="label", unit="rec")
    per = []
    for p in it:
        per.append(label_recording(p, horizon_s, num_points, image_size, max_slip_deg, retime_speed))
    names = [str(p) for p in recordings]
    if val_recordings:
        val = [i for i, p in enumerate(recordings) if p.name in val_recordings or str(p) in val_recordings]
    elif len(recordings) > 1 and val_fraction > 0:
        k = max(1, round(len(recordings) * val_fraction))
        val = list(np.linspace(len(recordings) - 1, 0, k, endpoint=False).round().astype(int)[::-1])
        val = sorted({int(v) for v in val})
    else:
        val = []
    frames = np.concatenate([r["frames"] for r in per]) if len(per) > 1 else per[0]["frames"]
    arrays: dict[str, np.ndarray] = {
        k: np.concatenate([r[k] for r in per]) for k in ("positions", "velocities", "controls", "speed")
    }
    arrays["session_time"] = np.concatenate([r["session_time"] for r in per])
    arrays["capture_ns"] = np.concatenate([r["capture_ns"] for r in per]).astype(np.int64)
    arrays["recording"] = np.concatenate([np.full(len(r["frames"]), i, np.int32) for i, r in enumerate(per)])
    offs = np.cumsum([0] + [int(r["segment_local"].max()) + 1 for r in per])
    arrays["segment"] = np.concatenate([r["segment_local"] + offs[i] for i, r in enumerate(per)]).astype(np.int32)
    arrays["bezier"] = bezier.fit(arrays["positions"].astype(np.float64), order).astype(np.float32)
    rates = []
    for r in per:
        st = r["session_time"]
        if len(st) > 1:
            rates.append(1.0 / float(np.median(np.diff(st))))
    manifest = {
        **shared_camera([r["metadata"] for r in per]),
        "name": out_dir.name,
        "recordings": names,
        "recording_frames": [len(r["frames"]) for r in per],
        "recording_metadata": [r["metadata"] for r in per],
        "horizon_s": horizon_s,
        "label_times": "linspace(0, horizon_s, num_points)",
        "frame_rate_hz": float(np.median(rates)) if rates else 0.0,
        "max_slip_deg": max_slip_deg,
        "retime_speed": retime_speed,
        "dropped_slip": int(sum(r["dropped_slip"] for r in per)),
        "split": {"by": "recording", "val_recordings": val, "val_names": [names[i] for i in val]},
        "counts": {
            "train": int(np.sum(~np.isin(arrays["recording"], val))),
            "val": int(np.sum(np.isin(arrays["recording"], val))),
        },
    }
    write_dataset(out_dir, frames, arrays, manifest)
    return json.loads((out_dir / "manifest.json").read_text())
