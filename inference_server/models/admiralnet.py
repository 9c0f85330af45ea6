"""AdmiralNet (the paper's §4.3–4.4): context window → intent window.

Per-frame CNN features drive C calls of an LSTM (hidden h) that build a learned encoding of the
context; p more calls are fed by the 3D-convolution branch (``use_3d``) or by learned constants
(the paper's ablation). Ours beside them (``temporal="streaming"``): the constants plus a streaming
causal motion term (layers.StreamingMotion) whose per-frame input is part of each frame's cached
features, so a new frame costs one temporal slice instead of a whole window through the 3D branch. Waypoint predictor: the p outputs → linear → p waypoints (x forward,
y left, m). Bézier predictor: the p outputs form a (p × h) feature grid → CNN → linear → n+1
control points.
"""

from __future__ import annotations

import torch
from torch import nn

from inference_server.models.base import DrivingModel, ModelMetadata
from inference_server.models.layers import FeatureGridCNN, ImageEncoder, StreamingMotion, VideoEncoder

STEM_LAYERS = 3  # the streaming branch reads the image encoder's map after its first three convolutions


def extra_calls(metadata: ModelMetadata) -> int:
    """p: the waypoint predictor makes one LSTM call per predicted waypoint; the Bézier one a fixed count."""
    if metadata.architecture == "waypoint":
        return metadata.num_waypoints
    return int(metadata.extra.get("extra_calls", 20))


class _AdmiralNet(DrivingModel):
    def __init__(self, metadata: ModelMetadata):
        super().__init__(metadata)
        m = metadata
        self.encoder = ImageEncoder(m.image_height, m.image_width, float(m.extra.get("dropout", 0.0)))
        f = self.encoder.features
        self.p = extra_calls(m)
        # labels are tens of metres; the linear output is scaled so initial outputs are O(label)
        self.output_scale = float(m.extra.get("output_scale", 1.0))
        self.lstm = nn.LSTM(f, m.hidden_size, batch_first=True)
        self.motion: StreamingMotion | None = None
        if m.use_3d and m.temporal == "streaming":
            with torch.no_grad():
                _, stem = self.encoder.forward_with_stem(torch.zeros(1, 3, m.image_height, m.image_width), STEM_LAYERS)
            self.motion = StreamingMotion(
                m.context_length,
                tuple(stem.shape[1:]),
                self.p,
                f,
                width=int(m.extra.get("stream_width", 64)),
                bottleneck=int(m.extra.get("conv3d_bottleneck", 32)),
            )
        if m.use_3d and self.motion is None:
            self.video = VideoEncoder(
                m.context_length,
                m.image_height,
                m.image_width,
                self.p,
                f,
                width=float(m.extra.get("conv3d_width", 1.0)),
                bottleneck=int(m.extra.get("conv3d_bottleneck", 32)),
            )
        else:
            self.video = None
            self.constants = nn.Parameter(torch.zeros(1, self.p, f))
            nn.init.normal_(self.constants, std=0.1)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        if self.motion is None:
            return self.encoder(frames)
        feats, stem = self.encoder.forward_with_stem(frames, STEM_LAYERS)
        return torch.cat([feats, stem.flatten(1)], dim=1)  # the stem rides in the server's feature cache

    def intent(self, features: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, F) → the (B, p, h) outputs of the p extra LSTM calls."""
        if self.motion is not None:
            f = self.encoder.features
            stems = features[..., f:].reshape(*features.shape[:2], *self.motion.stem_shape)
            features = features[..., :f]
        _, state = self.lstm(features)
        if self.video is not None:
            extra = self.video(frames)
        else:
            extra = self.constants.expand(features.shape[0], -1, -1)
            if self.motion is not None:
                extra = extra + self.motion(stems)
        y, _ = self.lstm(extra, state)
        return y


class WaypointPredictor(_AdmiralNet):
    """AdmiralNet waypoint predictor: (B, P, 2) waypoints at the times linspace(0, horizon, P)."""

    def __init__(self, metadata: ModelMetadata):
        super().__init__(metadata)
        self.out = nn.Linear(metadata.hidden_size, 2)

    def head(self, features: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return self.out(self.intent(features, frames)) * self.output_scale


class BezierPredictor(_AdmiralNet):
    """AdmiralNet Bézier predictor: (B, n+1, 2) control points of a degree-n curve over the horizon."""

    def __init__(self, metadata: ModelMetadata):
        super().__init__(metadata)
        if metadata.bezier_order is None or metadata.bezier_order < 1:
            raise ValueError("a Bézier predictor needs bezier_order >= 1")
        self.n = metadata.bezier_order
        self.grid = FeatureGridCNN(self.p, metadata.hidden_size, (self.n + 1) * 2)

    def head(self, features: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        grid = self.intent(features, frames)
        return self.grid(grid).view(-1, self.n + 1, 2) * self.output_scale
