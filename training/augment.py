"""Batch augmentation on the training device: mirror (with the consistent label flip) and colour jitter.

Mirroring flips the image left↔right and the world with it: y → −y for every label point, velocity
and control point, steer → −steer; x, throttle and brake are unchanged.
"""

from __future__ import annotations

import torch


def mirror_labels(batch: dict[str, torch.Tensor], mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """Flip the labels of the samples where ``mask`` (B,) is true."""
    out = dict(batch)
    sign = torch.where(mask, -1.0, 1.0).to(batch["positions"].dtype)
    for name in ("positions", "velocities", "bezier"):
        v = batch[name].clone()
        v[..., 1] = v[..., 1] * sign.view(-1, *([1] * (v.dim() - 2)))
        out[name] = v
    c = batch["controls"].clone()
    c[:, 0] = c[:, 0] * sign
    out["controls"] = c
    return out


def mirror_frames(frames: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W, 3) uint8 windows: flip the width axis of the masked samples."""
    if not bool(mask.any()):
        return frames
    out = frames.clone()
    out[mask] = torch.flip(frames[mask], dims=[3])
    return out


def mirror(batch: dict[str, torch.Tensor], mask: torch.Tensor) -> dict[str, torch.Tensor]:
    out = mirror_labels(batch, mask)
    out["frames"] = mirror_frames(batch["frames"], mask)
    return out


def colour_jitter(x01: torch.Tensor, strength: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, C, 3, H, W) in [0, 1]: per-sample brightness, contrast, saturation and per-channel gain."""
    if strength <= 0:
        return x01
    b = x01.shape[0]

    def u(*shape):
        return (torch.rand(*shape, generator=generator) * 2 - 1).to(x01.device) * strength

    shape = (b, 1, 1, 1, 1)
    grey = x01.mean(dim=2, keepdim=True)
    x = grey + (x01 - grey) * (1 + u(*shape))  # saturation
    mean = x.mean(dim=(2, 3, 4), keepdim=True)
    x = mean + (x - mean) * (1 + u(*shape))  # contrast
    x = x * (1 + u(*shape)) * (1 + 0.3 * u(b, 1, 3, 1, 1))  # brightness, colour balance
    return x.clamp_(0.0, 1.0)


def to_model_input(frames_uint8: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, jitter: float = 0.0):
    """(B, C, H, W, 3) uint8 → (B, C, 3, H, W) normalised float32 (jitter in [0, 1] space, before normalising)."""
    x = frames_uint8.permute(0, 1, 4, 2, 3).to(torch.float32).div_(255.0)
    x = colour_jitter(x, jitter)
    return (x - mean) / std
