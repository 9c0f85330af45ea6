"""The controller's math: pure pursuit on predicted curves, dead reckoning, yaw rate, speed laws, fail-safe rules."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller.ego_motion import YawRateEstimator, arc_displacement, dead_reckon, ego_speed
from controller.failsafe import FailSafeRules
from controller.pure_pursuit_control import (
    PursuitParams,
    control,
    curve_curvature,
    lookahead_distance,
    sample_prediction,
    track,
)
from controller.speed_law import BangBang, PiSpeed
from protocol import bezier
from protocol.messages import Telemetry, Vec3

# pure geometry: the arc starts at the curve's origin (the paper's pursuit from the car), reference
# speeds are the curve's (no calibration, no clamp)
P = PursuitParams(rear_axle_offset_m=0.0, max_reference_speed_mps=1e9, speed_scale=1.0, pursuit_origin_s=0.0)
speeds = st.floats(0.0, 90.0)
horizons = st.floats(0.5, 3.0)


def straight(length: float, n: int = 7) -> np.ndarray:
    """Control points evenly along the x axis: constant speed length / horizon, no curvature."""
    return np.stack([np.linspace(0.0, length, n + 1), np.zeros(n + 1)], axis=-1)


def arc(radius: float, length: float, n: int = 7, left: bool = True) -> np.ndarray:
    """Least-squares Bézier of a circular arc through the car, turning left (or right)."""
    s = np.linspace(0.0, length, 200)
    pts = np.stack([radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))], axis=-1)
    if not left:
        pts[:, 1] *= -1
    return bezier.fit(pts, n)


@settings(deadline=None)
@given(st.floats(5.0, 200.0), horizons, speeds, st.floats(0.0, 0.1))
def test_straight_curve_gives_zero_steer(length, horizon, speed, latency):
    tr = track(straight(length), horizon, speed, P, yaw_rate=0.0, latency_s=latency)
    assert abs(tr.steer) < 1e-9
    assert tr.reference_speed == pytest.approx(length / horizon, rel=1e-9)


@settings(deadline=None)
@given(st.floats(30.0, 2000.0), st.floats(20.0, 150.0), speeds)
def test_left_curve_steers_left_right_curve_mirrors(radius, length, speed):
    assume(length < math.pi * radius)  # less than a half circle: the lookahead point is ahead and to the side
    left = track(arc(radius, length), 2.0, speed, P)
    right = track(arc(radius, length, left=False), 2.0, speed, P)
    assert left.steer > 0
    assert right.steer == pytest.approx(-left.steer, abs=1e-12)
    assert left.lookahead_point[1] > 0


def tightening(k0: float, k1: float, length: float, n: int = 7) -> np.ndarray:
    """Bézier of a path whose curvature grows linearly from k0 at the car to k1 at its end (a clothoid):
    a corner the car, turning at k0 now, has yet to tighten into."""
    s = np.linspace(0.0, length, 400)
    heading = k0 * s + (k1 - k0) * s**2 / (2 * length)
    ds = np.diff(s, prepend=0.0)
    pts = np.stack([np.cumsum(np.cos(heading) * ds), np.cumsum(np.sin(heading) * ds)], axis=-1)
    return bezier.fit(pts - pts[0], n)


@settings(deadline=None)
@given(st.floats(40.0, 1000.0), st.floats(5.0, 60.0), st.floats(0.0, 0.5), st.booleans())
def test_the_pursuit_origin_keeps_a_circle_on_itself(radius, speed, origin, left):
    """From any pose on a circle, the arc through another of its points is the circle: where the pursuit
    starts changes nothing on a corner of constant radius."""
    length = speed * 1.4
    assume(length < 0.5 * math.pi * radius)
    cp = arc(radius, length, left=left)
    there = track(cp, 1.4, speed, replace(P, pursuit_origin_s=origin))
    assert abs(there.steering_angle_rad) == pytest.approx(math.atan(P.wheelbase_m / radius), rel=1e-2)
    assert (there.steer > 0) == left


def test_the_pursuit_origin_asks_for_the_curvature_the_corner_tightens_to():
    """Turning at R 70 m now into a corner that tightens to R 40 m within the horizon (an expert's path
    from outside its line): from the car, a short lookahead asks for about the curvature the car
    already has; from the curve's pose 0.1-0.3 s ahead it asks for more, and more the further ahead."""
    speed, horizon = 32.0, 1.4
    cp = tightening(1 / 70, 1 / 40, speed * horizon)
    short = replace(P, gamma=0.3)
    angles = [
        track(cp, horizon, speed, replace(short, pursuit_origin_s=o)).steering_angle_rad for o in (0, 0.1, 0.2, 0.3)
    ]
    assert math.atan(P.wheelbase_m / 70) < angles[0] < angles[1] < angles[2] < angles[3] < math.atan(P.wheelbase_m / 40)
    assert angles[0] < math.atan(P.wheelbase_m / 60)  # from the car: not much more than its own 1/70


