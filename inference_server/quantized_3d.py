"""The 3D branch's big convolutions in int8: the CPU paths ``compile-int8`` and ``halves-int8``.

The "same"-padded convolutions after the max pool hold ≈ 97 % of the branch's 3.3 GMAC. oneDNN runs
them on AMX-INT8 (or VNNI) at about twice its bf16 rate, but only with activation zero point 0: with
another zero point the largest one took 2.0 ms instead of 1.35. So each call shifts its input by its
own minimum, x - lo ≥ 0, and quantises that to uint8 with zero point 0 over [0, hi - lo]: the scale
follows the frames, no calibration data is needed, and none of the 256 levels is spent outside the
values present.

The shift is undone exactly: conv(x) = conv(x - lo) + lo · conv(1), and oneDNN pads with quantised
zeros (x - lo = 0 there), so conv(1) is the convolution of ones inside the input and zeros outside:
one constant map per layer and input shape, computed once from the int8 weights. Weights: batch
norm folded in, symmetric int8 per output channel.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from inference_server.models.layers import SpatialMaxPool


def fold_batch_norm(block: nn.Sequential) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, bias) of conv → batch norm (eval) as one convolution, float32."""
    conv, bn = block[0], block[1]
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    weight = conv.weight * scale.view(-1, *[1] * (conv.weight.dim() - 1))
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    return weight.detach().float(), bias.detach().float()


def _is_conv_bn_elu(layer: nn.Module) -> bool:
    return (
        isinstance(layer, nn.Sequential)
        and len(layer) == 3
        and isinstance(layer[0], nn.Conv3d)
        and isinstance(layer[1], nn.BatchNorm3d)
        and isinstance(layer[2], nn.ELU)
        and layer[2].alpha == 1.0
        and layer[0].groups == 1
        and layer[0].dilation == (1, 1, 1)
    )


class Int8Conv3dELU(nn.Module):
    """conv → batch norm → ELU for inputs of one fixed shape, the convolution in int8."""

    def __init__(self, block: nn.Sequential, in_shape: tuple[int, ...]):
        super().__init__()
        if not _is_conv_bn_elu(block):
            raise ValueError("int8 convolutions need conv3d → batch norm → ELU blocks")
        conv = block[0]
        weight, bias = fold_batch_norm(block)
        w_scale = (weight.abs().amax(dim=(1, 2, 3, 4)) / 127).clamp_min(1e-12)
        w_int = torch.round(weight / w_scale.view(-1, 1, 1, 1, 1)).clamp(-127, 127)
        self.stride, self.padding = list(conv.stride), list(conv.padding)
        packed = torch.ops.onednn.qconv_prepack(
            w_int.to(torch.int8), w_scale, 1.0, 0, self.stride, self.padding, [1, 1, 1], 1, list(in_shape)
        )
        # oneDNN's packed layout is not a plain tensor: kept out of state_dict (rebuilt from the model)
        self.register_buffer("w_packed", packed, persistent=False)
        self.register_buffer("w_scale", w_scale, persistent=False)
        self.register_buffer("w_zero", torch.zeros(len(w_scale), dtype=torch.long), persistent=False)
        self.register_buffer("bias", bias, persistent=False)
        with torch.no_grad():
            ones = torch.ones((1, *in_shape[1:]))
            inside = F.conv3d(ones, w_int * w_scale.view(-1, 1, 1, 1, 1), None, self.stride, self.padding)
        self.register_buffer("inside", inside.contiguous(memory_format=torch.channels_last_3d), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = torch.aminmax(x)
        lo = lo.float()
        scale = (hi.float() - lo).clamp_min(1e-6) / 255.0
        q = torch.round((x.float() - lo) / scale).clamp(0, 255).to(torch.uint8)
        y = torch.ops.onednn.qconv_pointwise.tensor(
            q.contiguous(memory_format=torch.channels_last_3d),
            scale,
            torch.zeros((), dtype=torch.long),  # a 0-d buffer here, frozen, became a constant inductor refuses
            self.w_packed,
            self.w_scale,
            self.w_zero,
            self.bias,
            self.stride,
            self.padding,
            [1, 1, 1],
            1,
            1.0,
            0,
            torch.float32,
            "none",
            [],
            None,
        )
        return F.elu(y + lo * self.inside).to(x.dtype)


def int8_convs(convs: nn.Sequential, in_shape: tuple[int, ...], dtype: torch.dtype = torch.bfloat16) -> nn.Sequential:
    """The branch's convolutions for inputs of ``in_shape`` (B, 3, C, H, W): the layers up to the max
    pool copied in ``dtype``, every block after it in int8. ``convs`` (float32) is left as it is."""
    layers = list(convs)
    pool = next((i for i, layer in enumerate(layers) if isinstance(layer, SpatialMaxPool)), None)
    if pool is None:
        raise ValueError("int8 convolutions follow the branch's max pool, and this branch has none")
    back = layers[pool + 1 :]
    if not back or not all(_is_conv_bn_elu(layer) for layer in back):
        raise ValueError("int8 convolutions need conv → batch norm → ELU blocks after the max pool")
    front = copy.deepcopy(nn.Sequential(*layers[: pool + 1])).to(dtype)
    for m in front.modules():
        if isinstance(m, nn.Conv3d):  # oneDNN's layout: no reorder per call
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)
    int8: list[nn.Module] = []
    with torch.no_grad():
        x = nn.Sequential(*layers[: pool + 1])(torch.zeros(in_shape))
        for block in back:
            int8.append(Int8Conv3dELU(block, tuple(x.shape)))
            x = block(x)
    return nn.Sequential(*front, *int8).eval()
