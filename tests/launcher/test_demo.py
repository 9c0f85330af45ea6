"""`deepracing demo` as a user runs it: it starts the four roles, and Ctrl-C tears them all down —
no orphan processes, no shared memory left behind."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from inference_server.models.base import save_checkpoint
from protocol.shm import ScreenBuffer
from tests.inference_server.serving_helpers import small_model
from tests.net_helpers import wait_for


def _children(pid: int) -> set[int]:
    """The role processes ``pid`` started, from /proc (not Python's own helpers: the shared-memory
    resource tracker the demo's process starts when it first opens the simulator's screen)."""
    kids = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                cmdline = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid and b"launcher.main" in cmdline:
                kids.add(int(d.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()


def test_ctrl_c_stops_every_role_and_leaves_no_shared_memory(tmp_path):
    ckpt = tmp_path / "m.pt"
    # not the usual 200x66: the simulator's screen and the agent's frames must follow the checkpoint
    save_checkpoint(ckpt, small_model("bezier_no3d", image_width=240, image_height=80))
    shm_before = {p.name for p in Path("/dev/shm").iterdir()}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "launcher.main",
            "demo",
            "--checkpoint",
            str(ckpt),
            "--plain",
            "--duration",
            "120",
            "--off-track-limit",
            "0",  # an untrained model leaves the track: the demo must not stop by itself before Ctrl-C
            "--log-dir",
            str(tmp_path / "logs"),
            "--extra",
            "server:--accel=eager",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "driving" in line:
                break
        assert any("driving" in ln for ln in lines), "".join(lines)
        kids = _children(proc.pid)
        assert len(kids) == 4, (kids, "".join(lines))
        new_shm = {p.name for p in Path("/dev/shm").iterdir()} - shm_before
        assert len({n for n in new_shm if n.startswith("deepracing-")}) == 2  # the simulator's screen and joystick
        # the simulator draws at the model's input size, as training collection renders (a bigger screen
        # shrunk by the agent is another camera geometry: the shipped model then left the track at 190 m)
        (screen,) = (n for n in new_shm if n.startswith("deepracing-screen-"))
        buf = ScreenBuffer(screen.removeprefix("deepracing-screen-"))
        try:
            assert (buf.width, buf.height) == (240, 80)
        finally:
            buf.close()
        time.sleep(2.0)  # let it drive a little
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines) + out
    assert proc.returncode == 130, text
    assert "report" in text and "commands" in text
    n, safe = (int(v) for v in re.search(r"commands (\d+) \((\d+) safe\)", text).groups())
    assert n > safe, text  # the server took the agent's 240x80 frames and predicted
    assert wait_for(lambda: not any(_alive(k) for k in kids), 5), [k for k in kids if _alive(k)]
    left = {p.name for p in Path("/dev/shm").iterdir()} & new_shm  # ours and Zenoh's shared-memory segments
    assert not left, left
