"""The simulated world: one car on one track, stepped at a fixed frame rate with physics sub-steps.

``Simulator.step(steer, throttle, brake)`` advances one frame (``1 / frame_rate`` s, default 60 Hz)
made of ``physics_hz / frame_rate`` vehicle sub-steps. Laps are counted by progress along the
centre line (the unwrapped lap distance), not by a start zone. Poses are reported in the game's
world frame: ``x`` and ``z`` on the ground, ``y`` up.
"""

from __future__ import annotations

import copy
import math

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simulator.render import CameraConfig, LookConfig, Renderer
from simulator.state import SimState
from simulator.track import Track, load_track
from simulator.udp import TelemetryEncoder
from simulator.vehicle import Vehicle, VehicleConfig, VehicleState

# CameraConfig and LookConfig live with the renderer, SimState in state.py; here as parts of SimConfig and results
__all__ = ["CameraConfig", "LookConfig", "SimConfig", "SimState", "Simulator"]


class SimConfig(BaseModel):
    """Everything a run needs; the defaults run the demo on the built-in circuit."""

    model_config = ConfigDict(extra="forbid")

    track: str = "builtin"
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    physics_hz: float = Field(240.0, ge=120)
    frame_rate: float = Field(60.0, gt=0, description="frames (steps) per simulated second")
    camera: CameraConfig = Field(default_factory=CameraConfig)
    look: LookConfig = Field(default_factory=LookConfig)