CURVATURE = replace(P, steering="curvature")


@settings(deadline=None)
@given(st.floats(40.0, 1000.0), st.floats(5.0, 60.0), st.floats(0.0, 0.5), st.booleans())
def test_curvature_steering_on_a_circle_is_the_circles_arc(radius, speed, preview, left):
    """On a corner of constant radius, curvature steering asks what pure pursuit asks: the arc of radius R."""
    length = speed * 1.4
    assume(length < 0.5 * math.pi * radius)
    tr = track(arc(radius, length, left=left), 1.4, speed, replace(CURVATURE, curvature_preview_s=preview))
    assert abs(tr.steering_angle_rad) == pytest.approx(math.atan(P.wheelbase_m / radius), rel=1e-2)
    assert (tr.steer > 0) == left


@settings(deadline=None)
@given(st.floats(1 / 300, 1 / 30), st.floats(-1 / 100, 1 / 100), st.floats(20.0, 120.0), st.floats(0.0, 1.4))
def test_curve_curvature_reads_a_clothoid_where_it_is(k0, dk, length, at_s):
    """The curvature at time t of a path whose curvature changes linearly along it (the Bézier is fitted
    uniformly in time, so parameter = time / horizon)."""
    k1 = k0 + dk
    cp = tightening(k0, k1, length)
    assert curve_curvature(cp, at_s / 1.4) == pytest.approx(k0 + (k1 - k0) * at_s / 1.4, abs=1.5e-3)


def test_curvature_steering_asks_for_the_curvature_the_path_reaches_after_the_preview():
    """The tightening corner above (R 70 m now, 40 m at the end): pure pursuit from the car asks for
    about the curvature the car has; curvature steering asks for the path's curvature that long later,
    more the later it reads, and none of it depends on the lookahead."""
    speed, horizon = 32.0, 1.4
    cp = tightening(1 / 70, 1 / 40, speed * horizon)
    pursuit = track(cp, horizon, speed, replace(P, gamma=0.3)).steering_angle_rad
    for gamma in (0.3, 0.6, 1.0):
        read = [
            track(cp, horizon, speed, replace(CURVATURE, gamma=gamma, curvature_preview_s=t)).steering_angle_rad
            for t in (0.15, 0.5, 1.0)
        ]
        expected = [math.atan(P.wheelbase_m * (1 / 70 + (1 / 40 - 1 / 70) * t / horizon)) for t in (0.15, 0.5, 1.0)]
        assert read == pytest.approx(expected, rel=0.05)
        assert pursuit < read[1] < read[2]


def test_curvature_steering_reads_from_where_the_car_is_now():
    """With latency the car has moved along the curve: the preview counts from its place there, so a
    straight that turns later is read later."""
    speed, horizon = 30.0, 1.4
    s = np.linspace(0.0, speed * horizon, 400)
    bend = np.where(s > 20.0, (s - 20.0) ** 2 / 400.0, 0.0)  # straight for 20 m, then curving left
    cp = bezier.fit(np.stack([s, bend], axis=-1), 7)
    params = replace(CURVATURE, curvature_preview_s=0.3)
    now, later = (track(cp, horizon, speed, params, latency_s=lat).steering_angle_rad for lat in (0.0, 0.4))
    assert abs(now) < 0.2 * later


