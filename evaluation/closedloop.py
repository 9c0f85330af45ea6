"""``deepracing evaluate-closedloop``: a model drives the simulator, in-process and in lockstep.

The simulator steps at its own rate; every 1/frame_rate s the model sees the newest C rendered
frames (at model size) and its output is held until the next frame. Trajectory outputs go through
the controller's own law (controller.pure_pursuit_control: pure pursuit with lookahead γ·v from the
rear axle, bang-bang or PI speed law on the curve's velocity at the lookahead point, traction cap;
waypoints are fitted with a Bézier curve first); end-to-end outputs are applied directly. Metrics come from
simulator.metrics (laps, lap time, boundary failures, BFS, TBF, DBF, distance to the racing line).
A run ends after ``laps`` laps, ``max_seconds``, or when the car is more than ``crash_m`` outside
the track (a crash: the run did not finish). ``until_failure`` is the paper's longevity test: a run
also ends at its first boundary failure, and ``laps_before_failure`` counts the laps it completed
before it (give many ``laps`` and a ``max_seconds`` to match).

``pilot="expert"`` puts the expert's own trajectory (the DAgger label: the path the expert drives from
the car's state, at the expert's pace, fitted as the model's output is) where the model's prediction
goes. That is a perfect model, so its figures are the controller's ceiling: a circuit it does not lap
cleanly, no model of this output shape laps through this controller either.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.pure_pursuit_control import (
    DEFAULT_CURVATURE_PREVIEW_S,
    DEFAULT_GAMMA_S,
    DEFAULT_PURSUIT_ORIGIN_S,
    DEFAULT_SPEED_PREVIEW_S,
    DEFAULT_SPEED_REFERENCE,
    DEFAULT_STEERING,
    PursuitParams,
    Steering,
)
from protocol.errors import UsageError


class ClosedLoopConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    checkpoint: Path
    track: str = "builtin"
    laps: int = Field(default=1, ge=1)
    max_seconds: float = Field(default=240.0, gt=0)
    runs: int = Field(default=1, ge=1)
    sim_rate: float = 60.0
    frame_rate: float | None = None
    gamma_s: float = Field(default=DEFAULT_GAMMA_S, gt=0)
    min_lookahead_m: float = 6.0
    max_lookahead_m: float = Field(default=PursuitParams.max_lookahead_m, gt=0)
    speed_scale: float | None = Field(default=None, gt=0, description="default: the checkpoint's calibration")
    speed_law: Literal["bangbang", "pi"] = "bangbang"
    speed_reference: Literal["lookahead", "preview"] = DEFAULT_SPEED_REFERENCE
    speed_preview_s: float = Field(default=DEFAULT_SPEED_PREVIEW_S, ge=0, le=2.0)
    pursuit_origin_s: float = Field(default=DEFAULT_PURSUIT_ORIGIN_S, ge=0, le=0.5)
    steering: Steering | None = Field(default=None, description="default: the checkpoint's (pursuit if none)")
    curvature_preview_s: float = Field(default=DEFAULT_CURVATURE_PREVIEW_S, ge=0, le=1.0)
    crash_m: float = 8.0
    until_failure: bool = Field(default=False, description="end each run at its first boundary failure (longevity)")
    out: Path = Path("runs/eval-closedloop")
    seed: int = 0
    looks: Literal["plain", "varied"] = Field(default="plain", description="the renderer's look (simulator.looks)")
    supersample: int | None = Field(
        default=None, ge=1, le=4, description="render k× and area-downscale; default: the checkpoint's (1 if none)"
    )
    look_seed: int | None = Field(default=None, description="seed of a varied look (default: the run's seed)")
    threads: int = Field(default=1, ge=0, description="torch intra-op threads (0 = torch's default)")
    pilot: Literal["model", "expert"] = Field(
        default="model", description="expert: the expert's own trajectory in place of the model's (the ceiling)"
    )
    expert_margin_m: float = Field(
        default=1.0, ge=0, le=3.0, description="pilot expert: its racing line kept this far inside the limits"
    )
    progress: bool = True


class TrajectoryPilot:
    """Model output (ego frame at the frame's time) → (steer, throttle, brake) with the product
    controller's own law (``controller.pure_pursuit_control.control``: pure pursuit from the rear
    axle, the configured speed law, traction cap), so closed-loop figures describe the controller
    the demo runs. Waypoint outputs are fitted with a degree-7 Bézier curve, as the server does."""

    def __init__(self, metadata, vehicle, cfg: ClosedLoopConfig):
        from dataclasses import replace

        from controller.config import ControllerSettings
        from controller.node import make_speed_law

        settings = ControllerSettings(speed_law=cfg.speed_law)
        self.md = metadata
        self.params = replace(
            PursuitParams.from_settings(settings),
            gamma=cfg.gamma_s,
            min_lookahead_m=cfg.min_lookahead_m,
            max_lookahead_m=cfg.max_lookahead_m,
            speed_scale=metadata.speed_scale if cfg.speed_scale is None else cfg.speed_scale,
            speed_reference=cfg.speed_reference,
            speed_preview_s=cfg.speed_preview_s,
            pursuit_origin_s=cfg.pursuit_origin_s,
            steering=(metadata.steering or DEFAULT_STEERING) if cfg.steering is None else cfg.steering,
            curvature_preview_s=cfg.curvature_preview_s,
            wheelbase_m=vehicle.wheelbase_m,
            max_steer_rad=vehicle.max_steer_rad,
        )
        self.law = make_speed_law(settings)

    def control(self, out: np.ndarray, speed: float, yaw_rate: float, dt: float) -> tuple[float, float, float]:
        from controller.pure_pursuit_control import control
        from protocol import bezier

        if self.md.output == "controls":
            a = float(out[1])
            return float(np.clip(out[0], -1, 1)), float(np.clip(a, 0, 1)), float(np.clip(-a, 0, 1))
        cp = out.astype(np.float64) if self.md.output == "bezier" else bezier.fit(out.astype(np.float64), 7)
        try:
            c = control(cp, self.md.horizon_s, speed, self.params, self.law, yaw_rate, 0.0, dt)
        except ValueError:  # a curve that does not evaluate: the controller's safe command
            return 0.0, 0.0, 1.0
        return c.steer, c.throttle, c.brake


class ExpertPrediction:
    """What a perfect model would output: the expert's path from the car's state at the expert's pace
    (``training.dagger.expert_label`` with ``label_speed="expert"``, as the shipped model's DAgger
    labels are made), shaped as the checkpoint's output (Bézier control points or waypoints)."""

    def __init__(self, metadata, track, vehicle, margin_m: float):
        from simulator.expert import ExpertConfig, ExpertDriver

        self.md = metadata
        self.expert = ExpertDriver(track, vehicle, ExpertConfig(line_margin_m=margin_m))

    def predict(self, sim) -> np.ndarray:
        from protocol import bezier
        from training.dagger import expert_label

        label = expert_label(sim, self.expert, self.md.horizon_s, self.md.num_waypoints, "expert")
        pos = label["positions"].astype(np.float64)
        return bezier.fit(pos, self.md.bezier_order) if self.md.output == "bezier" else pos


