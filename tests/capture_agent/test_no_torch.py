"""The agent must install and run without torch: importing every capture_agent module must not load it."""

import subprocess
import sys

CODE = """
import importlib, pkgutil, sys
import capture_agent
names = [m.name for m in pkgutil.walk_packages(capture_agent.__path__, "capture_agent.")]
for name in names:
    importlib.import_module(name)
import protocol.recording, protocol.clock
assert len(names) >= 15, names
assert "torch" not in sys.modules, "torch was imported"
print(len(names))
"""


def test_capture_agent_never_imports_torch() -> None:
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) >= 15
