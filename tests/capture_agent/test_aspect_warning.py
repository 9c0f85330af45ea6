"""Without --roi a source whose aspect is off the model input's (200:66) by more than 3 % is squeezed:
a real `deepracing agent` on a video file says so once, on stderr, and still runs (exit 0)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.launcher.cli_helpers import run_cli


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("aspect") / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 180))
    for i in range(12):
        vw.write(np.full((180, 320, 3), 10 * i, np.uint8))
    vw.release()
    return path


def _agent(clip, *extra: str):
    r = run_cli("agent", "--frame-source", f"video:{clip}", "--no-udp", "--max-frames", "6", "--status-interval", "0",
                *extra)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    return [line for line in r.stderr.splitlines() if "warning" in line and "roi" in line]


def test_a_squeezed_source_warns_once_naming_sizes_and_calibrate(clip):
    lines = _agent(clip)
    assert len(lines) == 1, lines
    line = lines[0]
    # 320x180 is 1.78; 200x66 is 3.03: (320/180)/(200/66) − 1 = −41 %
    expected = f"{(320 / 180) / (200 / 66) - 1:+.0%}"
    assert expected == "-41%"
    for needle in ("no --roi", "320x180", "200x66", expected, "deepracing calibrate", "--allow-aspect-mismatch"):
        assert needle in line, (needle, line)


def test_no_warning_with_a_matching_roi_or_when_allowed(clip):
    assert _agent(clip, "--roi", "0,37,320,106") == []  # 3.02: 0.4 % off
    assert _agent(clip, "--allow-aspect-mismatch") == []
    assert _agent(clip, "--frame-size", "160x90") == []  # the model input's own aspect: nothing squeezed
