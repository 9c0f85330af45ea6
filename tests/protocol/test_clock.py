"""Online clock sync: slope and offset under delay noise, loss, outliers, duplicates and new sessions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.clock import ClockSync, robust_fit

NS = 1_000_000_000


def _stream(seed: int, slope: float, offset: float, seconds: float, loss: float, outlier_frac: float):
    """(agent ns, session s, true session s at receive) for a 60 Hz game sending 3 packets per frame."""
    rng = np.random.default_rng(seed)
    t_agent0 = 5_000 * NS + int(rng.integers(0, NS))
    out = []
    for k in range(int(seconds * 60)):
        session = offset + k / 60.0
        send_agent_s = (session - offset) / slope  # agent seconds since t_agent0 when the game sends
        for p in range(3):
            if rng.random() < loss:
                continue
            delay = 50e-6 + rng.exponential(150e-6) + p * 20e-6
            if rng.random() < outlier_frac:
                delay += rng.uniform(5e-3, 80e-3)
            recv_ns = t_agent0 + int((send_agent_s + delay) * NS)
            out.append((recv_ns, session, offset + slope * (recv_ns - t_agent0) / NS))
    out.sort()
    return out


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    slope=st.floats(1 - 5e-4, 1 + 5e-4),
    offset=st.floats(0.0, 5000.0),
    loss=st.floats(0.0, 0.5),
    outliers=st.floats(0.0, 0.1),
)
def test_fit_recovers_slope_and_offset(seed, slope, offset, loss, outliers) -> None:
    data = _stream(seed, slope, offset, 8.0, loss, outliers)
    sync = ClockSync()
    for recv, session, _ in data:
        sync.add(recv, session, session_uid=42)
    rep = sync.report()
    assert rep is not None
    assert abs(rep.slope - slope) < 1e-4
    assert rep.inlier_residual_ms["p99"] < 1.0
    assert rep.steps == 0  # delayed packets, however many, are not a step of the game clock
    # estimate at receive time ≈ the true session time then, less the typical network delay
    recv, _, truth = data[len(data) // 2]
    assert abs(sync.estimate(recv) - truth) < 1e-3


def test_envelope_mode_tracks_the_least_delayed_packets() -> None:
    data = _stream(1, 1.0002, 100.0, 10.0, 0.1, 0.05)
    robust, env = ClockSync(mode="robust"), ClockSync(mode="envelope", envelope_quantile=0.95)
    for recv, session, _ in data:
        robust.add(recv, session, 1)
        env.add(recv, session, 1)
    errs_r = [abs(robust.estimate(r) - truth) for r, _, truth in data[-200:]]
    errs_e = [abs(env.estimate(r) - truth) for r, _, truth in data[-200:]]
    assert np.median(errs_e) < np.median(errs_r)
    assert np.median(errs_e) < 1e-4


def test_estimate_none_before_any_sample_and_offset_after_one() -> None:
    sync = ClockSync()
    assert sync.estimate(123) is None and sync.report() is None
    sync.add(10 * NS, 3.0, 7)
    assert sync.estimate(11 * NS) == pytest.approx(4.0)
    assert not sync.ready


def test_duplicates_of_one_game_frame_use_the_first_packet() -> None:
    sync = ClockSync()
    assert sync.add(1 * NS, 1.0, 1)
    assert not sync.add(1 * NS + 500_000, 1.0, 1)  # same frame, later packet
    assert sync.duplicates == 1


def test_new_session_uid_resets_at_once() -> None:
    sync = ClockSync()
    for k in range(120):
        sync.add(100 * NS + k * NS // 60, 50.0 + k / 60, session_uid=1)
    assert sync.estimate(102 * NS) == pytest.approx(52.0, abs=1e-6)
    resets = sync.resets
    sync.add(103 * NS, 0.0, session_uid=2)
    assert sync.resets == resets + 1 and sync.session_uid == 2
    assert sync.estimate(103 * NS) == pytest.approx(0.0, abs=1e-6)


def test_single_wild_sample_is_rejected_but_a_real_jump_resets() -> None:
    sync = ClockSync(confirm=3)
    for k in range(120):
        sync.add(100 * NS + k * NS // 60, 50.0 + k / 60, session_uid=1)
    t = 102 * NS
    before = sync.estimate(t)
    assert not sync.add(102 * NS, 999.0, 1)  # one wild sample
    assert sync.estimate(t) == before and sync.rejected == 1
    # a restart with the same uid: session time jumps back to 0 and stays consistent
    for k in range(3):
        sync.add(103 * NS + k * NS // 60, k / 60, 1)
    assert sync.estimate(103 * NS + NS) == pytest.approx(1.0, abs=1e-3)


def test_window_follows_drift() -> None:
    sync = ClockSync(window_s=5.0)
    # slope 1.0 for 20 s, then the game clock runs 0.1 % slow
    t = 0
    s = 0.0
    for _k in range(60 * 40):
        t += NS // 60
        s += (1 / 60) * (1.0 if t < 20 * NS else 0.999)
        sync.add(t, s, 1)
    assert sync.report().slope == pytest.approx(0.999, abs=1e-5)
    assert sync.steps == 0  # a drift is followed by the window, not taken for steps


def _hitched(step_s: float, at_s: float, seconds: float, slope: float = 1.00002):
    """A 60 Hz game whose clock loses ``step_s`` at ``at_s`` (a stall it never catches up)."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(int(seconds * 60)):
        t = k / 60
        session = 200.0 + slope * t - (step_s if t >= at_s else 0.0)  # sent on time: also the truth
        recv = 10 * NS + int((t + 60e-6 + rng.exponential(150e-6)) * NS)
        out.append((recv, session, session))
    return out


