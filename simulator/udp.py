"""The game's UDP telemetry, made from simulator states with ``protocol.f1`` (default format 2019,
any of ``protocol.f1.FORMATS``, 2026 included).

Every frame: motion, lap data and car telemetry for the player car (index 0); the session packet
every ``session_every`` frames (the game sends it at ~2 Hz). Conventions as in the game: speed in
km/h, ``steer`` −1 = full left lock (the sign of our +1 = left flipped), world forward/right
directions as int16 normalised by 32767, ``yaw = atan2(forward_x, forward_z)``. Fields a format
lacks are skipped, so newer formats get the same content where their layouts share names.
"""

from __future__ import annotations

import math
import socket

import numpy as np

from protocol import f1
from protocol.errors import UsageError
from simulator.state import SimState
from simulator.track import Track

# F1 2019 track ids of the circuits we have files for (−1 = unknown track).
_TRACK_IDS = {"australia": 0, "melbourne": 0, "spain": 4, "catalunya": 4}
_DIR = 32767.0
PLAYER = 0


def _set(rec: np.void, name: str, value: float | int) -> None:
    if name in rec.dtype.names:
        rec[name] = value


class TelemetryEncoder:
    """Turns SimState snapshots into the game's datagrams (records are reused between frames)."""

    def __init__(self, track: Track, packet_format: int = 2019, session_uid: int = 1, session_every: int = 30):
        if packet_format not in f1.FORMATS:
            raise UsageError(
                f"packet format {packet_format} not supported (choose from {', '.join(map(str, f1.FORMATS))})"
            )
        self.packet_format = packet_format
        self.track = track
        self.session_uid = session_uid
        self.session_every = session_every
        self._rec = {
            pid: f1.new_packet(packet_format, pid)
            for pid in (f1.PacketId.MOTION, f1.PacketId.LAP_DATA, f1.PacketId.CAR_TELEMETRY, f1.PacketId.SESSION)
        }
        self._best = 0.0
        name = track.name.lower()
        self.track_id = next((v for k, v in _TRACK_IDS.items() if k in name), -1)

    def _header(self, rec: np.void, st: SimState) -> None:
        h = rec["header"]
        h["session_uid"] = self.session_uid
        h["session_time"] = st.time
        h["frame_identifier"] = st.frame
        if "overall_frame_identifier" in h.dtype.names:
            h["overall_frame_identifier"] = st.frame
        h["player_car_index"] = PLAYER

    def motion(self, st: SimState) -> bytes:
        rec = self._rec[f1.PacketId.MOTION]
        self._header(rec, st)
        car = rec["car_motion_data"][PLAYER]
        for i, a in enumerate("xyz"):
            car[f"world_position_{a}"] = st.position[i]
            car[f"world_velocity_{a}"] = st.velocity[i]
            car[f"world_forward_dir_{a}"] = round(st.forward[i] * _DIR)
            car[f"world_right_dir_{a}"] = round(st.right[i] * _DIR)
        g = (st.g_lat, st.g_lon, 1.0)
        if car.dtype["g_force_lateral"].kind == "i":  # 2026 on: int16, read as milli-g by other tools
            g = tuple(max(-32768, min(32767, round(v * 1000))) for v in g)
        car["g_force_lateral"], car["g_force_longitudinal"], car["g_force_vertical"] = g
        car["yaw"] = math.atan2(st.forward[0], st.forward[2])
        car["pitch"] = 0.0
        car["roll"] = 0.0
        # Player-only extras (2019–2022 motion packet; later formats moved them elsewhere).
        _set(rec, "local_velocity_x", -st.vy)  # the game's local x points right
        _set(rec, "local_velocity_z", st.vx)
        _set(rec, "angular_velocity_y", -st.yaw_rate)
        _set(rec, "front_wheels_angle", -st.steer_angle)
        if "wheel_speed" in rec.dtype.names:
            rec["wheel_speed"][:] = st.speed
        return f1.encode(rec)

    def lap_data(self, st: SimState) -> bytes:
        rec = self._rec[f1.PacketId.LAP_DATA]
        self._header(rec, st)
        lap = rec["lap_data"][PLAYER]
        if st.lap_times:
            self._best = min(st.lap_times)
        names = lap.dtype.names
        if "current_lap_time" in names:  # 2019–2020: seconds
            lap["last_lap_time"] = st.last_lap_time
            lap["current_lap_time"] = st.lap_time
            _set(lap, "best_lap_time", self._best)
        else:  # 2021+: milliseconds
            lap["last_lap_time_in_ms"] = round(st.last_lap_time * 1000)
            lap["current_lap_time_in_ms"] = round(st.lap_time * 1000)
        lap["lap_distance"] = st.lap_distance
        lap["total_distance"] = st.total_distance
        lap["car_position"] = 1
        lap["current_lap_num"] = min(255, st.lap)
        lap["sector"] = min(2, int(3 * st.lap_distance / self.track.length))
        lap["grid_position"] = 1
        lap["driver_status"] = 1  # flying lap
        lap["result_status"] = 2  # active
        return f1.encode(rec)

    def car_telemetry(self, st: SimState) -> bytes:
        rec = self._rec[f1.PacketId.CAR_TELEMETRY]
        self._header(rec, st)
        car = rec["car_telemetry_data"][PLAYER]
        car["speed"] = min(65535, round(st.speed * 3.6))
        car["throttle"] = st.throttle
        car["steer"] = -st.steer  # the game: −1 = full left lock
        car["brake"] = st.brake
        car["gear"] = st.gear
        car["engine_rpm"] = round(st.rpm)
        car["rev_lights_percent"] = min(100, max(0, round((st.rpm - 4000) / 80)))
        return f1.encode(rec)

    def session(self, st: SimState, total_laps: int = 0) -> bytes:
        rec = self._rec[f1.PacketId.SESSION]
        self._header(rec, st)
        rec["track_id"] = self.track_id
        rec["track_length"] = min(65535, round(self.track.length))
        rec["total_laps"] = min(255, total_laps)
        rec["session_type"] = f1.FORMAT_TABLE[self.packet_format].time_trial_session
        rec["track_temperature"] = 30
        rec["air_temperature"] = 22
        rec["pit_speed_limit"] = 80
        rec["session_duration"] = 3600
        rec["session_time_left"] = max(0, 3600 - int(st.time))
        return f1.encode(rec)

    def datagrams(self, st: SimState, total_laps: int = 0) -> list[bytes]:
        out = [self.motion(st), self.lap_data(st), self.car_telemetry(st)]
        if st.frame % self.session_every == 0:
            out.append(self.session(st, total_laps))
        return out


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise UsageError(f"--udp wants HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError as exc:
        raise UsageError(f"--udp port must be a number, got {port!r}") from exc
    if not 0 < p < 65536:
        raise UsageError(f"--udp port {p} out of range")
    return host, p


class UdpSender:
    """Sends datagrams to HOST:PORT like the game does (fire and forget, counts what it sent)."""

    def __init__(self, host: str, port: int):
        self.address = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def send(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            try:
                self.sock.sendto(d, self.address)
                self.sent += 1
            except OSError:
                self.errors += 1  # nobody listening (ICMP refused) — like the game, carry on

    def close(self) -> None:
        self.sock.close()
