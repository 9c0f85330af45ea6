"""Helpers for the F1 telemetry tests: the real captures in ../shared/data/captures.

(A uniquely named module, so that `from f1_helpers import ...` never picks another folder's conftest.)
"""

from __future__ import annotations

from pathlib import Path

import pytest

CAPTURES = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "captures"
ALL_CAPTURES = [
    "f1-2019-catalunya-fixtures.pcap",
    "f1-2020-fixtures.pcap",
    "f1-2021-fixtures.pcap",
    "f1-2022-fixtures.pcap",
    "f1-2023-fixtures.pcap",
    "f1-2024-fixtures.pcap",
    "f1-25-catalunya.pcap",
]

_cache: dict[str, list[tuple[float, bytes]]] = {}


def capture_path(name: str) -> Path:
    path = CAPTURES / name
    if not path.exists():
        pytest.skip(f"shared capture {path} is not available (needs ../shared/data/captures)")
    return path


def capture_items(name: str) -> list[tuple[float, bytes]]:
    """(timestamp, payload) of every UDP datagram of a shared capture (read once per session)."""
    if name not in _cache:
        from protocol.f1 import read_capture

        _cache[name] = list(read_capture(capture_path(name)))
    return _cache[name]


@pytest.fixture(params=ALL_CAPTURES)
def any_capture(request: pytest.FixtureRequest) -> str:
    capture_path(request.param)
    return request.param
