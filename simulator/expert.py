"""The expert driver: pure pursuit along the racing line with a speed profile from the car's limits.

Steering is the paper's pure pursuit (``protocol.pure_pursuit``) with lookahead ``γ·v`` (floored
at ``min_lookahead_m``) on the followed line — the racing line, optionally shifted sideways for
data diversity. Speed follows a profile built from the line's curvature and the car's grip, power
and brakes (forward–backward pass), scaled by ``speed_scale``. It drives data collection and is
the "oracle" that checks the closed-loop machinery.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from protocol.pure_pursuit import select_lookahead, steering_angle
from simulator.geometry import ClosedCurve
from simulator.state import SimState
from simulator.track import Track
from simulator.vehicle import G, VehicleConfig
from simulator.world import Simulator


class ExpertConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    gamma_s: float = Field(0.15, gt=0, description="lookahead = γ·v (seconds)")
    min_lookahead_m: float = Field(6.0, gt=0)
    grip_fraction: float = Field(0.85, gt=0, le=1.2, description="share of the lateral grip the profile uses")
    brake_fraction: float = Field(0.85, gt=0, le=1.0, description="share of the braking limit the profile uses")
    speed_scale: float = Field(1.0, gt=0, le=1.2, description="scales the whole speed profile")
    lateral_offset_m: float = Field(0.0, description="follow the racing line shifted this far (+left)")
    speed_gain: float = Field(3.0, gt=0, description="speed loop gain (1/s)")
    preview_s: float = Field(0.15, ge=0, description="look this far ahead in the speed profile (actuator lags)")
    steer_gain: float = Field(1.0, gt=0, description="multiplies the pure-pursuit angle")
    error_lookahead: float = Field(4.0, ge=0, description="extra lookahead per metre off the line (beyond 0.5 m)")
    slip_margin: float = Field(1.0, gt=0, description="steering limit: kinematic angle + this × peak slip angle")
    line_margin_m: float = Field(
        0.0, ge=0, le=3.0, description="follow a racing line kept this much further inside the limits (m)"
    )


def speed_profile(
    line: ClosedCurve, vehicle: VehicleConfig, grip_fraction: float = 0.85, brake_fraction: float = 0.85
) -> np.ndarray:
    """Maximum speed (m/s) per sample of a closed line: lateral grip limit, then acceleration
    (forward pass) and braking (backward pass) limits, twice round the loop so it closes."""
    k = np.abs(line.curvature)
    win = max(1, round(8.0 / line.ds))
    k = np.convolve(np.concatenate([k[-win:], k, k[:win]]), np.ones(2 * win + 1) / (2 * win + 1), mode="valid")
    m = vehicle.mass_kg
    kd = vehicle.downforce_coeff()
    mu = vehicle.mu * grip_fraction
    denom = k - mu * kd / m
    v_top = 90.0
    v_lat = np.where(denom > 1e-6, np.sqrt(mu * G / np.maximum(denom, 1e-6)), v_top)
    v = np.minimum(v_lat, v_top)
    n, ds = len(v), line.ds

    def ay_share(vv: float, kk: float) -> float:
        lim = vehicle.lateral_limit(vv) * grip_fraction
        return min(1.0, vv * vv * kk / lim) if lim > 0 else 1.0

    for _ in range(2):
        for i in range(2 * n):  # forward: acceleration
            j, jn = i % n, (i + 1) % n
            vv = v[j]
            drag = vehicle.drag_coeff() * vv * vv
            fz_r = (m * G + kd * vv * vv) * vehicle.cg_to_front_m / vehicle.wheelbase_m
            drive = min(vehicle.engine_power_w / max(vv, 5.0), vehicle.traction_control * vehicle.mu * fz_r)
            acc = (drive - drag) / m * math.sqrt(max(0.0, 1.0 - ay_share(vv, k[j]) ** 2))
            v[jn] = min(v[jn], math.sqrt(max(0.0, vv * vv + 2 * max(acc, 0.0) * ds)))
        for i in range(2 * n, 0, -1):  # backward: braking
            j, jp = i % n, (i - 1) % n
            vv = v[j]
            drag = vehicle.drag_coeff() * vv * vv
            grip = vehicle.mu * (m * G + kd * vv * vv)
            dec = (min(vehicle.max_brake_g * m * G, grip) * brake_fraction + drag) / m
            dec *= math.sqrt(max(0.0, 1.0 - ay_share(vv, k[j]) ** 2))
            v[jp] = min(v[jp], math.sqrt(vv * vv + 2 * max(dec, 1.0) * ds))
    return v


class ExpertDriver:
    """Computes (steer, throttle, brake) for the simulator's car from its state."""

    def __init__(self, track: Track, vehicle: VehicleConfig | None = None, config: ExpertConfig | None = None):
        self.track = track
        self.vehicle = vehicle or VehicleConfig()
        self.config = config or ExpertConfig()
        c = self.config
        rl = track.inset_raceline(c.line_margin_m)
        self.line = rl
        self.line_xy = rl.offset(c.lateral_offset_m) if c.lateral_offset_m else rl.xy.copy()
        self.profile = speed_profile(rl, self.vehicle, c.grip_fraction, c.brake_fraction) * c.speed_scale
        self.ds = rl.ds
        # The profile's own acceleration dv/dt = d(v²/2)/ds, the speed loop's feedforward: a P loop
        # alone lags a 4 g braking ramp by ~a/gain ≈ 12 m/s, so the car arrived at every slow corner
        # too fast and ran wide (up to 3 m off the line, a wall's width on a street circuit).
        v2 = self.profile**2
        acc = (np.roll(v2, -1) - v2) / (2 * self.ds)
        k = max(1, round(3.0 / self.ds))
        self.profile_acc = np.convolve(
            np.concatenate([acc[-k:], acc, acc[:k]]), np.ones(2 * k + 1) / (2 * k + 1), "valid"
        )
        self.curvature = rl.curvature
        v = self.vehicle
        self.peak_slip = math.tan(math.pi / (2 * v.tyre_c)) / v.tyre_b  # α where μ·sin(C·atan(Bα)) peaks
        self._idx: int | None = None

    def reset(self) -> None:
        self._idx = None

    def _nearest(self, xz: np.ndarray) -> int:
        n = len(self.line_xy)
        if self._idx is None:
            i = int(self.line.project(xz[None])[2][0])
        else:
            window = (self._idx + np.arange(-20, 80)) % n
            d = np.sum((self.line_xy[window] - xz) ** 2, axis=1)
            i = int(window[int(np.argmin(d))])
            if d.min() > 30.0**2:  # lost (teleported): global search
                i = int(self.line.project(xz[None])[2][0])
        self._idx = i
        return i

    def target_speed(self, state: SimState) -> float:
        i = self._nearest(state.xz)
        ahead = round(state.speed * self.config.preview_s / self.ds)
        return float(self.profile[(i + ahead) % len(self.profile)])

    def control(self, state: SimState) -> tuple[float, float, float]:
        c, veh = self.config, self.vehicle
        xz = state.xz
        i = self._nearest(xz)
        v = state.speed
        # Off the line (a perturbed start, a recovery), look further ahead: a gentle rejoin
        # instead of a snap that would spin the car.
        err = float(np.sqrt(np.sum((self.line_xy[i] - xz) ** 2)))
        lookahead = max(c.min_lookahead_m, c.gamma_s * v) + c.error_lookahead * max(0.0, err - 0.5)
        # Ego frame at the rear axle: x forward, y left.
        f = np.array([math.cos(state.yaw), math.sin(state.yaw)])
        left = np.array([f[1], -f[0]])
        rear = xz - f * veh.cg_to_rear_m
        span = int((lookahead + veh.wheelbase_m) * 2 / self.ds) + 5
        pts = self.line_xy[(i + np.arange(span)) % len(self.line_xy)] - rear
        ego = np.column_stack([pts @ f, pts @ left])
        ego = ego[ego[:, 0] > 0.5]
        if len(ego) == 0:
            delta = 0.0
        else:
            delta = steering_angle(ego[select_lookahead(ego, lookahead)], veh.wheelbase_m) * c.steer_gain
            # Never steer far past the front tyres' peak slip angle: beyond it grip falls away
            # (the model's Pacejka curve), so more lock only makes the car run wide.
            k_line = float(np.max(np.abs(self.curvature[(i + np.arange(0, span)) % len(self.curvature)])))
            limit = math.atan(veh.wheelbase_m * k_line) + self.peak_slip * c.slip_margin
            delta = max(-limit, min(limit, delta))
        steer = max(-1.0, min(1.0, delta / veh.max_steer_rad))
        # Speed loop: desired acceleration → throttle or brake.
        ahead = round(v * c.preview_s / self.ds)
        j = (i + ahead) % len(self.profile)
        v_t = float(self.profile[j])
        a_cmd = float(self.profile_acc[j]) + c.speed_gain * (v_t - v)
        m = veh.mass_kg
        drag = veh.drag_coeff() * v * v
        if a_cmd >= 0:
            fz_r = (m * G + veh.downforce_coeff() * v * v) * veh.cg_to_front_m / veh.wheelbase_m
            drive_max = min(veh.engine_power_w / max(v, 5.0), veh.traction_control * veh.mu * fz_r)
            # Leave the rear tyres the lateral grip the corner needs (friction circle).
            share = min(1.0, abs(v * state.yaw_rate) / (veh.lateral_limit(v) * c.grip_fraction))
            cap = math.sqrt(max(0.0, 1.0 - share**2))
            throttle = min(cap, max(0.0, (a_cmd * m + drag) / drive_max))
            return steer, throttle, 0.0
        brake = min(1.0, max(0.0, (-a_cmd * m - drag) / (veh.max_brake_g * m * G)))
        return steer, 0.0, brake


