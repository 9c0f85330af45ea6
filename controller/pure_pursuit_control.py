"""From predicted control points to steering, throttle and brake (pure functions; no I/O, no torch).

Steps (the paper's §Pure Pursuit and §Implementation details):
1. sample the Bézier curve uniformly in time (``samples`` points) and its velocity |B'(s)| / horizon;
2. move the samples from the ego frame at capture time into the ego frame now (dead reckoning);
3. move the origin back to the rear axle (pure pursuit's arc starts there; predictions are about
   the car's reference point, ``rear_axle_offset_m`` ahead of it), keep only the part of the curve
   from the car's current position on, pick the sample whose distance is closest to γ·v (clamped);
   with ``pursuit_origin_s`` > 0 the arc starts from the curve's own pose that long ahead instead;
4. steering: pure pursuit arc through that point (protocol.pure_pursuit), normalised by full lock;
   with ``steering="curvature"`` the angle that drives the curve's own curvature ``curvature_preview_s``
   after the car's place on it instead (the lookahead point still sets a "lookahead" speed reference);
5. reference speed: the curve's speed ``speed_preview_s`` after the car's place on it (the paper's:
   at the lookahead sample, ``speed_reference="lookahead"``); the speed law turns it into pedals;
   throttle and brake are capped by the grip cornering leaves (friction circle: no wheelspin, no lock-up).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from controller.ego_motion import dead_reckon
from controller.speed_law import SpeedLaw
from protocol import bezier, pure_pursuit
from protocol.messages import Steering

# The lookahead γ (s): tuned for the shipped model on the built-in circuit (2 laps each, 2026-12-17):
# γ 0.3 → 1 boundary failure a lap in the hairpin, BFS 0.20 m, 84.2 s; 0.4 → none, 82.0 s; 0.5 → none,
# 80.6 s; 0.6 → none, 79.6 s; 0.7 → none, 78.6 s. On the held-out Russia trackfile γ 0.6 drove
# 4,789 m before its crash, against 1,276 m with 0.3. docs/models.md ("The controller's lookahead").
DEFAULT_GAMMA_S = 0.6
# Where the reference speed is read on the curve: "lookahead" is the paper's (the steering lookahead
# point, γ·v ahead); "preview" is ``speed_preview_s`` after the car's place on the curve. Perfect
# predictions, bang-bang, one standing lap of the built-in circuit: 67.0 s at the lookahead, 65.1 s with
# a 0.1 s preview (the expert 63.6 s), no boundary failure either way (docs/controller.md).
DEFAULT_SPEED_REFERENCE: Literal["lookahead", "preview"] = "preview"
DEFAULT_SPEED_PREVIEW_S = 0.1
# Where the pursuit arc starts: this long after the car's place on the curve, from the curve's own pose
# there (see pursuit_origin_index). 0 is the paper's pure pursuit from the car.
DEFAULT_PURSUIT_ORIGIN_S = 0.0
# How the wheel angle is chosen: "pursuit" is the paper's arc through the lookahead point; "curvature"
# steers for the curve's own curvature a little ahead (see curvature_steering_angle). Perfect
# predictions (evaluate-circuits --pilot expert), a standing lap of each of nine circuits: pursuit leaves
# three real trackfiles 7-10 times and crashes on Britain; curvature at 0.15 s never leaves the track
# (docs/controller.md, "Curvature steering").
DEFAULT_STEERING: Steering = "pursuit"
DEFAULT_CURVATURE_PREVIEW_S = 0.15


@dataclass(frozen=True)
class PursuitParams:
    wheelbase_m: float = 3.6
    gamma: float = DEFAULT_GAMMA_S
    min_lookahead_m: float = 6.0
    max_lookahead_m: float = 80.0
    max_steer_rad: float = 0.35
    samples: int = 60
    # × the curve's speed. The node sets it per prediction from the checkpoint's calibration unless
    # ControllerSettings.speed_scale overrides it; perfect predictions want 1.0
    speed_scale: float = 1.0
    speed_reference: Literal["lookahead", "preview"] = DEFAULT_SPEED_REFERENCE
    speed_preview_s: float = DEFAULT_SPEED_PREVIEW_S
    rear_axle_offset_m: float = 1.7
    pursuit_origin_s: float = DEFAULT_PURSUIT_ORIGIN_S
    steering: Steering = DEFAULT_STEERING
    curvature_preview_s: float = DEFAULT_CURVATURE_PREVIEW_S
    max_reference_speed_mps: float = 120.0
    traction_cap: bool = True
    lateral_grip_mps2: float = 14.2
    lateral_grip_per_v2: float = 0.0049
    brake_cap: bool = True
    full_brake_decel_mps2: float = 42.0

    @classmethod
    def from_settings(cls, s) -> PursuitParams:  # s: controller.config.ControllerSettings
        return cls(
            wheelbase_m=s.wheelbase_m,
            gamma=s.gamma,
            min_lookahead_m=s.min_lookahead_m,
            max_lookahead_m=s.max_lookahead_m,
            max_steer_rad=s.max_steer_rad,
            samples=s.samples,
            speed_scale=1.0 if s.speed_scale is None else s.speed_scale,
            speed_reference=s.speed_reference,
            speed_preview_s=s.speed_preview_s,
            rear_axle_offset_m=s.rear_axle_offset_m,
            pursuit_origin_s=s.pursuit_origin_s,
            steering=DEFAULT_STEERING if s.steering is None else s.steering,
            curvature_preview_s=s.curvature_preview_s,
            max_reference_speed_mps=s.max_reference_speed_mps,
            traction_cap=s.traction_cap,
            lateral_grip_mps2=s.lateral_grip_mps2,
            lateral_grip_per_v2=s.lateral_grip_per_v2,
            brake_cap=s.brake_cap,
            full_brake_decel_mps2=s.full_brake_decel_mps2,
        )


@dataclass(frozen=True)
class Tracking:
    """What pure pursuit decided, before the speed law (kept for logs and tests)."""

    steer: float  # −1..1, + = left
    steering_angle_rad: float
    lookahead_m: float
    lookahead_point: tuple[float, float]  # ego frame now, origin at the rear axle
    lookahead_index: int
    reference_speed: float  # m/s


def lookahead_distance(speed: float, p: PursuitParams) -> float:
    """γ·v clamped to [min, max]: short enough to hold the line when slow, long enough to be smooth fast."""
    return float(min(p.max_lookahead_m, max(p.min_lookahead_m, p.gamma * max(speed, 0.0))))


def sample_prediction(control_points: np.ndarray, horizon_s: float, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(samples, 2) points and (samples,) speeds (m/s) at uniform curve parameters.

    Raises ValueError when the curve does not evaluate to finite numbers (absurd model output), so
    the caller fails safe instead of steering by inf/NaN.
    """
    P = np.asarray(control_points, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        pts = bezier.evaluate(P, samples)
        speeds = np.linalg.norm(bezier.derivative_seconds(P, samples, horizon_s), axis=-1)
    if not (np.isfinite(pts).all() and np.isfinite(speeds).all()):
        raise ValueError("the predicted curve does not evaluate to finite points and speeds")
    return pts, speeds


def speed_preview_index(start: int, horizon_s: float, p: PursuitParams) -> int:
    """The sample ``speed_preview_s`` after the car's place on the curve (samples are uniform in time).

    Why not the lookahead point's speed: at γ·v the car asks now for the speed it should have γ s
    later, so it brakes γ early into every corner and stays that far ahead of the profile down to
    the apex. A preview of about the pedals' response time keeps the speed where the curve has it.
    """
    step = horizon_s / (p.samples - 1)
    return min(p.samples - 1, start + round(p.speed_preview_s / step))


def pursuit_origin_index(start: int, horizon_s: float, p: PursuitParams) -> int:
    """The sample ``pursuit_origin_s`` after the car's place on the curve, where the pursuit arc starts.

    Why not at the car: a predicted path is a trajectory, and its first tenths of a second are the
    car's present motion (steering and yaw take that long to change). From the car, a short
    lookahead lands on that stretch and asks for the curvature the car already has: off the line in
    a tightening corner the car never tightens and runs wide (the expert's own paths, fed as perfect
    predictions, crashed on Britain and Spain that way). Pursuing from the curve's pose a little
    ahead asks now for the curvature the path reaches once the car can respond.
    """
    step = horizon_s / (p.samples - 1)
    return max(start, min(p.samples - 3, start + round(p.pursuit_origin_s / step)))


def curve_curvature(control_points: np.ndarray, t: float) -> float:
    """Signed curvature (1/m, + = turning left) of the Bézier curve at parameter ``t``."""
    P = np.asarray(control_points, dtype=np.float64)
    d1 = bezier.derivative(P, np.array([t]), 1)[0]
    d2 = bezier.derivative(P, np.array([t]), 2)[0]
    n = float(np.hypot(d1[0], d1[1]))
    if n < 1e-6:  # a curve standing still has no heading to turn
        return 0.0
    return float(d1[0] * d2[1] - d1[1] * d2[0]) / n**3


def curvature_steering_angle(control_points: np.ndarray, start: int, horizon_s: float, p: PursuitParams) -> float:
    """The wheel angle whose arc has the curve's curvature ``curvature_preview_s`` after the car's place
    on it (sample ``start``): δ = atan(L·κ).

    Why not pure pursuit: a predicted path is the trajectory of a car that is already steering; its
    curvature at time t is what its wheel angle at t produced. The steering actuator needs about
    0.15–0.2 s to move (rate-limited), so asking now for the curvature the path has that much later
    tracks it where an arc to a point 0.6 s ahead averages over the corner's tightening and runs wide.
    """
    t = min(1.0, start / (p.samples - 1) + p.curvature_preview_s / horizon_s)
    return float(np.arctan(p.wheelbase_m * curve_curvature(control_points, t)))


def pose_frame(pts: np.ndarray, i: int) -> np.ndarray:
    """The points in the frame of the curve's own pose at sample 0 < i < len - 1 (origin there, x along
    its tangent)."""
    t = pts[i + 1] - pts[i - 1]
    n = float(np.hypot(t[0], t[1]))
    if n < 1e-9:
        return pts
    f = t / n
    left = np.array([-f[1], f[0]])
    return (pts - pts[i]) @ np.stack([f, left], 1)


def track(
    control_points: np.ndarray,
    horizon_s: float,
    speed: float,
    params: PursuitParams,
    yaw_rate: float = 0.0,
    latency_s: float = 0.0,
) -> Tracking:
    """Pure pursuit on a predicted curve, compensating ``latency_s`` of ego motion since capture."""
    pts, speeds = sample_prediction(control_points, horizon_s, params.samples)
    if latency_s > 0.0:
        pts = dead_reckon(pts, speed, yaw_rate, latency_s)
    # the car is somewhere along the curve now: pursue only what lies from there on
    start = int(np.argmin(np.hypot(pts[:, 0], pts[:, 1])))
    la = lookahead_distance(speed, params)
    origin = pursuit_origin_index(start, horizon_s, params)
    frame = pose_frame(pts, origin) if origin > start else pts
    # pure pursuit's arc starts at the rear axle, behind the car's reference point (the label origin)
    rear = np.array([params.rear_axle_offset_m, 0.0])
    frame, pts = frame + rear, pts + rear
    idx = origin + pure_pursuit.select_lookahead(frame[origin:], la)
    if params.steering == "curvature":  # curvature survives the dead reckoning's rigid move: read it off the curve
        delta = curvature_steering_angle(control_points, start, horizon_s, params)
    else:
        delta = pure_pursuit.steering_angle(frame[idx], params.wheelbase_m)
    steer = float(np.clip(delta / params.max_steer_rad, -1.0, 1.0))
    speed_idx = speed_preview_index(start, horizon_s, params) if params.speed_reference == "preview" else idx
    return Tracking(
        steer=steer,
        steering_angle_rad=delta,
        lookahead_m=la,
        lookahead_point=(float(pts[idx, 0]), float(pts[idx, 1])),
        lookahead_index=idx,
        reference_speed=float(min(speeds[speed_idx] * params.speed_scale, params.max_reference_speed_mps)),
    )


@dataclass(frozen=True)
class Control:
    steer: float
    throttle: float
    brake: float
    tracking: Tracking


def grip_left(speed: float, yaw_rate: float, p: PursuitParams) -> tuple[float, float]:
    """(a_max, share of it cornering leaves): the friction circle ``√(1 − (v·ω / a_max)²)`` with
    ``a_max = lateral_grip_mps2 + lateral_grip_per_v2 · v²`` (grip grows with downforce)."""
    a_max = p.lateral_grip_mps2 + p.lateral_grip_per_v2 * speed * speed
    share = min(1.0, abs(speed * yaw_rate) / a_max) if a_max > 0 else 0.0
    return a_max, (1.0 - share * share) ** 0.5


def traction_limit(throttle: float, speed: float, yaw_rate: float, p: PursuitParams) -> float:
    """Cap throttle to what the friction circle leaves after cornering: ``√(1 − (a_lat / a_max)²)``.

    ``a_lat = v·ω`` (measured), ``a_max = lateral_grip_mps2 + lateral_grip_per_v2 · v²`` (grip grows with
    downforce). Without it, full throttle out of a corner spins the car: in the simulator the
    oracle-fed controller spun and left the track 29 times in 100 s without the cap, never with it.
    """
    if not p.traction_cap:
        return throttle
    return min(throttle, grip_left(speed, yaw_rate, p)[1])


def brake_limit(brake: float, speed: float, yaw_rate: float, p: PursuitParams) -> float:
    """Cap the brake at what the tyres can transmit after cornering (no locked wheels):
    deceleration ``a_max · √(1 − (a_lat / a_max)²)`` out of the ``full_brake_decel_mps2`` a full pedal asks.

    The paper's bang-bang law brakes fully; below the speed where downforce carries a full-pedal stop
    the wheels lock, a locked front axle cannot steer and a locked rear spins the car. In the
    simulator the model-driven car spun out of the first hairpin at 20–30 m/s under full brake
    every time; with the cap it brakes as hard as the grip allows and keeps steering.
    """
    if not p.brake_cap:
        return brake
    a_max, left = grip_left(speed, yaw_rate, p)
    return min(brake, a_max * left / p.full_brake_decel_mps2)


def control(
    control_points: np.ndarray,
    horizon_s: float,
    speed: float,
    params: PursuitParams,
    speed_law: SpeedLaw,
    yaw_rate: float = 0.0,
    latency_s: float = 0.0,
    dt: float = 0.0,
) -> Control:
    """Steering from :func:`track`, pedals from the speed law on the reference speed at the lookahead
    (throttle capped by :func:`traction_limit`, brake by :func:`brake_limit`)."""
    tr = track(control_points, horizon_s, speed, params, yaw_rate, latency_s)
    throttle, brake = speed_law(speed, tr.reference_speed, dt)
    throttle = traction_limit(throttle, speed, yaw_rate, params)
    brake = brake_limit(brake, speed, yaw_rate, params)
    return Control(steer=tr.steer, throttle=float(throttle), brake=float(brake), tracking=tr)
