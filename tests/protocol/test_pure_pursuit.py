import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from protocol.pure_pursuit import select_lookahead, steering_angle


def test_straight_ahead_means_no_steering():
    assert steering_angle(np.array([20.0, 0.0]), 3.6) == 0.0


@given(st.floats(1.0, 100.0), st.floats(0.1, 50.0), st.floats(1.0, 5.0))
def test_sign_and_symmetry(x, y, wheelbase):
    left = steering_angle(np.array([x, y]), wheelbase)
    right = steering_angle(np.array([x, -y]), wheelbase)
    assert left > 0 > right
    assert math.isclose(left, -right)


def test_arc_through_point_matches_closed_form():
    # a point on a circle of radius R tangent to the x axis at the origin
    radius, wheelbase, theta = 50.0, 3.0, 0.4
    p = np.array([radius * math.sin(theta), radius * (1 - math.cos(theta))])
    assert math.isclose(steering_angle(p, wheelbase), math.atan(wheelbase / radius), rel_tol=1e-9)


def test_lookahead_picks_the_closest_distance():
    pts = np.stack([np.linspace(0, 60, 61), np.zeros(61)], axis=1)
    assert select_lookahead(pts, 22.4) == 22
