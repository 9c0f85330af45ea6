"""Shared fixtures for the simulator tests."""

from __future__ import annotations

import pytest
from sim_data import F1_TRACKS, need


@pytest.fixture(scope="session")
def australia_prefix() -> str:
    need(F1_TRACKS / "Australia_innerlimit.track")
    return str(F1_TRACKS / "Australia")


@pytest.fixture(scope="session")
def spain_prefix() -> str:
    need(F1_TRACKS / "Spain_innerlimit.track")
    return str(F1_TRACKS / "Spain")
