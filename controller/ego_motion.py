"""Ego motion between a frame's capture and now: yaw rate from telemetry, and dead reckoning.

A prediction is in the ego frame at the frame's capture time; by the time a command goes out the
car has moved on (tens of metres per 100 ms at racing speed). Assuming constant speed and yaw rate
over that latency, the car drove an arc; expressing the predicted points in the car's frame *now*
keeps pure pursuit from steering at a point the car has already passed.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.messages import Telemetry


def ego_speed(t: Telemetry) -> float:
    """The car's speed (m/s) at the telemetry's own frame: |world velocity| of the motion packet.

    ``Telemetry.speed`` is the car-telemetry packet's integer km/h (±0.14 m/s) and, because the game
    sends the motion packet of a frame first, it is the *previous* frame's value when the Telemetry is
    emitted; the motion packet's float velocity is exact and belongs to the same frame as the pose
    (measured in the lockstep demo: 21.389 vs 21.551 m/s, which moved pure pursuit's lookahead sample
    and flipped bang-bang decisions against the in-process evaluation). A source that does not fill
    the velocity (all zeros while ``speed`` says the car moves) falls back to ``speed``.
    """
    v = t.velocity
    speed = math.sqrt(v.x * v.x + v.y * v.y + v.z * v.z)
    if not math.isfinite(speed) or (speed == 0.0 and t.speed > 0.0):
        return float(t.speed)
    return speed


def arc_displacement(speed: float, yaw_rate: float, dt: float) -> tuple[float, float, float]:
    """(dx, dy, dθ) of the car's new pose in its old frame after ``dt`` s at constant speed and yaw rate.

    Uses ``sin(θ)/θ`` and ``(1 - cos θ)/θ`` forms that stay exact as the yaw rate goes to zero.
    """
    dist = speed * dt
    th = yaw_rate * dt
    if abs(th) < 1e-6:
        return dist * (1.0 - th * th / 6.0), dist * th / 2.0, th
    return dist * math.sin(th) / th, dist * (1.0 - math.cos(th)) / th, th


def dead_reckon(points: np.ndarray, speed: float, yaw_rate: float, dt: float) -> np.ndarray:
    """Points (N, 2) in the ego frame at time 0 → the same points in the ego frame at time ``dt``."""
    if dt <= 0.0 or (speed == 0.0 and yaw_rate == 0.0):
        return np.asarray(points, dtype=np.float64)
    dx, dy, th = arc_displacement(speed, yaw_rate, dt)
    c, s = math.cos(th), math.sin(th)
    shifted = np.asarray(points, dtype=np.float64) - (dx, dy)
    # rotate by -θ: new x = c·x + s·y, new y = -s·x + c·y
    return shifted @ np.array([[c, -s], [s, c]])


class YawRateEstimator:
    """Yaw rate (rad/s, + = turning left) from consecutive telemetry headings.

    The sign comes from the car's own left vector (−right), so it holds in any world handedness;
    time steps come from the game's session time (the agent's receive time if that does not advance).
    A gap longer than ``max_gap_s`` or a new session restarts the estimate.
    """

    def __init__(self, smoothing: float = 0.5, max_gap_s: float = 0.5):
        self.smoothing = smoothing
        self.max_gap_s = max_gap_s
        self.yaw_rate = 0.0
        self._prev: Telemetry | None = None

    def update(self, t: Telemetry) -> float:
        prev, self._prev = self._prev, t
        if prev is None or prev.session_uid != t.session_uid:
            self.yaw_rate = 0.0
            return self.yaw_rate
        dt = t.session_time - prev.session_time
        if dt <= 0.0:
            dt = (t.receive_time_ns - prev.receive_time_ns) / 1e9
        if dt <= 0.0:
            return self.yaw_rate
        if dt > self.max_gap_s:
            self.yaw_rate = 0.0
            return self.yaw_rate
        f0 = np.array([prev.forward.x, prev.forward.y, prev.forward.z])
        left0 = -np.array([prev.right.x, prev.right.y, prev.right.z])
        f1 = np.array([t.forward.x, t.forward.y, t.forward.z])
        dtheta = math.atan2(float(f1 @ left0), float(f1 @ f0))
        rate = dtheta / dt
        self.yaw_rate = self.smoothing * self.yaw_rate + (1.0 - self.smoothing) * rate
        return self.yaw_rate
