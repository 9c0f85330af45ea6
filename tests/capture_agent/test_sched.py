"""Helper threads are SCHED_BATCH (they never wake-preempt the capture loop); the capture thread is not."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from capture_agent.sched import helper_threads, thread_policy

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_BATCH is Linux's")


def _policy_of(native_id: int) -> int:
    return os.sched_getscheduler(native_id)


def test_threads_started_in_the_block_are_batch_and_the_caller_gets_its_policy_back() -> None:
    seen: list[str] = []
    with helper_threads("batch") as mode:
        assert mode == "batch"
        t = threading.Thread(target=lambda: seen.append(thread_policy()))
        t.start()
        t.join()
    assert seen == ["batch"]
    assert thread_policy() == "other"
    with helper_threads("normal") as mode:
        t = threading.Thread(target=lambda: seen.append(thread_policy()))
        t.start()
        t.join()
    assert mode == "normal" and seen[-1] == "other"


def test_the_agents_helper_threads_are_batch(tmp_path) -> None:
    from capture_agent.agent import Agent
    from capture_agent.config import AgentSettings
    from protocol.zenoh_config import ZenohSettings
    from tests.net_helpers import free_port

    settings = AgentSettings(
        frame_source="none",
        udp_host="127.0.0.1",
        udp_port=0,
        record=tmp_path / "s.mcap",
        zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"]),
        status_interval_s=0,
    )
    before = {t.native_id for t in threading.enumerate()}
    tasks_before = {int(tid) for tid in os.listdir("/proc/self/task")}
    agent = Agent(settings, log=lambda _m: None).start()
    try:
        assert agent.helper_threads == "batch"
        assert thread_policy() == "other"  # the capture thread (the one that called start)
        new = [t for t in threading.enumerate() if t.native_id not in before]
        names = {t.name for t in new}
        assert {"telemetry-pipeline", "recording-writer"} <= names and any(n.startswith("udp-") for n in names)
        assert all(_policy_of(t.native_id) == os.SCHED_BATCH for t in new), [
            (t.name, _policy_of(t.native_id)) for t in new
        ]
        # native threads too (Zenoh's): every thread of the process created since is batch
        native = {int(tid) for tid in os.listdir("/proc/self/task")} - tasks_before
        assert {t.native_id for t in new} <= native  # plus any Zenoh started for this session
        assert all(_policy_of(tid) == os.SCHED_BATCH for tid in native)
    finally:
        agent.close()
