"""The labelled dataset on disk and the windows the trainer reads from it.

A dataset is a directory::

    manifest.json        format version, source recordings, horizon, image size, counts, split
    frames.npy           (N, H, W, 3) uint8 RGB at model size, memory-mapped on read
    positions.npy        (N, K, 2) float32 future positions, ego frame at the frame's time (x fwd, y left, m)
    velocities.npy       (N, K, 2) float32 future velocities in that same ego frame (m/s)
    bezier.npy           (N, n+1, 2) float32 least-squares Bézier fit of positions (protocol.bezier.fit)
    controls.npy         (N, 3) float32 steer (+ left), throttle, brake at the frame's time
    speed.npy            (N,) float32 m/s
    session_time.npy     (N,) float64 s
    capture_ns.npy       (N,) int64 agent clock of the frame (optional)
    recording.npy        (N,) int32 index into manifest["recordings"]
    segment.npy          (N,) int32 contiguous-run id: a window never straddles two segments

The K label times are ``linspace(0, horizon_s, K)``: sample 0 is the car itself. A window of C frames
ends at frame i (the frame whose label it gets) and needs frames i-C+1 … i in i's segment. The split
is by recording (``manifest["split"]["val_recordings"]``), never by random frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.errors import UsageError

# A window is a sharp corner when its label ends this far to the side (m): at the 1.4 s horizon, the
# corners where every model before corner weighting left the real circuits (docs/models.md, "Curvature
# steering and corner-weighted training").
SHARP_CORNER_SIDE_M = 10.0


def sharp_corners(positions: np.ndarray, side_m: float = SHARP_CORNER_SIDE_M) -> np.ndarray:
    """(N,) bool: the labels (N, K, 2) that end more than ``side_m`` to either side."""
    return np.abs(positions[:, -1, 1]) > side_m


FORMAT_VERSION = 1
ARRAYS = ("positions", "velocities", "bezier", "controls", "speed", "session_time", "recording", "segment")
OPTIONAL = ("capture_ns",)  # the agent clock of each frame (recordings only)


def write_dataset(
    out_dir: str | Path,
    frames: np.ndarray,
    arrays: dict[str, np.ndarray],
    manifest: dict,
) -> Path:
    """Write frames + label arrays + manifest (``manifest`` gets counts and the format version added)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = len(frames)
    for name in ARRAYS:
        if name not in arrays:
            raise ValueError(f"dataset array {name!r} missing")
        if len(arrays[name]) != n:
            raise ValueError(f"{name} has {len(arrays[name])} rows for {n} frames")
    np.save(out / "frames.npy", np.ascontiguousarray(frames, dtype=np.uint8))
    for name in ARRAYS + OPTIONAL:
        if name in arrays:
            np.save(out / f"{name}.npy", arrays[name])
    manifest = dict(manifest)
    manifest.update(
        format_version=FORMAT_VERSION,
        num_frames=int(n),
        image_height=int(frames.shape[1]),
        image_width=int(frames.shape[2]),
        num_points=int(arrays["positions"].shape[1]),
        bezier_order=int(arrays["bezier"].shape[1] - 1),
    )
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return out


class ConcatFrames:
    """Several memory-mapped frame arrays read as one, by index arrays (how the trainer reads)."""

    def __init__(self, parts: list[np.ndarray]):
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])
        self.shape = (int(self.offsets[-1]), *parts[0].shape[1:])
        self.dtype = parts[0].dtype

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index) -> np.ndarray:
        flat = np.atleast_1d(np.asarray(index))
        out = np.empty((len(flat), *self.shape[1:]), self.dtype)
        part = np.searchsorted(self.offsets, flat, side="right") - 1
        for j in np.unique(part):
            sel = part == j
            out[sel] = self.parts[j][flat[sel] - self.offsets[j]]
        return out[0] if np.ndim(index) == 0 else out


# what datasets trained on together must agree on
_COMPATIBLE = ("horizon_s", "num_points", "bezier_order", "image_height", "image_width")


