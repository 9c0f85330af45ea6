"""``deepracing collect``: expert driving in the simulator, recorded exactly as the capture agent records.

The simulator runs in-process and in lockstep (as fast as it computes). Each session is one MCAP
recording (protocol.recording.RecordingWriter): frames at model size (raw RGB by default — exact
pixels, no decode cost when labelling), the game's 2019 UDP datagrams stamped with a simulated
monotonic receive clock (sim time + a small random network delay), and the Telemetry the agent's
EgoTracker derives from them. FrameMeta.session_time is left unset, as from an agent without a
clock sync, so labelling recovers frame times from the recorded datagrams.

Variations, drawn per session from the seed: lateral offset of the followed line, speed scale,
start position, renderer brightness/colour (and with ``looks="varied"`` a whole look: palette,
textures, lighting, other cars; simulator.looks), and recoveries — every ``perturb_every_s`` (mean) the
car is put back off the line with a heading error (``simulator.expert.perturb``) and the expert's
recovery is recorded. The simulator's ground truth (pose per step on the same clock) goes to a
sidecar ``<session>.truth.npz`` for checking label accuracy.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from protocol.errors import UsageError

MONO_BASE_NS = 5_000_000_000_000  # the simulated agent clock starts here (any monotonic origin)


class CollectConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    out: Path = Path("runs/recordings")
    track: str = "builtin"
    sessions: int = Field(default=8, ge=1)
    seconds: float = Field(default=60.0, gt=0, description="simulated seconds per session")
    sim_rate: float = Field(default=60.0, gt=0, description="simulator steps (and motion packets) per second")
    frame_rate: float = Field(default=30.0, gt=0, description="recorded frames per second (divides sim_rate)")
    width: int = 200
    height: int = 66
    encoding: str = "raw"
    jpeg_quality: int = 95
    seed: int = 0
    max_offset_m: float = Field(default=2.0, ge=0)
    speed_min: float = Field(default=0.8, gt=0)
    speed_max: float = Field(default=1.0, gt=0)
    perturb_every_s: float = Field(default=6.0, ge=0, description="0 = no recoveries")
    perturb_lateral_m: float = 2.5
    perturb_heading_rad: float = 0.12
    colour_jitter: float = Field(default=0.15, ge=0, le=0.5)
    looks: Literal["plain", "varied"] = Field(
        default="plain", description="plain: today's look; varied: a look per session from its seed"
    )
    supersample: int = Field(default=1, ge=1, le=4, description="render k× and area-downscale (CameraConfig)")
    latency_ms: tuple[float, float] = (0.2, 0.6)
    packet_format: int = 2019
    progress: bool = True
    name_prefix: str = "expert"


def draw_session_look(rng: np.random.Generator, speed_min: float, speed_max: float, colour_jitter: float) -> dict:
    """Expert speed scale, start point, lighting and renderer seed of one session (shared with dagger)."""
    return {
        "speed_scale": float(rng.uniform(speed_min, speed_max)) if speed_max > speed_min else speed_min,
        "start_fraction": float(rng.uniform(0, 1)),
        "brightness": float(rng.uniform(0.8, 1.2)) if colour_jitter > 0 else 1.0,
        "colour_jitter": colour_jitter,
        "sim_seed": int(rng.integers(0, 2**31 - 1)),
    }


def session_variation(cfg: CollectConfig, index: int) -> dict:
    """The variation of session ``index`` (deterministic from the seed)."""
    rng = np.random.default_rng([cfg.seed, index])
    offset = 0.0 if index == 0 else float(rng.uniform(-cfg.max_offset_m, cfg.max_offset_m))
    return {"lateral_offset_m": offset, **draw_session_look(rng, cfg.speed_min, cfg.speed_max, cfg.colour_jitter)}


def camera_metadata(camera) -> dict[str, str]:
    """The rendering camera, as recording metadata: labelling carries it into the dataset and training
    into the checkpoint's ``extra``, where ``deepracing calibrate`` finds the view the model learned."""
    return {
        "camera_hfov_deg": str(camera.fov_deg),
        "camera_pitch_deg": str(camera.pitch_deg),
        "camera_height_m": str(camera.height_m),
        "camera_supersample": str(camera.supersample),
    }


def _telemetry_from_datagrams(tracker, f1, datagrams, recv_ns):
    out = []
    for d in datagrams:
        t = tracker.feed(f1.decode(d), recv_ns)
        if t is not None:
            out.append(t)
    return out


