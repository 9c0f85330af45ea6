"""Procedural circuits (``procedural:SEED``): every seed a valid, drivable, repeatable circuit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import UsageError
from simulator.expert import ExpertDriver, drive_laps
from simulator.procedural import (
    CLEARANCE_M,
    HALF_WIDTH_RANGE_M,
    LENGTH_RANGE_M,
    MIN_RADIUS_M,
    parse_seed,
    procedural_centre,
)
from simulator.track import RACELINE_MARGIN, first_self_crossing, load_track
from simulator.world import SimConfig, Simulator

REPO = Path(__file__).resolve().parents[2]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_every_seed_gives_a_plausible_circuit(seed: int):
    centre, w_left, w_right = procedural_centre(seed)
    assert LENGTH_RANGE_M[0] <= centre.length <= LENGTH_RANGE_M[1]
    assert np.abs(centre.curvature).max() <= 1.0 / MIN_RADIUS_M
    for w in (w_left, w_right):
        assert HALF_WIDTH_RANGE_M[0] <= w.min() and w.max() <= HALF_WIDTH_RANGE_M[1]
    for lateral in (0.0, w_left, -w_right):  # the centre line and both limits
        assert first_self_crossing(centre.offset(lateral)) is None
    # Parts of the lap far apart along it are far apart on the ground too (room for both barriers).
    far = np.arange(0, len(centre), 25)
    d = np.hypot(*(centre.xy[far, None] - centre.xy[None, far]).transpose(2, 0, 1))
    gap = np.abs(centre.s[far, None] - centre.s[None, far])
    gap = np.minimum(gap, centre.length - gap)
    reach = 2 * max(w_left.max(), w_right.max()) + CLEARANCE_M
    assert d[gap >= 3 * reach].min() >= reach


def test_same_seed_same_circuit_other_seed_other_circuit():
    a, b, c = (procedural_centre(s)[0] for s in (7, 7, 8))
    assert np.array_equal(a.xy, b.xy)
    assert a.length != c.length


def test_the_seeds_cover_real_circuits_corners():
    """Across seeds: straights, hairpins, and corners both ways, as a calendar of real circuits has."""
    stats = []
    for seed in range(60):
        k = procedural_centre(seed)[0].curvature
        stats.append(
            (np.mean(np.abs(k) < 1 / 500), np.abs(k).max() > 1 / 30, (k > 1 / 60).any() and (k < -1 / 60).any())
        )
    straight, hairpin, both_ways = np.array(stats).T
    assert straight.min() > 0.15
    assert hairpin.mean() > 0.75
    assert both_ways.mean() > 0.5


def test_load_track_builds_a_racing_line_the_expert_laps_cleanly():
    track = load_track("procedural:3")
    assert track.name == "procedural-3" and track.source == "procedural:3"
    assert load_track("procedural:3") is track
    assert track.distance_outside(track.raceline.xy, margin=RACELINE_MARGIN - 0.1).max() == 0.0
    sim = Simulator(SimConfig(track="procedural:3"), seed=0)
    metrics = drive_laps(sim, ExpertDriver(sim.track, sim.config.vehicle), 1)
    (lap,) = [lap for lap in metrics.laps() if lap.completed]
    assert lap.boundary_failures == 0
    assert lap.mean_raceline_distance_m <= 0.34
    assert 40.0 < lap.lap_time_s < 90.0


@pytest.mark.parametrize("spec", ["procedural:", "procedural:x", "procedural:-3", "procedural:1.5", "procedural:²"])
def test_bad_seeds_are_usage_errors(spec: str):
    with pytest.raises(UsageError, match="procedural:SEED"):
        load_track(spec)


def test_parse_seed_leaves_other_specs_alone():
    assert parse_seed("builtin") is None
    assert parse_seed("../shared/data/tracks/f1-game/Spain") is None
    assert parse_seed("Procedural:12") == 12


def test_cli_names_a_bad_seed_in_one_line():
    p = subprocess.run(
        [sys.executable, "-m", "launcher.main", "sim", "--no-progress", "--track", "procedural:abc"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert "procedural:SEED" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_map_sheet_cli_writes_the_png(tmp_path):
    out = tmp_path / "maps.png"
    cmd = [sys.executable, "-m", "simulator.procedural", "sheet", str(out), "--seeds", "1", "2", "3", "--cols", "3"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] == 3 * img.shape[0]  # three maps in one row
    assert img.std() > 10
    p = subprocess.run([*cmd[:-1], "0"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--cols" in p.stderr and "Traceback" not in p.stderr