class FeatureWindow:
    """The model's window of the newest C frames, each frame encoded once, as the server's session
    cache does it (before C frames exist the oldest is repeated: a standing start looks the same
    for a few frames). The per-frame CNN is nearly all of a 2D model's cost (one frame 32 ms of 138 ms
    for the whole window, bezier_no3d on one loaded core), so a lockstep lap and a DAgger
    session cost one frame's CNN per prediction instead of C."""

    def __init__(self, model, context_length: int):
        self.model = model
        self.c = context_length
        self._frames: list = []  # normalised (1, 1, 3, H, W): the 3D branch reads the pixels
        self._features: list = []  # (1, F) each, None until a prediction needs it

    def clear(self) -> None:
        self._frames.clear()
        self._features.clear()

    def add(self, image) -> None:
        """The newest (H, W, 3) uint8 frame; encoded only when a prediction needs it."""
        import torch

        self._frames.append(self.model.normalise(torch.from_numpy(image[None, None])))
        self._features.append(None)
        del self._frames[: -self.c], self._features[: -self.c]

    def predict(self) -> np.ndarray:
        """The model's output for the window, as numpy."""
        import torch

        with torch.no_grad():
            todo = [i for i, f in enumerate(self._features) if f is None]
            if todo:
                new = self.model.encode_frames(torch.cat([self._frames[i][0] for i in todo]))
                for j, i in enumerate(todo):
                    self._features[i] = new[j : j + 1]
            pad = self.c - len(self._frames)
            frames = torch.cat([self._frames[0]] * pad + self._frames, dim=1)
            features = torch.stack([self._features[0]] * pad + self._features, dim=1)
            return self.model.head(features, frames)[0].numpy()


