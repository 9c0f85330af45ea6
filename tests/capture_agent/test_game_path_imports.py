"""The game path (``deepracing agent`` on a Windows game host) must not reach a POSIX-only or a
simulator-only module: the simulator's shared memory (protocol.shm: ``resource_tracker``,
``/dev/shm``) and the demo's process groups are fine for the simulator, and nowhere else.

Three checks, all runnable on Linux:

* a fresh interpreter in which the POSIX-only stdlib modules and the simulator-only modules cannot
  be imported (as on Windows, where they do not exist) imports every game-path module, parses the
  documented game command, and runs the agent for a moment with UDP, Zenoh and no frame source;
  any attempt by our own code to import a blocked module is reported with its file and line;
* every import statement in the game-path sources, function-level ones included, is checked: a
  simulator-only module may be imported only under an ``if`` that chose the ``sim`` spec;
* no game-path source names a POSIX-only call (``os.killpg``, ``os.setsid``, ``/dev/shm``, …).

It also checks the install metadata (the Windows pad and capture libraries in ``[agent]``) and the
display-delay offset applied to frame times, which belong to the same game path.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# only the simulator (or the demo) needs these
SIM_ONLY = ("simulator", "protocol.shm", "capture_agent.sources.sim", "capture_agent.joystick.sim", "launcher.demo")
# other roles, which the game host does not install
OTHER_ROLES = ("torch", "inference_server", "controller", "training", "evaluation")
# stdlib modules that exist on POSIX only (Windows has none of them)
POSIX_ONLY = (
    "fcntl",
    "resource",
    "termios",
    "tty",
    "pty",
    "grp",
    "pwd",
    "syslog",
    "_posixshmem",
    "multiprocessing.resource_tracker",
)
POSIX_CALLS = ("killpg", "setsid", "getpgid", "setpgrp", "fork", "SIGKILL", "SIGHUP", "SIGUSR1", "/dev/shm")


def game_path_modules() -> list[str]:
    """Every capture_agent module but the simulator's, the protocol modules, and the launcher's entry."""
    import capture_agent
    import protocol

    names = []
    for pkg, prefix in ((capture_agent, "capture_agent."), (protocol, "protocol.")):
        names += [prefix.rstrip(".")] + [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix)]
    names = [n for n in names if not n.startswith(SIM_ONLY)]
    return [*names, "launcher", "launcher.main"]


def _source(module: str) -> Path:
    base = REPO.joinpath(*module.split("."))
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


CHILD = r"""
import importlib, json, os, sys, time, traceback
from importlib.abc import MetaPathFinder

REPO = sys.argv[1]
BLOCKED = json.loads(sys.argv[2])
MODULES = json.loads(sys.argv[3])
attempts, failures = [], {}

def blocked(name):
    return any(name == b or name.startswith(b + ".") for b in BLOCKED)

