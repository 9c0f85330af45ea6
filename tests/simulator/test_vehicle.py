"""The bicycle model behaves like an F1 car: top speed, braking, aero grip, actuator limits, determinism."""

from __future__ import annotations

import math

import pytest

from simulator.vehicle import G, Vehicle, VehicleConfig, VehicleState


def _run(v: Vehicle, seconds: float, steer: float, throttle: float, brake: float) -> None:
    for _ in range(round(seconds / v.dt)):
        v.step(steer, throttle, brake)


def test_top_speed_is_85_to_90_mps():
    v = Vehicle()
    _run(v, 60.0, 0.0, 1.0, 0.0)
    assert 85.0 <= v.state.vx <= 90.0
    assert abs(v.state.vy) < 1e-6 and abs(v.state.yaw) < 1e-9  # straight on a straight


def test_braking_from_top_speed_is_4_to_5_g():
    v = Vehicle()
    v.state = VehicleState(vx=85.0)
    _run(v, 0.2, 0.0, 0.0, 1.0)  # the brake lag settles
    v0 = v.state.vx
    _run(v, 0.5, 0.0, 0.0, 1.0)
    decel_g = (v0 - v.state.vx) / 0.5 / G
    assert 4.0 <= decel_g <= 5.0
    _run(v, 10.0, 0.0, 0.0, 1.0)
    assert v.state.vx == 0.0  # stops and does not reverse


def test_grip_rises_with_speed():
    cfg = VehicleConfig()
    assert cfg.lateral_limit(70.0) > 2.0 * cfg.lateral_limit(20.0)
    # and the simulated car really corners harder at speed: steady full-ish steer on a skidpad
    peaks = []
    for speed in (25.0, 60.0):
        v = Vehicle(cfg)
        v.state = VehicleState(vx=speed)
        best = 0.0
        for _ in range(round(3.0 / v.dt)):
            # hold speed with throttle, steer to the tyres' peak slip
            v.step(0.25, 0.6 if v.state.vx < speed else 0.0, 0.0)
            best = max(best, abs(v.state.ay))
        peaks.append(best)
    assert peaks[1] > 1.5 * peaks[0]


def test_steering_lock_and_rate_limits():
    cfg = VehicleConfig()
    v = Vehicle(cfg)
    v.state = VehicleState(vx=30.0)
    v.step(1.0, 0.0, 0.0)
    assert v.state.steer_angle == pytest.approx(cfg.steer_rate_rad_s * v.dt)
    _run(v, 2.0, 1.0, 0.0, 0.0)
    assert v.state.steer_angle == pytest.approx(cfg.max_steer_rad)
    _run(v, 2.0, 5.0, 0.0, 0.0)  # commands beyond ±1 are clamped
    assert v.state.steer_angle == pytest.approx(cfg.max_steer_rad)


def test_throttle_and_brake_lag():
    cfg = VehicleConfig()
    v = Vehicle(cfg)
    _run(v, cfg.throttle_tau_s, 0.0, 1.0, 0.0)
    assert 0.55 < v.state.throttle < 0.7  # ≈ 1 − 1/e after one time constant
    v2 = Vehicle(cfg)
    _run(v2, cfg.brake_tau_s, 0.0, 0.0, 1.0)
    assert 0.55 < v2.state.brake < 0.7


def test_left_steer_turns_left():
    """+steer = left: the heading angle atan2(f_z, f_x) decreases (the game's frame, seen from above)."""
    v = Vehicle()
    v.state = VehicleState(vx=20.0)
    _run(v, 1.0, 0.3, 0.3, 0.0)
    assert v.state.yaw < -0.1
    assert v.state.r > 0
    # position moved to the car's left, which for heading +x is −z
    assert v.state.z < -1.0


def test_deterministic():
    def drive() -> tuple[float, ...]:
        v = Vehicle()
        for i in range(2000):
            v.step(math.sin(i * 0.01) * 0.4, 0.8, 0.1 if i % 300 < 40 else 0.0)
        s = v.state
        return (s.x, s.z, s.yaw, s.vx, s.vy, s.r)

    assert drive() == drive()


def test_rejects_coarse_integration():
    with pytest.raises(ValueError):
        Vehicle(physics_hz=60)
