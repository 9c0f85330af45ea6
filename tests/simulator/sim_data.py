"""Paths of the real data lives in ../shared/data beside the repository (never copied)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / ".." / "shared" / "data"
F1_TRACKS = DATA / "tracks" / "f1-game"
TUMFTM = DATA / "tracks" / "tumftm"
CAPTURES = DATA / "captures"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data {path} not present")
    return path
