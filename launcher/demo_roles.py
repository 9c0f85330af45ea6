"""The demo's roles as processes: what each is started with, starting and stopping them, their readiness.

Every role is ``python -m launcher.main ROLE …`` in its own session (Ctrl-C reaches the demo only: it
stops them in order), dies with the demo (PR_SET_PDEATHSIG) and logs to its own file.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROLES = ("sim", "server", "agent", "controller")


def _die_with_parent() -> None:  # runs in the child before exec (Linux): no orphans if the demo is killed
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Role:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    log_file: object = None

    def start(self, env: dict[str, str]) -> None:
        self.log_file = open(self.log_path, "wb")  # noqa: SIM115 - kept open for the child's lifetime
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "launcher.main", *self.argv],
            stdout=self.log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,  # Ctrl-C reaches the demo only; it stops the roles in order
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)

    def tail(self, lines: int = 15) -> str:
        with contextlib.suppress(OSError):
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        return ""


def stop_roles(roles: list[Role], grace_s: float = 8.0) -> None:
    """SIGINT in order (controller first: the agent's deadman then holds the car safe), SIGKILL stragglers."""
    for r in roles:
        r.signal(signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for r in roles:
        if r.proc is None:
            continue
        with contextlib.suppress(subprocess.TimeoutExpired):
            r.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
        if r.alive():
            r.signal(signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                r.proc.wait(timeout=3)
        if r.log_file:
            r.log_file.close()


def remove_shm(instance: str) -> list[str]:
    """Unlink the simulator's blocks if a killed simulator left them behind; returns what was removed."""
    from protocol.shm import joystick_name, screen_name

    removed = []
    for name in (screen_name(instance), joystick_name(instance)):
        p = Path("/dev/shm") / name
        if p.exists():
            with contextlib.suppress(OSError):
                p.unlink()
                removed.append(name)
    return removed


def role_alive(session, role: str, name: str) -> bool:
    """Whether ``role`` ``name`` holds its liveliness token on the bus now (asked, 0.3 s at most)."""
    from protocol import keys

    return bool(list(session.liveliness().get(keys.alive(role, name), timeout=0.3)))


def sim_ready(instance: str) -> bool:
    """The simulator has created its screen and joystick (it does so once its track is loaded)."""
    from protocol.shm import joystick_name, screen_name

    return all((Path("/dev/shm") / n).exists() for n in (screen_name(instance), joystick_name(instance)))


def describe_checkpoint(path: Path) -> str:
    from inference_server.models.base import read_metadata

    m = read_metadata(path)
    prov = ", ".join(f"{k}={v}" for k, v in list(m.training.items())[:6]) or "no training record"
    return (
        f"{path} — {m.model_id or m.architecture} v{m.version} ({m.architecture}{' + 3D conv' if m.use_3d else ''},"
        f" output {m.output}, C={m.context_length}); {prov}"
    )


def steps_per_model_frame(path: Path, sim_rate_hz: float = 60.0) -> int:
    """Simulator frames (1/60 s) between two frames the model sees: its training frame rate decides."""
    from inference_server.models.base import read_metadata

    rate = float(read_metadata(path).extra.get("frame_rate_hz", sim_rate_hz))
    return max(1, round(sim_rate_hz / rate))


def model_screen_size(path: Path) -> str:
    """``WxH`` of the model's input: what the agent sends and the server accepts.

    The renderer keeps square pixels and a fixed horizontal field of view, so a 1280×720 screen shrunk
    to 200×66 is a different picture (taller vertical field of view, horizon elsewhere) from a native
    200×66 render — the frames the model was trained on: the demo's screen is this size, or a whole
    multiple of it (:func:`sim_screen_size`)."""
    from inference_server.models.base import read_metadata

    m = read_metadata(path)
    return f"{m.image_width}x{m.image_height}"


def sim_screen_size(path: Path) -> str:
    """``WxH`` of the simulator's screen in the demo: the model's input times the render it learnt
    (``camera_supersample``, 1 for the shipped checkpoints), so that the agent's area downscale of the screen
    makes the supersampled view it was trained on, as it would from the game's frame."""
    from inference_server.models.base import read_metadata

    m = read_metadata(path)
    k = m.render_supersample
    return f"{m.image_width * k}x{m.image_height * k}"


def pick_checkpoint() -> tuple[Path, str]:
    """The shipped checkpoint; until one is shipped, the newest one our pipeline made under runs/ (said so)."""
    from inference_server.config import default_checkpoint
    from protocol.errors import UsageError

    try:
        return default_checkpoint(), ""
    except UsageError:
        runs = Path(__file__).resolve().parents[1] / "runs"
        made = sorted(runs.rglob("*.pt"), key=lambda p: p.stat().st_mtime) if runs.is_dir() else []
        if not made:
            raise
        return made[-1], (
            f"no checkpoint is shipped yet: using the newest one our pipeline has made, {made[-1]} "
            "(pass --checkpoint to choose)"
        )


def build_roles(args, endpoint: str, instance: str, udp_port: int, log_dir: Path, metrics_json: Path) -> list[Role]:
    # every role also listens on a free loopback port: the router's gossip then links the roles directly
    # (one hop agent → server → controller → agent, no detour through the router process)
    connect = ["--connect", endpoint, "--listen", "tcp/127.0.0.1:0"]
    sim = [
        "sim",
        "--track",
        args.track,
        "--driver",
        "joystick",
        "--laps",
        str(args.laps),
        "--screen",
        instance,
        "--screen-size",
        args.screen_size or sim_screen_size(args.checkpoint),
        "--joystick",
        instance,
        "--udp",
        f"127.0.0.1:{udp_port}",
        "--metrics-json",
        str(metrics_json),
    ]
    if args.lockstep:
        # one command per model frame: the simulator must render at the rate the model was trained on
        sim += ["--lockstep", "--steps-per-command", str(steps_per_model_frame(args.checkpoint))]
    server = ["server", "--name", f"demo-{instance[:8]}", "--http-port", str(args.http_port), *connect]
    server += ["--checkpoint", str(args.checkpoint)] if args.checkpoint else []
    server += ["--accel", args.accel] if args.accel else []
    server += ["--threads", str(args.server_threads)] if args.server_threads else []
    agent = [
        "agent",
        "--car",
        args.car,
        "--frame-source",
        f"sim:{instance}",
        "--frame-size",
        model_screen_size(args.checkpoint),  # what the server accepts (it rejects other sizes)
        "--udp-port",
        str(udp_port),
        "--joystick",
        f"sim:{instance}",
        *connect,
    ]
    controller = ["controller", "--car", args.car, *connect]
    controller += ["--lockstep"] if args.lockstep else []  # exactly one command (= one sim step) per prediction
    agent += ["--command-max-age-ms", "0"] if args.lockstep else []  # the world waits for the model: no age limit
    argv = {"sim": sim, "server": server, "agent": agent, "controller": controller}
    for extra in args.extra:
        role, _, arg = extra.partition(":")
        if role not in argv or not arg:
            from protocol.errors import UsageError

            raise UsageError(f"--extra {extra!r}: expected ROLE:ARG with ROLE one of {', '.join(ROLES)}")
        argv[role].append(arg)
    return [Role(name, argv[name], log_dir / f"{name}.log") for name in ROLES]
