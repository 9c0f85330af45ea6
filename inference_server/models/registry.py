"""Model registry: the paper's six configurations and our streaming one, building a model from its metadata, loading checkpoints."""

from __future__ import annotations

from pathlib import Path

import torch

from inference_server.models.admiralnet import BezierPredictor, WaypointPredictor
from inference_server.models.base import (
    CheckpointError,
    DrivingModel,
    ModelMetadata,
    exception_summary,
    read_checkpoint,
)
from inference_server.models.endtoend import CNNLSTM, PilotNet

# configuration name → the metadata fields that define it (the rest keep ModelMetadata's defaults)
CONFIGURATIONS: dict[str, dict] = {
    "pilotnet": {"architecture": "pilotnet", "output": "controls", "use_3d": False, "context_length": 1},
    "cnn_lstm": {"architecture": "cnn_lstm", "output": "controls", "use_3d": False, "context_length": 5},
    "waypoint": {"architecture": "waypoint", "output": "waypoints", "use_3d": True, "num_waypoints": 20},
    "waypoint_no3d": {"architecture": "waypoint", "output": "waypoints", "use_3d": False, "num_waypoints": 20},
    "bezier": {"architecture": "bezier", "output": "bezier", "use_3d": True, "bezier_order": 7},
    "bezier_no3d": {"architecture": "bezier", "output": "bezier", "use_3d": False, "bezier_order": 7},
    # ours beside the paper's: the Bézier predictor with a streaming causal 3D branch (layers.StreamingMotion)
    "bezier_stream3d": {
        "architecture": "bezier",
        "output": "bezier",
        "use_3d": True,
        "temporal": "streaming",
        "bezier_order": 7,
    },
}
CONFIGURATION_NAMES: tuple[str, ...] = tuple(CONFIGURATIONS)
PAPER_CONFIGURATION_NAMES: tuple[str, ...] = CONFIGURATION_NAMES[:6]

_CLASSES = {"pilotnet": PilotNet, "cnn_lstm": CNNLSTM, "waypoint": WaypointPredictor, "bezier": BezierPredictor}


def configuration_name(metadata: ModelMetadata) -> str:
    """The configuration a metadata describes, e.g. ``bezier_no3d``."""
    if metadata.architecture in ("pilotnet", "cnn_lstm"):
        return metadata.architecture
    if metadata.use_3d and metadata.temporal == "streaming":
        return metadata.architecture + "_stream3d"
    return metadata.architecture + ("" if metadata.use_3d else "_no3d")


def default_metadata(name: str, **overrides: object) -> ModelMetadata:
    """Metadata of one of the six configurations, with field overrides (horizon, order, …)."""
    if name not in CONFIGURATIONS:
        raise ValueError(f"unknown model configuration {name!r}; choose one of {', '.join(CONFIGURATION_NAMES)}")
    fields = {"model_id": name, **CONFIGURATIONS[name], **overrides}
    if fields["architecture"] != "bezier":
        fields.setdefault("bezier_order", None)
    return ModelMetadata(**fields)


def build_model(metadata: ModelMetadata) -> DrivingModel:
    """A freshly initialised model for the metadata (float32, train mode)."""
    cls = _CLASSES[metadata.architecture]
    return cls(metadata).to(torch.float32)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> DrivingModel:
    """Weights + metadata → a float32 model in eval mode (half-precision stored weights are upcast)."""
    payload, metadata = read_checkpoint(path)
    model = build_model(metadata)
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in payload["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:  # weights of another shape or another model
        raise CheckpointError(f"{path}: its weights do not fit its metadata ({exception_summary(exc)})") from None
    return model.to(map_location).eval()
