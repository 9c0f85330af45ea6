"""``deepracing evaluate-openloop``: models vs the validation split of a labelled dataset.

End-to-end models: RMSE of steering and of the signed longitudinal command (throttle − brake),
as the paper's table. Trajectory models: mean position error over the horizon (ADE), final
position error (FDE) and mean velocity error; Bézier curves are sampled at the label times and
differentiated in closed form, waypoints are compared at their own times (velocity by finite
differences). Writes report.json, report.md and PNG plots (predicted vs true paths, error histograms).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from protocol.errors import UsageError
from training.dataset import SHARP_CORNER_SIDE_M, sharp_corners

PAPER_TABLE = {"pilotnet": (0.179, 0.317), "cnn_lstm": (0.184, 0.302)}


def predict(model, ds, ends: np.ndarray, batch_size: int = 32):
    """Raw model outputs (numpy) for windows ending at ``ends``."""
    import torch

    from training.augment import to_model_input

    md = model.metadata
    outs = []
    with torch.no_grad():
        for i in range(0, len(ends), batch_size):
            b = ds.batch(ends[i : i + batch_size], md.context_length)
            x = to_model_input(torch.from_numpy(b["frames"]), model.input_mean, model.input_std)
            outs.append(model(x).float().numpy())
    return np.concatenate(outs) if outs else np.zeros((0,))


def trajectory_errors(model, pred: np.ndarray, positions: np.ndarray, velocities: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample ADE, FDE and mean velocity error, plus the predicted path and the true one it is compared to."""
    import torch

    from training.losses import bezier_curve, waypoint_targets

    md = model.metadata
    if md.output == "bezier":
        p, v = bezier_curve(torch.from_numpy(pred), positions.shape[1], md.horizon_s)
        p, v = p.numpy(), v.numpy()
        gt_p, gt_v = positions, velocities
    else:
        p = pred
        gt_p = waypoint_targets(torch.from_numpy(positions), p.shape[1]).numpy()
        gt_v = waypoint_targets(torch.from_numpy(velocities), p.shape[1]).numpy()
        dt = md.horizon_s / (p.shape[1] - 1)
        v = np.gradient(p, dt, axis=1)
    d = np.linalg.norm(p - gt_p, axis=-1)
    return {
        "ade": d.mean(1),
        "fde": d[:, -1],
        "vel": np.linalg.norm(v - gt_v, axis=-1).mean(1),
        "lateral": np.abs(p[..., 1] - gt_p[..., 1]).mean(1),
        "pred_path": p,
        "true_path": gt_p,
    }


def corner_turn_ratio(pred_path: np.ndarray, true_path: np.ndarray, side_m: float = SHARP_CORNER_SIDE_M):
    """(ratio, windows): how far the predicted paths end to the side, as a share of the labels', over the
    windows whose label ends more than ``side_m`` to the side (None when there are none).

    Why: the mean errors hide the one that crashes cars. 1.0 turns as far as the expert; a model that
    regresses to the mean in corners scores below 1 even on its own training frames, and a car driven
    by it runs wide in exactly the corners that matter.
    """
    y_true, y_pred = true_path[:, -1, 1], pred_path[:, -1, 1]
    sharp = sharp_corners(true_path, side_m)
    if not sharp.any():
        return None, 0
    return float(np.sum(np.sign(y_true[sharp]) * y_pred[sharp]) / np.sum(np.abs(y_true[sharp]))), int(sharp.sum())


def evaluate_model(checkpoint: Path, ds, split: str, limit: int, batch_size: int) -> tuple[dict, dict]:
    from inference_server.models.registry import configuration_name, load_checkpoint
    from training.losses import controls_target

    try:
        model = load_checkpoint(checkpoint)
    except (ValueError, RuntimeError, KeyError) as exc:
        raise UsageError(f"{checkpoint}: cannot load: {exc}") from None
    md = model.metadata
    ends = ds.window_ends(split, md.context_length)
    if len(ends) == 0:
        raise UsageError(f"{ds.root}: no {split} windows of {md.context_length} frames")
    if limit and len(ends) > limit:
        ends = ends[np.linspace(0, len(ends) - 1, limit).astype(int)]
    pred = predict(model, ds, ends, batch_size)
    name = configuration_name(md)
    row: dict = {"model": name, "checkpoint": str(checkpoint), "output": md.output, "samples": len(ends)}
    detail: dict = {"ends": ends}
    if md.output == "controls":
        import torch

        target = controls_target(torch.from_numpy(ds.arrays["controls"][ends])).numpy()
        err = pred - target
        row["steer_rmse"] = float(math.sqrt(np.mean(err[:, 0] ** 2)))
        row["throttle_rmse"] = float(math.sqrt(np.mean(err[:, 1] ** 2)))
        detail.update(steer_err=err[:, 0], throttle_err=err[:, 1])
    else:
        e = trajectory_errors(model, pred, ds.arrays["positions"][ends], ds.arrays["velocities"][ends])
        for k in ("ade", "fde", "vel", "lateral"):
            row[f"{k}_m" if k != "vel" else "vel_mps"] = float(np.mean(e[k]))
        row["ade_p95_m"] = float(np.quantile(e["ade"], 0.95))
        row["sharp_turn_ratio"], row["sharp_windows"] = corner_turn_ratio(e["pred_path"], e["true_path"])
        detail.update(e)
    return row, detail


