"""The fastest speed now from which the car can still take every corner of the predicted curve.

Why: the model's curve under-states speed on the straights (it tops out near 62 m/s where the
expert reaches 87), so a speed scale above 1 laps faster, but scaling the corners too ran the car
off the track (speed scale 1.3: a crash in the last sector). The curve's own geometry says where
it bends: with the grip model the traction cap already uses (``a_max = a0 + c·v²``, grip growing
with downforce), a bend of curvature κ can be taken at ``v² = a0 / (κ − c)``, and the car can slow
to it over the distance left at ``brake_mps2``. The minimum over the curve ahead caps the reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol import bezier


@dataclass(frozen=True)
class CornerLimit:
    grip_mps2: float = 14.2  # a0: lateral grip at rest
    grip_per_v2: float = 0.0049  # c: its growth with downforce, per (m/s)²
    grip_share: float = 0.85  # share of that grip the corners may use
    brake_mps2: float = 25.0  # deceleration assumed on the way to a corner
    min_curve_speed_mps: float = 5.0  # slower parts of the curve (a standing start) bend by noise
    floor_mps: float = 10.0  # never cap below this: the car must always be able to move on


def curvature(control_points: np.ndarray, samples: int) -> np.ndarray:
    """|κ| (1/m) at ``samples`` uniform curve parameters, from the curve's exact derivatives."""
    d1 = bezier.derivative(control_points, samples, 1)
    d2 = bezier.derivative(control_points, samples, 2)
    cross = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    norm3 = np.maximum(np.linalg.norm(d1, axis=1), 1e-9) ** 3
    return cross / norm3


def speed_cap(kappa: np.ndarray, dist: np.ndarray, speeds: np.ndarray, limit: CornerLimit) -> float:
    """Highest speed (m/s) now from which braking at ``limit.brake_mps2`` meets each point ``dist`` metres
    ahead (curvature ``kappa``, the curve's own speed ``speeds``) at or below its grip speed; ``inf``
    where nothing ahead bends enough to matter."""
    a0 = limit.grip_mps2 * limit.grip_share
    c = limit.grip_per_v2 * limit.grip_share
    bends = (kappa > c) & (speeds >= limit.min_curve_speed_mps)
    if not bends.any():
        return float("inf")
    v_now = np.sqrt(a0 / (kappa[bends] - c) + 2.0 * limit.brake_mps2 * dist[bends])
    return float(max(limit.floor_mps, v_now.min()))


def corner_speed_cap(
    control_points: np.ndarray, points: np.ndarray, speeds: np.ndarray, start: int, limit: CornerLimit
) -> float:
    """:func:`speed_cap` along the curve from sample ``start`` (the car's place on it) on.

    ``points``/``speeds`` are the curve's uniform samples, in any rigid frame (curvature and arc
    length do not depend on it).
    """
    kappa = curvature(np.asarray(control_points, dtype=np.float64), len(points))[start:]
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points[start:], axis=0).T))])
    return speed_cap(kappa, dist, speeds[start:], limit)
