"""The contract between the models, the trainer and the server.

A model takes a window of C frames and returns one of three outputs (``ModelMetadata.output``):
``controls`` (B, 2) steering (+ left) and throttle (negative = brake); ``waypoints`` (B, P, 2) and
``bezier`` (B, n+1, 2) in the ego frame (x forward, y left, metres). Everything a consumer needs to
interpret the output (order, horizon, sample count, context length, normalisation) lives in the
metadata, saved in the checkpoint beside the weights.

Models split into a per-frame encoder and a head so the server can cache each frame's features
and push one new image through the 2D CNN per frame, not C.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from protocol.errors import UsageError
from protocol.messages import Steering

CHECKPOINT_FORMAT = 1
MAX_SPEED_SCALE = 2.0  # beyond it a speed calibration is a typo, not a trait of the model


class ModelMetadata(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    architecture: Literal["pilotnet", "cnn_lstm", "waypoint", "bezier"]
    use_3d: bool = False
    # how the 3D branch sees time: the paper's whole window of raw frames, or our streaming variant (a causal
    # temporal convolution over per-frame maps that the server caches with each frame's features)
    temporal: Literal["window", "streaming"] = "window"
    output: Literal["controls", "waypoints", "bezier"]
    model_id: str = ""
    version: str = "0"
    context_length: int = Field(default=5, ge=1)
    image_height: int = 66
    image_width: int = 200
    bezier_order: int | None = 7
    num_waypoints: int = 60
    horizon_s: float = 1.4
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    hidden_size: int = 100
    # × the curve's speed in the controller: this checkpoint's calibration (``deepracing export
    # --speed-scale``), carried to the controller in every prediction; perfect predictions want 1.0
    speed_scale: float = Field(default=1.0, gt=0, le=MAX_SPEED_SCALE)
    # the controller's steering law this checkpoint was trained through (``deepracing export --steering``),
    # carried in every prediction like the calibration; None: pursuit, the paper's
    steering: Steering | None = None
    extra: dict[str, float | int | str | bool] = Field(default_factory=dict)
    training: dict[str, float | int | str] = Field(default_factory=dict, description="recipe and provenance")

    @property
    def render_supersample(self) -> int:
        """How the training frames were rendered (``extra["camera_supersample"]``: ``export --supersample``, or
        carried from the data), 1 when none is named: the model is driven and corrected in the view it learnt."""
        return int(self.extra.get("camera_supersample", 1))


class DrivingModel(nn.Module):
    """Base class: subclasses implement ``encode_frames`` and ``head``."""

    def __init__(self, metadata: ModelMetadata):
        super().__init__()
        self.metadata = metadata
        self.register_buffer("input_mean", torch.tensor(metadata.mean).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("input_std", torch.tensor(metadata.std).view(1, 1, 3, 1, 1), persistent=False)

    def normalise(self, frames_uint8: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W, 3) uint8 RGB → (B, C, 3, H, W) float32 normalised."""
        x = frames_uint8.permute(0, 1, 4, 2, 3).to(torch.float32).div_(255.0)
        return (x - self.input_mean) / self.input_std

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) normalised → (N, F) per-frame features (the cacheable part)."""
        raise NotImplementedError

    def head(self, features: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, F) features and the (B, C, 3, H, W) window (for the 3D conv) → output."""
        raise NotImplementedError

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, 3, H, W) normalised window → output."""
        b, c = frames.shape[:2]
        feats = self.encode_frames(frames.flatten(0, 1)).view(b, c, -1)
        return self.head(feats, frames)


def save_checkpoint(path: str | Path, model: DrivingModel, **state: object) -> None:
    """Weights + metadata (+ optimizer/epoch state for resume) in one torch file."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "metadata": model.metadata.model_dump_json(),
        "state_dict": model.state_dict(),
        **state,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


class CheckpointError(UsageError, ValueError):
    """A file given as a checkpoint that is not one of ours: the user's mistake, and a ValueError to callers."""


def exception_summary(exc: BaseException) -> str:
    """The first line of an exception (torch's unpickling errors run to paragraphs)."""
    first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
    return f"{type(exc).__name__}: {first}"[:200] if first else type(exc).__name__


def read_checkpoint(path: str | Path) -> tuple[dict, ModelMetadata]:
    """The checkpoint's payload (weights-only load) and metadata, checked to be a DeepRacing checkpoint.

    Every loader goes through here, so a random file or someone else's torch file is one clear
    error (:class:`CheckpointError`, a UsageError) wherever a checkpoint is read, not a traceback.
    """
    import zipfile

    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path} is a directory, not a checkpoint file")
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is not ours
        raise CheckpointError(f"{path} is not a DeepRacing checkpoint: not a torch.save archive")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types here (UnpicklingError, RuntimeError, …)
        raise CheckpointError(
            f"{path} is not a DeepRacing checkpoint: torch cannot read it ({exception_summary(exc)})"
        ) from None
    if not isinstance(payload, dict) or "metadata" not in payload or "state_dict" not in payload:
        raise CheckpointError(f"{path} is not a DeepRacing checkpoint: a torch file without metadata and state_dict")
    if int(payload.get("format", CHECKPOINT_FORMAT)) > CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} has checkpoint format {payload['format']}, newer than {CHECKPOINT_FORMAT}")
    try:
        metadata = ModelMetadata.model_validate(json.loads(payload["metadata"]))
    except Exception as exc:  # bad JSON or a metadata field we do not know
        raise CheckpointError(
            f"{path} is not a DeepRacing checkpoint: bad metadata ({exception_summary(exc)})"
        ) from None
    return payload, metadata


def read_metadata(path: str | Path) -> ModelMetadata:
    return read_checkpoint(path)[1]
