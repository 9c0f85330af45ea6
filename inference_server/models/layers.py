"""Building blocks shared by the paper's models.

Fixes over the reference implementation: every convolution is followed by batch norm AND a
nonlinearity (the reference stacked linear convolutions), the window is permuted (never viewed)
into (B, 3, C, H, W) before the 3D convolution, everything is float32, and every feature count is
derived from the layer shapes with a dummy forward pass instead of being hard-coded.
"""

from __future__ import annotations

import torch
from torch import nn


def conv_bn_act(cin: int, cout: int, kernel: int, stride: int = 1, padding: int = 0) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, bias=False),
        nn.BatchNorm2d(cout),
        nn.ELU(inplace=True),
    )


class ImageEncoder(nn.Module):
    """The paper's per-frame deep CNN (PilotNet's five convolutions): 66×200×3 → 1×18×64 → 1152 features."""

    def __init__(self, image_height: int = 66, image_width: int = 200, dropout: float = 0.0):
        super().__init__()
        self.convs = nn.Sequential(
            conv_bn_act(3, 24, 5, stride=2),
            conv_bn_act(24, 36, 5, stride=2),
            conv_bn_act(36, 48, 5, stride=2),
            conv_bn_act(48, 64, 3),
            conv_bn_act(64, 64, 3),
        )
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        with torch.no_grad():
            self.out_shape = tuple(self.convs(torch.zeros(1, 3, image_height, image_width)).shape[1:])
        self.features = int(torch.tensor(self.out_shape).prod())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.convs(x).flatten(1))

    def forward_with_stem(self, x: torch.Tensor, stem_layers: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
        """The features and the map after the first ``stem_layers`` convolutions (the streaming branch's
        input: it comes for free with the features, so caching it costs no extra convolution)."""
        stem = self.convs[:stem_layers](x)
        return self.dropout(self.convs[stem_layers:](stem).flatten(1)), stem


def conv3d_bn_act(cin: int, cout: int, kernel, stride, padding) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, cout, kernel, stride=stride, padding=padding, bias=False),
        nn.BatchNorm3d(cout),
        nn.ELU(inplace=True),
    )


class SpatialMaxPool(nn.Module):
    """``nn.MaxPool3d((1, k, k), stride=1)`` computed as separable shifted maxima: the same values,
    ≈ 20× faster on CPU (the 3D pooling kernel took 2.7 of the 3D branch's 15 ms in bf16)."""

    def __init__(self, kernel: int):
        super().__init__()
        self.kernel = kernel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = self.kernel
        rows = x[..., : x.shape[-2] - k + 1, :]
        for i in range(1, k):
            rows = torch.maximum(rows, x[..., i : x.shape[-2] - k + 1 + i, :])
        out = rows[..., : rows.shape[-1] - k + 1]
        for i in range(1, k):
            out = torch.maximum(out, rows[..., i : rows.shape[-1] - k + 1 + i])
        return out


class VideoEncoder(nn.Module):
    """The spatio-temporal (3D convolution) branch that feeds the LSTM's p extra calls.

    (B, C, 3, H, W) → permute → (B, 3, C, H, W) → six 3D convolutions (the reference's widths
    10-20-40-120-120-240, ≈ 3.3 GMAC per 5×66×200 window) → spatial mean → (B, 240·C) → a small
    linear bottleneck → (B, p, d) → a shared linear map to the LSTM input size → (B, p, F).
    The bottleneck keeps the checkpoint at a few MB instead of a 100 MB dense projection.
    """

    def __init__(
        self,
        context_length: int,
        image_height: int,
        image_width: int,
        extra_calls: int,
        lstm_input: int,
        width: float = 1.0,
        bottleneck: int = 32,
    ):
        super().__init__()
        w = [max(1, round(c * width)) for c in (10, 20, 40, 120, 120, 240)]
        self.convs = nn.Sequential(
            conv3d_bn_act(3, w[0], (5, 3, 3), (1, 2, 2), (2, 0, 0)),
            conv3d_bn_act(w[0], w[1], (5, 3, 3), (1, 2, 2), (2, 0, 0)),
            conv3d_bn_act(w[1], w[2], (3, 3, 3), (1, 1, 1), (1, 0, 0)),
            SpatialMaxPool(3),
            conv3d_bn_act(w[2], w[3], (3, 3, 3), (1, 1, 1), (1, 1, 1)),
            conv3d_bn_act(w[3], w[4], (3, 3, 3), (1, 1, 1), (1, 1, 1)),
            conv3d_bn_act(w[4], w[5], (3, 3, 3), (1, 1, 1), (1, 1, 1)),
        )
        with torch.no_grad():
            out = self.convs(torch.zeros(1, 3, context_length, image_height, image_width))
        self.out_shape = tuple(out.shape[1:])
        pooled = out.shape[1] * out.shape[2]
        self.extra_calls = extra_calls
        self.bottleneck = bottleneck
        self.project = nn.Sequential(nn.Linear(pooled, extra_calls * bottleneck), nn.ELU(inplace=True))
        self.expand = nn.Linear(bottleneck, lstm_input)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.permute(0, 2, 1, 3, 4)  # (B, C, 3, H, W) → (B, 3, C, H, W): time stays time
        x = self.convs(x).mean(dim=(3, 4)).flatten(1)
        x = self.project(x).view(x.shape[0], self.extra_calls, self.bottleneck)
        return self.expand(x)


