"""Server configuration: defaults < config file (TOML/JSON) < env ``DEEPRACING_SERVER_*`` < command-line flags.

The defaults run the demo on one machine (shipped checkpoint, auto device, HTTP on 127.0.0.1:8080).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from protocol.errors import UsageError
from protocol.settings import LayeredSettings
from protocol.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
HTTP_PORT_HINT = "pass another --http-port, 0 for any free port, or --no-http"

Accel = Literal["auto", "eager", "bf16", "compile", "halves", "compile-int8", "halves-int8", "compile-fp32", "onnx"]


class ServerSettings(LayeredSettings):
    """Everything ``deepracing server`` can be told; env vars are ``DEEPRACING_SERVER_<FIELD>``."""

    model_config = SettingsConfigDict(
        env_prefix="DEEPRACING_SERVER_", env_nested_delimiter="__", extra="forbid", protected_namespaces=()
    )

    name: str = Field(default="server0", description="liveliness name: deepracing/v1/alive/server/<name>")
    checkpoint: Path | None = Field(default=None, description="model checkpoint; None = the shipped one")
    device: str = Field(default="auto", description="auto | cpu | cuda | cuda:N")
    accel: Accel = Field(
        default="auto", description="inference path; auto = the fastest path whose outputs match eager fp32"
    )
    threads: int = Field(default=0, ge=0, description="torch intra-op threads; 0 = min(cores, 4)")
    interop_threads: int = Field(default=1, ge=1)
    warmup_iters: int = Field(default=5, ge=0)
    max_batch: int = Field(default=16, ge=1, description="most cars in one head batch")
    max_cars: int = Field(default=64, ge=1, description="frames of further cars are dropped")
    shard: Literal["auto", "all"] = Field(
        default="auto",
        description="auto: several live servers split the cars by rendezvous hashing over their liveliness "
        "tokens (alive/server/<name>: names must be unique); all: serve every car (docs/scale-out.md)",
    )
    idle_timeout_s: float = Field(default=2.0, gt=0, description="a car silent this long loses its session")
    max_frame_gap: int = Field(default=1, ge=1, description="a frame-id jump above this resets the window")
    max_time_gap_s: float = Field(default=0.5, gt=0, description="a capture-time jump above this resets the window")
    resize: bool = Field(default=False, description="resize frames of another size to the model's (else reject)")
    deadline_ms: float = Field(default=16.7, gt=0, description="capture → prediction published budget")
    publish_controls: bool = Field(
        default=False, description="end-to-end (controls) models have no curve; they are served over HTTP only"
    )
    status_interval_s: float = Field(default=5.0, ge=0, description="0 = no status line")
    trajectory_samples: int = Field(default=30, ge=2, le=1000, description="points of the HTTP sampled trajectory")
    http: bool = True
    http_host: str = "127.0.0.1"
    http_port: int = Field(default=8080, ge=0, le=65535, description="0 = any free port")
    token: str | None = Field(
        default=None,
        description="bearer token for /v1/*, /metrics and the Zenoh predict queryable; required beyond loopback",
    )
    tls_cert: Path | None = Field(default=None, description="HTTPS: the server's certificate (PEM)")
    tls_key: Path | None = Field(default=None, description="HTTPS: the server's private key (PEM)")
    max_body_bytes: int = Field(default=8 * 1024 * 1024, ge=1024)
    zenoh: ZenohSettings = Field(
        default_factory=lambda: ZenohSettings(listen=[DEFAULT_ENDPOINT]),
        description="default: peer listening on tcp/127.0.0.1:7447, the endpoint agents and controllers connect to",
    )

    @model_validator(mode="after")
    def _https(self) -> ServerSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together (--tls-cert and --tls-key)")
        if self.token is not None and not self.token.strip():
            raise ValueError("token is empty")
        return self

    def check_exposure(self) -> None:
        """UsageError unless whatever listens or links beyond loopback requires the token.

        Loopback is trusted (the single-machine demo needs no token); anything else is not: an
        HTTP API on 0.0.0.0, or a Zenoh session that a remote host reaches (its predict queryable).
        """
        if self.token is not None:
            return
        from protocol.zenoh_config import beyond_loopback, is_loopback

        how = "pass --token TOKEN (or set DEEPRACING_SERVER_TOKEN)"
        if self.http and not is_loopback(self.http_host):
            raise UsageError(
                f"the HTTP API would listen on {self.http_host} (beyond loopback) without a token: {how}, "
                "or --http-host 127.0.0.1"
            )
        remote = beyond_loopback(self.zenoh.listen + self.zenoh.connect)
        if remote:
            raise UsageError(
                f"the Zenoh predict queryable would be reachable over {', '.join(remote)} (beyond loopback) "
                f"without a token: {how}"
            )

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        if v not in ("auto", "cpu", "cuda") and not (v.startswith("cuda:") and v[5:].isdigit()):
            raise ValueError(f"device {v!r} is not auto, cpu, cuda or cuda:N")
        return v


def load_settings(config_file: str | Path | None = None, **flags: Any) -> ServerSettings:
    """Merge the sources; ``flags`` holds only the options the user actually gave (None = not given)."""
    return ServerSettings.load(config_file, "server", {k: v for k, v in flags.items() if v is not None})


def default_checkpoint() -> Path:
    """The shipped checkpoint: ``checkpoints/default.pt`` if present, else the only/first ``*.pt`` there.

    Files whose name contains ``bezier`` are preferred (the paper's main predictor).
    """
    env = os.environ.get("DEEPRACING_SERVER_CHECKPOINT")
    if env:
        return Path(env)
    if (CHECKPOINT_DIR / "default.pt").is_file():
        return CHECKPOINT_DIR / "default.pt"
    found = sorted(CHECKPOINT_DIR.glob("*.pt"), key=lambda p: ("bezier" not in p.name, p.name))
    if not found:
        raise UsageError(f"no checkpoint given and none shipped in {CHECKPOINT_DIR}; pass --checkpoint PATH")
    return found[0]