def markdown_table(rows: list[dict]) -> str:
    lines = ["| model | checkpoint | samples | RMSE steering | RMSE throttle | ADE (m) | FDE (m) | velocity err (m/s) "
             "| sharp-corner turn (windows) | paper RMSE st/th |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]  # fmt: skip

    def f(v):
        return "—" if v is None else f"{v:.3f}"

    def turn(r):
        ratio = r.get("sharp_turn_ratio")
        return "—" if ratio is None else f"{ratio:.2f} ({r['sharp_windows']})"

    for r in rows:
        paper = PAPER_TABLE.get(r["model"])
        lines.append(
            f"| {r['model']} | {r['checkpoint']} | {r['samples']} | {f(r.get('steer_rmse'))} | {f(r.get('throttle_rmse'))} | "
            f"{f(r.get('ade_m'))} | {f(r.get('fde_m'))} | {f(r.get('vel_mps'))} | {turn(r)} | "
            f"{'{:.3f} / {:.3f}'.format(*paper) if paper else '—'} |"
        )
    return "\n".join(lines)


def _plots(out: Path, rows: list[dict], details: list[dict], samples: int = 4) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    traj = [(r, d) for r, d in zip(rows, details, strict=True) if "pred_path" in d]
    if traj:
        n = len(traj[0][1]["ade"])
        pick = np.linspace(0, n - 1, min(samples, n)).astype(int)
        fig, axes = plt.subplots(1, len(pick), figsize=(4 * len(pick), 4), squeeze=False)
        for j, k in enumerate(pick):
            ax = axes[0, j]
            gt = traj[0][1]["true_path"][k]
            ax.plot(-gt[:, 1], gt[:, 0], "k-", lw=2, label="ground truth")
            for r, d in traj:
                p = d["pred_path"][k]
                ax.plot(-p[:, 1], p[:, 0], "--", label=r["model"])
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("right (m)")
            ax.set_ylabel("forward (m)")
            ax.set_title(f"sample {k}")
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "paths.png", dpi=90)
        plt.close(fig)
        files.append("paths.png")
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for r, d in zip(rows, details, strict=True):
        if "ade" in d:
            ax[0].hist(d["ade"], bins=40, alpha=0.5, label=r["model"])
        if "steer_err" in d:
            ax[1].hist(d["steer_err"], bins=40, alpha=0.5, label=r["model"])
    ax[0].set_xlabel("ADE (m)")
    ax[1].set_xlabel("steering error")
    for a in ax:
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=90)
    plt.close(fig)
    files.append("errors.png")
    return files


def evaluate_openloop(
    checkpoints: list[Path], data: Path, out: Path, split: str = "val", limit: int = 0, batch_size: int = 32,
    plots: bool = True, progress: bool = True,
) -> dict:  # fmt: skip
    """Evaluate each checkpoint; write report.json / report.md / plots into ``out``; return the report."""
    from training.dataset import LabelledDataset

    if not checkpoints:
        raise UsageError("no checkpoints to evaluate")
    for c in checkpoints:
        if not c.exists():
            raise UsageError(f"checkpoint {c} does not exist")
    ds = LabelledDataset.open(data)
    if split == "val" and not ds.val_recordings():
        raise UsageError(f"{data} has no validation recordings; use --split all or relabel with --val-fraction")
    rows, details = [], []
    it = checkpoints
    if progress:
        from tqdm import tqdm

        it = tqdm(checkpoints, desc="evaluate", unit="model")
    for c in it:
        r, d = evaluate_model(c, ds, split, limit, batch_size)
        rows.append(r)
        details.append(d)
    out.mkdir(parents=True, exist_ok=True)
    report = {"dataset": str(data), "split": split, "rows": rows, "paper": PAPER_TABLE}
    report["plots"] = _plots(out, rows, details) if plots else []
    (out / "report.json").write_text(json.dumps(report, indent=2))
    md = [f"# Open-loop evaluation on {data} ({split} split)", "", markdown_table(rows), ""]
    md += [f"![{p}]({p})" for p in report["plots"]]
    (out / "report.md").write_text("\n".join(md) + "\n")
    return report
