"""The paper's losses. Bernstein matrices come from protocol.bezier (the single source of truth).

Label samples are at times linspace(0, horizon, K), i.e. curve parameters s = linspace(0, 1, K).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from protocol import bezier

BEZIER_WEIGHTS = {"position": 1.0, "velocity": 0.1, "control_point": 0.05}


@lru_cache(maxsize=32)
def _matrices(num: int, order: int) -> tuple[torch.Tensor, torch.Tensor]:
    a = torch.from_numpy(np.array(bezier.bernstein_matrix(num, order), dtype=np.float32))
    ad = torch.from_numpy(np.array(order * bezier.bernstein_matrix(num, order - 1), dtype=np.float32))
    return a, ad


def bezier_curve(cp: torch.Tensor, num: int, horizon_s: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Control points (B, n+1, 2) → positions (B, num, 2) and velocities dY/dt (B, num, 2) in m/s."""
    n = cp.shape[-2] - 1
    a, ad = _matrices(num, n)
    a, ad = a.to(cp), ad.to(cp)
    pos = a @ cp
    vel = (ad @ (cp[..., 1:, :] - cp[..., :-1, :])) / horizon_s
    return pos, vel


def bezier_loss(
    cp: torch.Tensor,
    positions: torch.Tensor,
    velocities: torch.Tensor,
    fit: torch.Tensor,
    horizon_s: float,
    weights: dict[str, float] = BEZIER_WEIGHTS,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted position (mean distance) + velocity (mean distance) + control-point (mean distance) loss."""
    pos, vel = bezier_curve(cp.float(), positions.shape[-2], horizon_s)
    terms = {
        "position": (pos - positions).norm(dim=-1).mean(),
        "velocity": (vel - velocities).norm(dim=-1).mean(),
        "control_point": (cp.float() - fit).norm(dim=-1).mean(),
    }
    return sum(weights[k] * v for k, v in terms.items()), terms


@lru_cache(maxsize=32)
def resample_matrix(num_in: int, num_out: int) -> torch.Tensor:
    """(num_out, num_in) linear-interpolation matrix from K uniform label times to P uniform times."""
    src = np.linspace(0.0, 1.0, num_in)
    dst = np.linspace(0.0, 1.0, num_out)
    m = np.zeros((num_out, num_in), np.float32)
    for j, s in enumerate(dst):
        k = min(int(np.searchsorted(src, s, side="right")) - 1, num_in - 2)
        f = (s - src[k]) / (src[k + 1] - src[k])
        m[j, k], m[j, k + 1] = 1 - f, f
    return torch.from_numpy(m)


def waypoint_targets(positions: torch.Tensor, num_out: int) -> torch.Tensor:
    """Labels (B, K, 2) → (B, P, 2) at the waypoint predictor's P times."""
    if positions.shape[-2] == num_out:
        return positions
    return resample_matrix(positions.shape[-2], num_out).to(positions) @ positions


def waypoint_loss(pred: torch.Tensor, positions: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Mean Euclidean distance between predicted and ground-truth waypoints."""
    d = (pred.float() - waypoint_targets(positions, pred.shape[-2])).norm(dim=-1).mean()
    return d, {"position": d}


def controls_target(controls: torch.Tensor) -> torch.Tensor:
    """(B, 3) steer/throttle/brake → (B, 2) steer and the signed longitudinal command (throttle − brake)."""
    return torch.stack([controls[:, 0], controls[:, 1] - controls[:, 2]], dim=-1)


def endtoend_loss(pred: torch.Tensor, controls: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """½[(φ* − φ̂)² + (a* − â)²] averaged over the batch."""
    err = (pred.float() - controls_target(controls)) ** 2
    return 0.5 * err.sum(-1).mean(), {"steer_mse": err[:, 0].mean(), "throttle_mse": err[:, 1].mean()}


def model_loss(output_kind: str, pred: torch.Tensor, batch: dict[str, torch.Tensor], horizon_s: float):
    """Dispatch on ModelMetadata.output."""
    if output_kind == "bezier":
        return bezier_loss(pred, batch["positions"], batch["velocities"], batch["bezier"], horizon_s)
    if output_kind == "waypoints":
        return waypoint_loss(pred, batch["positions"])
    return endtoend_loss(pred, batch["controls"])