def drive(sim: Simulator, expert: ExpertDriver, frames: int) -> SimState:
    """Let the expert drive ``frames`` frames (a helper for scripts and tests)."""
    st = sim.state
    for _ in range(frames):
        st = sim.step(*expert.control(st))
    return st


def drive_laps(sim: Simulator, expert: ExpertDriver, laps: int, max_time_s: float | None = None):
    """Let the expert drive ``laps`` laps of progress from where the car is (or until ``max_time_s``
    simulated seconds pass); returns the ClosedLoopMetrics of the drive (without rendering)."""
    from simulator.metrics import ClosedLoopMetrics

    vc = sim.config.vehicle
    metrics = ClosedLoopMetrics(sim.track, vc.length_m, vc.width_m)
    limit = sim.time + (max_time_s if max_time_s is not None else 300.0 * laps)
    st = sim.state
    # Laps by progress from here (as the metrics count them), wherever the car starts.
    goal = st.total_distance + laps * sim.track.length
    metrics.update(st.time, st.xz, yaw=st.yaw)
    while st.total_distance < goal and sim.time < limit:
        st = sim.step(*expert.control(st))
        metrics.update(st.time, st.xz, yaw=st.yaw)
    return metrics


def perturb(
    sim: Simulator,
    rng: np.random.Generator,
    max_lateral_m: float = 2.0,
    max_heading_rad: float = 0.08,
    speed_fraction: float = 0.7,
) -> SimState:
    """Reset the car to a random point near the racing line (offset and heading error, uniform
    in ±max) at ``speed_fraction`` of the profile speed there, so the expert's recovery can be
    recorded. Call ``expert.reset()`` afterwards."""
    tr = sim.track
    s = float(rng.uniform(0, tr.length))
    lat = float(rng.uniform(-max_lateral_m, max_lateral_m))
    hdg = float(rng.uniform(-max_heading_rad, max_heading_rad))
    prof = speed_profile(tr.raceline, sim.config.vehicle)
    i = int(np.argmin(np.abs(((tr.raceline_progress - s) + tr.length / 2) % tr.length - tr.length / 2)))
    return sim.reset(progress=s, lateral=lat, heading=hdg, speed=speed_fraction * float(prof[i]))