class Simulator:
    """One car on one track. See the ``simulator`` package docstring for the API tour."""

    def __init__(self, config: SimConfig | None = None, seed: int = 0, track: Track | None = None):
        self.config = config or SimConfig()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.track = track if track is not None else load_track(self.config.track)
        self.vehicle = Vehicle(self.config.vehicle, self.config.physics_hz)
        self.substeps = max(1, round(self.config.physics_hz / self.config.frame_rate))
        self.dt = 1.0 / self.config.frame_rate
        self._renderers: dict[tuple[int, int], Renderer] = {}
        self._udp: TelemetryEncoder | None = None
        self.reset()

    # ------------------------------------------------------------------ control

    def reset(
        self,
        progress: float | None = None,
        lateral: float = 0.0,
        heading: float = 0.0,
        speed: float | None = None,
    ) -> SimState:
        """Put the car on the racing line at lap distance ``progress`` (default: the start line),
        ``lateral`` m to the left of it, ``heading`` rad off its direction (+ = pointing left), at ``speed`` m/s
        (default 0 at the start line, 40 m/s elsewhere); restarts time, laps and the frame count."""
        tr = self.track
        if progress is None:
            xz, yaw = tr.start_pose()
        else:
            i = int(np.argmin(np.abs(((tr.raceline_progress - progress) + tr.length / 2) % tr.length - tr.length / 2)))
            xz, yaw = tr.raceline.xy[i].copy(), float(tr.raceline.heading[i])
        i = int(tr.raceline.project(xz[None])[2][0])
        xz = xz + tr.raceline.normal[i] * lateral
        if speed is None:
            speed = 0.0 if progress is None else 40.0
        self.vehicle.state = VehicleState(x=float(xz[0]), z=float(xz[1]), yaw=float(yaw - heading), vx=float(speed))
        self.time = 0.0
        self.frame = 0
        s0 = float(tr.progress(xz[None])[0])
        self._last_s = s0
        self._total = s0 if s0 < tr.length / 2 else s0 - tr.length
        self._lap_start_total = 0.0 if progress is None else math.floor(self._total / tr.length) * tr.length
        self._lap_start_time = 0.0
        self._lap_times: list[float] = []
        self._cmd = (0.0, 0.0, 0.0)
        self._state = self._snapshot()
        return self._state

    def step(self, steer: float, throttle: float, brake: float, frames: int = 1) -> SimState:
        """Hold the command for ``frames`` frames (each ``1/frame_rate`` s); return the new state."""
        steer = min(1.0, max(-1.0, float(steer)))
        self._cmd = (steer, float(throttle), float(brake))
        veh = self.vehicle
        tr = self.track
        for _ in range(frames):
            for _ in range(self.substeps):
                veh.step(steer, throttle, brake)
            self.time += self.dt
            self.frame += 1
            st = veh.state
            s = float(tr.progress(np.array([[st.x, st.z]]))[0])
            ds = s - self._last_s
            if ds > tr.length / 2:
                ds -= tr.length
            elif ds < -tr.length / 2:
                ds += tr.length
            self._last_s = s
            self._total += ds
            # A lap ends when the progress passes the next multiple of the length (interpolated).
            if self._total >= self._lap_start_total + tr.length:
                over = (self._total - self._lap_start_total - tr.length) / max(st.speed, 1e-3)
                t_cross = self.time - min(over, self.dt)
                self._lap_times.append(t_cross - self._lap_start_time)
                self._lap_start_time = t_cross
                self._lap_start_total += tr.length
        self._state = self._snapshot()
        return self._state

    def fork(self) -> Simulator:
        """An independent copy of the world as it is now (car, time, laps), sharing the track.

        For looking ahead without touching this world: the DAgger labeller lets the expert drive a
        fork from the state the model reached. The fork renders with fresh renderers.
        """
        other = copy.copy(self)
        other.vehicle = Vehicle(self.config.vehicle, self.config.physics_hz)
        other.vehicle.state = self.vehicle.state.copy()
        other.rng = copy.deepcopy(self.rng)
        other._renderers = {}
        other._udp = None
        other._lap_times = list(self._lap_times)
        return other

    def set_speed(self, speed: float) -> SimState:
        """Put the car at ``speed`` m/s on the path it is on now: velocity and yaw rate scaled together
        (same heading, slip angle and path curvature). For a fork only: the DAgger labeller uses it
        to ask what the expert would drive from here at the expert's own pace."""
        st = self.vehicle.state
        speed = max(0.0, float(speed))
        if st.speed > 0.1:
            f = speed / st.speed
            st.vx, st.vy, st.r = st.vx * f, st.vy * f, st.r * f
        else:  # standing: along the heading, no slip, no rotation
            st.vx, st.vy, st.r = speed, 0.0, 0.0
        self._state = self._snapshot()
        return self._state

    # ------------------------------------------------------------------ read-outs

    @property
    def state(self) -> SimState:
        return self._state

    @property
    def lap_times(self) -> list[float]:
        return list(self._lap_times)

    def footprint(self, state: SimState | None = None) -> np.ndarray:
        """The car's four corners in the ground plane (4, 2)."""
        st = state or self._state
        c = self.config.vehicle
        f = st.forward[[0, 2]]
        left = np.array([f[1], -f[0]])
        hl, hw = c.length_m / 2, c.width_m / 2
        centre = st.xz
        return np.array(
            [
                centre + f * hl + left * hw,
                centre + f * hl - left * hw,
                centre - f * hl - left * hw,
                centre - f * hl + left * hw,
            ]
        )

    def _snapshot(self) -> SimState:
        st = self.vehicle.state
        tr = self.track
        cy, sy = math.cos(st.yaw), math.sin(st.yaw)
        s = self._last_s
        y = float(tr.height_at(s))
        vxw = st.vx * cy + st.vy * sy
        vzw = st.vx * sy - st.vy * cy
        gear, rpm = self.vehicle.gear_and_rpm(st.speed)
        lap = len(self._lap_times) + 1
        return SimState(
            time=self.time,
            frame=self.frame,
            position=np.array([st.x, y, st.z]),
            velocity=np.array([vxw, 0.0, vzw]),
            forward=np.array([cy, 0.0, sy]),
            right=np.array([-sy, 0.0, cy]),  # the game's right: forward turned +90° in (x, z)
            yaw=st.yaw,
            yaw_rate=st.r,
            speed=st.speed,
            vx=st.vx,
            vy=st.vy,
            steer=self._cmd[0],
            steer_angle=st.steer_angle,
            throttle=st.throttle,
            brake=st.brake,
            gear=gear,
            rpm=rpm,
            g_lat=st.ay / 9.81,
            g_lon=st.ax / 9.81,
            lap=lap,
            lap_distance=float(np.mod(s, tr.length)),
            total_distance=self._total,
            lap_time=self.time - self._lap_start_time,
            last_lap_time=self._lap_times[-1] if self._lap_times else 0.0,
            lap_times=tuple(self._lap_times),
        )

    # ------------------------------------------------------------------ outputs

    def render(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """The driver's view as RGB uint8 (height, width, 3); default size from the camera config,
        rendered ``camera.supersample`` times larger and area-downscaled when that is above 1."""
        k = self.config.camera.supersample
        if k == 1:
            return self._renderer(width, height).render(self._state)
        w = width or self.config.camera.width
        h = height or self.config.camera.height
        big = self._renderer(w * k, h * k).render(self._state)
        return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)

    def project_ground(
        self, ego_points: np.ndarray, width: int | None = None, height: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where ground points in the car's ego frame fall in :meth:`render`'s image of that size:
        ``(uv (N, 2) pixels, visible (N,))`` (see ``Renderer.project_ground``)."""
        return self._renderer(width, height).project_ground(self._state, ego_points)

    def _renderer(self, width: int | None, height: int | None) -> Renderer:
        w = width or self.config.camera.width
        h = height or self.config.camera.height
        r = self._renderers.get((w, h))
        if r is None:
            cam = self.config.camera.model_copy(update={"width": w, "height": h})
            r = Renderer(self.track, cam, self.config.look, seed=self.seed)
            self._renderers[(w, h)] = r
        return r

    def telemetry_datagrams(self, packet_format: int = 2019) -> list[bytes]:
        """The game's UDP packets for the current frame (motion, lap data, car telemetry, session)."""
        if self._udp is None or self._udp.packet_format != packet_format:
            self._udp = TelemetryEncoder(
                self.track,
                packet_format,
                session_uid=int(np.random.default_rng([self.seed, 2019]).integers(1, 2**63 - 1)),
            )
        return self._udp.datagrams(self._state)
