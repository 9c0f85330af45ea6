"""The expert driver: the paper's oracle figures (0 boundary failures, mean distance to the racing
line ≤ 0.34 m) on the built-in circuit, every real trackfile set and a street-like circuit."""

from __future__ import annotations

import numpy as np
import pytest
from sim_data import F1_TRACKS, need, street_circuit

from simulator.expert import ExpertConfig, ExpertDriver, drive, drive_laps, perturb, speed_profile
from simulator.metrics import ClosedLoopMetrics
from simulator.runner import RunOptions, run
from simulator.world import SimConfig, Simulator


def _check(metrics, laps: int, lap_time: tuple[float, float] | None = None) -> None:
    done = [lap for lap in metrics.laps() if lap.completed]
    assert len(done) == laps
    for lap in done:
        assert lap.boundary_failures == 0, lap
        assert lap.mean_raceline_distance_m <= 0.34, lap
        if lap_time:
            assert lap_time[0] <= lap.lap_time_s <= lap_time[1], lap


def _expert_run(track: str, laps: int):
    sim = Simulator(SimConfig(track=track), seed=0)
    expert = ExpertDriver(sim.track, sim.config.vehicle)
    return drive_laps(sim, expert, laps)


# Ten laps: 130 s (built-in) and 250 s (Australia) on the loaded shared box, so slow; the default
# run keeps one real lap (Russia, through the runner) and the street-like circuit.
@pytest.mark.slow
def test_builtin_ten_laps():
    _check(_expert_run("builtin", 10), 10, (50.0, 80.0))


@pytest.mark.slow
def test_australia_ten_laps(australia_prefix):
    _check(_expert_run(australia_prefix, 10), 10, (80.0, 100.0))


def test_speed_profile_respects_limits():
    sim = Simulator()
    rl = sim.track.raceline
    v = speed_profile(rl, sim.config.vehicle)
    assert v.max() <= 90.0 and v.min() > 15.0
    # never faster than the grip allows in a corner
    k = np.abs(rl.curvature)
    k = np.convolve(np.concatenate([k[-8:], k, k[:8]]), np.ones(17) / 17, mode="valid")  # as the profile sees it
    lim = np.array([sim.config.vehicle.lateral_limit(x) for x in v])
    assert np.all(v**2 * k <= lim * ExpertConfig().grip_fraction * 1.01)
    # braking zones: the profile falls before the tightest corner
    i = int(np.argmax(k))
    assert v[(i - 150) % len(v)] > v[i] + 10


def test_lateral_offset_and_speed_scale():
    sim = Simulator()
    ex = ExpertDriver(sim.track, sim.config.vehicle, ExpertConfig(lateral_offset_m=1.0, speed_scale=0.8))
    sim.reset(progress=100.0, speed=30.0)
    st = drive(sim, ex, 60 * 20)
    d = sim.track.raceline.project(st.xz[None])[1][0]
    assert d == pytest.approx(1.0, abs=0.4)  # follows the line shifted 1 m to the left
    assert st.speed < 0.85 * 90


def _closest_approach(sim: Simulator, expert: ExpertDriver, progress: float, seconds: float) -> float:
    """The least room (m) the car's footprint leaves to a limit over ``seconds`` of driving."""
    tr = sim.track
    st = sim.reset(progress=progress, speed=None)
    expert.reset()
    room = np.inf
    for _ in range(round(seconds / sim.dt)):
        st = sim.step(*expert.control(st))
        _, lat, idx = tr.centre.project(sim.footprint(st))
        room = min(room, float(np.min(np.minimum(tr.w_left[idx] - lat, lat + tr.w_right[idx]))))
    return room


def test_inset_line_leaves_room_at_the_fast_exits():
    """Through the built-in circuit's fast esses (900–1650 m, where learned models run wide) the
    racing line leaves the footprint a few tenths; the line 1 m further in leaves that much more."""
    sim = Simulator(seed=0)
    base = _closest_approach(sim, ExpertDriver(sim.track, sim.config.vehicle), 900.0, 10.0)
    inset = ExpertDriver(sim.track, sim.config.vehicle, ExpertConfig(line_margin_m=1.0))
    assert inset.line is sim.track.inset_raceline(1.0)
    room = _closest_approach(sim, inset, 900.0, 10.0)
    assert 0.0 < base < 0.6
    assert room > base + 0.7


def test_recovers_from_perturbed_starts():
    sim = Simulator(seed=3)
    ex = ExpertDriver(sim.track, sim.config.vehicle)
    rng = np.random.default_rng(3)
    for _ in range(5):
        st = perturb(sim, rng, max_lateral_m=2.0, max_heading_rad=0.08)
        ex.reset()
        start = abs(sim.track.raceline.project(st.xz[None])[1][0])
        m = drive_laps(sim, ex, 1, max_time_s=8.0)
        end = float(sim.track.raceline_distance(sim.state.xz[None])[0])
        assert end < 0.6, (start, end)
        assert sum(lap.boundary_failures for lap in m.laps()) == 0