def test_pure_pursuit_steering_matches_the_arc_geometry():
    # on a circle of radius R, the arc through the car and any point of that circle has curvature 1/R
    R = 100.0
    tr = track(arc(R, 80.0), 2.0, 40.0, P)
    assert tr.steering_angle_rad == pytest.approx(math.atan(P.wheelbase_m / R), rel=2e-3)
    assert tr.steer == pytest.approx(tr.steering_angle_rad / P.max_steer_rad)


@settings(deadline=None)
@given(st.floats(0.0, 3.0), st.floats(20.0, 200.0), speeds)
def test_lookahead_is_measured_from_the_rear_axle(offset, length, speed):
    shifted = PursuitParams(rear_axle_offset_m=offset)
    a = track(straight(length), 2.0, speed, P)
    b = track(straight(length), 2.0, speed, shifted)
    pts, _ = sample_prediction(straight(length), 2.0, P.samples)
    assert b.lookahead_point[0] == pytest.approx(pts[b.lookahead_index, 0] + offset)
    assert b.lookahead_index <= a.lookahead_index
    # on a curve the offset lowers the pursuit curvature a little: same side, smaller or equal angle
    left = track(arc(200.0, 120.0), 2.0, speed, P)
    left_b = track(arc(200.0, 120.0), 2.0, speed, shifted)
    assert left_b.steer > 0 and left.steer > 0


def test_traction_cap_leaves_throttle_only_inside_the_friction_circle():
    from controller.pure_pursuit_control import traction_limit

    p = PursuitParams()
    assert traction_limit(1.0, 40.0, 0.0, p) == 1.0
    a_max = p.lateral_grip_mps2 + p.lateral_grip_per_v2 * 40.0**2
    half = traction_limit(1.0, 40.0, 0.5 * a_max / 40.0, p)
    assert half == pytest.approx(math.sqrt(0.75))
    assert traction_limit(1.0, 40.0, -2 * a_max / 40.0, p) == 0.0
    assert traction_limit(0.2, 40.0, 0.5 * a_max / 40.0, p) == 0.2
    assert traction_limit(1.0, 40.0, 5.0, PursuitParams(traction_cap=False)) == 1.0


def test_brake_cap_never_asks_more_than_the_tyres_transmit():
    from controller.pure_pursuit_control import brake_limit

    p = PursuitParams()
    for v in (10.0, 20.0, 40.0, 80.0):
        a_max = p.lateral_grip_mps2 + p.lateral_grip_per_v2 * v * v
        straight = brake_limit(1.0, v, 0.0, p)
        assert straight == pytest.approx(min(1.0, a_max / p.full_brake_decel_mps2))
        cornering = brake_limit(1.0, v, 0.6 * a_max / v, p)
        assert cornering == pytest.approx(min(1.0, 0.8 * a_max / p.full_brake_decel_mps2))  # √(1 − 0.6²)
    assert brake_limit(1.0, 20.0, 0.0, p) < brake_limit(1.0, 60.0, 0.0, p) < 1.0  # downforce lets it brake harder
    assert brake_limit(0.1, 20.0, 0.0, p) == 0.1  # a light brake is left alone
    assert brake_limit(1.0, 20.0, 9.0, p) == 0.0  # all grip used sideways
    assert brake_limit(1.0, 20.0, 0.0, PursuitParams(brake_cap=False)) == 1.0


@settings(deadline=None)
@given(st.floats(0.0, 300.0))
def test_lookahead_is_gamma_times_speed_clamped(speed):
    la = lookahead_distance(speed, P)
    assert la == pytest.approx(min(P.max_lookahead_m, max(P.min_lookahead_m, P.gamma * speed)))


