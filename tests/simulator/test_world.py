"""The world step: determinism, frames and sub-steps, lap counting, resets, argument parsers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.argtypes import parse_size
from simulator.expert import ExpertDriver, drive
from simulator.udp import parse_hostport
from simulator.world import SimConfig, Simulator


def test_same_seed_same_run():
    def run(seed: int):
        sim = Simulator(SimConfig(track="builtin"), seed=seed)
        ex = ExpertDriver(sim.track, sim.config.vehicle)
        st = drive(sim, ex, 900)
        return st.position.copy(), st.speed, sim.render(200, 66), sim.telemetry_datagrams(2019)

    a, b = run(7), run(7)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    assert np.array_equal(a[2], b[2])
    assert a[3] == b[3]  # byte-identical UDP, session uid included


def test_frames_and_substeps():
    sim = Simulator(SimConfig(physics_hz=240, frame_rate=60))
    assert sim.substeps == 4 and sim.dt == pytest.approx(1 / 60)
    st = sim.step(0.0, 1.0, 0.0, frames=30)
    assert st.frame == 30 and st.time == pytest.approx(0.5)
    assert st.speed > 3.0 and st.gear >= 1
    assert st.lap == 1 and st.lap_distance > 0


def test_reset_places_the_car_on_the_racing_line():
    sim = Simulator()
    tr = sim.track
    st = sim.reset(progress=1200.0, lateral=1.5, heading=0.05, speed=33.0)
    assert st.speed == pytest.approx(33.0)
    assert st.lap_distance == pytest.approx(1200.0, abs=3.0)
    _, lat, _ = tr.raceline.project(st.xz[None])
    assert lat[0] == pytest.approx(1.5, abs=0.05)  # +left of the line
    st0 = sim.reset()
    assert st0.speed == 0.0 and st0.time == 0.0 and st0.frame == 0 and sim.lap_times == []
    assert min(st0.lap_distance, tr.length - st0.lap_distance) < 3.0


def test_lap_counter_and_telemetry_lap_fields():
    sim = Simulator()
    ex = ExpertDriver(sim.track, sim.config.vehicle)
    st = sim.state
    while len(sim.lap_times) < 1 and sim.time < 120:
        st = sim.step(*ex.control(st))
    assert st.lap == 2 and st.last_lap_time == pytest.approx(sim.lap_times[0])
    assert 50 < sim.lap_times[0] < 80
    assert st.lap_time < 0.1  # just crossed the line
    assert st.total_distance > sim.track.length


@given(st.integers(1, 4096), st.integers(1, 4096))
def test_parse_size_roundtrip(w, h):
    assert parse_size(f"{w}x{h}") == (w, h)


@given(st.text(max_size=12))
def test_parse_size_rejects_junk(text):
    try:
        w, h = parse_size(text)
    except ValueError:
        return
    assert w > 0 and h > 0


@given(st.integers(1, 65535))
def test_parse_hostport_roundtrip(port):
    assert parse_hostport(f"localhost:{port}") == ("localhost", port)


@settings(deadline=None, max_examples=60)  # the first example builds the track
@given(st.floats(0.5, 90.0), st.floats(1.0, 60.0), st.floats(-0.3, 0.3))
def test_set_speed_keeps_the_pose_heading_slip_and_path_curvature(target, speed, steer):
    sim = Simulator(SimConfig(), seed=2)
    sim.reset(progress=700.0, speed=speed)
    sim.step(steer, 0.3, 0.0, frames=20)  # cornering: yaw rate and side slip
    before = sim.vehicle.state.copy()
    fork = sim.fork()
    fst = fork.set_speed(target)
    after = fork.vehicle.state
    assert fst.speed == pytest.approx(target, abs=1e-9)
    assert (after.x, after.z, after.yaw) == (before.x, before.z, before.yaw)
    if before.speed > 0.1:
        assert np.arctan2(after.vy, after.vx) == pytest.approx(np.arctan2(before.vy, before.vx), abs=1e-9)
        assert after.r / after.speed == pytest.approx(before.r / before.speed, rel=1e-9, abs=1e-12)
    assert sim.vehicle.state.speed == pytest.approx(before.speed)  # the world itself is untouched


def test_set_speed_from_standing_points_along_the_heading():
    sim = Simulator(SimConfig(), seed=2)
    sim.reset()
    fst = sim.fork().set_speed(30.0)
    assert fst.speed == pytest.approx(30.0)
    assert np.allclose(fst.velocity[[0, 2]] / 30.0, fst.forward[[0, 2]], atol=1e-9)
    assert sim.fork().set_speed(0.0).speed == 0.0


def test_fork_runs_ahead_without_touching_the_world():
    sim = Simulator(SimConfig(), seed=3)
    expert = ExpertDriver(sim.track, sim.config.vehicle)
    st = sim.reset(progress=500.0)
    for _ in range(30):
        st = sim.step(*expert.control(st))
    before = (sim.time, sim.frame, st.position.copy(), st.total_distance)
    ahead = sim.fork()
    fst = ahead.state
    for _ in range(120):
        fst = ahead.step(*expert.control(fst))
    assert fst.total_distance > before[3] + 50  # the fork drove on
    assert (sim.time, sim.frame) == before[:2] and np.array_equal(sim.state.position, before[2])
    # and the world, stepped the same way, follows the fork's path exactly (same physics, same state)
    expert.reset()
    st = sim.state
    for _ in range(120):
        st = sim.step(*expert.control(st))
    assert np.allclose(st.position, fst.position) and st.total_distance == fst.total_distance
