"""The paper's fully end-to-end baselines: PilotNet (one frame) and CNN-LSTM (C frames).

Both output (B, 2): steering (+ left, the game's convention flipped) and throttle, where a
negative throttle means brake (the paper's single longitudinal scalar). No clamp: training sees
raw outputs; consumers clip to the actuator range.
"""

from __future__ import annotations

import torch
from torch import nn

from inference_server.models.base import DrivingModel, ModelMetadata
from inference_server.models.layers import ImageEncoder


class PilotNet(DrivingModel):
    """NVIDIA's PilotNet: five convolutions (with nonlinearities) + 100-50-10-2 fully connected, last frame only."""

    def __init__(self, metadata: ModelMetadata):
        super().__init__(metadata)
        self.encoder = ImageEncoder(
            metadata.image_height, metadata.image_width, float(metadata.extra.get("dropout", 0.0))
        )
        f = self.encoder.features
        self.fc = nn.Sequential(
            nn.Linear(f, 100), nn.ELU(inplace=True), nn.Linear(100, 50), nn.ELU(inplace=True),
            nn.Linear(50, 10), nn.ELU(inplace=True), nn.Linear(10, 2),
        )  # fmt: skip

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        return self.encoder(frames)

    def head(self, features: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return self.fc(features[:, -1])


class CNNLSTM(DrivingModel):
    """The per-frame CNN's C feature vectors drive an LSTM; its last output maps to steering/throttle."""

    def __init__(self, metadata: ModelMetadata):
        super().__init__(metadata)
        self.encoder = ImageEncoder(
            metadata.image_height, metadata.image_width, float(metadata.extra.get("dropout", 0.0))
        )
        self.lstm = nn.LSTM(self.encoder.features, metadata.hidden_size, batch_first=True)
        self.out = nn.Linear(metadata.hidden_size, 2)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        return self.encoder(frames)

    def head(self, features: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        y, _ = self.lstm(features)
        return self.out(y[:, -1])