@dataclass
class LabelledDataset:
    """A dataset opened read-only (frames memory-mapped; labels loaded — they are small)."""

    root: Path
    manifest: dict
    frames: np.ndarray | ConcatFrames  # memory-mapped (N, H, W, 3) uint8, or several read as one
    arrays: dict[str, np.ndarray]

    @classmethod
    def open(cls, root: str | Path) -> LabelledDataset:
        root = Path(root)
        mf = root / "manifest.json"
        if not root.is_dir():
            raise UsageError(f"dataset directory {root} does not exist (make one with `deepracing label`)")
        if not mf.is_file():
            raise UsageError(f"{root} is not a dataset: no manifest.json (make one with `deepracing label`)")
        try:
            manifest = json.loads(mf.read_text())
        except json.JSONDecodeError as exc:
            raise UsageError(f"{mf} is not valid JSON: {exc}") from None
        if manifest.get("format_version") != FORMAT_VERSION:
            raise UsageError(f"{root}: dataset format {manifest.get('format_version')}, expected {FORMAT_VERSION}")
        missing = [n for n in ("frames", *ARRAYS) if not (root / f"{n}.npy").is_file()]
        if missing:
            raise UsageError(f"{root}: dataset incomplete, missing {', '.join(m + '.npy' for m in missing)}")
        frames = np.load(root / "frames.npy", mmap_mode="r")
        arrays = {n: np.load(root / f"{n}.npy") for n in ARRAYS}
        arrays.update({n: np.load(root / f"{n}.npy") for n in OPTIONAL if (root / f"{n}.npy").is_file()})
        return cls(root, manifest, frames, arrays)

    @classmethod
    def open_all(cls, roots: list[str | Path] | str | Path) -> LabelledDataset:
        """One dataset, or several read as one (e.g. expert data + DAgger data): recordings,
        segments and the validation split are renumbered so each keeps its own."""
        roots = [roots] if isinstance(roots, str | Path) else list(roots)
        if not roots:
            raise UsageError("no dataset given")
        parts = [cls.open(r) for r in roots]
        if len(parts) == 1:
            return parts[0]
        first = parts[0].manifest
        for p in parts[1:]:
            for key in _COMPATIBLE:
                if p.manifest.get(key) != first.get(key):
                    raise UsageError(
                        f"datasets {parts[0].root} and {p.root} differ in {key} "
                        f"({first.get(key)} vs {p.manifest.get(key)}): they cannot be trained on together"
                    )
            r0, r1 = float(first.get("frame_rate_hz", 0)), float(p.manifest.get("frame_rate_hz", 0))
            if abs(r0 - r1) > 0.02 * max(r0, r1, 1e-9):
                raise UsageError(f"datasets {parts[0].root} and {p.root} have frame rates {r0:.2f} and {r1:.2f} Hz")
        counts = [max(len(p.manifest.get("recordings", [])), int(p.arrays["recording"].max()) + 1) for p in parts]
        rec_off = np.cumsum([0, *counts])
        seg_off = np.cumsum([0] + [int(p.arrays["segment"].max()) + 1 for p in parts])
        arrays: dict[str, np.ndarray] = {}
        for name in ARRAYS + OPTIONAL:
            if all(name in p.arrays for p in parts):
                arrays[name] = np.concatenate([p.arrays[name] for p in parts])
        arrays["recording"] = np.concatenate([p.arrays["recording"] + rec_off[i] for i, p in enumerate(parts)])
        arrays["segment"] = np.concatenate([p.arrays["segment"] + seg_off[i] for i, p in enumerate(parts)])
        val = [int(v + rec_off[i]) for i, p in enumerate(parts) for v in p.val_recordings()]
        manifest = {
            **{k: first[k] for k in (*_COMPATIBLE, "label_times", "frame_rate_hz", "format_version") if k in first},
            **{
                k: v for k, v in first.items() if k.startswith("camera_") and all(p.manifest.get(k) == v for p in parts)
            },
            "name": "+".join(str(p.manifest.get("name", p.root.name)) for p in parts),
            "parts": [str(p.root) for p in parts],
            "recordings": [r for p in parts for r in p.manifest.get("recordings", [])],
            "num_frames": int(sum(len(p) for p in parts)),
            "split": {"by": "recording", "val_recordings": val},
        }
        frames = ConcatFrames([p.frames for p in parts])
        return cls(Path(roots[0]), manifest, frames, arrays)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def horizon_s(self) -> float:
        return float(self.manifest["horizon_s"])

    def val_recordings(self) -> list[int]:
        return list(self.manifest.get("split", {}).get("val_recordings", []))

    def window_ends(self, split: str, context_length: int) -> np.ndarray:
        """Frame indices that end a complete C-frame window in the split ('train', 'val' or 'all')."""
        seg = self.arrays["segment"]
        idx = np.arange(len(seg))
        ok = idx >= context_length - 1
        back = np.clip(idx - (context_length - 1), 0, None)
        ok &= seg[back] == seg
        rec = self.arrays["recording"]
        val = np.isin(rec, self.val_recordings())
        if split == "train":
            ok &= ~val
        elif split == "val":
            ok &= val
        elif split != "all":
            raise ValueError(f"split must be train, val or all, not {split!r}")
        return idx[ok]

    def batch(self, ends: np.ndarray, context_length: int) -> dict[str, np.ndarray]:
        """Gather windows ending at ``ends``: frames (B, C, H, W, 3) uint8 + the end frames' labels."""
        offs = np.arange(-(context_length - 1), 1)
        win = ends[:, None] + offs[None, :]
        order = np.argsort(win, axis=None)  # sorted reads are kinder to the page cache
        flat = np.empty((win.size, *self.frames.shape[1:]), dtype=np.uint8)
        flat[order] = self.frames[win.ravel()[order]]
        out = {"frames": flat.reshape(len(ends), context_length, *self.frames.shape[1:])}
        for name in ("positions", "velocities", "bezier", "controls", "speed"):
            out[name] = self.arrays[name][ends]
        return out

    def run_starts(self, split: str, context_length: int, run_length: int) -> np.ndarray:
        """Window ends e whose next ``run_length`` − 1 frames also end windows of the same segment."""
        ends = self.window_ends(split, context_length)
        ok = np.isin(ends + run_length - 1, ends)
        last = np.clip(ends + run_length - 1, 0, len(self) - 1)
        ok &= self.arrays["segment"][last] == self.arrays["segment"][ends]
        return ends[ok]

    def run_batch(self, starts: np.ndarray, context_length: int, run_length: int) -> dict[str, np.ndarray]:
        """Runs of ``run_length`` consecutive windows: frames (R, L+C−1, H, W, 3) — each frame once —
        and the labels of the R·L windows (run-major)."""
        span = np.arange(-(context_length - 1), run_length)
        idx = starts[:, None] + span[None, :]
        frames = np.asarray(self.frames[idx.ravel()]).reshape(len(starts), len(span), *self.frames.shape[1:])
        ends = (starts[:, None] + np.arange(run_length)[None, :]).ravel()
        out = {"frames": frames}
        for name in ("positions", "velocities", "bezier", "controls", "speed"):
            out[name] = self.arrays[name][ends]
        return out


