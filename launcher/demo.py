"""``deepracing demo``: the whole loop on one machine, each role its own process, joined by Zenoh on loopback.

    simulator ──screen (shm)──▶ agent ──frames──▶ server ──predictions──▶ controller
        ▲                         │  ◀──────────────── commands ─────────────────┘
        └──── virtual joystick ◀──┘            (all Zenoh traffic through the demo's router)

The demo process itself opens a Zenoh session in mode "router", listening on a free TCP port on
127.0.0.1; every role connects to it (peer mode, scouting off), so any role can be killed and
restarted without taking the others' links down. It waits for readiness (the server's, agent's
and controller's liveliness tokens), shows live progress (lap, speed, boundary failures, loop
rate, latency percentiles), prints a short report and tears everything down — on Ctrl-C too:
children get SIGINT, then SIGKILL after a grace period, die with the demo (PR_SET_PDEATHSIG) and
leave no shared memory behind.

The parts: demo_roles.py (the roles as processes), demo_stats.py (what the demo hears and shows
while it drives), demo_report.py (the closing report and ``--report-json``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import tempfile
import time
import uuid
from pathlib import Path

from launcher.demo_report import report
from launcher.demo_roles import (
    Role,
    build_roles,
    describe_checkpoint,
    model_screen_size,
    pick_checkpoint,
    remove_shm,
    role_alive,
    sim_ready,
    stop_roles,
)
from launcher.demo_stats import AppliedProbe, LiveStats, Printer, progress_table, progress_text, subscribe
from launcher.ports import free_port

# the CLI entry; model_screen_size stays importable from here (tests pick the demo's screen size with it)
__all__ = ["model_screen_size", "register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run the whole loop locally: simulator + agent + server + controller, with live progress",
        description="Starts the simulator (joystick driver), the capture agent, the inference server (shipped "
        "checkpoint) and the controller as separate processes on loopback, drives --laps laps of the "
        "built-in circuit from the model's predictions and reports lap times, boundary failures and latency.",
    )
    p.add_argument("--laps", type=int, default=1, help="laps to drive (default 1)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds of wall time (default: when the laps are done, at most 15 min)",
    )
    p.add_argument("--track", default="builtin", help="track spec for the simulator (default: the built-in circuit)")
    p.add_argument("--checkpoint", type=Path, default=None, help="model checkpoint (default: the shipped one)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="the simulator advances only on new commands (deterministic, as fast as the loop allows)",
    )
    p.add_argument("--metrics-json", type=Path, default=None, help="write the simulator's closed-loop metrics here")
    p.add_argument(
        "--off-track-limit",
        type=float,
        default=10.0,
        metavar="S",
        help="stop when the car has been off the track for S simulated seconds (default 10; 0 = never)",
    )
    p.add_argument(
        "--report-json",
        type=Path,
        default=None,
        help="write the demo's report (outcome, distance, commands, latency percentiles, simulator metrics) here",
    )
    p.add_argument("--car", default="0", help="car id (default 0)")
    p.add_argument(
        "--screen-size",
        default=None,
        metavar="WxH",
        help="simulator screen (default: the checkpoint's input size, which is how training collection renders; "
        "another size is shrunk by the agent, and the model then sees another camera geometry)",
    )
    p.add_argument("--accel", default=None, help="server inference path (default: the server's auto choice)")
    p.add_argument("--server-threads", type=int, default=None, help="server torch threads")
    p.add_argument("--http-port", type=int, default=0, help="server HTTP port (default: any free port)")
    p.add_argument("--log-dir", type=Path, default=None, help="keep each role's log here (default: a temp dir)")
    p.add_argument("--plain", action="store_true", help="plain progress lines instead of a live table")
    p.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="ROLE:ARG",
        help="pass one more argument to a role, e.g. controller:--speed-scale=0.9 (repeatable)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from protocol.errors import UsageError
    from protocol.zenoh_config import ZenohSettings

    if args.laps < 1:
        raise UsageError("--laps must be at least 1")
    note = ""
    if args.checkpoint is None:
        args.checkpoint, note = pick_checkpoint()
    if not args.checkpoint.is_file():
        raise UsageError(f"checkpoint {args.checkpoint} does not exist")
    max_wall = args.duration if args.duration is not None else 900.0
    tmp = tempfile.TemporaryDirectory(prefix="deepracing-demo-")
    log_dir = args.log_dir or Path(tmp.name)
    log_dir.mkdir(parents=True, exist_ok=True)
    metrics_json = args.metrics_json or Path(tmp.name) / "metrics.json"
    instance = uuid.uuid4().hex[:12]
    port, udp_port = free_port(), free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{port}"

    out = Printer(plain=args.plain)
    out.line(
        f"[bold]DeepRacing demo[/bold]: {args.laps} lap(s) of {args.track!r}"
        f"{' (lockstep)' if args.lockstep else ''}; checkpoint {describe_checkpoint(args.checkpoint)}"
    )
    if note:
        out.line(note)
    kept_note = "" if args.log_dir else " (removed at the end unless the run fails; --log-dir DIR keeps them)"
    out.line(f"Zenoh router (this process) on {endpoint}; logs in {log_dir}{kept_note}")

    router = zenoh.open(zenoh.Config.from_json5(ZenohSettings(mode="router", listen=[endpoint]).to_json5()))
    stats = LiveStats()
    with contextlib.suppress(Exception):
        from simulator.metrics import ClosedLoopMetrics
        from simulator.track import load_track

        stats.track = load_track(args.track)
        stats._metrics = ClosedLoopMetrics(stats.track)
    probe = AppliedProbe(instance)
    stats.probe = probe
    subs = subscribe(router, args.car, stats, probe)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    roles = build_roles(args, endpoint, instance, udp_port, log_dir, metrics_json)
    by_name = {r.name: r for r in roles}
    interrupted = False
    sigint = {"n": 0}

    def _on_sigint(_sig, _frm):  # count Ctrl-Cs, so one that lands during teardown still means "interrupted"
        sigint["n"] += 1
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, _on_sigint)
    outcome = "error"
    t_start = time.monotonic()
    try:
        # the server first, alone: it times its inference paths at start-up, and should not do so while
        # the other roles are importing and starting
        by_name["server"].start(env)
        outcome = _wait_ready(router, by_name, args, out, instance, ("server",), t_start)
        if outcome == "ready":
            for name in ("sim", "controller", "agent"):
                by_name[name].start(env)
            outcome = _wait_ready(router, by_name, args, out, instance, ("agent", "controller"), t_start)
        if outcome == "ready":
            t_drive = time.monotonic()
            out.line(f"all roles ready after {t_drive - t_start:.1f} s — driving")
            outcome = _drive(by_name, stats, args, out, max_wall, t_drive)
    except KeyboardInterrupt:
        interrupted, outcome = True, "interrupted"
    finally:
        out.stop()
        stop_order = [by_name[n] for n in ("controller", "agent", "server", "sim")]
        try:
            stop_roles(stop_order)
        except KeyboardInterrupt:  # a second Ctrl-C: kill at once
            for r in stop_order:
                r.signal(signal.SIGKILL)
        for s in subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        probe.close()
        router.close()
        leftovers = remove_shm(instance)
    code = report(outcome, stats, by_name, metrics_json, args, time.monotonic() - t_start, leftovers, out)
    if args.log_dir is None and code != 0:
        kept = Path(tempfile.mkdtemp(prefix="deepracing-demo-logs-"))
        for r in roles:
            with contextlib.suppress(OSError):
                (kept / r.log_path.name).write_bytes(r.log_path.read_bytes())
        out.line(f"role logs kept in {kept}")
    tmp.cleanup()
    signal.signal(signal.SIGINT, previous)
    return 130 if interrupted or sigint["n"] else code


def _wait_ready(
    router,
    by_name: dict[str, Role],
    args,
    out,
    instance: str,
    names: tuple[str, ...],
    t0: float,
    timeout_s: float = 240.0,
) -> str:
    idents = {
        "server": ("server", f"demo-{instance[:8]}"),
        "agent": ("agent", args.car),
        "controller": ("controller", args.car),
    }
    need = {n: idents[n] for n in names}
    ready: set[str] = set()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for name, r in by_name.items():
            if r.proc is not None and not r.alive():
                out.line(f"[red]{name} exited during start-up (code {r.proc.returncode}):[/red]\n{r.tail()}")
                return "error"
        for name, (role, ident) in need.items():
            if name not in ready and role_alive(router, role, ident):
                ready.add(name)
                out.line(f"  {name} ready after {time.monotonic() - t0:.1f} s")
        if "agent" in need and "sim" not in ready and sim_ready(instance):
            ready.add("sim")
            out.line(f"  sim ready after {time.monotonic() - t0:.1f} s")
        if len(ready - {"sim"}) == len(need) and ("agent" not in need or "sim" in ready):
            return "ready"
        time.sleep(0.2)
    out.line(f"[red]not ready after {timeout_s:.0f} s: waiting for {sorted(set(need) - ready)}[/red]")
    return "error"


def _drive(by_name: dict[str, Role], stats: LiveStats, args, out, max_wall: float, t0: float) -> str:
    sim = by_name["sim"]
    next_line = 0.0
    while True:
        now = time.monotonic()
        if not sim.alive():
            return "done" if sim.proc.returncode == 0 else "sim_failed"
        for name in ("server", "agent", "controller"):
            if not by_name[name].alive():
                out.line(f"[red]{name} exited (code {by_name[name].proc.returncode}):[/red]\n{by_name[name].tail()}")
                return "error"
        if now - t0 >= max_wall:
            return "duration"
        if args.off_track_limit > 0 and stats.off_track_s > args.off_track_limit:
            out.line(
                f"the car left the track and stayed off it for {args.off_track_limit:.0f} s of simulated time: "
                "stopping (that is the model's driving, not the loop; --off-track-limit 0 keeps going)"
            )
            return "off_track"
        out.progress(progress_table(stats, args, now - t0))
        if out.plain and now >= next_line:  # --plain, or output that is not a terminal (a file, a pipe)
            next_line = now + 5.0
            out.line(progress_text(stats, args, now - t0))
        time.sleep(0.25)
