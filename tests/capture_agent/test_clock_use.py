"""Every stamp on the game path comes from protocol.clock_now.now_ns (AST check): on Windows before
Python 3.13 ``time.monotonic_ns`` moves in 15.6 ms steps, so no game-path module may read it (or the
wall clock) to stamp a frame, a datagram or a command."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
# calibrate grabs one frame and stamps nothing
EXEMPT = {"capture_agent/calibrate.py"}
# the kernel's SO_TIMESTAMPNS is CLOCK_REALTIME: the listener reads the wall clock beside now_ns
# to convert it (Linux only)
WALL_OK = {"capture_agent/telemetry/udp.py"}
# the modules that stamp frames, datagrams and commands
STAMPERS = (
    "capture_agent/agent.py",
    "capture_agent/sources/base.py",
    "capture_agent/sources/files.py",
    "capture_agent/sources/screen.py",
    "capture_agent/telemetry/udp.py",
    "capture_agent/telemetry/replay.py",
    "capture_agent/publish.py",
    "capture_agent/joystick/deadman.py",
    "capture_agent/latency.py",
)


def _time_calls(path: Path) -> list[tuple[int, str]]:
    """``time.X`` attribute reads (calls or references) of the stamping clocks."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        is_time = isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "time"
        if is_time and node.attr in ("monotonic_ns", "time_ns", "time", "perf_counter_ns"):
            out.append((node.lineno, node.attr))
        if isinstance(node, ast.ImportFrom) and node.module == "time":
            out += [(node.lineno, a.name) for a in node.names if a.name in ("monotonic_ns", "time_ns", "time")]
    return out


def test_no_game_path_module_stamps_with_the_time_module():
    bad = []
    for path in sorted((REPO / "capture_agent").rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        if rel in EXEMPT:
            continue
        for line, attr in _time_calls(path):
            if attr == "perf_counter_ns" and rel == "capture_agent/agent.py":
                continue  # a duration (the ring insert), never a stamp
            if attr == "time_ns" and rel in WALL_OK:
                continue
            bad.append(f"{rel}:{line}: time.{attr}")
    assert not bad, "use protocol.clock_now.now_ns:\n" + "\n".join(bad)


def test_the_stamping_modules_use_now_ns():
    for rel in STAMPERS:
        tree = ast.parse((REPO / rel).read_text())
        imported = any(
            isinstance(n, ast.ImportFrom)
            and n.module == "protocol.clock_now"
            and any(a.name == "now_ns" for a in n.names)
            for n in ast.walk(tree)
        )
        called = any(isinstance(n, ast.Name) and n.id == "now_ns" for n in ast.walk(tree))
        assert imported and called, rel