def collect_session(cfg: CollectConfig, index: int, bar=None) -> dict:
    """Drive and record one session; returns its summary."""
    from protocol import f1
    from protocol.messages import FrameMeta
    from protocol.recording import RecordingWriter
    from simulator.expert import ExpertConfig, ExpertDriver, perturb
    from simulator.looks import look_metadata, session_look
    from simulator.track import load_track
    from simulator.world import CameraConfig, SimConfig, Simulator

    var = session_variation(cfg, index)
    steps_per_frame = max(1, round(cfg.sim_rate / cfg.frame_rate))
    look = session_look(cfg.looks, var["sim_seed"], brightness=var["brightness"], colour_jitter=var["colour_jitter"])
    try:
        track = load_track(cfg.track)
    except (OSError, ValueError) as exc:
        raise UsageError(f"track {cfg.track!r}: {exc}") from None
    sim_cfg = SimConfig(
        track=cfg.track, frame_rate=cfg.sim_rate, look=look, camera=CameraConfig(supersample=cfg.supersample)
    )
    sim = Simulator(sim_cfg, seed=var["sim_seed"], track=track)
    expert = ExpertDriver(
        track,
        sim.config.vehicle,
        ExpertConfig(speed_scale=var["speed_scale"], lateral_offset_m=var["lateral_offset_m"]),
    )
    rng = np.random.default_rng([cfg.seed, index, 7])
    name = f"{cfg.name_prefix}-{cfg.seed:03d}-{index:03d}"
    path = Path(cfg.out) / f"{name}.mcap"
    meta = {
        "source": "deepracing collect",
        "track": cfg.track,
        "frame_rate_hz": str(cfg.sim_rate / steps_per_frame),
        **camera_metadata(sim.config.camera),
        **{k: str(v) for k, v in var.items()},
        **look_metadata(cfg.looks, look),  # what the frames show (the varied look's every parameter)
    }
    st = sim.reset(progress=var["start_fraction"] * track.length, speed=None)
    expert.reset()
    tracker = f1.EgoTracker()
    total_steps = round(cfg.seconds * cfg.sim_rate)
    dt_ns = round(1e9 / cfg.sim_rate)
    mono = MONO_BASE_NS + index * 10**12
    next_perturb = rng.exponential(cfg.perturb_every_s) if cfg.perturb_every_s > 0 else np.inf
    episode, frame_id, elapsed = 0, 0, 0.0
    truth: dict[str, list] = {k: [] for k in ("mono_ns", "session_time", "episode", "position", "forward", "right")}
    lo, hi = cfg.latency_ms
    w, h = cfg.width, cfg.height
    with RecordingWriter(path, car_id="0", metadata=meta, max_queue=1 << 16) as rec:
        for step in range(total_steps):
            if elapsed >= next_perturb:
                st = perturb(sim, rng, cfg.perturb_lateral_m, cfg.perturb_heading_rad)
                expert.reset()
                episode += 1
                next_perturb = elapsed + rng.exponential(cfg.perturb_every_s)
            st = sim.step(*expert.control(st))
            mono += dt_ns
            elapsed += 1.0 / cfg.sim_rate
            truth["mono_ns"].append(mono)
            truth["session_time"].append(st.time)
            truth["episode"].append(episode)
            truth["position"].append(st.position)
            truth["forward"].append(st.forward)
            truth["right"].append(st.right)
            recv = mono + int(rng.uniform(lo, hi) * 1e6)
            dgs = sim.telemetry_datagrams(cfg.packet_format)
            while rec.queue_depth > (1 << 16) - 64:
                time.sleep(0.002)
            for d in dgs:
                rec.write_datagram(recv, d)
            for t in _telemetry_from_datagrams(tracker, f1, dgs, recv):
                rec.write_telemetry(t)
            if step % steps_per_frame == 0:
                img = sim.render(w, h)
                if cfg.encoding == "jpeg":
                    import cv2

                    _, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
                    data: bytes | np.ndarray = buf.tobytes()
                else:
                    data = img
                fm = FrameMeta(frame_id=frame_id, capture_time_ns=mono, width=w, height=h, encoding=cfg.encoding)
                while rec.queue_depth > (1 << 16) - 64:  # lockstep: let the writer catch up, never drop
                    time.sleep(0.002)
                rec.write_frame(fm, data)
                frame_id += 1
            if bar is not None:
                bar.update(1)
        stats = rec.stats.as_dict()
    np.savez(
        Path(cfg.out) / f"{name}.truth.npz",
        **{k: np.asarray(v) for k, v in truth.items()},
    )
    return {"path": str(path), "frames": frame_id, "episodes": episode + 1, "laps": len(sim.lap_times), **var,
            "looks": cfg.looks, "dropped": {k: v["dropped"] for k, v in stats.items()}}  # fmt: skip


def collect(cfg: CollectConfig) -> dict:
    """All sessions; returns a summary with each session's path and variation."""
    if cfg.speed_max < cfg.speed_min:
        raise UsageError("--speed-max must be >= --speed-min")
    if cfg.encoding not in ("raw", "jpeg"):
        raise UsageError(f"encoding must be raw or jpeg, not {cfg.encoding!r}")
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.sessions * round(cfg.seconds * cfg.sim_rate), desc="collect", unit="step")
    t0 = time.perf_counter()
    sessions = [collect_session(cfg, i, bar) for i in range(cfg.sessions)]
    if bar is not None:
        bar.close()
    return {"sessions": sessions, "wall_s": time.perf_counter() - t0, "out": str(cfg.out)}
