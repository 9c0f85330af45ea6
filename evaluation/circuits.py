"""``deepracing evaluate-circuits``: one checkpoint, several circuits, a row each.

Generalising is read circuit by circuit: does the model lap it, and if not, how far it gets. So this
runs ``evaluate-closedloop`` once per circuit, each in its own process (a fault in one costs that row
only, and ``jobs`` of them run side by side), keeps each circuit's own ``report.json`` in
``OUT/<circuit>/`` (the file users already read), and writes ``OUT/report.json``, ``OUT/report.md``
and ``OUT/circuits.png``. A circuit whose report already holds the same settings is not driven again,
so an interrupted evaluation resumes where it stopped.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from controller.pure_pursuit_control import (
    DEFAULT_CURVATURE_PREVIEW_S,
    DEFAULT_PURSUIT_ORIGIN_S,
    DEFAULT_STEERING,
    Steering,
)
from protocol.errors import UsageError

DEFAULT_TRACKS = ("builtin", "procedural:2001", "procedural:2002", "procedural:2003", "procedural:2004")
# The settings a kept report must match to stand for this run (the rest only change how fast it runs).
_SAME = (
    "checkpoint", "track", "laps", "runs", "max_seconds", "seed", "looks", "speed_scale", "pursuit_origin_s", "pilot",
    "expert_margin_m", "steering", "curvature_preview_s", "supersample",
)  # fmt: skip

# settings newer than some kept reports, and the value those reports were made with
_BEFORE = {"supersample": 1}


class CircuitsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    checkpoint: Path
    tracks: list[str] = Field(default=list(DEFAULT_TRACKS), min_length=1)
    laps: int = Field(default=1, ge=1)
    runs: int = Field(default=1, ge=1)
    max_seconds: float = Field(default=200.0, gt=0)
    seed: int = 0
    looks: Literal["plain", "varied"] = "plain"
    supersample: int | None = Field(default=None, ge=1, le=4, description="default: the checkpoint's (1 if none)")
    speed_scale: float | None = Field(default=None, gt=0, description="default: the checkpoint's calibration")
    pursuit_origin_s: float = Field(default=DEFAULT_PURSUIT_ORIGIN_S, ge=0, le=0.5, description="the controller's")
    steering: Steering | None = Field(default=None, description="default: the checkpoint's (pursuit if none)")
    curvature_preview_s: float = Field(
        default=DEFAULT_CURVATURE_PREVIEW_S, ge=0, le=1.0, description="the controller's"
    )
    threads: int = Field(default=1, ge=0, description="torch threads in each circuit's process")
    jobs: int = Field(default=1, ge=1, le=64, description="circuits driven side by side")
    pilot: Literal["model", "expert"] = Field(default="model", description="expert: the controller's ceiling")
    expert_margin_m: float = Field(default=1.0, ge=0, le=3.0)
    out: Path = Path("runs/eval-circuits")
    plots: bool = True
    progress: bool = True


def circuit_dirs(names: list[str]) -> list[str]:
    """A directory name per circuit: its track name, made safe and unique (the same name twice gets -2, -3…)."""
    used: set[str] = set()
    out = []
    for name in names:
        base = "".join(c if c.isascii() and (c.isalnum() or c in "-_.") else "_" for c in name).strip(".") or "track"
        candidate, n = base, 1
        while candidate in used:
            n += 1
            candidate = f"{base}-{n}"
        used.add(candidate)
        out.append(candidate)
    return out


def _command(cfg: CircuitsConfig, track: str, out: Path) -> list[str]:
    return [
        sys.executable, "-m", "launcher.main", "evaluate-closedloop", str(cfg.checkpoint), "--track", track,
        "--laps", str(cfg.laps), "--runs", str(cfg.runs), "--max-seconds", repr(cfg.max_seconds),
        "--seed", str(cfg.seed), "--looks", cfg.looks, "--speed-scale", repr(cfg.speed_scale),
        "--pursuit-origin", repr(cfg.pursuit_origin_s), *(("--steering", cfg.steering) if cfg.steering else ()),
        *(("--supersample", str(cfg.supersample)) if cfg.supersample else ()),
        "--curvature-preview", repr(cfg.curvature_preview_s),
        "--threads", str(cfg.threads), "--pilot", cfg.pilot, "--expert-margin", repr(cfg.expert_margin_m),
        "--no-progress", "--out", str(out),
    ]  # fmt: skip


def _kept(cfg: CircuitsConfig, track: str, out: Path) -> dict | None:
    """The circuit's existing report when it was made with these settings, else None."""
    path = out / "report.json"
    try:
        if path.stat().st_mtime < cfg.checkpoint.stat().st_mtime:  # the checkpoint has changed since
            return None
        report = json.loads(path.read_text())
        made = report["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    want = {**cfg.model_dump(mode="json", include=set(_SAME)), "track": track}
    return None if any(made.get(k, _BEFORE.get(k)) != v for k, v in want.items()) else report


def circuit_row(track: str, name: str, lap_length_m: float, laps: int, report: dict) -> dict:
    """One circuit's line of the table, from its evaluate-closedloop report."""
    s = report["summary"]
    runs = report["runs"]
    lapped = sum(not r["summary"]["crashed"] and r["summary"]["laps_completed"] >= laps for r in runs)
    crash_at = [r["summary"]["distance_m"] for r in runs if r["summary"]["crashed"]]
    share = s["distance_m"] / (laps * lap_length_m) if s.get("distance_m") is not None else 0.0
    return {
        "track": track,
        "name": name,
        "status": "done",
        "lap_length_m": lap_length_m,
        "runs": s["runs"],
        "runs_lapped": lapped,
        "successful_laps": s["successful_laps"],
        "crashes": s["crashes"],
        "crash_at_m": crash_at,
        "distance_m": s["distance_m"],
        "share_of_laps": min(1.0, share),
        "boundary_failures": s["boundary_failures"],
        "bfs_m": s["bfs_m"],
        "mean_lap_time_s": s["mean_lap_time_s"],
        "speed_scale": report["config"].get("speed_scale"),
    }


def _drive(cfg: CircuitsConfig, track: str, name: str, lap_length_m: float) -> dict:
    out = cfg.out / name
    kept = _kept(cfg, track, out)
    if kept is not None:
        return circuit_row(track, name, lap_length_m, cfg.laps, kept) | {"kept": True, "wall_s": None}
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").unlink(missing_ok=True)  # a stale report must not pass for this run's
    t0 = time.perf_counter()
    with open(out / "log.txt", "w") as log:
        rc = subprocess.run(_command(cfg, track, out), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    report = _kept(cfg, track, out) if rc.returncode == 0 else None
    if report is None:
        lines = (out / "log.txt").read_text(errors="replace").strip().splitlines()
        why = lines[-1] if lines else f"exit status {rc.returncode}"
        return {"track": track, "name": name, "status": "failed", "error": why, "wall_s": wall}
    return circuit_row(track, name, lap_length_m, cfg.laps, report) | {"kept": False, "wall_s": wall}


def evaluate_circuits(cfg: CircuitsConfig) -> dict:
    from inference_server.models.registry import load_checkpoint
    from simulator.track import load_track

    if not cfg.checkpoint.is_file():
        raise UsageError(f"checkpoint {cfg.checkpoint} does not exist")
    model = load_checkpoint(cfg.checkpoint)  # not a checkpoint: one error now, not one per circuit
    if cfg.pilot == "expert" and model.metadata.output == "controls":
        raise UsageError("--pilot expert feeds the controller trajectories: give a waypoint or Bézier model")
    if cfg.speed_scale is None:  # the checkpoint's calibration, as evaluate-closedloop takes it
        cfg = cfg.model_copy(update={"speed_scale": model.metadata.speed_scale})
    if cfg.steering is None:  # the checkpoint's steering law, likewise
        cfg = cfg.model_copy(update={"steering": model.metadata.steering or DEFAULT_STEERING})
    if cfg.supersample is None:  # and its render
        cfg = cfg.model_copy(update={"supersample": model.metadata.render_supersample})
    if len(set(cfg.tracks)) != len(cfg.tracks):
        raise UsageError(f"--tracks names a circuit twice: {' '.join(cfg.tracks)}")
    tracks = [load_track(t) for t in cfg.tracks]  # every bad name is reported before anything drives
    names = circuit_dirs([t.name for t in tracks])
    cfg.out.mkdir(parents=True, exist_ok=True)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tracks), desc="circuits", unit="circuit")

    def one(i: int) -> dict:
        row = _drive(cfg, cfg.tracks[i], names[i], float(tracks[i].length))
        if bar is not None:
            bar.set_postfix_str(names[i])
            bar.update(1)
        return row

    with ThreadPoolExecutor(max_workers=cfg.jobs) as pool:
        rows = list(pool.map(one, range(len(tracks))))
    if bar is not None:
        bar.close()
    done = [r for r in rows if r["status"] == "done"]
    summary = {
        "checkpoint": str(cfg.checkpoint),
        "pilot": cfg.pilot,
        "circuits": len(rows),
        "evaluated": len(done),
        "failed": [r["name"] for r in rows if r["status"] != "done"],
        "circuits_lapped": sum(r["runs_lapped"] == r["runs"] for r in done),
        "runs_lapped": sum(r["runs_lapped"] for r in done),
        "runs": sum(r["runs"] for r in done),
        "mean_share_of_laps": sum(r["share_of_laps"] for r in done) / len(done) if done else None,
    }
    report = {"summary": summary, "circuits": rows, "config": json.loads(cfg.model_dump_json())}
    (cfg.out / "report.json").write_text(json.dumps(report, indent=2))
    (cfg.out / "report.md").write_text(markdown_table(rows) + "\n")
    if cfg.plots and done:
        who = (
            cfg.checkpoint.name
            if cfg.pilot == "model"
            else f"the expert's trajectory as {cfg.checkpoint.name}'s output"
        )
        plot_circuits(done, cfg.out / "circuits.png", f"{who}: {cfg.laps} lap(s) × {cfg.runs} run(s)")
    return report