@settings(deadline=None)
@given(st.floats(20.0, 200.0), horizons, speeds)
def test_lookahead_point_is_the_sample_nearest_the_lookahead_distance(length, horizon, speed):
    tr = track(straight(length), horizon, speed, P)
    pts, _ = sample_prediction(straight(length), horizon, P.samples)
    d = np.hypot(pts[:, 0], pts[:, 1])
    assert abs(d[tr.lookahead_index] - tr.lookahead_m) == pytest.approx(np.abs(d - tr.lookahead_m).min())


@settings(deadline=None)
@given(st.floats(20.0, 200.0), horizons, st.floats(0.0, 90.0), st.floats(0.01, 1.0))
def test_bang_bang_brakes_when_faster_than_reference(length, horizon, speed, margin):
    ref = length / horizon
    law = BangBang(max_throttle=1.0, max_brake=0.8)
    p = replace(P, brake_cap=False)  # the law's own output, before the lock-up cap
    slow = control(straight(length), horizon, max(0.0, ref * (1 - margin)), p, law)
    fast = control(straight(length), horizon, ref * (1 + margin), p, law)
    assert (slow.throttle, slow.brake) == (1.0, 0.0)
    assert (fast.throttle, fast.brake) == (0.0, 0.8)


def braking_curve(horizon: float) -> np.ndarray:
    """A straight braking trajectory: v(τ) = 60 − 20 τ / horizon m/s at time τ along it."""
    t = bezier.uniform_t(200)
    x = 60.0 * horizon * t - 10.0 * horizon * t**2
    return bezier.fit(np.stack([x, np.zeros_like(x)], -1), 7)


def test_reference_speed_follows_the_curve_derivative_at_the_lookahead():
    # a braking trajectory: fast at first, slow later; the paper's reference is the speed at that point
    horizon = 2.0
    tr = track(braking_curve(horizon), horizon, 50.0, replace(P, speed_reference="lookahead"))  # lookahead 25 m
    s = np.roots(  # solve x(s) = lookahead x on the known profile
        [-10.0 * horizon, 60.0 * horizon, -tr.lookahead_point[0]]
    ).real.min()
    assert tr.reference_speed == pytest.approx(60.0 - 20.0 * s, rel=1e-3)


@settings(deadline=None)
@given(horizons, st.floats(0.0, 0.5), st.floats(0.0, 0.2), st.floats(0.1, 2.0))
def test_speed_preview_reads_the_curve_that_long_after_the_car_whatever_the_lookahead(horizon, preview, latency, gamma):
    p = replace(P, speed_reference="preview", speed_preview_s=preview, gamma=gamma)
    tr = track(braking_curve(horizon), horizon, 60.0, p, latency_s=latency)
    step = horizon / (p.samples - 1)  # samples are uniform in time: the index is right to ±1 sample
    # the car dead-reckons 60·latency m along the curve: x(τ) = 60 τ − 10 τ² / horizon there
    at = min(horizon, float(np.roots([-10.0 / horizon, 60.0, -60.0 * latency]).real.min()))
    expected = 60.0 - 20.0 * min(at + preview, horizon) / horizon  # past the curve's end: its last speed
    assert tr.reference_speed == pytest.approx(expected, abs=20.0 / horizon * 1.5 * step + 1e-3)


def test_speed_preview_brakes_later_than_the_lookahead_point_into_a_corner():
    # the paper's reference (the lookahead point, γ 0.6 s ahead at 50 m/s) asks for the speed the car
    # should have 0.6 s later, so bang-bang brakes now; a 0.1 s preview still wants 59 m/s: full throttle
    law = BangBang()
    at_lookahead = control(braking_curve(2.0), 2.0, 55.0, replace(P, speed_reference="lookahead"), law)
    preview = control(braking_curve(2.0), 2.0, 55.0, P, law)  # the default: 0.1 s
    assert at_lookahead.tracking.reference_speed < 55.0 < preview.tracking.reference_speed
    assert at_lookahead.throttle == 0.0 and at_lookahead.brake > 0.0
    assert preview.throttle == 1.0 and preview.brake == 0.0


