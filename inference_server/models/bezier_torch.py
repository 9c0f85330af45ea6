"""Torch views of the Bézier matrices in :mod:`protocol.bezier` (the single source of truth).

Every matrix here is ``torch.from_numpy`` of (a copy of) a ``protocol.bezier`` matrix, cast once per
(device, dtype) and cached, so a training loss, the server and the numpy controller agree on
what a set of control points means. Gradients flow through the control points and the samples
(both enter by matmul); a tensor of curve parameters ``t`` is treated as data (no gradient into t).

Shapes follow protocol.bezier: control points ``(..., n+1, d)``, samples ``(..., N, d)``; ``t`` is an
int N (uniform, cached), a shared ``(N,)`` or per-sample ``(..., N)`` tensor/array.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from torch import nn

from protocol import bezier

ParamLike = int | np.ndarray | torch.Tensor


def _to_numpy_t(t: ParamLike) -> int | np.ndarray:
    if isinstance(t, torch.Tensor):
        return t.detach().to("cpu", torch.float64).numpy()
    return t


@lru_cache(maxsize=512)
def _cached(kind: str, num: int, n: int, arg: int | bool, device: str, dtype: torch.dtype) -> torch.Tensor:
    if kind == "A":
        m = bezier.bernstein_matrix(num, n)
    elif kind == "D":
        m = bezier.derivative_matrix(num, n, int(arg))
    elif kind == "fit":
        m = bezier.fit_matrices(num, n, bool(arg))[0]
    else:  # "corr": the pinned-fit correction column
        m = bezier.fit_matrices(num, n, True)[1]
    return torch.from_numpy(np.array(m)).to(device=device, dtype=dtype)  # copy: the numpy cache is read-only


def _matrix(kind: str, t: ParamLike, n: int, arg: int | bool, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    if isinstance(t, (int, np.integer)):
        return _cached(kind, int(t), n, arg, str(device), dtype)
    tn = _to_numpy_t(t)
    if kind == "A":
        m = bezier.bernstein_matrix(tn, n)
    elif kind == "D":
        m = bezier.derivative_matrix(tn, n, int(arg))
    elif kind == "fit":
        m = bezier.fit_matrices(tn, n, bool(arg))[0]
    else:
        m = bezier.fit_matrices(tn, n, True)[1]
    return torch.from_numpy(np.array(m)).to(device=device, dtype=dtype)  # copy: the numpy cache is read-only


@lru_cache(maxsize=512)
def _cached_kron(kind: str, num: int, n: int, arg: int | bool, d: int, device: str, dtype: torch.dtype) -> torch.Tensor:
    m = _cached(kind, num, n, arg, device, dtype)
    return torch.kron(m, torch.eye(d, device=device, dtype=dtype)).T.contiguous()


def _apply(kind: str, t: ParamLike, n: int, arg: int | bool, X: torch.Tensor) -> torch.Tensor:
    """``M @ X`` for a batch X (..., K, d). For uniform t the batch goes through ONE GEMM against the
    cached (M ⊗ I_d)ᵀ, with no expanded copy of M (≈ 4x faster on CPU than broadcast matmul at B=1024)."""
    dtype = _float(X)
    X = X.to(dtype)
    if X.ndim > 2 and isinstance(t, (int, np.integer)):
        k, d = X.shape[-2:]
        kt = _cached_kron(kind, int(t), n, arg, d, str(X.device), dtype)
        return (X.reshape(-1, k * d) @ kt).reshape(*X.shape[:-2], kt.shape[1] // d, d)
    return _matrix(kind, t, n, arg, X.device, dtype) @ X


def _float(x: torch.Tensor) -> torch.dtype:
    return x.dtype if x.is_floating_point() else torch.float32


def bernstein_matrix(
    t: ParamLike, n: int, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """``A(t, n)`` as a tensor (cached per device/dtype for int t)."""
    return _matrix("A", t, n, 0, torch.device(device), dtype)


def derivative_matrix(
    t: ParamLike, n: int, order: int = 1, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Matrix mapping control points to k-th derivative samples (per unit curve parameter)."""
    return _matrix("D", t, n, order, torch.device(device), dtype)


