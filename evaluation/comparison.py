"""The paper's closed-loop comparison beside ours: one table and two plots from a comparison run's reports.

It reads what `scripts/paper_comparison.sh` leaves under its run directory (``CFG/log.csv`` and
``CFG/config.json`` from training, ``ol_CFG/report.json`` from `evaluate-openloop`, ``cl_CFG/report.json``
from `evaluate-closedloop`) and never runs a model, so the table can be rebuilt at any time, also while
configurations are still training (their cells say so).
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from evaluation.openloop import PAPER_TABLE as PAPER_OPENLOOP

# The paper's closed-loop table (5 runs each, arithmetic means; lap time None = DNF) and its longevity test.
PAPER_CLOSED_LOOP: dict[str, dict[str, float | None]] = {
    "pilotnet": {"lap_s": None, "tbf_s": 4.07, "dbf_m": 181.444, "nbf": 1.8, "bfs_m": 4.267, "laps": 0},
    "cnn_lstm": {"lap_s": None, "tbf_s": 6.367, "dbf_m": 304.490, "nbf": 3.6, "bfs_m": 2.539, "laps": 0},
    "waypoint_no3d": {"lap_s": 113.38, "tbf_s": 11.92, "dbf_m": 626.23, "nbf": 6.6, "bfs_m": 7.02, "laps": 1},
    "waypoint": {"lap_s": 106.683, "tbf_s": 16.739, "dbf_m": 855.817, "nbf": 5.6, "bfs_m": 0.239, "laps": 4},
    "bezier_no3d": {"lap_s": 99.95, "tbf_s": 19.01, "dbf_m": 1008.46, "nbf": 7.4, "bfs_m": 2.89, "laps": 5},
    "bezier": {"lap_s": 101.72, "tbf_s": 33.62, "dbf_m": 1786.36, "nbf": 1.8, "bfs_m": 0.041, "laps": 5},
}
PAPER_LAPS_TO_FAILURE = {"bezier": 106, "bezier_no3d": 86, "waypoint": 11, "waypoint_no3d": 1}
ORDER = ("pilotnet", "cnn_lstm", "waypoint_no3d", "waypoint", "bezier_no3d", "bezier", "bezier_stream3d")


@dataclass
class ConfigResult:
    """What one configuration's run directory holds; None where a step has not run (yet)."""

    config: str
    samples_seen: int | None = None
    train_s: float | None = None
    val_loss: float | None = None
    openloop: dict = field(default_factory=dict)
    closedloop: dict = field(default_factory=dict)

    @property
    def status(self) -> str:
        if self.closedloop:
            return "done"
        if self.openloop:
            return "driving"
        return "training" if self.samples_seen else "pending"


def _training(run: Path) -> tuple[int | None, float | None, float | None]:
    """(samples seen, training seconds, last validation loss) from a run's log.csv and config.json."""
    log = run / "log.csv"
    if not log.is_file():
        return None, None, None
    rows = list(csv.DictReader(log.open()))
    if not rows:
        return None, None, None
    batch = (
        json.loads((run / "config.json").read_text()).get("batch_size", 32) if (run / "config.json").is_file() else 32
    )
    last = rows[-1]
    # elapsed_s counts the whole run across resumes, except in runs resumed from a last.pt older than
    # that (it restarted at each part): the sum of each part's last value is right for both
    elapsed = [float(r["elapsed_s"]) for r in rows]
    train_s = sum(a for a, b in zip(elapsed, [*elapsed[1:], 0.0], strict=True) if b < a)
    return int(last["step"]) * int(batch), train_s, float(last["val_loss"])


def _json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def collect(root: Path, configs: tuple[str, ...] = ORDER) -> list[ConfigResult]:
    """One result per configuration, in the paper's order, from the reports under ``root``."""
    out = []
    for cfg in configs:
        samples, train_s, val = _training(root / cfg)
        ol = _json(root / f"ol_{cfg}" / "report.json")
        cl = _json(root / f"cl_{cfg}" / "report.json")
        out.append(
            ConfigResult(
                cfg, samples, train_s, val, openloop=(ol.get("rows") or [{}])[0], closedloop=cl.get("summary", {})
            )
        )
    return out


def _f(v: float | None, fmt: str = "{:.2f}") -> str:
    return "—" if v is None else fmt.format(v)


def _cell(ours: float | None, paper: dict | None, key: str, fmt: str, dnf: bool = False) -> str:
    """``ours \\| paper's`` (only ours for a configuration the paper did not have); None is DNF where ``dnf``."""
    mine = "DNF" if dnf and ours is None else _f(ours, fmt)
    if paper is None:
        return mine
    theirs = paper.get(key)
    return f"{mine} \\| {'DNF' if dnf and theirs is None else _f(theirs, fmt)}"