@settings(deadline=None)
@given(st.floats(1.0, 90.0), st.floats(0.0, 0.2), st.floats(5.0, 100.0))
def test_latency_compensation_measures_lookahead_from_where_the_car_is_now(speed, latency, length):
    # the car has driven speed·latency along the predicted straight line since the frame
    cp = straight(length + 200.0)
    tr = track(cp, 4.0, speed, P, latency_s=latency)
    moved = speed * latency
    pts, _ = sample_prediction(cp, 4.0, P.samples)
    spacing = (length + 200.0) / (P.samples - 1)
    assert tr.lookahead_point[0] == pytest.approx(pts[tr.lookahead_index, 0] - moved)
    assert abs(tr.lookahead_point[0] - tr.lookahead_m) <= spacing / 2 + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.floats(5.0, 80.0), st.floats(30.0, 500.0), st.floats(0.0, 0.3), st.floats(0.0, 60.0), st.booleans())
def test_dead_reckoning_keeps_a_circle_on_itself(speed, radius, dt, s, left):
    # a car on a circle at constant speed: the point s metres ahead becomes the point s - v·dt ahead
    sign = 1.0 if left else -1.0

    def p(arc_len: float) -> np.ndarray:
        a = arc_len / radius
        return np.array([[radius * math.sin(a), sign * radius * (1 - math.cos(a))]])

    got = dead_reckon(p(s), speed, sign * speed / radius, dt)
    np.testing.assert_allclose(got, p(s - speed * dt), atol=1e-9 * (1 + radius))


@settings(deadline=None)
@given(st.floats(0.0, 90.0), st.floats(-1e-7, 1e-7), st.floats(0.0, 0.5))
def test_arc_displacement_is_continuous_at_zero_yaw_rate(speed, yaw_rate, dt):
    dx, dy, th = arc_displacement(speed, yaw_rate, dt)
    assert dx == pytest.approx(speed * dt, abs=1e-9)
    assert abs(dy) < 1e-6 and abs(th) < 1e-6


def _telemetry(theta: float, t: float, mirror: bool = False) -> Telemetry:
    # heading θ in the ground plane (x, z); left = d forward / dθ; right = −left
    z = -1.0 if mirror else 1.0
    fwd = Vec3(x=math.cos(theta), y=0.0, z=z * math.sin(theta))
    right = Vec3(x=math.sin(theta), y=0.0, z=-z * math.cos(theta))
    return Telemetry(receive_time_ns=int(t * 1e9), session_time=t, forward=fwd, right=right, speed=40.0)


@settings(deadline=None)
@given(st.floats(-2.0, 2.0), st.booleans())
def test_yaw_rate_estimate_has_the_left_positive_sign_in_either_world_handedness(rate, mirror):
    est = YawRateEstimator(smoothing=0.0)
    for k in range(10):
        t = k / 60.0
        got = est.update(_telemetry(rate * t, t, mirror))
    assert got == pytest.approx(rate, abs=1e-9)


def test_yaw_rate_resets_after_a_gap():
    est = YawRateEstimator(smoothing=0.0)
    est.update(_telemetry(0.0, 0.0))
    assert est.update(_telemetry(0.1, 1 / 60)) > 0
    assert est.update(_telemetry(0.5, 5.0)) == 0.0


@given(st.floats(-90.0, 90.0), st.floats(-5.0, 5.0), st.floats(-90.0, 90.0), st.integers(0, 400))
def test_speed_is_the_motion_packets_velocity_not_the_stale_integer_kmh(vx, vy, vz, kmh):
    t = Telemetry(receive_time_ns=1, session_time=1.0, speed=kmh / 3.6, velocity=Vec3(x=vx, y=vy, z=vz))
    v = math.sqrt(vx * vx + vy * vy + vz * vz)
    if v == 0.0 and kmh > 0:  # a source that does not fill the velocity: the packet's speed
        assert ego_speed(t) == kmh / 3.6
    else:
        assert ego_speed(t) == pytest.approx(v, rel=1e-12, abs=0.0)


