"""``deepracing evaluate-stretch``: open loop along the expert's own drive through a stretch of a lap.

Closed loop says where a model leaves the track, not why: by then its own errors have put the car
where no label was ever made. Here the expert drives, so every state is one the labels cover, and at
every frame the model's prediction is set against what the expert drives from there (the DAgger
label, ``training.dagger.expert_label``). Where the error jumps along the lap is where the model
misreads the view. Writes report.json (per-frame rows, a summary), a plot against lap distance, and
the view where the model was most wrong with both paths drawn on it (worst.png).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from protocol.errors import UsageError


class StretchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    checkpoint: Path
    track: str = "builtin"
    from_m: float = Field(default=0.0, ge=0, description="lap distance where the stretch starts (m)")
    to_m: float | None = Field(default=None, gt=0, description="where it ends (m; default one lap on)")
    lead_in_m: float = Field(default=200.0, ge=0, description="the expert drives this far before the stretch")
    looks: Literal["plain", "varied"] = "plain"
    supersample: int | None = Field(default=None, ge=1, le=4, description="default: the checkpoint's (1 if none)")
    seed: int = 0
    threads: int = Field(default=1, ge=0)
    out: Path = Path("runs/eval-stretch")
    plots: bool = True
    progress: bool = True


def _drive(model, cfg: StretchConfig, track, to_m: float, bar=None) -> tuple[list[dict], dict]:
    """The rows, and the frame where the end point was furthest off (its picture only with ``cfg.plots``)."""
    from evaluation.closedloop import FeatureWindow
    from evaluation.openloop import trajectory_errors
    from simulator.expert import ExpertDriver
    from simulator.looks import session_look
    from simulator.world import CameraConfig, SimConfig, Simulator
    from training.dagger import expert_label

    md = model.metadata
    frame_rate = float(md.extra.get("frame_rate_hz", 60.0))
    look = session_look(cfg.looks, cfg.seed)
    camera = CameraConfig(supersample=cfg.supersample or md.render_supersample)
    sim_cfg = SimConfig(track=cfg.track, frame_rate=frame_rate, look=look, camera=camera)
    sim = Simulator(sim_cfg, seed=cfg.seed, track=track)
    driver = ExpertDriver(track, sim.config.vehicle)  # drives the car
    labeller = ExpertDriver(track, sim.config.vehicle)  # drives the forks that make the labels
    start = (cfg.from_m - cfg.lead_in_m) % track.length
    st = sim.reset(progress=start)
    st = sim.set_speed(driver.target_speed(st))
    window = FeatureWindow(model, md.context_length)
    begin = st.total_distance + (cfg.from_m - start) % track.length
    end = begin + (to_m - cfg.from_m)
    rows: list[dict] = []
    worst: dict = {"fde_m": -1.0}
    limit = round((end - st.total_distance) / 5.0 * frame_rate) + round(60 * frame_rate)  # ≥ 5 m/s, +1 min
    for _ in range(limit):
        frame = sim.render(md.image_width, md.image_height)
        window.add(frame)
        if st.total_distance >= begin:
            out = window.predict()
            label = expert_label(sim, labeller, md.horizon_s, md.num_waypoints)
            e = trajectory_errors(model, out[None], label["positions"][None], label["velocities"][None])
            if cfg.plots and e["fde"][0] > worst["fde_m"]:
                worst = {"fde_m": float(e["fde"][0]), "lap_distance_m": float(st.lap_distance), "frame": frame}
                worst["view"] = _view_with_paths(sim, frame.shape, e["true_path"][0], e["pred_path"][0])
            rows.append({
                "lap_distance_m": float(st.lap_distance), "speed_mps": float(st.speed),
                "ade_m": float(e["ade"][0]), "fde_m": float(e["fde"][0]),
                "predicted_end": [float(v) for v in e["pred_path"][0, -1]],
                "expert_end": [float(v) for v in e["true_path"][0, -1]],
            })  # fmt: skip
            if bar is not None:
                bar.update(1)
        if st.total_distance >= end:
            break
        st = sim.step(*driver.control(st))
    return rows, worst


VIEW_SCALE = 3  # the worst frame's picture: the model's input size × this
EXPERT_BGR, MODEL_BGR = (60, 200, 60), (0, 140, 255)


def _view_with_paths(sim, input_shape: tuple, expert: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """The driver's view at VIEW_SCALE × the model's input, the expert's and the model's paths drawn on
    the ground (BGR, for cv2)."""
    import cv2

    h, w = input_shape[0] * VIEW_SCALE, input_shape[1] * VIEW_SCALE
    view = np.ascontiguousarray(sim.render(w, h)[..., ::-1])
    for path, colour in ((expert, EXPERT_BGR), (predicted, MODEL_BGR)):
        uv, visible = sim.project_ground(path, w, h)
        pts = np.round(uv[visible] * 16).astype(np.int32)  # 4 fractional bits: sub-pixel lines
        cv2.polylines(view, [pts], False, colour, 2, cv2.LINE_AA, shift=4)
    return view


def _worst_picture(out: Path, worst: dict) -> str:
    """What the model saw where it was most wrong (its own input, enlarged), over the same view with
    the expert's path (green) and its prediction (orange): so a reader sees what misled it."""
    import cv2

    view = worst["view"]
    seen = cv2.resize(worst["frame"][..., ::-1], (view.shape[1], view.shape[0]), interpolation=cv2.INTER_NEAREST)
    img = np.concatenate([seen, view], axis=0)
    caption = f"{worst['lap_distance_m']:.0f} m: the model's input (top); end point {worst['fde_m']:.1f} m off"
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, caption, (6, 18), font, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    y = view.shape[0] + 18
    cv2.putText(img, "expert", (6, y), font, 0.5, EXPERT_BGR, 1, cv2.LINE_AA)
    cv2.putText(img, "model", (66, y), font, 0.5, MODEL_BGR, 1, cv2.LINE_AA)
    cv2.imwrite(str(out / "worst.png"), img)
    return "worst.png"


