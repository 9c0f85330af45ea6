"""The snapshot of the car after a step: what the world hands its readers (the renderer, the UDP
encoder, the expert, the metrics), in its own module so they need not import the world."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, slots=True)
class SimState:
    """A snapshot of the car after a step (world frame: x, z ground, y up; SI units)."""

    time: float
    frame: int
    position: np.ndarray  # (3,) x, y, z
    velocity: np.ndarray  # (3,)
    forward: np.ndarray  # (3,) unit
    right: np.ndarray  # (3,) unit
    yaw: float  # heading angle atan2(forward_z, forward_x), rad (a left turn decreases it)
    yaw_rate: float  # rad/s, + turning left
    speed: float
    vx: float
    vy: float
    steer: float  # commanded, −1..1, +1 = full left
    steer_angle: float  # front wheels, rad, +left
    throttle: float  # actuator 0..1
    brake: float
    gear: int
    rpm: float
    g_lat: float
    g_lon: float
    lap: int  # 1-based current lap
    lap_distance: float  # m along the centre line from the start line
    total_distance: float  # unwrapped progress since reset (m)
    lap_time: float  # s since the current lap started
    last_lap_time: float  # s, 0 before the first completed lap
    lap_times: tuple[float, ...] = field(default=())

    @property
    def xz(self) -> np.ndarray:
        return self.position[[0, 2]]
