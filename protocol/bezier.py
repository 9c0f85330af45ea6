"""Bézier curve math (the paper's §Bézier Curves), numpy only.

The Bernstein matrix ``A(t, n)`` (``N × (n+1)``, ``A_ij = C(n, j) (1 - t_i)^(n-j) t_i^j``) is the single
source of truth: evaluation is ``A(t, n) P``, the k-th derivative is ``n!/(n-k)! · A(t, n-k) Δ^k P``
and the least-squares fit is ``pinv(A) L`` with the pseudo-inverse taken through the SVD. The torch
wrappers in ``inference_server.models.bezier_torch`` use these very matrices, so training, serving
and control agree bit for bit on what a set of control points means.

Shapes: control points ``P`` are ``(..., n+1, d)``; samples are ``(..., N, d)``. A parameter argument
``t`` is either an ``int`` N (N uniform samples of [0, 1], whose matrices are cached because models
and the controller use the same N every call), a shared vector ``(N,)``, or per-sample ``(..., N)``.
The curve parameter s lives in [0, 1]; a curve predicted over ``horizon_s`` seconds has
``dY/dt = dY/ds / horizon_s`` (see :func:`to_seconds`).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

ParamLike = int | np.ndarray

#: Gauss–Legendre nodes per interval used by the arc-length routines; |B'(t)| is smooth, so a
#: handful of nodes on each of 64 intervals is exact to ~1e-10 even for hairpin-like degree-7 curves.
_GL_NODES = 8
_GL_INTERVALS = 64


def uniform_t(num: int) -> np.ndarray:
    """``num`` parameters evenly spaced on [0, 1] (``t_k = k / (num - 1)``), as in the paper."""
    if num < 1:
        raise ValueError(f"need at least one sample, got {num}")
    if num == 1:
        return np.zeros(1)
    return np.linspace(0.0, 1.0, num)


def _check_degree(n: int) -> int:
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"Bézier degree must be a non-negative integer, got {n!r}")
    return int(n)


def _bernstein(t: np.ndarray, n: int) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    binom = np.array([math.comb(n, k) for k in range(n + 1)], dtype=np.float64)
    # powers by repeated multiplication into contiguous planes (t^0 = 1 exactly, so the end points
    # are exact): ≈ 1.4x faster than a broadcast ** for per-sample t
    tp = np.empty((n + 1, *t.shape))
    sp = np.empty((n + 1, *t.shape))
    tp[0] = 1.0
    sp[0] = 1.0
    s = 1.0 - t
    for j in range(1, n + 1):
        np.multiply(tp[j - 1], t, out=tp[j])
        np.multiply(sp[j - 1], s, out=sp[j])
    tp *= sp[::-1]
    tp *= binom.reshape(-1, *([1] * t.ndim))
    return np.ascontiguousarray(np.moveaxis(tp, 0, -1))


@lru_cache(maxsize=256)
def _bernstein_uniform(num: int, n: int) -> np.ndarray:
    a = _bernstein(uniform_t(num), n)
    a.flags.writeable = False
    return a


def bernstein_matrix(t: ParamLike, n: int) -> np.ndarray:
    """The Bernstein matrix ``A(t, n)``: ``(N, n+1)`` for a vector or int ``t``, ``(..., N, n+1)`` for per-sample t.

    An int ``t`` means that many uniform samples; that matrix is cached (read-only) by ``(N, n)``.
    """
    n = _check_degree(n)
    if isinstance(t, (int, np.integer)):
        return _bernstein_uniform(int(t), n)
    t = np.asarray(t, dtype=np.float64)
    if t.ndim == 0:
        t = t[None]
    return _bernstein(t, n)


def _as_points(P: np.ndarray, name: str = "control points") -> np.ndarray:
    P = np.asarray(P)
    if P.ndim < 2:
        raise ValueError(f"{name} must be (..., n+1, d), got shape {P.shape}")
    if not np.issubdtype(P.dtype, np.floating):
        P = P.astype(np.float64)
    return P


@lru_cache(maxsize=256)
def _kron_cached(key: tuple, d: int, dtype: str) -> np.ndarray:
    kind, num, n, pin = key
    A = _bernstein_uniform(num, n) if kind == "A" else _fit_matrices_uniform(num, n, pin)[0]
    k = _kron_t(A, d).astype(dtype)
    k.flags.writeable = False
    return k


def _kron_t(A: np.ndarray, d: int) -> np.ndarray:
    return np.ascontiguousarray(np.kron(A, np.eye(d)).T)


def _matmul(A: np.ndarray, P: np.ndarray, key: tuple | None = None) -> np.ndarray:
    """``A @ P`` in P's float dtype.

    A shared 2-D A against a batch (..., K, d) becomes ONE GEMM: the batch is viewed as (B, K·d) and
    multiplied by (A ⊗ I_d)ᵀ, which needs no transposed copy of the batch (measured ≈ 2-9x faster than
    numpy's stacked matmul or tensordot for 1024 × 60 × 2). ``key`` names a cached uniform matrix.
    """
    if A.ndim == 2 and P.ndim > 2:
        K, d = P.shape[-2:]
        batch = P.shape[:-2]
        flat = np.ascontiguousarray(P).reshape(-1, K * d)
        kt = _kron_cached(key, d, P.dtype.str) if key is not None else _kron_t(A, d).astype(P.dtype, copy=False)
        return (flat @ kt).reshape(*batch, A.shape[0], d)
    return A.astype(P.dtype, copy=False) @ P


def degree(P: np.ndarray) -> int:
    """Degree n of a curve with ``n+1`` control points."""
    return np.shape(P)[-2] - 1


def evaluate(P: np.ndarray, t: ParamLike) -> np.ndarray:
    """Points of the curve at ``t``: ``A(t, n) P`` → ``(..., N, d)``."""
    P = _as_points(P)
    return _matmul(bernstein_matrix(t, degree(P)), P, _uniform_key(t, degree(P)))


def _uniform_key(t: ParamLike, n: int, kind: str = "A", pin: bool = False) -> tuple | None:
    return (kind, int(t), n, pin) if isinstance(t, (int, np.integer)) else None


def derivative_control_points(P: np.ndarray, order: int = 1) -> np.ndarray:
    """Control points of the ``order``-th derivative curve: ``n!/(n-k)! · Δ^k P`` (degree n-k).

    The derivative of a degree-n Bézier curve is itself a Bézier curve, which is why derivatives
    cost one more small matmul and need no numerical differencing. Beyond the degree the derivative
    is identically zero (returned as one zero control point).
    """
    P = _as_points(P)
    if order < 0:
        raise ValueError(f"derivative order must be >= 0, got {order}")
    n = degree(P)
    if order == 0:
        return P
    if order > n:
        return np.zeros((*P.shape[:-2], 1, P.shape[-1]), dtype=P.dtype)
    scale = math.perm(n, order)  # n! / (n - k)!
    return scale * np.diff(P, n=order, axis=-2)


def derivative(P: np.ndarray, t: ParamLike, order: int = 1) -> np.ndarray:
    """``d^k B / ds^k`` at ``t`` (per unit curve parameter; see :func:`to_seconds`) → ``(..., N, d)``."""
    D = derivative_control_points(P, order)
    return _matmul(bernstein_matrix(t, degree(D)), D, _uniform_key(t, degree(D)))


def difference_matrix(n: int, order: int = 1) -> np.ndarray:
    """``(n+1-k) × (n+1)`` matrix ``n!/(n-k)! · Δ^k``: derivative control points = this @ P."""
    n = _check_degree(n)
    if order > n:
        return np.zeros((1, n + 1))
    return math.perm(n, order) * np.diff(np.eye(n + 1), n=order, axis=0)


@lru_cache(maxsize=256)
def _derivative_matrix_uniform(num: int, n: int, order: int) -> np.ndarray:
    m = _derivative_matrix(num, n, order)
    m.flags.writeable = False
    return m


def _derivative_matrix(t: ParamLike, n: int, order: int) -> np.ndarray:
    if order > n:
        return np.zeros_like(bernstein_matrix(t, n))
    return bernstein_matrix(t, n - order) @ difference_matrix(n, order)


def derivative_matrix(t: ParamLike, n: int, order: int = 1) -> np.ndarray:
    """``N × (n+1)`` matrix mapping control points straight to k-th derivative samples (per unit s).

    ``A(t, n-k) · n!/(n-k)! · Δ^k`` folded into one matrix, so a torch loss needs one matmul and the
    same numbers as :func:`derivative`. Cached for uniform (int) t.
    """
    n = _check_degree(n)
    if order < 0:
        raise ValueError(f"derivative order must be >= 0, got {order}")
    if isinstance(t, (int, np.integer)):
        return _derivative_matrix_uniform(int(t), n, order)
    return _derivative_matrix(t, n, order)


def to_seconds(d_ds: np.ndarray, horizon_s: float | np.ndarray, order: int = 1) -> np.ndarray:
    """Rescale a k-th derivative from per-curve-parameter to per-second: ``d^kY/dt^k = d^kY/ds^k / Δt^k``.

    ``horizon_s`` (Δt, the time the curve spans) may be a scalar or one value per batch element.
    """
    h = np.asarray(horizon_s, dtype=np.float64)
    if np.any(h <= 0):
        raise ValueError("horizon must be positive")
    if h.ndim:
        h = h.reshape(h.shape + (1,) * 2)  # (B,) → (B, 1, 1) against (B, N, d)
    return d_ds / h**order


def derivative_seconds(P: np.ndarray, t: ParamLike, horizon_s: float | np.ndarray, order: int = 1) -> np.ndarray:
    """Derivative in SI units (m/s, m/s², ...) of a curve that spans ``horizon_s`` seconds."""
    return to_seconds(derivative(P, t, order), horizon_s, order)


def normalise_times(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (..., N) → curve parameters ``s = (t - t0) / Δt`` in [0, 1] and Δt (...,)."""
    times = np.asarray(times, dtype=np.float64)
    t0 = times[..., :1]
    dt = times[..., -1:] - t0
    if np.any(dt <= 0):
        raise ValueError("sample times must increase from first to last")
    return (times - t0) / dt, dt[..., 0]


def pseudo_inverse(A: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """Moore–Penrose pseudo-inverse through the SVD, ``V Σ⁻¹ Uᵀ`` (batched over leading axes).

    Singular values below ``rcond · σ_max`` are dropped, so an under-determined fit (too few distinct
    times) degrades to the minimum-norm solution instead of blowing up.
    """
    u, sv, vt = np.linalg.svd(A, full_matrices=False)
    keep = sv > rcond * sv.max(axis=-1, keepdims=True)
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    return np.swapaxes(vt, -1, -2) @ (inv[..., None] * np.swapaxes(u, -1, -2))


@lru_cache(maxsize=256)
def _fit_matrices_uniform(num: int, n: int, pin_first: bool) -> tuple[np.ndarray, np.ndarray | None]:
    m, a0 = _fit_matrices(_bernstein_uniform(num, n), pin_first)
    m.flags.writeable = False
    if a0 is not None:
        a0.flags.writeable = False
    return m, a0


def _fit_matrices(A: np.ndarray, pin_first: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """(pinv, correction): free fit P = pinv L; pinned fit P[1:] = pinv L - correction ⊗ P0."""
    if not pin_first:
        return pseudo_inverse(A), None
    M = pseudo_inverse(A[..., 1:])
    return M, M @ A[..., :1]  # (..., n, N), (..., n, 1)


def fit_matrices(t: ParamLike, n: int, pin_first: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Both matrices of a fit: ``M`` and, when pinned, ``c = M @ A[:, :1]`` with ``P[1:] = M L - c P0``."""
    n = _check_degree(n)
    if isinstance(t, (int, np.integer)):
        return _fit_matrices_uniform(int(t), n, pin_first)
    return _fit_matrices(bernstein_matrix(t, n), pin_first)


def fit_matrix(t: ParamLike, n: int, pin_first: bool = False) -> np.ndarray:
    """The matrix that maps samples to control points: ``pinv(A(t, n))`` (``(n+1) × N``).

    With ``pin_first`` it is ``pinv(A[:, 1:])`` (``n × N``), the free control points after P0 is fixed.
    Cached for uniform (int) t. Exposed so the torch wrappers share it.
    """
    n = _check_degree(n)
    if isinstance(t, (int, np.integer)):
        return _fit_matrices_uniform(int(t), n, pin_first)[0]
    return _fit_matrices(bernstein_matrix(t, n), pin_first)[0]


def fit(
    points: np.ndarray,
    n: int,
    t: ParamLike | None = None,
    pin_first: bool = False,
    first_point: np.ndarray | None = None,
) -> np.ndarray:
    """Least-squares control points ``argmin_P ||A(t, n) P - L||`` for samples ``L`` (..., N, d) → (..., n+1, d).

    ``t`` defaults to uniform samples (the paper's case). With a shared t the whole batch is ONE matmul
    against a precomputed (cached, for uniform t) pseudo-inverse, which is what makes labelling and
    loss computation fast; per-sample t (..., N) takes a batched SVD.

    ``pin_first`` fixes P0 (to ``first_point``, default the first sample) and fits the other n control
    points to what is left, so a trajectory in the ego frame starts exactly at the car.
    """
    n = _check_degree(n)
    L = _as_points(points, "points")
    num = L.shape[-2]
    t = num if t is None else t
    if not isinstance(t, (int, np.integer)):
        t = np.asarray(t, dtype=np.float64)
        if t.shape[-1] != num:
            raise ValueError(f"{t.shape[-1]} parameters for {num} points")
    elif int(t) != num:
        raise ValueError(f"{int(t)} uniform parameters for {num} points")
    free = n if pin_first else n + 1
    if num < free:
        raise ValueError(f"a degree-{n} fit needs at least {free} points, got {num}")
    if not isinstance(t, (int, np.integer)) and t.ndim > 1:
        return _fit_per_sample(L, bernstein_matrix(t, n), pin_first, first_point)
    if isinstance(t, (int, np.integer)):
        M, corr = _fit_matrices_uniform(num, n, pin_first)
    else:
        M, corr = _fit_matrices(bernstein_matrix(t, n), pin_first)
    key = _uniform_key(t, n, "fit", pin_first)
    if not pin_first:
        return _matmul(M, L, key)
    p0 = L[..., :1, :] if first_point is None else np.asarray(first_point, dtype=L.dtype)[..., None, :]
    rest = _matmul(M, L, key) - corr.astype(L.dtype, copy=False) * p0
    p0 = np.broadcast_to(p0, (*rest.shape[:-2], 1, rest.shape[-1]))
    return np.concatenate([p0, rest], axis=-2)


def _lstsq_svd(A: np.ndarray, L: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """Batched least squares through the SVD, ``V Σ⁻¹ (Uᵀ L)``, without forming the pseudo-inverse
    (each sample has its own A, so there is no matrix to reuse; this skips a (n+1) × N product)."""
    u, sv, vt = np.linalg.svd(A, full_matrices=False)
    keep = sv > rcond * sv.max(axis=-1, keepdims=True)
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    return np.swapaxes(vt, -1, -2) @ (inv[..., None] * (np.swapaxes(u, -1, -2) @ L))


def _fit_per_sample(L: np.ndarray, A: np.ndarray, pin_first: bool, first_point: np.ndarray | None) -> np.ndarray:
    Lf = L.astype(np.float64, copy=False)
    if not pin_first:
        return _lstsq_svd(A, Lf).astype(L.dtype, copy=False)
    p0 = Lf[..., :1, :] if first_point is None else np.asarray(first_point, dtype=np.float64)[..., None, :]
    rest = _lstsq_svd(A[..., 1:], Lf - A[..., :1] * p0)
    p0 = np.broadcast_to(p0, (*rest.shape[:-2], 1, rest.shape[-1]))
    return np.concatenate([p0, rest], axis=-2).astype(L.dtype, copy=False)


def _gl_nodes(k: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(k)
    return (x + 1.0) / 2.0, w / 2.0  # on [0, 1]


def _speed(D: np.ndarray, t: np.ndarray) -> np.ndarray:
    """|B'(t)| for derivative control points D (..., n, d) at per-batch t (..., M)."""
    return np.linalg.norm(_matmul(bernstein_matrix(t, degree(D)), D), axis=-1)


def arc_length(P: np.ndarray, t0: float = 0.0, t1: float = 1.0, intervals: int = _GL_INTERVALS) -> np.ndarray:
    """Length of the curve between parameters t0 and t1 (..,): composite Gauss–Legendre over |B'(t)|."""
    P = _as_points(P)
    edges = np.linspace(t0, t1, intervals + 1)
    x, w = _gl_nodes(_GL_NODES)
    h = np.diff(edges)
    nodes = (edges[:-1, None] + h[:, None] * x).ravel()
    weights = (h[:, None] * w).ravel()
    speed = np.linalg.norm(derivative(P, nodes), axis=-1)  # (..., M)
    return speed @ weights


def cumulative_arc_length(P: np.ndarray, t: ParamLike) -> np.ndarray:
    """Arc length from 0 to each t (..., N) for a shared increasing t (or int N uniform).

    Each step is split into enough Gauss–Legendre intervals that the whole curve gets at least as
    many as :func:`arc_length` uses, so the last entry agrees with it.
    """
    P = _as_points(P)
    tv = uniform_t(int(t)) if isinstance(t, (int, np.integer)) else np.asarray(t, dtype=np.float64)
    if tv.ndim != 1:
        raise ValueError("cumulative_arc_length takes a shared parameter vector")
    sub = max(1, -(-_GL_INTERVALS // len(tv)))
    x, w = _gl_nodes(_GL_NODES)
    edges = np.concatenate([[0.0], tv])
    lo = edges[:-1, None] + np.diff(edges)[:, None] * (np.arange(sub) / sub)  # (N, sub) sub-interval starts
    h = np.diff(edges)[:, None] / sub  # (N, 1)
    nodes = (lo[..., None] + h[..., None] * x).ravel()  # (N, sub, GL)
    speed = np.linalg.norm(derivative(P, nodes), axis=-1).reshape(*P.shape[:-2], len(tv), sub * _GL_NODES)
    return np.cumsum((speed * np.tile(w, sub)).sum(-1) * h[:, 0], axis=-1)


def arc_length_parameters(P: np.ndarray, num: int, grid: int = 128, newton_steps: int = 3) -> np.ndarray:
    """Curve parameters (..., num) splitting the curve into ``num - 1`` pieces of equal arc length.

    A cumulative-length table on a grid gives a first guess by linear interpolation; Newton steps
    on ``s(t) - s*`` (``s'(t) = |B'(t)|``) polish it to near machine precision. A degenerate curve
    (zero length) returns uniform parameters.
    """
    P = _as_points(P)
    batch = P.shape[:-2]
    Pf = P.reshape(-1, *P.shape[-2:]).astype(np.float64)
    nb = Pf.shape[0]
    D = derivative_control_points(Pf)
    tg = uniform_t(grid + 1)
    cum = np.concatenate([np.zeros((nb, 1)), cumulative_arc_length(Pf, tg[1:])], axis=-1)  # (B, G+1)
    total = cum[:, -1:]
    frac = uniform_t(num)
    target = frac * total  # (B, num)
    # batched inverse interpolation: shift each row so the flattened table stays sorted
    offs = np.arange(nb)[:, None] * (total.max() + 1.0)
    idx = np.searchsorted((cum + offs).ravel(), (target + offs).ravel(), side="right").reshape(nb, num)
    idx = np.clip(idx - np.arange(nb)[:, None] * (grid + 1), 1, grid)
    c0 = np.take_along_axis(cum, idx - 1, axis=1)
    c1 = np.take_along_axis(cum, idx, axis=1)
    g0 = tg[idx - 1]
    seg = np.where(c1 - c0 > 0, (target - c0) / np.where(c1 - c0 > 0, c1 - c0, 1.0), 0.0)
    t = g0 + seg * (tg[1] - tg[0])
    x, w = _gl_nodes(_GL_NODES)
    for _ in range(newton_steps):
        # s(t) = cum[g] + ∫_{g}^{t} |B'|, with g the grid node left of t
        k = np.clip(np.floor(t * grid).astype(int), 0, grid - 1)
        base_t = tg[k]
        h = t - base_t
        nodes = base_t[..., None] + h[..., None] * x  # (B, num, GL)
        sp = _speed(D, nodes.reshape(nb, -1)).reshape(nb, num, _GL_NODES)
        s = np.take_along_axis(cum, k, axis=1) + (sp * w).sum(-1) * h
        v = _speed(D, t)
        t = np.clip(t - np.where(v > 1e-12, (s - target) / np.where(v > 1e-12, v, 1.0), 0.0), 0.0, 1.0)
    t[:, 0], t[:, -1] = 0.0, 1.0
    t = np.where(total > 1e-12, t, frac)
    return t.reshape(*batch, num)


def resample_uniform_time(P: np.ndarray, num: int) -> np.ndarray:
    """``num`` points at equal parameter (time) steps: what the paper feeds pure pursuit."""
    return evaluate(P, int(num))


def resample_uniform_arc_length(P: np.ndarray, num: int) -> tuple[np.ndarray, np.ndarray]:
    """``num`` points equally spaced along the curve, and their parameters: (..., num, d), (..., num)."""
    t = arc_length_parameters(P, num)
    P = _as_points(P)
    return bernstein_matrix(t, degree(P)).astype(P.dtype, copy=False) @ P, t
