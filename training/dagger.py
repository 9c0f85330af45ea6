"""``deepracing dagger CKPT --out DIR``: labelled frames from the states the model itself drives into.

Behaviour cloning only shows the model the expert's states; a model that drifts sees frames it
never trained on and drifts further (compounding errors). DAgger (Ross, Gordon & Bagnell 2011)
fixes the state distribution: the model drives, and each frame is labelled with what the expert
would do from there. The simulator makes the label exact: a fork of the world is driven by the
expert for the label horizon, and its path (positions, velocities in the ego frame at the frame's
time) is the label — the same quantities `deepracing label` derives from recordings.

When the car's footprint gets ``takeover_m`` outside the limits the expert takes the wheel for
``takeover_s`` (those frames are labelled too: they are the recoveries the model needs); a car
``crash_m`` outside is put back on the line (a new segment, so no window straddles the jump).
The output is a dataset directory in training.dataset's format; train on it together with the
expert data (``deepracing train MODEL --data EXPERT_DS DAGGER_DS``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.pure_pursuit_control import (
    DEFAULT_CURVATURE_PREVIEW_S,
    DEFAULT_GAMMA_S,
    DEFAULT_PURSUIT_ORIGIN_S,
    DEFAULT_STEERING,
    Steering,
)
from protocol.errors import UsageError

LabelSpeed = Literal["current", "expert"]


class DaggerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    checkpoint: Path
    out: Path
    track: str = "builtin"
    sessions: int = Field(default=4, ge=1)
    seconds: float = Field(default=60.0, gt=0, description="simulated seconds per session")
    seed: int = 0
    speed_min: float = Field(default=0.85, gt=0, description="smallest expert speed scale (labels, takeovers)")
    speed_max: float = Field(default=1.0, gt=0)
    expert_share: float = Field(default=0.0, ge=0, le=1, description="share of 1-s blocks the expert drives (β)")
    takeover_m: float = Field(default=0.5, ge=0, description="footprint this far outside the limits: expert drives")
    takeover_s: float = Field(default=1.5, gt=0)
    crash_m: float = Field(default=6.0, gt=0, description="this far outside: reset onto the racing line")
    colour_jitter: float = Field(default=0.15, ge=0, le=0.5)
    looks: Literal["plain", "varied"] = Field(
        default="plain", description="plain: today's look; varied: a look per session from its seed"
    )
    val_sessions: int = Field(default=1, ge=0, description="sessions held out for validation")
    supersample: int | None = Field(
        default=None, ge=1, le=4, description="render k× and area-downscale; default: the pilot checkpoint's"
    )
    gamma_s: float = DEFAULT_GAMMA_S
    min_lookahead_m: float = 6.0
    speed_scale: float | None = Field(default=None, gt=0, description="the pilot's; default: the checkpoint's")
    pursuit_origin_s: float = Field(
        default=DEFAULT_PURSUIT_ORIGIN_S, ge=0, le=0.5, description="the pilot's controller (controller docs, step 3)"
    )
    steering: Steering | None = Field(
        default=None, description="the pilot's controller (controller docs, step 4); default: the checkpoint's"
    )
    curvature_preview_s: float = Field(default=DEFAULT_CURVATURE_PREVIEW_S, ge=0, le=1.0)
    label_speed: LabelSpeed = Field(
        default="current",
        description="the labels' pace: current (the expert from the car's own speed) or expert (from the "
        "expert's target speed at that point: a slow model still learns the expert's pace)",
    )
    label_margin_m: float = Field(
        default=0.0,
        ge=0,
        le=3.0,
        description="the expert (labels, takeovers) follows a racing line kept this much further inside the "
        "limits: room for the model's own path error",
    )
    start_m: tuple[float, float] | None = Field(
        default=None,
        description="sessions start between these distances along the lap (m), at the expert's speed there: "
        "data where the model is weak; default anywhere on the lap, at 40 m/s",
    )
    progress: bool = True

    @model_validator(mode="after")
    def _start_range(self) -> DaggerConfig:
        if self.start_m is not None and not 0 <= self.start_m[0] < self.start_m[1]:
            raise ValueError(f"start_m: need 0 ≤ from < to, got {self.start_m[0]:g} and {self.start_m[1]:g}")
        return self


def session_start(sim, expert, fraction: float, start_m: tuple[float, float] | None):
    """The session's first state: anywhere on the lap at 40 m/s, or inside ``start_m`` at the expert's
    own speed there (a 40 m/s start would reach a fast corner slower than the model ever does)."""
    if start_m is None:
        return sim.reset(progress=fraction * sim.track.length, speed=None)
    at = start_m[0] + fraction * (start_m[1] - start_m[0])
    return sim.reset(progress=at, speed=expert.target_speed(sim.reset(progress=at)))


def session_look(cfg: DaggerConfig, index: int) -> dict:
    """Per-session variation, deterministic from the seed (drawn as `deepracing collect` draws it)."""
    from training.collect import draw_session_look

    rng = np.random.default_rng([cfg.seed, index, 11])
    return draw_session_look(rng, cfg.speed_min, cfg.speed_max, cfg.colour_jitter)


def expert_label(
    sim, expert, horizon_s: float, num_points: int, label_speed: LabelSpeed = "current"
) -> dict[str, np.ndarray]:
    """What the expert would drive from the world as it is now: positions and velocities (K, 2) in
    the ego frame at this instant (x forward, y left, origin the car), the expert's command now.

    ``label_speed="expert"``: the fork's car is first put at the expert's target speed for this
    point (same pose and path curvature), so the label is the path at the expert's pace. With the
    car's own speed a slow model is taught its own pace: from 67 m/s on a straight the expert gains
    ~2 m/s in the lookahead's 0.6 s, and a model that reads its place from the image, not its
    speed, learns "≈ 68 here" where the expert reaches 83 (measured on the built-in circuit).
    """
    from scipy.interpolate import CubicSpline

    st = sim.state
    ahead = sim.fork()
    expert.reset()
    command = expert.control(st)
    if label_speed == "expert":
        st = ahead.set_speed(expert.target_speed(st))
    frames = math.ceil(horizon_s / sim.dt) + 1
    t = np.empty(frames + 1)
    xz = np.empty((frames + 1, 2))
    vel = np.empty((frames + 1, 2))
    fst = st
    for k in range(frames + 1):
        if k:
            fst = ahead.step(*expert.control(fst))
        t[k] = fst.time - st.time
        xz[k] = fst.xz
        vel[k] = fst.velocity[[0, 2]]
    f = st.forward[[0, 2]]
    left = np.array([f[1], -f[0]])
    axes = np.stack([f, left], 1)  # world (x, z) → ego (forward, left)
    times = np.linspace(0.0, horizon_s, num_points)
    pos = CubicSpline(t, (xz - st.xz) @ axes)(times)
    v = CubicSpline(t, vel @ axes)(times)
    return {"positions": pos.astype(np.float32), "velocities": v.astype(np.float32), "controls": np.array(command)}


def dagger_session(model, cfg: DaggerConfig, index: int, bar=None) -> dict:
    """One session of model driving with expert labels; returns its arrays and summary."""
    from evaluation.closedloop import ClosedLoopConfig, FeatureWindow, TrajectoryPilot
    from simulator.expert import ExpertConfig, ExpertDriver
    from simulator.looks import look_metadata
    from simulator.looks import session_look as draw_look
    from simulator.track import load_track
    from simulator.world import CameraConfig, SimConfig, Simulator

    md = model.metadata
    var = session_look(cfg, index)
    track = load_track(cfg.track)
    look = draw_look(cfg.looks, var["sim_seed"], brightness=var["brightness"], colour_jitter=var["colour_jitter"])
    frame_rate = float(md.extra.get("frame_rate_hz", 60.0))
    camera = CameraConfig(supersample=cfg.supersample or md.render_supersample)
    sim_cfg = SimConfig(track=cfg.track, frame_rate=frame_rate, look=look, camera=camera)
    sim = Simulator(sim_cfg, seed=var["sim_seed"], track=track)
    expert_cfg = ExpertConfig(speed_scale=var["speed_scale"], line_margin_m=cfg.label_margin_m)
    driver = ExpertDriver(track, sim.config.vehicle, expert_cfg)  # takes the wheel on takeovers
    labeller = ExpertDriver(track, sim.config.vehicle, expert_cfg)  # drives the forks
    pilot = TrajectoryPilot(
        md,
        sim.config.vehicle,
        ClosedLoopConfig(
            checkpoint=cfg.checkpoint, gamma_s=cfg.gamma_s, min_lookahead_m=cfg.min_lookahead_m,
            speed_scale=cfg.speed_scale, pursuit_origin_s=cfg.pursuit_origin_s, steering=cfg.steering,
            curvature_preview_s=cfg.curvature_preview_s,
        ),
    )  # fmt: skip
    rng = np.random.default_rng([cfg.seed, index, 13])
    k_points = md.num_waypoints
    st = session_start(sim, driver, var["start_fraction"], cfg.start_m)
    window = FeatureWindow(model, md.context_length)
    out: dict[str, list] = {
        k: [] for k in ("frames", "positions", "velocities", "controls", "speed", "time", "segment")
    }
    segment, expert_until, block_expert = 0, -1.0, False
    takeovers = resets = model_frames = 0
    steps = round(cfg.seconds * frame_rate)
    block = max(1, round(frame_rate))
    for step in range(steps):
        img = sim.render(md.image_width, md.image_height)
        label = expert_label(sim, labeller, md.horizon_s, k_points, cfg.label_speed)
        for key, val in (("frames", img), ("speed", st.speed), ("time", st.time), ("segment", segment)):
            out[key].append(val)
        for key in ("positions", "velocities", "controls"):
            out[key].append(label[key])
        window.add(img)
        if step % block == 0:
            block_expert = bool(rng.random() < cfg.expert_share)
        if block_expert or st.time < expert_until:
            cmd = driver.control(st)
        else:
            pred = window.predict()
            cmd = pilot.control(pred, st.speed, st.yaw_rate, 1.0 / frame_rate)
            model_frames += 1
        st = sim.step(*cmd)
        outside = float(track.distance_outside(sim.footprint(st)).max())
        if outside > cfg.crash_m:
            st = sim.reset(progress=float(rng.uniform(0, track.length)))
            driver.reset()
            window.clear()
            segment += 1
            resets += 1
            expert_until = st.time + cfg.takeover_s  # get going again on the line before the model drives
        elif outside > cfg.takeover_m and st.time >= expert_until:
            driver.reset()
            expert_until = st.time + cfg.takeover_s
            takeovers += 1
        if bar is not None:
            bar.update(1)
    arrays = {k: np.asarray(v) for k, v in out.items()}
    summary = {
        "session": index, **var, **look_metadata(cfg.looks, look), "frames": steps, "model_frames": model_frames, "takeovers": takeovers,
        "resets": resets, "distance_m": float(st.total_distance),
    }  # fmt: skip
    return {"arrays": arrays, "summary": summary}


def dagger(cfg: DaggerConfig) -> dict:
    """All sessions → one dataset directory; returns its manifest."""
    import json

    import torch

    from inference_server.models.registry import load_checkpoint
    from protocol import bezier
    from simulator.world import CameraConfig
    from training.collect import camera_metadata
    from training.dataset import write_dataset

    if not cfg.checkpoint.exists():
        raise UsageError(f"checkpoint {cfg.checkpoint} does not exist")
    if cfg.speed_max < cfg.speed_min:
        raise UsageError("--speed-max must be >= --speed-min")
    if cfg.val_sessions >= cfg.sessions and cfg.val_sessions:
        raise UsageError(f"--val-sessions {cfg.val_sessions} leaves no training session of {cfg.sessions}")
    model = load_checkpoint(cfg.checkpoint)
    if model.metadata.output == "controls":
        raise UsageError("DAgger labels trajectories: give a waypoint or Bézier model, not an end-to-end one")
    if cfg.steering is None:  # the pilot's own steering law, recorded in the manifest by name
        cfg = cfg.model_copy(update={"steering": model.metadata.steering or DEFAULT_STEERING})
    if cfg.supersample is None:  # the pilot's render: it drives in the view it learnt
        cfg = cfg.model_copy(update={"supersample": model.metadata.render_supersample})
    torch.set_num_threads(1)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        rate = float(model.metadata.extra.get("frame_rate_hz", 60.0))
        bar = tqdm(total=cfg.sessions * round(cfg.seconds * rate), desc="dagger", unit="frame")
    per = [dagger_session(model, cfg, i, bar) for i in range(cfg.sessions)]
    if bar is not None:
        bar.close()
    md = model.metadata
    names = [f"dagger-{cfg.seed:03d}-{i:03d}" for i in range(cfg.sessions)]
    val = list(range(cfg.sessions - cfg.val_sessions, cfg.sessions))
    cat = {k: np.concatenate([p["arrays"][k] for p in per]) for k in per[0]["arrays"]}
    offs = np.cumsum([0] + [int(p["arrays"]["segment"].max()) + 1 for p in per])
    rec = np.concatenate([np.full(len(p["arrays"]["speed"]), i, np.int32) for i, p in enumerate(per)])
    arrays = {
        "positions": cat["positions"],
        "velocities": cat["velocities"],
        "bezier": bezier.fit(cat["positions"].astype(np.float64), md.bezier_order).astype(np.float32),
        "controls": cat["controls"].astype(np.float32),
        "speed": cat["speed"].astype(np.float32),
        "session_time": cat["time"].astype(np.float64),
        "recording": rec,
        "segment": np.concatenate([p["arrays"]["segment"] + offs[i] for i, p in enumerate(per)]).astype(np.int32),
    }
    manifest = {
        "name": Path(cfg.out).name,
        "source": "deepracing dagger",
        "policy": str(cfg.checkpoint),
        "label_speed": cfg.label_speed,
        "label_margin_m": cfg.label_margin_m,
        "pursuit_origin_s": cfg.pursuit_origin_s,
        "steering": cfg.steering,
        "curvature_preview_s": cfg.curvature_preview_s,
        "start_m": list(cfg.start_m) if cfg.start_m else None,
        "recordings": names,
        "recording_frames": [len(p["arrays"]["speed"]) for p in per],
        "recording_metadata": [p["summary"] for p in per],
        "horizon_s": md.horizon_s,
        "label_times": "linspace(0, horizon_s, num_points)",
        "frame_rate_hz": float(md.extra.get("frame_rate_hz", 60.0)),
        # the camera, as `label` writes it: training carries it into the checkpoint when every set agrees
        **{k: float(v) for k, v in camera_metadata(CameraConfig(supersample=cfg.supersample)).items()},
        "split": {"by": "recording", "val_recordings": val, "val_names": [names[i] for i in val]},
        "counts": {"train": int(np.sum(~np.isin(rec, val))), "val": int(np.sum(np.isin(rec, val)))},
    }
    write_dataset(cfg.out, cat["frames"], arrays, manifest)
    return json.loads((Path(cfg.out) / "manifest.json").read_text())
