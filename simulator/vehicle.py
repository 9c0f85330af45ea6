"""A single-track (bicycle) model that behaves like an F1 car at racing speed.

Body frame: x forward, y left, yaw rate positive turning left. The pose lives in the game's
ground plane ``(x, z)`` with ``yaw`` the heading angle ``atan2(forward_z, forward_x)``; because
the game's frame is right-handed with y up, a left turn DEcreases that angle (see
``simulator.geometry``). Tyres: a Pacejka-like saturating lateral force
``μ F_z sin(C atan(B α))`` per axle inside a friction circle shared with the longitudinal force.
Normal loads grow with aero downforce (grip rises with speed); drag and engine power set the top
speed (≈ 88 m/s); brakes give ≈ 4.5 g at speed. The steering actuator has a lock and a rate
limit, throttle and brake follow their commands with first-order lags. The integrator is a fixed
step (``physics_hz``, default 240 Hz) semi-implicit Euler; nothing is random, so a run is
reproducible bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

G = 9.81


class VehicleConfig(BaseModel):
    """Physical parameters (SI units) — the defaults are a 2019-ish F1 car."""

    model_config = ConfigDict(extra="forbid")

    mass_kg: float = Field(800.0, gt=0)
    yaw_inertia_kgm2: float = Field(1100.0, gt=0)
    cg_to_front_m: float = Field(1.9, gt=0, description="a: centre of gravity to front axle")
    cg_to_rear_m: float = Field(1.7, gt=0, description="b: centre of gravity to rear axle")
    width_m: float = Field(2.0, gt=0)
    length_m: float = Field(5.6, gt=0)
    mu: float = Field(1.9, gt=0, description="tyre friction coefficient")
    tyre_b: float = Field(18.0, gt=0, description="Pacejka stiffness factor B (1/rad)")
    tyre_c: float = Field(1.4, gt=1.0, le=2.0, description="Pacejka shape factor C")
    air_density: float = Field(1.2, gt=0)
    downforce_cla: float = Field(5.0, ge=0, description="lift coefficient × area (m²)")
    drag_cda: float = Field(1.15, gt=0, description="drag coefficient × area (m²)")
    rolling_resistance: float = Field(0.015, ge=0)
    engine_power_w: float = Field(500_000.0, gt=0)
    traction_control: float = Field(0.8, gt=0, le=1.0, description="drive force cap as a share of rear grip")
    max_brake_g: float = Field(4.3, gt=0, description="brake system limit (plus drag) in g")
    max_steer_rad: float = Field(0.35, gt=0, description="front-wheel angle at full lock")
    steer_rate_rad_s: float = Field(1.6, gt=0)
    throttle_tau_s: float = Field(0.08, gt=0)
    brake_tau_s: float = Field(0.05, gt=0)
    kinematic_below_mps: float = Field(4.0, ge=0, description="below this speed the kinematic model is used")
    gears: int = Field(8, ge=1)
    top_gear_speed_mps: float = Field(92.0, gt=0)
    idle_rpm: float = 4000.0
    max_rpm: float = 12000.0

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_m + self.cg_to_rear_m

    def downforce_coeff(self) -> float:
        """Downforce / v² (N s²/m²)."""
        return 0.5 * self.air_density * self.downforce_cla

    def drag_coeff(self) -> float:
        return 0.5 * self.air_density * self.drag_cda

    def lateral_limit(self, v: float) -> float:
        """Steady-state lateral acceleration limit at speed v (m/s²)."""
        return self.mu * (G + self.downforce_coeff() * v * v / self.mass_kg)


@dataclass(slots=True)
class VehicleState:
    """Pose and motion in the ground plane: (x, z) of the centre of gravity, heading angle yaw."""

    x: float = 0.0
    z: float = 0.0
    yaw: float = 0.0
    vx: float = 0.0  # body forward speed (m/s)
    vy: float = 0.0  # body lateral speed, +left
    r: float = 0.0  # yaw rate, +left (rad/s)
    steer_angle: float = 0.0  # front-wheel angle (rad), +left
    throttle: float = 0.0  # actuator state 0..1
    brake: float = 0.0
    ax: float = 0.0  # body accelerations (m/s²), for g-forces
    ay: float = 0.0

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    def copy(self) -> VehicleState:
        return VehicleState(
            self.x,
            self.z,
            self.yaw,
            self.vx,
            self.vy,
            self.r,
            self.steer_angle,
            self.throttle,
            self.brake,
            self.ax,
            self.ay,
        )


class Vehicle:
    """Integrates a VehicleState under commands (steer −1..1, +1 = full left lock; throttle, brake 0..1)."""

    def __init__(self, config: VehicleConfig | None = None, physics_hz: float = 240.0):
        if physics_hz < 120:
            raise ValueError("physics_hz must be ≥ 120")
        self.cfg = config or VehicleConfig()
        self.dt = 1.0 / physics_hz
        self.state = VehicleState()

    def gear_and_rpm(self, speed: float) -> tuple[int, float]:
        c = self.cfg
        band = c.top_gear_speed_mps / c.gears
        if speed < 0.5:
            return 0, c.idle_rpm  # neutral at a standstill
        gear = min(c.gears, 1 + int(speed / band))
        frac = min(1.0, (speed - (gear - 1) * band) / band)
        return gear, c.idle_rpm + (c.max_rpm - c.idle_rpm) * (0.55 + 0.45 * frac)

    def step(self, steer: float, throttle: float, brake: float) -> None:
        """One physics step of ``dt`` seconds."""
        c, s, dt = self.cfg, self.state, self.dt
        steer = min(1.0, max(-1.0, steer))
        throttle = min(1.0, max(0.0, throttle))
        brake = min(1.0, max(0.0, brake))
        # Actuators.
        target = steer * c.max_steer_rad
        max_d = c.steer_rate_rad_s * dt
        s.steer_angle += min(max_d, max(-max_d, target - s.steer_angle))
        s.throttle += (throttle - s.throttle) * min(1.0, dt / c.throttle_tau_s)
        s.brake += (brake - s.brake) * min(1.0, dt / c.brake_tau_s)

        m, a, b = c.mass_kg, c.cg_to_front_m, c.cg_to_rear_m
        L = a + b
        vx = max(0.0, s.vx)
        v2 = vx * vx + s.vy * s.vy
        down = c.downforce_coeff() * v2
        fz_f = (m * G + down) * b / L
        fz_r = (m * G + down) * a / L
        drag = c.drag_coeff() * v2 + c.rolling_resistance * (m * G + down) if vx > 0.01 else 0.0

        # Longitudinal tyre forces: engine on the rear, brakes split by load.
        drive = s.throttle * min(c.engine_power_w / max(vx, 5.0), c.traction_control * c.mu * fz_r)
        brake_force = s.brake * c.max_brake_g * m * G
        if vx < 0.05:
            brake_force = 0.0
        fx_r = min(drive - brake_force * a / L, c.mu * fz_r)
        fx_r = max(fx_r, -c.mu * fz_r)
        fx_f = max(-brake_force * b / L, -c.mu * fz_f)
        d = s.steer_angle

        if vx < c.kinematic_below_mps:
            # Kinematic bicycle: no slip at walking pace (the tyre model is singular at v → 0).
            ax = (fx_r + fx_f - drag) / m
            vx_new = max(0.0, vx + ax * dt)
            beta = math.atan(b / L * math.tan(d))
            s.vx = vx_new
            s.vy = vx_new * math.tan(beta)
            s.r = vx_new * math.cos(beta) * math.tan(d) / L
            s.ax, s.ay = ax, s.r * vx_new
        else:
            alpha_f = d - math.atan2(s.vy + a * s.r, vx)
            alpha_r = -math.atan2(s.vy - b * s.r, vx)
            lat_f = math.sqrt(max(0.0, (c.mu * fz_f) ** 2 - fx_f * fx_f))
            lat_r = math.sqrt(max(0.0, (c.mu * fz_r) ** 2 - fx_r * fx_r))
            fy_f = lat_f * math.sin(c.tyre_c * math.atan(c.tyre_b * alpha_f))
            fy_r = lat_r * math.sin(c.tyre_c * math.atan(c.tyre_b * alpha_r))
            cd, sd = math.cos(d), math.sin(d)
            ax = (fx_r + fx_f * cd - fy_f * sd - drag) / m
            ay = (fy_r + fy_f * cd + fx_f * sd) / m
            r_dot = (a * (fy_f * cd + fx_f * sd) - b * fy_r) / c.yaw_inertia_kgm2
            s.vx = max(0.0, vx + (ax + s.vy * s.r) * dt)
            s.vy += (ay - vx * s.r) * dt
            s.r += r_dot * dt
            s.ax, s.ay = ax, ay
        # Pose (semi-implicit: the updated velocities move the car).
        s.yaw -= s.r * dt  # a left turn decreases the (x, z) heading angle
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        # forward = (cos, sin), left = (sin, −cos) in (x, z)
        s.x += (s.vx * cy + s.vy * sy) * dt
        s.z += (s.vx * sy - s.vy * cy) * dt
        if s.yaw > math.pi:
            s.yaw -= 2 * math.pi
        elif s.yaw < -math.pi:
            s.yaw += 2 * math.pi
