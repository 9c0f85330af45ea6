"""The 3D branch as two column halves, each a whole single-threaded computation on its own core.

Intra-op threads split every operation and meet at a barrier after each one; on a small host shared
with the simulator and the agent, one descheduled thread stalls every barrier (the 3D model at two
threads took 22 ms per frame in the closed loop against 13 ms at one). Two independent halves meet
once per window instead.

Exact, not approximate: spatially unpadded layers see only real columns, and each padded layer
(stride 1, "same" width) spoils ``padding`` more columns at a cut edge, so each half carries that many
extra columns and drops them before the spatial mean. Needs the padded layers after every strided
one — true of the paper's branch; :func:`plan_halves` refuses any other shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from inference_server.models.layers import SpatialMaxPool, VideoEncoder


@dataclass(frozen=True)
class HalvesPlan:
    """Input columns of each half, and which of its output columns are kept (in its own indexing)."""

    left_input: tuple[int, int]
    right_input: tuple[int, int]
    left_keep: tuple[int, int]
    right_keep: tuple[int, int]
    output_width: int


def _width_ops(video: VideoEncoder) -> list[tuple[int, int, int]]:
    """(kernel, stride, padding) along the image width, layer by layer."""
    ops = []
    for layer in video.convs:
        if isinstance(layer, SpatialMaxPool):
            ops.append((layer.kernel, 1, 0))
            continue
        conv = layer[0] if isinstance(layer, nn.Sequential) else layer
        if not isinstance(conv, nn.Conv3d):
            raise ValueError(f"no column plan for a {type(conv).__name__} layer")
        ops.append((conv.kernel_size[2], conv.stride[2], conv.padding[2]))
    return ops


def plan_halves(video: VideoEncoder, width: int) -> HalvesPlan:
    """Split the branch's input of ``width`` columns so each half yields exact output columns."""
    ops = _width_ops(video)
    first_padded = next((i for i, (_, _, p) in enumerate(ops) if p), len(ops))
    valid, padded = ops[:first_padded], ops[first_padded:]
    if any(p == 0 or s != 1 or k != 2 * p + 1 for k, s, p in padded):
        raise ValueError("the padded layers must keep the width (stride 1, kernel 2·padding+1) and follow the others")
    spoiled = sum(p for _, _, p in padded)  # columns spoiled at a cut edge by the zero padding there
    out = width
    for k, s, _ in valid:
        out = (out - k) // s + 1
    stride = 1
    for _, s, _ in valid:
        stride *= s
    if out < 2 * spoiled + 2:
        raise ValueError(f"an output of {out} columns is too narrow to split")
    m = (out + 1) // 2  # the left half keeps output columns [0, m), the right one [m, out)

    def input_extent(n: int) -> int:  # input columns that n output columns of the valid layers read
        for k, s, _ in reversed(valid):
            n = (n - 1) * s + k
        return n

    left_cols = min(out, m + spoiled)
    start = m - spoiled  # the right half's first output column, in the branch's own indexing
    return HalvesPlan(
        left_input=(0, min(width, input_extent(left_cols))),
        right_input=(start * stride, width),
        left_keep=(0, m),
        right_keep=(spoiled, out - start),
        output_width=out,
    )


class HalfColumnSum(nn.Module):
    """One half: the branch's convolutions on a column crop, summed over its kept output columns and
    all rows (the numerator of the branch's spatial mean)."""

    def __init__(self, convs: nn.Module, columns: tuple[int, int], keep: tuple[int, int]):
        super().__init__()
        self.convs = convs  # the branch's convolutions (for int8 ones: built for this crop's shape)
        self.columns, self.keep = columns, keep

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames[..., self.columns[0] : self.columns[1]].permute(0, 2, 1, 3, 4)
        y = self.convs(x)[..., self.keep[0] : self.keep[1]]
        return y.float().sum(dim=(3, 4))


def combine_halves(video: VideoEncoder, left: torch.Tensor, right: torch.Tensor, plan: HalvesPlan) -> torch.Tensor:
    """The two halves' column sums → the branch's output (B, p, F), as ``VideoEncoder.forward``."""
    rows = video.out_shape[2]
    x = ((left + right) / (rows * plan.output_width)).flatten(1)
    x = video.project(x.to(video.expand.weight.dtype)).view(x.shape[0], video.extra_calls, video.bottleneck)
    return video.expand(x)