def test_drive_laps_from_mid_track():
    sim = Simulator()
    sim.reset(progress=1500.0, speed=40.0)
    m = drive_laps(sim, ExpertDriver(sim.track, sim.config.vehicle), 1)
    done = [lap for lap in m.laps() if lap.completed]
    assert len(done) == 1 and done[0].boundary_failures == 0
    # the simulator's own lap counter (the game's) changes at the start line: one crossing, after
    # the partial lap from 1500 m
    assert len(sim.lap_times) == 1 and sim.lap_times[0] < 0.8 * done[0].lap_time_s


def test_speed_follows_the_braking_ramp():
    """The profile's own deceleration is fed forward: without it the P loop lagged a 4 g ramp by
    ~12 m/s and the car reached every slow corner too fast and ran wide."""
    sim = Simulator()
    ex = ExpertDriver(sim.track, sim.config.vehicle)
    st = sim.state
    over = []
    while not sim.lap_times:
        st = sim.step(*ex.control(st))
        i = ex._nearest(st.xz)
        over.append(st.speed - ex.profile[i])
    assert max(over) < 1.5


def test_street_circuit_walls(tmp_path):
    """Walls 10 m apart, 12–16 m corners, a bus-stop chicane and a flick (a stand-in for the
    street circuits held back from us): clean, on the line, and the whole car stays 0.2 m
    inside the walls everywhere."""
    for racing_line in (False, True):
        prefix = street_circuit(tmp_path / f"street{int(racing_line)}", racing_line=racing_line)
        sim = Simulator(SimConfig(track=prefix), seed=0)
        ex = ExpertDriver(sim.track, sim.config.vehicle)
        vc = sim.config.vehicle
        m = ClosedLoopMetrics(sim.track, vc.length_m, vc.width_m, origin_s=0.0)
        st = sim.state
        m.update(st.time, st.xz, yaw=st.yaw)
        closest = np.inf
        while len(sim.lap_times) < 2 and sim.time < 200:
            st = sim.step(*ex.control(st))
            m.update(st.time, st.xz, yaw=st.yaw)
            corners = sim.footprint(st)
            _, lat, idx = sim.track.centre.project(corners)
            room = np.minimum(sim.track.w_left[idx] - lat, sim.track.w_right[idx] + lat)
            closest = min(closest, float(room.min()))
        _check(m, 2)
        assert closest >= 0.2, (racing_line, closest)


@pytest.mark.parametrize("name", ["Russia"])
def test_runner_counts_the_last_lap_on_a_real_circuit(name):
    """``deepracing sim --laps N`` stops on the simulator's lap counter; the report's metrics must
    count the same laps (Russia starts 0.33 m past the line: lap 1 used to be "not completed")."""
    need(F1_TRACKS / f"{name}_innerlimit.track")
    rep = run(RunOptions(track=str(F1_TRACKS / name), laps=1, lockstep=True, progress=False)).report
    assert rep["summary"]["laps_completed"] == 1 and rep["laps"][0]["completed"]
    assert rep["laps"][0]["boundary_failures"] == 0 and rep["laps"][0]["mean_raceline_distance_m"] <= 0.34


def _last_dist(path) -> float:
    rows = [ln for ln in path.read_text().splitlines()[2:] if ln.strip() and not ln.startswith("#")]
    return float(rows[-1].split(",")[0])


# Two laps each as the held-back check runs them (``deepracing sim --track PREFIX --driver expert
# --laps 2 --lockstep``); 20–60 s each here, so slow.
@pytest.mark.slow
@pytest.mark.parametrize("name", ["builtin", "Australia", "Spain", "Britain", "Russia"])
def test_two_laps_each_circuit_through_the_runner(name):
    if name == "builtin":
        track = "builtin"
    else:
        need(F1_TRACKS / f"{name}_innerlimit.track")
        track = str(F1_TRACKS / name)
    rep = run(RunOptions(track=track, laps=2, lockstep=True, progress=False)).report
    assert rep["summary"]["laps_completed"] == 2
    for lap in rep["laps"]:
        assert lap["completed"] and lap["boundary_failures"] == 0, lap
        assert lap["mean_raceline_distance_m"] <= 0.34, lap
    if name != "builtin":
        d = _last_dist(F1_TRACKS / f"{name}_innerlimit.track")
        assert abs(rep["track_length_m"] - d) <= 0.01 * d
