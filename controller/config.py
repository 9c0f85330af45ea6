"""Controller configuration: defaults < config file (TOML/JSON) < env ``DEEPRACING_CONTROLLER_*`` < flags.

The defaults drive the simulator's default car (wheelbase 3.6 m, 0.35 rad full lock) in the demo.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from controller.pure_pursuit_control import (
    DEFAULT_CURVATURE_PREVIEW_S,
    DEFAULT_GAMMA_S,
    DEFAULT_PURSUIT_ORIGIN_S,
    DEFAULT_SPEED_PREVIEW_S,
    DEFAULT_SPEED_REFERENCE,
)
from protocol import keys
from protocol.messages import Steering
from protocol.settings import LayeredSettings
from protocol.zenoh_config import ZenohSettings


class ControllerSettings(LayeredSettings):
    """Everything ``deepracing controller`` can be told; env vars are ``DEEPRACING_CONTROLLER_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="DEEPRACING_CONTROLLER_", env_nested_delimiter="__", extra="forbid")

    car: str = Field(default="0", description="car id: subscribes deepracing/v1/<car>/{prediction,telemetry}")
    # --- pure pursuit
    wheelbase_m: float = Field(default=3.6, gt=0, description="distance between the axles (L in the paper)")
    gamma: float = Field(default=DEFAULT_GAMMA_S, gt=0, description="lookahead = gamma · speed (s)")
    min_lookahead_m: float = Field(default=6.0, gt=0, description="lookahead floor, so a slow car does not weave")
    max_lookahead_m: float = Field(default=80.0, gt=0)
    rear_axle_offset_m: float = Field(
        default=1.7, ge=0, description="rear axle behind the prediction's origin (the car's reference point)"
    )
    max_steer_rad: float = Field(default=0.35, gt=0, description="front-wheel angle that maps to steer ±1")
    pursuit_origin_s: float = Field(
        default=DEFAULT_PURSUIT_ORIGIN_S,
        ge=0,
        le=0.5,
        description="the pursuit arc starts from the curve's own pose this long after the car's place on it "
        "(0 = from the car, the paper's): a path's first tenths are the car's present motion",
    )
    steering: Steering | None = Field(
        default=None,
        description="pursuit: the arc through the lookahead point (the paper's); curvature: the wheel angle of "
        "the curve's own curvature curvature_preview_s ahead (tracks tightening corners); default: the one the "
        "checkpoint was trained through, carried in each prediction (pursuit when it names none)",
    )
    curvature_preview_s: float = Field(
        default=DEFAULT_CURVATURE_PREVIEW_S,
        ge=0,
        le=1.0,
        description="with steering=curvature: where on the curve its curvature is read, s after the car's place "
        "(about the steering actuator's response time)",
    )
    samples: int = Field(default=60, ge=2, le=2000, description="uniform samples taken from the predicted curve")
    compensate_latency: bool = Field(
        default=True, description="dead-reckon the car's motion from frame capture to now before pursuing"
    )
    # --- speed law
    speed_law: Literal["bangbang", "pi"] = Field(
        default="bangbang", description="bangbang: the paper's full throttle / full brake; pi: PI + feed-forward"
    )
    speed_scale: float | None = Field(
        default=None,
        gt=0,
        description="multiplies the curve's reference speed; default: the checkpoint's calibration, carried "
        "in each prediction (1.0 when it carries none)",
    )
    speed_reference: Literal["lookahead", "preview"] = Field(
        default=DEFAULT_SPEED_REFERENCE,
        description="where the reference speed is read: lookahead = at the steering lookahead point (the paper), "
        "preview = speed_preview_s after the car's place on the curve",
    )
    speed_preview_s: float = Field(
        default=DEFAULT_SPEED_PREVIEW_S, ge=0, le=2.0, description="preview time of the reference speed (s)"
    )
    traction_cap: bool = Field(default=True, description="cap throttle by the grip cornering leaves")
    lateral_grip_mps2: float = Field(default=14.2, gt=0, description="lateral acceleration limit at rest")
    lateral_grip_per_v2: float = Field(default=0.0049, ge=0, description="limit growth with downforce, per (m/s)²")
    brake_cap: bool = Field(default=True, description="cap the brake at the grip left after cornering (no lock-up)")
    full_brake_decel_mps2: float = Field(
        default=42.0, gt=0, description="deceleration a full brake pedal asks of the car (brake system limit)"
    )
    max_reference_speed_mps: float = Field(default=120.0, gt=0, description="clamp on the curve's reference speed")
    max_throttle: float = Field(default=1.0, ge=0, le=1)
    max_brake: float = Field(default=1.0, ge=0, le=1)
    pi_kp: float = Field(default=0.5, ge=0, description="throttle per m/s of speed error")
    pi_ki: float = Field(default=0.2, ge=0, description="throttle per m of integrated speed error")
    pi_integral_max: float = Field(default=0.3, ge=0, description="bound on the integral term's contribution")
    pi_ff_speed_mps: float = Field(
        default=90.0, gt=0, description="feed-forward throttle = v_ref / this (≈ the car's top speed)"
    )
    pi_brake_gain: float = Field(default=1.0, gt=0, description="brake per unit of negative control effort")
    # --- fail-safe
    stale_after_ms: float = Field(default=100.0, gt=0, description="a prediction older than this is not followed")
    telemetry_stale_after_ms: float = Field(default=250.0, gt=0, description="speed older than this is unknown")
    age_reference: Literal["auto", "capture", "receive"] = Field(
        default="auto",
        description="auto: age = now - frame capture, the capture time brought onto this host's clock by the "
        "offset estimated from the telemetry's stamps (right on one host and across machines); capture: the "
        "capture time as it is (one host only); receive: age = now - arrival here (ignores the upstream delay)",
    )
    safe_brake: float = Field(default=0.5, ge=0, le=1, description="brake of the safe command (steer 0, throttle 0)")
    watch_server: bool = Field(default=True, description="require a live server (liveliness) to steer")
    # --- loop
    lockstep: bool = Field(
        default=False,
        description="for a lockstep simulator (each command advances it): one command per prediction, "
        "no ticks, no age limits, no latency compensation",
    )
    lockstep_idle_ms: float = Field(
        default=250.0,
        gt=0,
        description="lockstep: with no prediction for this long, one safe command advances the world "
        "(the server needs C frames before its first prediction; keep it under the server's 0.5 s gap limit)",
    )
    lockstep_telemetry_wait_ms: float = Field(
        default=50.0,
        ge=0,
        description="lockstep: wait this long after a prediction for the telemetry of its frame (same session "
        "time) before following it with older telemetry",
    )
    tick_hz: float = Field(
        default=60.0, ge=1, le=1000, description="a command is sent on every prediction and at least this often"
    )
    status_interval_s: float = Field(default=5.0, ge=0, description="seconds between status lines; 0 = none")
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)

    @field_validator("car")
    @classmethod
    def _car(cls, v: str) -> str:
        return keys.check_car_id(v)

    @model_validator(mode="after")
    def _lookahead(self) -> ControllerSettings:
        if self.max_lookahead_m < self.min_lookahead_m:
            raise ValueError(f"max_lookahead_m {self.max_lookahead_m} < min_lookahead_m {self.min_lookahead_m}")
        return self


def load_settings(config_file: str | Path | None = None, **flags: Any) -> ControllerSettings:
    """Merge the sources; ``flags`` holds only the options the user actually gave (None = not given)."""
    return ControllerSettings.load(config_file, "controller", {k: v for k, v in flags.items() if v is not None})
