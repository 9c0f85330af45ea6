"""The controller across machines: the game host's monotonic clock is seconds off the controller's.

The telemetry and the predictions carry the agent's stamps; here they are 5 s behind this host's
clock, as on a second machine booted 5 s later. With the capture stamp taken as it is, every
prediction looks 5 s old (all commands safe); the default (``auto``) brings it onto this clock with
the offset estimated from the telemetry's stamps and follows the predictions, and still fails safe
when they stop.
"""

from __future__ import annotations

import time

import pytest

from tests.controller.test_node_integration import Loop, first_normal, first_safe
from tests.net_helpers import wait_for

OFFSET_NS = -5_000_000_000  # the game host's clock reads 5 s less than this one
PIPELINE_MS = 10.0  # capture → prediction published, on the game host


class RemoteLoop(Loop):
    """The test's telemetry feed, stamped on the game host's clock."""

    clock_offset_ns = OFFSET_NS


@pytest.fixture
def remote():
    lp = RemoteLoop()
    yield lp
    lp.close()


def _source(lp: Loop):
    # the source stamps capture = now − pipeline: 5 s more of "pipeline" is the game host's clock
    return lp.start_source("--pipeline-ms", str(PIPELINE_MS - OFFSET_NS / 1e6))


@pytest.mark.timeout(120)
def test_the_default_age_follows_a_game_host_whose_clock_is_5_s_off(remote):
    remote.start_controller()
    src = _source(remote)
    got = first_normal(remote, 0, timeout=15.0)
    assert got, "no prediction followed: the 5 s clock offset made them all look stale"
    time.sleep(1.0)
    followed = [c for _, c in remote.since(got[0]) if not c.safe]
    assert len(followed) > 20
    # capture → command on this host's clock: the 10 ms pipeline plus this hop, not 5 s
    totals = sorted(c.timing.total_ms for c in followed if c.timing.total_ms is not None)
    assert totals and PIPELINE_MS - 1.0 < totals[len(totals) // 2] < PIPELINE_MS + 200.0, totals[:5]
    # still fails safe when the predictions stop
    t_kill = time.monotonic_ns()
    src.kill()
    safe = first_safe(remote, t_kill, timeout=5.0)
    assert safe and ("stale" in safe[1].reason or "no inference server" in safe[1].reason), safe


@pytest.mark.timeout(120)
def test_the_capture_stamp_as_it_is_sees_only_stale_predictions(remote):
    remote.start_controller("--age-reference", "capture")
    _source(remote)
    assert wait_for(lambda: any("stale" in c.reason for _, c in remote.since(0)), 15.0)
    time.sleep(1.0)
    assert not [c for _, c in remote.since(0) if not c.safe], "followed a prediction it must judge 5 s old"