def evaluate(P: torch.Tensor, t: ParamLike) -> torch.Tensor:
    """Curve samples ``A(t, n) P`` → (..., N, d)."""
    return _apply("A", t, P.shape[-2] - 1, 0, P)


def derivative(P: torch.Tensor, t: ParamLike, order: int = 1) -> torch.Tensor:
    """k-th derivative samples per unit curve parameter → (..., N, d)."""
    return _apply("D", t, P.shape[-2] - 1, order, P)


def to_seconds(d_ds: torch.Tensor, horizon_s: float | torch.Tensor, order: int = 1) -> torch.Tensor:
    """``d^kY/dt^k = d^kY/ds^k / Δt^k`` for a curve spanning ``horizon_s`` seconds (scalar or per batch)."""
    if isinstance(horizon_s, torch.Tensor) and horizon_s.ndim:
        horizon_s = horizon_s.reshape(*horizon_s.shape, 1, 1)
    return d_ds / horizon_s**order


def derivative_seconds(P: torch.Tensor, t: ParamLike, horizon_s: float | torch.Tensor, order: int = 1) -> torch.Tensor:
    """Derivative in SI units (m/s for order 1) of a curve spanning ``horizon_s`` seconds."""
    return to_seconds(derivative(P, t, order), horizon_s, order)


def fit(
    points: torch.Tensor,
    n: int,
    t: ParamLike | None = None,
    pin_first: bool = False,
    first_point: torch.Tensor | None = None,
) -> torch.Tensor:
    """Least-squares control points (..., n+1, d) of samples (..., N, d): one matmul with the SVD pseudo-inverse."""
    num = points.shape[-2]
    t = num if t is None else t
    free = n if pin_first else n + 1
    if num < free:
        raise ValueError(f"a degree-{n} fit needs at least {free} points, got {num}")
    fitted = _apply("fit", t, n, pin_first, points)
    if not pin_first:
        return fitted
    corr = _matrix("corr", t, n, True, points.device, _float(points))
    p0 = points[..., :1, :] if first_point is None else first_point.unsqueeze(-2)
    rest = fitted - corr * p0
    return torch.cat([p0.expand(*rest.shape[:-2], 1, rest.shape[-1]), rest], dim=-2)


class BezierCurve(nn.Module):
    """Fixed (order, samples) evaluator with its matrices as buffers, so ``.to(device)`` moves them.

    For models and losses that sample the same N points every step: positions, velocities (per
    second, given the horizon) and the least-squares fit of ground-truth samples.
    """

    def __init__(self, order: int, num_samples: int, horizon_s: float | None = None):
        super().__init__()
        self.order = int(order)
        self.num_samples = int(num_samples)
        self.horizon_s = horizon_s
        f32 = torch.float32
        self.register_buffer("basis", _cached("A", num_samples, order, 0, "cpu", f32).clone(), persistent=False)
        self.register_buffer(
            "velocity_basis", _cached("D", num_samples, order, 1, "cpu", f32).clone(), persistent=False
        )
        self.register_buffer(
            "fit_basis", _cached("fit", num_samples, order, False, "cpu", f32).clone(), persistent=False
        )

    def forward(self, P: torch.Tensor) -> torch.Tensor:
        """(..., n+1, d) control points → (..., N, d) samples."""
        return self.basis.to(P.dtype) @ P

    def velocity(self, P: torch.Tensor, horizon_s: float | torch.Tensor | None = None) -> torch.Tensor:
        """(..., N, d) velocities: per second if a horizon is known, else per unit curve parameter."""
        v = self.velocity_basis.to(P.dtype) @ P
        h = self.horizon_s if horizon_s is None else horizon_s
        return v if h is None else to_seconds(v, h)

    def fit(self, points: torch.Tensor) -> torch.Tensor:
        """(..., N, d) samples → (..., n+1, d) least-squares control points."""
        return self.fit_basis.to(points.dtype) @ points