def test_a_hitch_is_followed_at_once_and_the_slope_keeps_its_window() -> None:
    data = _hitched(0.040, 15.0, 30.0)
    sync, blind = ClockSync(), ClockSync(step_confirm=10**9)
    errors, blind_errors = [], []
    for recv, session, truth in data:
        sync.add(recv, session, 1)
        blind.add(recv, session, 1)
        if recv > 10 * NS + int(15.5 * NS):  # from half a second after the hitch
            errors.append(abs(sync.estimate(recv) - truth))
            if recv < 10 * NS + int(17.5 * NS):
                blind_errors.append(abs(blind.estimate(recv) - truth))
    assert sync.steps == 1
    assert np.percentile(errors, 99) < 1e-3 and max(errors) < 2e-3  # the errors are the packets' delays
    assert np.median(blind_errors) > 0.03  # the plain window fit keeps the old offset for seconds
    assert sync.report().slope == pytest.approx(1.00002, abs=2e-6)


def test_a_stall_backlog_is_not_a_step() -> None:
    """The agent stalls 400 ms: the game's datagrams of that time (24 game frames, more than the 12
    that confirm a step) arrive together after it, each delayed by a different amount; the game
    clock did not step."""
    data = []
    for recv, session, truth in _hitched(0.0, 0.0, 20.0):
        t = (recv - 10 * NS) / NS
        if 10.0 <= t < 10.4:
            recv = 10 * NS + int(10.4 * NS) + int((t - 10.0) * 1e6)  # delivered in a burst, µs apart
        data.append((recv, session, truth))
    data.sort()
    sync = ClockSync()
    for recv, session, _ in data:
        sync.add(recv, session, 1)
    assert sync.steps == 0
    recv, _, truth = data[-1]
    assert abs(sync.estimate(recv) - truth) < 1e-3


@settings(max_examples=30, deadline=None)
@given(
    a=st.floats(-1e4, 1e4),
    b=st.floats(0.5, 2.0),
    n=st.integers(5, 400),
    seed=st.integers(0, 1000),
)
def test_robust_fit_exact_on_clean_lines_despite_outliers(a, b, n, seed) -> None:
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(0, 100, n))
    y = a + b * x
    k = n // 10
    idx = rng.choice(n, size=k, replace=False)
    y[idx] += rng.uniform(1.0, 50.0, k)
    fa, fb, mask = robust_fit(x, y)
    assert fb == pytest.approx(b, rel=1e-9, abs=1e-9)
    assert fa == pytest.approx(a, abs=1e-6 * max(1.0, abs(a)))
    assert not mask[idx].any()


def test_bad_mode_is_rejected() -> None:
    with pytest.raises(ValueError, match="mode"):
        ClockSync(mode="magic")  # type: ignore[arg-type]


def test_non_finite_session_time_is_rejected() -> None:
    sync = ClockSync()
    assert not sync.add(1, float("nan"), 1)
