"""scripts/gpu_check.sh on a machine without a GPU: one clear line, exit 3, nothing installed.

The script runs from a copy of scripts/ whose setup.sh only leaves a marker, so that "nothing was
installed" is checked rather than trusted (and this box's .venv is never touched).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "gpu_check.sh"


@pytest.fixture
def tree(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(SCRIPT, tmp_path / "scripts" / "gpu_check.sh")
    (tmp_path / "scripts" / "setup.sh").write_text('#!/usr/bin/env bash\ntouch "$(dirname "$0")/../INSTALLED"\n')
    (tmp_path / "bin").mkdir()
    return tmp_path


def _run(tree: Path, path: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": path}
    return subprocess.run(
        ["bash", str(tree / "scripts" / "gpu_check.sh")], env=env, capture_output=True, text=True, timeout=30
    )


def _path_without_nvidia_smi(tree: Path) -> str:
    # this box's own PATH, minus any directory holding an nvidia-smi (none here: no GPU is lent)
    dirs = [d for d in os.environ.get("PATH", "").split(os.pathsep) if d and not (Path(d) / "nvidia-smi").exists()]
    return os.pathsep.join([str(tree / "bin"), *dirs])


def test_without_nvidia_smi_it_says_so_and_exits_3_before_installing(tree):
    r = _run(tree, _path_without_nvidia_smi(tree))
    assert r.returncode == 3, r.stderr
    assert r.stderr.strip().splitlines() == [
        "gpu_check: no NVIDIA GPU here (nvidia-smi not found): run this on the GPU box; nothing was installed"
    ]
    assert r.stdout == "" and not (tree / "INSTALLED").exists()


def test_a_failing_nvidia_smi_is_no_gpu_either(tree):
    # a container with the tools but no device: nvidia-smi exists and fails, as the real one does
    fake = tree / "bin" / "nvidia-smi"
    fake.write_text(
        "#!/usr/bin/env bash\necho 'NVIDIA-SMI has failed because it could not communicate with the NVIDIA driver.'\nexit 9\n"
    )
    fake.chmod(0o755)
    r = _run(tree, _path_without_nvidia_smi(tree))
    assert r.returncode == 3, r.stderr
    line = r.stderr.strip()
    assert line.startswith("gpu_check: no NVIDIA GPU here (nvidia-smi failed: NVIDIA-SMI has failed because")
    assert line.endswith("nothing was installed") and "\n" not in line
    assert not (tree / "INSTALLED").exists()