def run_once(model, cfg: ClosedLoopConfig, run: int, bar=None) -> dict:
    from simulator.looks import session_look
    from simulator.metrics import ClosedLoopMetrics
    from simulator.track import load_track
    from simulator.world import CameraConfig, SimConfig, Simulator

    md = model.metadata
    track = load_track(cfg.track)
    look = session_look(cfg.looks, cfg.seed + run if cfg.look_seed is None else cfg.look_seed)
    camera = CameraConfig(supersample=cfg.supersample or md.render_supersample)
    sim_cfg = SimConfig(track=cfg.track, frame_rate=cfg.sim_rate, look=look, camera=camera)
    sim = Simulator(sim_cfg, seed=cfg.seed + run, track=track)
    st = sim.reset()
    frame_rate = cfg.frame_rate or float(md.extra.get("frame_rate_hz", 30.0))
    k = max(1, round(cfg.sim_rate / frame_rate))
    pilot = TrajectoryPilot(md, sim.config.vehicle, cfg)
    vcfg = sim.config.vehicle
    # laps from the start line, as the simulator counts them (the grid is a few decimetres past it:
    # counting from the first pose stopped the run on the simulator's count with the report's last
    # lap still that far short)
    metrics = ClosedLoopMetrics(track, vcfg.length_m, vcfg.width_m, origin_s=0.0)
    window = FeatureWindow(model, md.context_length)
    oracle = ExpertPrediction(md, track, vcfg, cfg.expert_margin_m) if cfg.pilot == "expert" else None
    cmd = (0.0, 0.0, 0.0)
    steps = round(cfg.max_seconds * cfg.sim_rate)
    crashed = False
    failed_at = None
    outside_since = None
    model_ms: list[float] = []
    trace = []
    for step in range(steps):
        if step % k == 0:
            if oracle is not None:
                out = oracle.predict(sim)
            else:
                window.add(sim.render(md.image_width, md.image_height))
                t0 = time.perf_counter()
                out = window.predict()
                model_ms.append((time.perf_counter() - t0) * 1e3)
            cmd = pilot.control(out, st.speed, st.yaw_rate, k / cfg.sim_rate)
        st = sim.step(*cmd)
        outside = metrics.update(st.time, st.xz, st.forward[[0, 2]])
        if step % 6 == 0:
            trace.append((st.time, float(st.position[0]), float(st.position[2]), st.speed, *cmd))
        if bar is not None:
            bar.update(1)
        if cfg.until_failure and outside > 0.0:
            failed_at = st.time
            break
        if outside is not None and outside > cfg.crash_m:
            outside_since = st.time if outside_since is None else outside_since
            if st.time - outside_since > 0.5:
                crashed = True
                break
        else:
            outside_since = None
        if min(len(sim.lap_times), metrics.completed_laps) >= cfg.laps:
            break
    summary = metrics.summary()
    summary.update(
        run=run, crashed=crashed, sim_time_s=st.time, model_ms_p50=float(np.median(model_ms)) if model_ms else None
    )
    if cfg.until_failure:
        summary.update(failed_at_s=failed_at, laps_before_failure=int(summary["laps_completed"]))
    return {"summary": summary, "laps": [lap.to_dict() for lap in metrics.laps()], "trace": trace}