def _plot(out: Path, rows: list[dict], title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = np.array([r["lap_distance_m"] for r in rows])
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(s, [r["ade_m"] for r in rows], label="ADE")
    ax[0].plot(s, [r["fde_m"] for r in rows], label="FDE (end of the horizon)")
    ax[0].set_ylabel("error (m)")
    ax[0].legend(fontsize=8)
    ax[0].set_title(title)
    ax[1].plot(s, [r["expert_end"][1] for r in rows], "k-", label="expert")
    ax[1].plot(s, [r["predicted_end"][1] for r in rows], "--", label="model")
    ax[1].set_ylabel("end point, lateral (m, + left)")
    ax[1].set_xlabel("lap distance (m)")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "stretch.png", dpi=90)
    plt.close(fig)
    return "stretch.png"


def evaluate_stretch(cfg: StretchConfig) -> dict:
    import torch

    from inference_server.models.registry import configuration_name, load_checkpoint
    from simulator.track import load_track

    if not cfg.checkpoint.exists():
        raise UsageError(f"checkpoint {cfg.checkpoint} does not exist")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    model = load_checkpoint(cfg.checkpoint).eval()
    if model.metadata.output == "controls":
        raise UsageError(f"{cfg.checkpoint} predicts controls, not a path: evaluate-stretch compares paths")
    if cfg.supersample is None:  # the checkpoint's render, recorded in the report as a number
        cfg = cfg.model_copy(update={"supersample": model.metadata.render_supersample})
    track = load_track(cfg.track)
    if cfg.from_m >= track.length:
        raise UsageError(f"--from {cfg.from_m:g}: the lap of {track.name} is {track.length:.0f} m")
    to_m = cfg.from_m + track.length if cfg.to_m is None else cfg.to_m
    if to_m <= cfg.from_m:
        raise UsageError(f"--to {to_m:g} is not after --from {cfg.from_m:g}")
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(desc="stretch", unit="frame")
    rows, worst_view = _drive(model, cfg, track, to_m, bar)
    if bar is not None:
        bar.close()
    if not rows:
        raise UsageError(f"the expert never reached {cfg.from_m:g} m on {track.name}")
    worst = max(rows, key=lambda r: r["fde_m"])
    summary = {
        "model": configuration_name(model.metadata),
        "checkpoint": str(cfg.checkpoint),
        "track": cfg.track,
        "from_m": cfg.from_m,
        "to_m": to_m,
        "frames": len(rows),
        "ade_m": float(np.mean([r["ade_m"] for r in rows])),
        "fde_m": float(np.mean([r["fde_m"] for r in rows])),
        "worst_fde_m": worst["fde_m"],
        "worst_at_m": worst["lap_distance_m"],
    }
    cfg.out.mkdir(parents=True, exist_ok=True)
    plots = []
    if cfg.plots:
        plots = [_plot(cfg.out, rows, f"{summary['model']} on {track.name}: open loop along the expert")]
        plots.append(_worst_picture(cfg.out, worst_view))
    report = {"summary": summary, "rows": rows, "plots": plots, "config": json.loads(cfg.model_dump_json())}
    (cfg.out / "report.json").write_text(json.dumps(report, indent=2))
    return report