def markdown(results: list[ConfigResult]) -> str:
    """The closed-loop table, ours beside the paper's (ours | paper in each cell), then open loop and cost."""
    head = (
        "| configuration | successful laps | lap time (s) | boundary failures | BFS (m) | TBF (s) | DBF (m) "
        "| distance per run (m) | crashes |"
    )
    lines = [head, "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        p = PAPER_CLOSED_LOOP.get(r.config)
        s = r.closedloop
        if not s:
            lines.append(f"| {r.config} | *{r.status}* | | | | | | | |")
            continue
        runs = s.get("runs", 0)

        laps = f"{s['successful_laps']}/{runs}" + (f" \\| {p['laps']}/5" if p else "")
        lines.append(
            f"| {r.config} | {laps} | {_cell(s.get('mean_lap_time_s'), p, 'lap_s', '{:.2f}', dnf=True)} | "
            f"{_cell(s.get('boundary_failures'), p, 'nbf', '{:.1f}')} | {_cell(s.get('bfs_m'), p, 'bfs_m', '{:.3f}')} | "
            f"{_cell(s.get('tbf_s'), p, 'tbf_s', '{:.1f}')} | {_cell(s.get('dbf_m'), p, 'dbf_m', '{:.0f}')} | "
            f"{_f(s.get('distance_m'), '{:.0f}')} | {s.get('crashes', '—')} |"
        )
    lines += [
        "",
        "| configuration | samples seen | training (min) | val loss | ADE (m) | FDE (m) | RMSE steering | "
        "RMSE throttle | paper RMSE steering / throttle | model ms p50 (closed loop) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |",
    ]
    for r in results:
        o = r.openloop
        paper = PAPER_OPENLOOP.get(r.config)
        lines.append(
            f"| {r.config} | {_f(r.samples_seen, '{:,}')} | {_f(None if r.train_s is None else r.train_s / 60, '{:.1f}')} "
            f"| {_f(r.val_loss)} | {_f(o.get('ade_m'))} | {_f(o.get('fde_m'))} | {_f(o.get('steer_rmse'), '{:.3f}')} "
            f"| {_f(o.get('throttle_rmse'), '{:.3f}')} | {'{:.3f} / {:.3f}'.format(*paper) if paper else '—'} "
            f"| {_f(r.closedloop.get('model_ms_p50'), '{:.1f}')} |"
        )
    return "\n".join(lines)


def plots(results: list[ConfigResult], out: Path) -> list[str]:
    """distance.png: how far each model drives, and its successful laps beside the paper's;
    openloop_vs_closedloop.png: each model's open-loop error against how far it drove (the paper's claim
    is that the one does not predict the other)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in results if r.closedloop]
    files: list[str] = []
    if not done:
        return files
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    names = [r.config for r in done]
    x = range(len(done))
    ax[0].bar(x, [r.closedloop.get("distance_m", 0) for r in done], color="tab:blue")  # the runs' mean
    ax[0].set_ylabel("distance driven per run (m)")
    ax[0].set_title("ours: how far each model drives (5 runs, ≤ 1 lap)")
    width = 0.4
    ax[1].bar([i - width / 2 for i in x], [r.closedloop.get("successful_laps", 0) for r in done], width, label="ours")
    ax[1].bar(
        [i + width / 2 for i in x], [PAPER_CLOSED_LOOP.get(n, {}).get("laps", 0) for n in names], width, label="paper"
    )
    ax[1].set_ylabel("successful laps of 5")
    ax[1].legend()
    for a in ax:
        a.set_xticks(list(x), names, rotation=30, ha="right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "distance.png", dpi=90)
    plt.close(fig)
    files.append("distance.png")

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for a, key, label in ((ax[0], "ade_m", "open-loop ADE (m)"), (ax[1], "steer_rmse", "open-loop RMSE steering")):
        pts = [(r.openloop.get(key), r.closedloop.get("distance_m", 0), r.config)
               for r in done if r.openloop.get(key) is not None]  # fmt: skip
        for ol, dist, name in pts:
            a.scatter(ol, dist)
            a.annotate(name, (ol, dist), fontsize=8, xytext=(3, 3), textcoords="offset points")
        a.set_xlabel(label)
        a.set_ylabel("closed loop: distance per run (m)")
    ax[0].set_title("trajectory models")
    ax[1].set_title("end-to-end models")
    fig.tight_layout()
    fig.savefig(out / "openloop_vs_closedloop.png", dpi=90)
    plt.close(fig)
    files.append("openloop_vs_closedloop.png")
    return files


def write_comparison(root: Path, out: Path, make_plots: bool = True) -> dict:
    """comparison.md, comparison.json and the plots into ``out``; returns the JSON."""
    results = collect(root)
    out.mkdir(parents=True, exist_ok=True)
    files = plots(results, out) if make_plots else []
    report = {
        "runs": str(root),
        "results": [asdict(r) | {"status": r.status} for r in results],
        "paper_closed_loop": PAPER_CLOSED_LOOP,
        "paper_laps_to_failure": PAPER_LAPS_TO_FAILURE,
        "plots": files,
    }
    (out / "comparison.json").write_text(json.dumps(report, indent=2))
    md = ["Ours \\| the paper's in each cell (the paper: the real game, Australia; ours: our simulator).", ""]
    md += [markdown(results), ""] + [f"![{p}]({p})" for p in files]
    (out / "comparison.md").write_text("\n".join(md) + "\n")
    return report
