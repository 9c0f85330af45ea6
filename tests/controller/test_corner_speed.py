"""The corner cap: grip speed of the predicted curve's bends, reached by braking over the distance left."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.corner_speed import CornerLimit, corner_speed_cap, curvature, speed_cap
from controller.pure_pursuit_control import PursuitParams, sample_prediction, track
from protocol import bezier

HORIZON_S = 1.4
LIMIT = CornerLimit(grip_mps2=14.2, grip_per_v2=0.0049, grip_share=0.85, brake_mps2=25.0)


def _curve(xy: np.ndarray) -> np.ndarray:
    """Degree-7 Bézier fitted to points sampled uniformly in time (as the server fits waypoints)."""
    return bezier.fit(xy, 7)


def _arc(radius: float, speed: float, n: int = 200) -> np.ndarray:
    """A left-hand arc of ``radius`` from the origin heading +x, driven at ``speed`` for HORIZON_S."""
    theta = speed * HORIZON_S / radius * np.linspace(0.0, 1.0, n)
    return np.stack([radius * np.sin(theta), radius * (1.0 - np.cos(theta))], axis=1)


def _grip_speed(radius: float) -> float:
    a0, c = LIMIT.grip_mps2 * LIMIT.grip_share, LIMIT.grip_per_v2 * LIMIT.grip_share
    return math.sqrt(a0 / (1.0 / radius - c))


@settings(max_examples=40, deadline=None)
@given(radius=st.floats(20.0, 150.0), speed=st.floats(10.0, 60.0))
def test_an_arc_is_capped_at_its_grip_speed(radius, speed):
    cp = _curve(_arc(radius, speed))
    np.testing.assert_allclose(curvature(cp, 60), 1.0 / radius, rtol=2e-3)
    pts, speeds = sample_prediction(cp, HORIZON_S, 60)
    assert math.isclose(
        corner_speed_cap(cp, pts, speeds, 0, LIMIT), max(LIMIT.floor_mps, _grip_speed(radius)), rel_tol=5e-3
    )


@settings(max_examples=40, deadline=None)
@given(straight_m=st.floats(0.0, 60.0), radius=st.floats(10.0, 200.0), v=st.floats(5.0, 90.0))
def test_a_bend_ahead_allows_the_speed_that_brakes_down_to_it(straight_m, radius, v):
    """A straight then an arc: the cap is √(v_bend² + 2·b·d), d the straight's length, v_bend² = a0/(1/R − c)."""
    dist = np.linspace(0.0, straight_m + 50.0, 300)
    kappa = np.where(dist < straight_m, 0.0, 1.0 / radius)
    bend_at = dist[dist >= straight_m][0]
    expected = math.sqrt(_grip_speed(radius) ** 2 + 2 * LIMIT.brake_mps2 * bend_at)
    got = speed_cap(kappa, dist, np.full(len(dist), v), LIMIT)
    assert math.isclose(got, max(LIMIT.floor_mps, expected), rel_tol=1e-9)


def test_a_straight_is_not_capped_and_a_standing_start_is_never_held_below_the_floor():
    straight = _curve(np.stack([np.linspace(0, 80, 100), np.zeros(100)], axis=1))
    pts, sp = sample_prediction(straight, HORIZON_S, 60)
    assert corner_speed_cap(straight, pts, sp, 0, LIMIT) == math.inf
    # a few centimetres of wobble at a standstill: curvature is huge, but the curve is too slow to count
    crawl = _curve(np.stack([np.linspace(0, 2, 100), 0.05 * np.sin(np.linspace(0, 6, 100))], axis=1))
    pts, sp = sample_prediction(crawl, HORIZON_S, 60)
    assert sp.max() < LIMIT.min_curve_speed_mps
    assert corner_speed_cap(crawl, pts, sp, 0, LIMIT) == math.inf
    hairpin = _curve(_arc(8.0, 15.0))
    pts, sp = sample_prediction(hairpin, HORIZON_S, 60)
    assert corner_speed_cap(hairpin, pts, sp, 0, LIMIT) == LIMIT.floor_mps


def test_track_uses_the_cap_only_when_asked():
    cp = _curve(_arc(40.0, 50.0))
    off = track(cp, HORIZON_S, 50.0, PursuitParams(corner_cap=False, speed_scale=1.3))
    on = track(cp, HORIZON_S, 50.0, PursuitParams(corner_cap=True, speed_scale=1.3))
    assert math.isclose(off.reference_speed, 50.0 * 1.3, rel_tol=0.02) and off.corner_cap_mps == math.inf
    assert math.isclose(on.reference_speed, _grip_speed(40.0), rel_tol=0.01)
    assert on.steer == off.steer