def _plant(law, v_ref: float, seconds: float = 30.0, dt: float = 0.01) -> tuple[float, list[float]]:
    """A crude car: a = 12·throttle − 40·brake − 0.0015·v² (top speed ≈ 90 m/s)."""
    v, hist = 0.0, []
    for _ in range(int(seconds / dt)):
        thr, brk = law(v, v_ref, dt)
        assert not (thr > 0 and brk > 0)
        v = max(0.0, v + dt * (12 * thr - 40 * brk - 0.0015 * v * v))
        hist.append(v)
    return v, hist


@pytest.mark.parametrize("v_ref", [20.0, 50.0, 80.0])
def test_both_speed_laws_reach_the_reference_and_pi_holds_it_smoothly(v_ref):
    v, hist = _plant(PiSpeed(), v_ref)
    assert v == pytest.approx(v_ref, abs=0.5)
    tail = np.array(hist[-500:])
    assert tail.std() < 0.3
    v_bb, _ = _plant(BangBang(), v_ref)
    assert v_bb == pytest.approx(v_ref, abs=1.0)


def test_pi_integral_is_bounded_and_reset():
    law = PiSpeed(ki=0.2, integral_max=0.3)
    for _ in range(1000):
        law(0.0, 80.0, 0.05)  # saturated: no wind-up
    assert abs(law.ki * law.integral) <= 0.3 + 1e-12
    law.reset()
    assert law.integral == 0.0
    thr, brk = law(80.0, 40.0, 0.01)  # much too fast → brake, no throttle
    assert thr == 0.0 and brk > 0


R = FailSafeRules(stale_after_ms=100.0, telemetry_stale_after_ms=250.0)
MS = 1_000_000


@settings(deadline=None)
@given(st.integers(0, 10**6), st.floats(0.0, 99.0), st.floats(100.5, 10_000.0))
def test_failsafe_staleness_threshold(start_ms, fresh_age, stale_age):
    cap = start_ms * MS
    assert R.reason(cap + int(fresh_age * MS), 1, (cap, cap), cap) is None
    why = R.reason(cap + int(stale_age * MS), 1, (cap, cap), cap + int(stale_age * MS))
    assert why is not None and why.startswith("prediction stale")
    assert R.prediction_deadline_ns(cap, cap) == cap + 100 * MS + 1


def test_failsafe_reasons_in_order():
    now = 10_000 * MS
    assert R.reason(now, 0, (now, now), now) == "no inference server alive"
    assert R.reason(now, 1, None, now) == "waiting for the first prediction"
    assert R.reason(now, 1, (now, now), None) == "waiting for telemetry"
    assert R.reason(now, 1, (now, now), now - 300 * MS).startswith("telemetry stale")
    assert FailSafeRules(watch_server=False).reason(now, 0, (now, now), now) is None
    # lockstep: the world waits for the loop, so age limits are off (the server must still be alive)
    lock = FailSafeRules(check_age=False)
    assert lock.reason(now, 1, (now - 10_000 * MS, now - 10_000 * MS), now - 10_000 * MS) is None
    assert lock.reason(now, 0, (now, now), now) == "no inference server alive"
    # across machines: age from arrival here, whatever the remote capture clock says
    remote = FailSafeRules(age_reference="receive")
    assert remote.reason(now, 1, (123, now - 50 * MS), now) is None


def test_absurd_predictions_raise_instead_of_steering_by_inf():
    huge = np.array([[0.0, 0.0], [1e300, 1e300], [-1e300, 1e300], [1e300, -1e300]])
    with pytest.raises(ValueError, match="finite"):
        track(huge, 1e-300, 30.0, P)
    clamped = PursuitParams()
    fast = track(straight(1000.0), 1.0, 30.0, clamped)  # 1000 m/s along the curve
    assert fast.reference_speed == clamped.max_reference_speed_mps == 120.0