def synthetic_dataset(
    out_dir: str | Path,
    num_recordings: int = 3,
    frames_per_recording: int = 60,
    num_points: int = 60,
    horizon_s: float = 1.4,
    order: int = 7,
    image_size: tuple[int, int] = (66, 200),
    seed: int = 0,
) -> Path:
    """A small dataset whose labels are a learnable function of the image (for tests and benchmarks).

    Each frame shows a road whose bend and brightness encode a curvature κ and a speed v; the label
    is the arc of curvature κ driven at speed v, so a model that reads the image can fit it.
    """
    from protocol import bezier

    rng = np.random.default_rng(seed)
    h, w = image_size
    n = num_recordings * frames_per_recording
    t = np.linspace(0.0, horizon_s, num_points)
    kappa = np.zeros(n, np.float32)
    speed = np.zeros(n, np.float32)
    for r in range(num_recordings):
        s = slice(r * frames_per_recording, (r + 1) * frames_per_recording)
        phase = rng.uniform(0, 2 * np.pi)
        k = np.arange(frames_per_recording)
        kappa[s] = 0.02 * np.sin(phase + k / 15.0)
        speed[s] = 30.0 + 15.0 * np.cos(phase + k / 20.0)
    heading = kappa[:, None] * speed[:, None] * t[None, :]
    # arc: x = sin(κ v t)/κ, y = (1 - cos(κ v t))/κ  (→ v t, 0 as κ → 0)
    safe = np.where(np.abs(kappa) < 1e-6, 1e-6, kappa)[:, None]
    pos = np.stack([np.sin(heading) / safe, (1 - np.cos(heading)) / safe], -1).astype(np.float32)
    vel = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None, None]
    frames = np.zeros((n, h, w, 3), np.uint8)
    rows = np.arange(h)[:, None]
    cols = np.arange(w)[None, :]
    for i in range(n):
        depth = (h - rows) / h
        centre = w / 2 - kappa[i] * 4000 * depth**2
        road = np.abs(cols - centre) < (w * 0.35 * (1 - 0.8 * depth) + 2)
        img = np.full((h, w, 3), (40, 110, 40), np.uint8)
        img[road] = int(60 + 3 * speed[i])
        frames[i] = img
    cp = bezier.fit(pos.astype(np.float64), order).astype(np.float32)
    controls = np.stack([np.clip(kappa * 40, -1, 1), np.clip((speed - 25) / 20, 0, 1), np.zeros(n)], -1)
    rec = np.repeat(np.arange(num_recordings), frames_per_recording).astype(np.int32)
    arrays = {
        "positions": pos,
        "velocities": vel.astype(np.float32),
        "bezier": cp,
        "controls": controls.astype(np.float32),
        "speed": speed,
        "session_time": np.tile(np.arange(frames_per_recording) / 30.0, num_recordings),
        "recording": rec,
        "segment": rec.copy(),
    }
    manifest = {
        "source": "synthetic",
        "recordings": [f"synthetic-{r}" for r in range(num_recordings)],
        "horizon_s": horizon_s,
        "frame_rate_hz": 30.0,
        "split": {"val_recordings": [num_recordings - 1] if num_recordings > 1 else []},
    }
    return write_dataset(out_dir, frames, arrays, manifest)