def _outcome(r: dict) -> str:
    if r["status"] != "done":
        return f"not evaluated: {r['error']}"
    parts = [f"lapped {r['runs_lapped']}/{r['runs']}"]
    if r["crash_at_m"]:
        parts.append("crash at " + ", ".join(f"{d:,.0f} m" for d in r["crash_at_m"]))
    timed_out = r["runs"] - r["runs_lapped"] - len(r["crash_at_m"])
    if timed_out:
        parts.append(f"{timed_out} out of time")
    return "; ".join(parts)


def markdown_table(rows: list[dict]) -> str:
    head = (
        "| circuit | lap (m) | outcome | share of the laps driven | boundary failures a run | BFS (m) | mean lap (s) |"
    )
    lines = [head, "| --- | ---: | --- | ---: | ---: | ---: | ---: |"]
    for r in rows:
        if r["status"] != "done":
            lines.append(f"| {r['name']} | | {_outcome(r)} | | | | |")
            continue
        bfs = "" if r["bfs_m"] is None else f"{r['bfs_m']:.2f}"
        lap = "" if r["mean_lap_time_s"] is None else f"{r['mean_lap_time_s']:.1f}"
        lines.append(
            f"| {r['name']} | {r['lap_length_m']:,.0f} | {_outcome(r)} | {100 * r['share_of_laps']:.0f} % "
            f"| {r['boundary_failures']:.1f} | {bfs} | {lap} |"
        )
    return "\n".join(lines)


def plot_circuits(rows: list[dict], path: Path, title: str) -> None:
    """A bar per circuit: the share of the laps driven before a crash (green where every run lapped)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 0.45 * len(rows) + 1.4))
    y = range(len(rows))
    colours = ["tab:green" if r["runs_lapped"] == r["runs"] else "tab:red" for r in rows]
    ax.barh(list(y), [100 * r["share_of_laps"] for r in rows], color=colours)
    for i, r in zip(y, rows, strict=True):
        ax.text(1, i, _outcome(r), va="center", fontsize=8, color="white" if r["share_of_laps"] > 0.3 else "black")
    ax.set_yticks(list(y), [r["name"] for r in rows])
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("share of the laps driven before a crash (%), mean over runs")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
