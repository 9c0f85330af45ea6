"""The demo's closing report: the lines it prints and the ``--report-json`` it writes."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

from launcher.demo_stats import LiveStats, p50_p99, percentile

PAPER_LOOP_MS = 61.0


def report(outcome, stats: LiveStats, by_name, metrics_json: Path, args, wall_s: float, leftovers, out) -> int:
    metrics = None
    if metrics_json.is_file():
        with contextlib.suppress(ValueError, OSError):
            metrics = json.loads(metrics_json.read_text())
    loop = list(stats.loop_ms)
    summary = (metrics or {}).get("summary", metrics or {}) if isinstance(metrics, dict) else {}
    lines = [
        f"outcome: {outcome} after {wall_s:.1f} s wall time",
        f"{stats.progress_m:.0f} m along the track ({stats.distance_m:.0f} m driven), top speed {stats.max_speed * 3.6:.0f} km/h, "
        f"boundary failures (live count) {stats.boundary_failures}",
        *(
            [
                f"crashed (more than {stats.crash_m:g} m outside for {stats.crash_s:g} s, as evaluate-closedloop "
                f"counts) {stats.crash_progress_m:.0f} m along the track, {stats.crash_time_s:.1f} s simulated"
            ]
            if stats.crash_progress_m is not None
            else []
        ),
        f"commands {stats.n_commands} ({stats.n_safe} safe); capture → command sent {p50_p99(loop)} (context, "
        f"not comparable: the paper's loop was {PAPER_LOOP_MS:g} ms on a GTX 1080Ti in the real game)",
    ]
    applied = list(stats.probe.applied_ms) if stats.probe is not None else []
    if applied:
        lines.append(f"capture → command applied by the agent {p50_p99(applied)}")
    if summary:
        keys_ = (
            "laps_completed",
            "boundary_failures",
            "mean_lap_time_s",
            "best_lap_time_s",
            "bfs_m",
            "mean_raceline_distance_m",
        )
        lines.append("simulator metrics: " + ", ".join(f"{k} {_fmt(summary.get(k))}" for k in keys_ if k in summary))
    if args.metrics_json:
        lines.append(f"metrics JSON: {args.metrics_json}" + ("" if metrics else " (the simulator wrote none)"))
    if leftovers:
        lines.append(f"removed leftover shared memory: {', '.join(leftovers)}")
    out.line("[bold]report[/bold]\n  " + "\n  ".join(lines))
    if args.report_json:
        doc = {
            "outcome": outcome,
            "wall_s": wall_s,
            "checkpoint": str(args.checkpoint),
            "distance_m": stats.distance_m,
            "progress_m": stats.progress_m,
            "crash_progress_m": stats.crash_progress_m,  # None: no crash by evaluate-closedloop's rule
            "crash_time_s": stats.crash_time_s,
            "max_speed_mps": stats.max_speed,
            "boundary_failures_live": stats.boundary_failures,
            "commands": stats.n_commands,
            "safe_commands": stats.n_safe,
            "frames_measured": len(loop),
            "capture_to_command_sent_ms": {"p50": percentile(loop, 50), "p99": percentile(loop, 99)},
            "capture_to_command_applied_ms": {"p50": percentile(applied, 50), "p99": percentile(applied, 99)},
            "simulator_metrics": metrics,
        }
        args.report_json.parent.mkdir(parents=True, exist_ok=True)
        args.report_json.write_text(json.dumps(doc, indent=2, default=str))
    if outcome in ("error", "sim_failed"):
        for name, r in by_name.items():
            if r.proc is not None and r.proc.returncode not in (0, None, -2, 130):
                out.line(f"--- {name} log (exit {r.proc.returncode}) ---\n{r.tail()}")
        return 1
    return 0


def _fmt(v) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)
