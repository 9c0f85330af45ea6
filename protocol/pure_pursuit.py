"""Pure pursuit geometry (the paper's §Pure Pursuit), shared by the controller and the simulator's expert.

Points are in the ego frame (x forward, y left, metres); a positive steering angle turns left.
"""

from __future__ import annotations

import numpy as np


def select_lookahead(points: np.ndarray, lookahead_m: float) -> int:
    """Index of the point whose distance from the car is closest to the lookahead distance."""
    d = np.hypot(points[:, 0], points[:, 1])
    return int(np.argmin(np.abs(d - lookahead_m)))


def steering_angle(point: np.ndarray, wheelbase_m: float) -> float:
    """Front-wheel angle (rad) of the arc through the car's rear axle and the lookahead point."""
    x, y = float(point[0]), float(point[1])
    ld2 = x * x + y * y
    if ld2 < 1e-9:
        return 0.0
    # curvature of the arc = 2 y / ld²  →  δ = atan(L · κ)
    return float(np.arctan(wheelbase_m * 2.0 * y / ld2))
