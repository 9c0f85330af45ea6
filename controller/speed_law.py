"""Speed laws: reference speed at the lookahead point + current speed → (throttle, brake).

``BangBang`` is the paper's (§Implementation details): full throttle while slower than the
reference, full brake otherwise — never both. ``PiSpeed`` is a smoother option: feed-forward
throttle for the reference speed plus a PI correction on the speed error, with a bounded integral
that stops growing while the output is saturated (no wind-up), and brake for negative effort.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


class SpeedLaw(Protocol):
    def __call__(self, speed: float, reference: float, dt: float) -> tuple[float, float]: ...

    def reset(self) -> None: ...


@dataclass
class BangBang:
    max_throttle: float = 1.0
    max_brake: float = 1.0

    def __call__(self, speed: float, reference: float, dt: float) -> tuple[float, float]:
        return (self.max_throttle, 0.0) if speed < reference else (0.0, self.max_brake)

    def reset(self) -> None:
        """Stateless."""


@dataclass
class PiSpeed:
    kp: float = 0.5
    ki: float = 0.2
    integral_max: float = 0.3
    ff_speed_mps: float = 90.0
    brake_gain: float = 1.0
    max_throttle: float = 1.0
    max_brake: float = 1.0
    integral: float = 0.0  # ∫ error dt (m)

    def __call__(self, speed: float, reference: float, dt: float) -> tuple[float, float]:
        err = reference - speed
        dt = min(max(dt, 0.0), 0.1)  # a long pause must not dump a big step into the integral
        u_ff = reference / self.ff_speed_mps
        u_free = u_ff + self.kp * err + self.ki * self.integral
        saturated = (u_free >= self.max_throttle and err > 0) or (
            u_free <= -self.max_brake / self.brake_gain and err < 0
        )
        if not saturated and self.ki > 0:
            lim = self.integral_max / self.ki
            self.integral = min(lim, max(-lim, self.integral + err * dt))
        u = u_ff + self.kp * err + self.ki * self.integral
        if u >= 0:
            return min(u, self.max_throttle), 0.0
        return 0.0, min(-u * self.brake_gain, self.max_brake)

    def reset(self) -> None:
        self.integral = 0.0