class StreamingMotion(nn.Module):
    """Our streaming 3D branch: a causal temporal convolution over per-frame maps cached by the server.

    The paper's branch convolves a whole window of raw frames again for every new frame (≈ 3.3 GMAC).
    Here the spatial work is the image encoder's first three convolutions, done once per frame and
    cached with its features; the one temporal convolution spans exactly the C cached maps that end
    at the newest frame (causal: past and present only) and produces a single time slice, then one
    spatial convolution, a mean over rows, and the same bottleneck into the LSTM's p extra inputs
    as the paper's branch (≈ 17 MMAC a frame). ``expand`` starts at zero, so a model warm-started
    from the no-3D configuration begins exactly where that model was and learns the motion term.
    """

    def __init__(
        self,
        context_length: int,
        stem_shape: tuple[int, int, int],
        extra_calls: int,
        lstm_input: int,
        width: int = 64,
        bottleneck: int = 32,
    ):
        super().__init__()
        cin = stem_shape[0]
        self.stem_shape = stem_shape
        self.temporal = conv3d_bn_act(cin, width, (context_length, 3, 3), (1, 1, 1), (0, 1, 1))
        self.spatial = conv_bn_act(width, width * 3 // 2, 3, stride=2, padding=1)
        with torch.no_grad():
            out = self.spatial(self.temporal(torch.zeros(1, cin, context_length, *stem_shape[1:])).squeeze(2))
        self.extra_calls, self.bottleneck = extra_calls, bottleneck
        self.project = nn.Sequential(nn.Linear(out.shape[1] * out.shape[3], extra_calls * bottleneck), nn.ELU())
        self.expand = nn.Linear(bottleneck, lstm_input)
        nn.init.zeros_(self.expand.weight)
        nn.init.zeros_(self.expand.bias)

    def forward(self, stems: torch.Tensor) -> torch.Tensor:
        """(B, C, c, h, w) cached maps, oldest first → (B, p, F) LSTM inputs."""
        x = self.temporal(stems.permute(0, 2, 1, 3, 4)).squeeze(2)  # (B, width, h, w): one time slice
        x = self.spatial(x).mean(dim=2).flatten(1)
        x = self.project(x).view(x.shape[0], self.extra_calls, self.bottleneck)
        return self.expand(x)


class FeatureGridCNN(nn.Module):
    """The Bézier predictor's CNN over the (p × h) grid of the LSTM's extra outputs, read as an image."""

    def __init__(self, rows: int, cols: int, outputs: int):
        super().__init__()
        self.convs = nn.Sequential(
            conv_bn_act(1, 16, 3, padding=1),
            conv_bn_act(16, 32, 3, stride=2, padding=1),
            conv_bn_act(32, 32, 3, stride=2, padding=1),
        )
        with torch.no_grad():
            n = self.convs(torch.zeros(1, 1, rows, cols)).numel()
        self.fc = nn.Sequential(nn.Linear(n, 128), nn.ELU(inplace=True), nn.Linear(128, outputs))

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(grid.unsqueeze(1)).flatten(1))