class Block(MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if not blocked(name):
            return None
        f = sys._getframe(1)
        while f is not None and (f.f_code.co_filename.startswith("<frozen") or "importlib" in f.f_code.co_filename):
            f = f.f_back
        fn = f.f_code.co_filename if f is not None else "?"
        if fn.startswith(REPO) and "/.venv/" not in fn and "site-packages" not in fn:
            attempts.append(f"{os.path.relpath(fn, REPO)}:{f.f_lineno} imports {name}")
        raise ModuleNotFoundError(f"{name} is blocked (not on the game path)", name=name)

for name in list(sys.modules):
    if blocked(name):
        del sys.modules[name]
sys.meta_path.insert(0, Block())

for m in MODULES:
    try:
        importlib.import_module(m)
    except Exception:
        failures[m] = traceback.format_exc(limit=3)

# the documented game command, parsed and turned into settings as `deepracing agent` does
try:
    from launcher.main import build_parser
    from capture_agent.cli import settings_from_args
    args = build_parser("capture_agent.cli").parse_args(
        ["agent", "--frame-source", "screen:1", "--roi", "0,200,1920,640", "--joystick", "vigem",
         "--mode", "client", "--connect", "tcp/192.0.2.1:7447", "--display-delay-ms", "33"])
    s = settings_from_args(args)
    assert s.joystick == "vigem" and s.display_delay_ms == 33.0
    from capture_agent.joystick import open_backend
    from protocol.errors import UsageError
    for spec in ("vigem", "vjoy:1", "none"):
        try:
            open_backend(spec).close()
        except UsageError:
            pass  # not Windows: one line, and nothing simulator-only was reached
    # the agent itself for a moment: UDP listener, telemetry pipeline, Zenoh, deadman (null pad)
    from capture_agent.agent import Agent
    from capture_agent.config import load_settings
    port = int(sys.argv[4])
    s = load_settings(None, {"frame_source": "none", "udp_host": "127.0.0.1", "udp_port": 0,
                             "joystick": "none", "status_interval_s": 0,
                             "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}})
    agent = Agent(s, log=lambda m: None).start()
    agent.run(seconds=0.3)
    agent.close()
except Exception:
    failures["<game command>"] = traceback.format_exc(limit=5)

loaded = sorted(n for n in sys.modules if blocked(n))
print(json.dumps({"attempts": attempts, "failures": failures, "loaded": loaded}))
"""


def test_game_path_never_reaches_posix_only_or_simulator_only_modules() -> None:
    from tests.net_helpers import free_port

    modules = game_path_modules()
    assert "capture_agent.cli" in modules and "capture_agent.joystick.devices" in modules
    assert not any(m.startswith(SIM_ONLY) for m in modules)
    blocked = [*SIM_ONLY, *OTHER_ROLES, *POSIX_ONLY]
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(REPO), json.dumps(blocked), json.dumps(modules), str(free_port())],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["attempts"] == [], "our code imports what the game host does not have:\n" + "\n".join(res["attempts"])
    assert res["failures"] == {}, "\n".join(f"{k}:\n{v}" for k, v in res["failures"].items())
    assert res["loaded"] == []


def _imports(tree: ast.AST, module: str) -> list[tuple[str, ast.AST, list[ast.AST]]]:
    """(imported module, node, enclosing nodes) for every import statement, relative ones resolved."""
    found: list[tuple[str, ast.AST, list[ast.AST]]] = []

    def walk(node: ast.AST, parents: list[ast.AST]) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                found.extend((a.name, child, parents) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:  # relative: from the module's package, one level up per extra dot
                    parts = module.split(".") if _source(module).name == "__init__.py" else module.split(".")[:-1]
                    parts = parts[: len(parts) - child.level + 1]
                    base = ".".join([*parts, base] if base else parts)
                found.append((base, child, parents))
                found.extend((f"{base}.{a.name}", child, parents) for a in child.names)
            walk(child, [*parents, child])

    walk(tree, [])
    return found


def _under_sim_branch(parents: list[ast.AST]) -> bool:
    """True if an enclosing ``if`` tests a spec against the string "sim" (the simulator was chosen)."""
    for p in parents:
        if isinstance(p, ast.If):
            consts = [n.value for n in ast.walk(p.test) if isinstance(n, ast.Constant)]
            if "sim" in consts:
                return True
    return False


def test_game_path_sources_import_simulator_modules_only_for_the_sim_spec() -> None:
    bad = []
    for m in game_path_modules():
        src = _source(m)
        tree = ast.parse(src.read_text(), str(src))
        for name, node, parents in _imports(tree, m):
            hit_sim = any(name == b or name.startswith(b + ".") for b in SIM_ONLY)
            hit_posix = any(name == b or name.startswith(b + ".") for b in POSIX_ONLY)
            if hit_posix or (hit_sim and not _under_sim_branch(parents)):
                bad.append(f"{src.relative_to(REPO)}:{node.lineno} imports {name}")
    assert bad == []


def test_game_path_sources_name_no_posix_only_call() -> None:
    bad = []
    for m in game_path_modules():
        src = _source(m)
        for node in ast.walk(ast.parse(src.read_text(), str(src))):
            name = (
                node.attr
                if isinstance(node, ast.Attribute)
                else node.value
                if isinstance(node, ast.Constant) and isinstance(node.value, str)
                else None
            )
            if name is None:
                continue
            for call in POSIX_CALLS:
                if name == call or (call.startswith("/") and call in name):
                    bad.append(f"{src.relative_to(REPO)}:{node.lineno} uses {call}")
    assert bad == []


def test_the_agent_extra_installs_the_windows_pads_and_capture() -> None:
    """``pip install deepracing[agent]`` on Windows brings pyvjoy, vgamepad and dxcam; never torch."""
    from packaging.requirements import Requirement

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    reqs = [Requirement(r) for r in extras["agent"]]

    def on(platform: str) -> set[str]:
        env = {"sys_platform": platform, "platform_system": "Windows" if platform == "win32" else "Linux"}
        return {r.name for r in reqs if r.marker is None or r.marker.evaluate(env)}

    assert {"pyvjoy", "vgamepad", "dxcam", "mss", "eclipse-zenoh", "opencv-python-headless"} <= on("win32")
    assert not {"pyvjoy", "vgamepad", "dxcam"} & on("linux")
    assert "torch" not in on("win32") | on("linux")
    uinput = [Requirement(r) for r in extras["uinput"]]
    assert any(r.name == "evdev" and r.marker.evaluate({"sys_platform": "linux"}) for r in uinput)


# ---- the display delay, applied to the frame times the labels are made from ----


def _agent_with_clock(delay_ms: float):
    from capture_agent.agent import Agent
    from capture_agent.config import load_settings

    agent = Agent(load_settings(None, {"display_delay_ms": delay_ms, "frame_source": "none"}), log=lambda m: None)
    for i in range(200):  # game session time = agent time − 1000 s, 60 Hz
        t = 5_000_000_000 + i * 16_666_667
        agent.clock.add(t, t / 1e9 - 1000.0, session_uid=7)
    return agent


class _Frame:
    def __init__(self, capture_time_ns: int, source_time: float | None = None) -> None:
        self.capture_time_ns, self.source_time = capture_time_ns, source_time


def test_display_delay_shifts_estimated_frame_times_back() -> None:
    t = 5_000_000_000 + 150 * 16_666_667
    plain = _agent_with_clock(0.0)._session_time(_Frame(t))
    delayed = _agent_with_clock(33.0)._session_time(_Frame(t))
    assert plain == pytest.approx(t / 1e9 - 1000.0, abs=1e-6)
    assert plain - delayed == pytest.approx(0.033, abs=1e-9)


def test_display_delay_leaves_the_simulators_exact_stamps_alone() -> None:
    agent = _agent_with_clock(50.0)
    assert agent._session_time(_Frame(6_000_000_000, source_time=12.5)) == 12.5
    assert agent._session_time(_Frame(1, None)) is not None


def test_display_delay_setting_from_flag_env_and_bounds(monkeypatch: pytest.MonkeyPatch) -> None:
    from capture_agent.cli import settings_from_args
    from capture_agent.config import load_settings
    from launcher.main import build_parser
    from protocol.errors import UsageError

    parse = build_parser("capture_agent.cli").parse_args
    assert settings_from_args(parse(["agent"])).display_delay_ms == 0.0
    assert settings_from_args(parse(["agent", "--display-delay-ms", "41.5"])).display_delay_ms == 41.5
    monkeypatch.setenv("DEEPRACING_AGENT_DISPLAY_DELAY_MS", "25")
    assert load_settings().display_delay_ms == 25.0
    with pytest.raises(UsageError):
        load_settings(None, {"display_delay_ms": 900})