def evaluate_closedloop(cfg: ClosedLoopConfig) -> dict:
    import torch

    from inference_server.models.registry import configuration_name, load_checkpoint

    if not cfg.checkpoint.exists():
        raise UsageError(f"checkpoint {cfg.checkpoint} does not exist")
    if cfg.max_lookahead_m < cfg.min_lookahead_m:
        raise UsageError(f"--max-lookahead {cfg.max_lookahead_m} is shorter than --min-lookahead {cfg.min_lookahead_m}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    model = load_checkpoint(cfg.checkpoint)
    if cfg.pilot == "expert" and model.metadata.output == "controls":
        raise UsageError("--pilot expert feeds the controller trajectories: give a waypoint or Bézier model")
    if cfg.speed_scale is None:  # the checkpoint's calibration, recorded in the report as a number
        cfg = cfg.model_copy(update={"speed_scale": model.metadata.speed_scale})
    if cfg.steering is None:  # the checkpoint's steering law, recorded in the report by name
        cfg = cfg.model_copy(update={"steering": model.metadata.steering or DEFAULT_STEERING})
    if cfg.supersample is None:  # the checkpoint's render, recorded in the report as a number
        cfg = cfg.model_copy(update={"supersample": model.metadata.render_supersample})
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.runs * round(cfg.max_seconds * cfg.sim_rate), desc="closed loop", unit="step")
    runs = [run_once(model, cfg, r, bar) for r in range(cfg.runs)]
    if bar is not None:
        bar.close()
    sums = [r["summary"] for r in runs]

    def mean(key):
        vals = [s[key] for s in sums if s.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    summary = {
        "model": configuration_name(model.metadata),
        "pilot": cfg.pilot,
        "checkpoint": str(cfg.checkpoint),
        "track": cfg.track,
        "runs": cfg.runs,
        "successful_laps": int(sum(s["laps_completed"] for s in sums)),
        "crashes": int(sum(s["crashed"] for s in sums)),
        **{
            k: mean(k)
            for k in (
                "mean_lap_time_s",
                "boundary_failures",
                "bfs_m",
                "tbf_s",
                "dbf_m",
                "mean_raceline_distance_m",
                "distance_m",
                "model_ms_p50",
            )
        },
        **(
            {
                "until_failure": True,
                "laps_before_failure": mean("laps_before_failure"),
                "runs_without_failure": int(sum(s["failed_at_s"] is None for s in sums)),
            }
            if cfg.until_failure
            else {}
        ),
    }
    report = {"summary": summary, "runs": runs, "config": json.loads(cfg.model_dump_json())}
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "report.json").write_text(json.dumps(report, indent=2))
    _plot(cfg.out, runs, cfg.track)
    return report


def _plot(out: Path, runs: list[dict], track_spec: str) -> None:
    """The driven paths over the track's limits (a crash marked ×) and speed against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from simulator.track import load_track

    track = load_track(track_spec)
    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    for limit in (track.left_limit, track.right_limit):
        xy = np.vstack([limit, limit[:1]])
        ax[0].plot(xy[:, 0], xy[:, 1], color="0.6", lw=0.8)
    rl = np.vstack([track.raceline.xy, track.raceline.xy[:1]])
    ax[0].plot(rl[:, 0], rl[:, 1], color="0.8", lw=0.6, ls="--", label="racing line")
    for r in runs:
        tr = np.asarray(r["trace"])
        if len(tr):
            (line,) = ax[0].plot(tr[:, 1], tr[:, 2], lw=1.2, label=f"run {r['summary']['run']}")
            if r["summary"].get("crashed"):
                ax[0].plot(tr[-1, 1], tr[-1, 2], "x", color=line.get_color(), ms=10, mew=2)
            ax[1].plot(tr[:, 0], tr[:, 3], lw=1, color=line.get_color())
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].legend(loc="best", fontsize=8)
    ax[0].set_title(f"path on {track.name} (world x, z; × = crash)")
    ax[1].set_xlabel("time (s)")
    ax[1].set_ylabel("speed (m/s)")
    fig.tight_layout()
    fig.savefig(out / "closedloop.png", dpi=90)
    plt.close(fig)
