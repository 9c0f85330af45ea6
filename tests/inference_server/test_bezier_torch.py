"""The torch Bézier wrappers agree with protocol.bezier (the numpy source of truth) and carry gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from inference_server.models import bezier_torch as bt
from protocol import bezier as bz


def _case(seed: int, n: int, batch: int = 3, d: int = 2) -> np.ndarray:
    return np.random.default_rng(seed).normal(scale=10.0, size=(batch, n + 1, d))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 9), st.integers(2, 70), st.integers(0, 3))
def test_evaluate_and_derivative_match_numpy(seed, n, num, order):
    P = _case(seed, n)
    Pt = torch.from_numpy(P)
    np.testing.assert_allclose(bt.evaluate(Pt, num).numpy(), bz.evaluate(P, num), atol=1e-10)
    np.testing.assert_allclose(bt.derivative(Pt, num, order).numpy(), bz.derivative(P, num, order), atol=1e-8)
    t = np.random.default_rng(seed + 1).uniform(size=(3, num))
    np.testing.assert_allclose(bt.evaluate(Pt, torch.from_numpy(t)).numpy(), bz.evaluate(P, t), atol=1e-10)
    np.testing.assert_allclose(bt.derivative(Pt, t, order).numpy(), bz.derivative(P, t, order), atol=1e-8)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 8), st.integers(0, 40), st.booleans())
def test_fit_matches_numpy(seed, n, extra, pin):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(4, n + 1 + extra, 2))
    want = bz.fit(L, n, pin_first=pin)
    got = bt.fit(torch.from_numpy(L), n, pin_first=pin).numpy()
    np.testing.assert_allclose(got, want, atol=1e-9)
    t = np.sort(rng.uniform(size=n + 1 + extra))
    t = (np.arange(t.size) + 0.5) / t.size  # distinct, well spread
    np.testing.assert_allclose(
        bt.fit(torch.from_numpy(L), n, t=torch.from_numpy(t), pin_first=pin).numpy(),
        bz.fit(L, n, t=t, pin_first=pin),
        atol=1e-9,
    )


def test_float32_path_and_the_curve_module():
    P = _case(0, 7).astype(np.float32)
    Pt = torch.from_numpy(P)
    curve = bt.BezierCurve(order=7, num_samples=60, horizon_s=2.0)
    np.testing.assert_allclose(curve(Pt).numpy(), bz.evaluate(P.astype(np.float64), 60), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(
        curve.velocity(Pt).numpy(), bz.derivative_seconds(P.astype(np.float64), 60, 2.0), rtol=1e-5, atol=1e-4
    )
    samples = bz.evaluate(P.astype(np.float64), 60)
    np.testing.assert_allclose(curve.fit(torch.from_numpy(samples).float()).numpy(), P, rtol=1e-4, atol=1e-3)
    assert curve(Pt).dtype == torch.float32
    assert curve(Pt.double()).dtype == torch.float64
    # the buffers follow the module, and are not saved into checkpoints
    assert curve.state_dict() == {}
    assert curve.double().basis.dtype == torch.float64


def test_matrices_are_cached_per_device_and_dtype_and_equal_numpy():
    a = bt.bernstein_matrix(60, 7)
    assert a is bt.bernstein_matrix(60, 7)
    assert a.dtype == torch.float32
    b = bt.bernstein_matrix(60, 7, dtype=torch.float64)
    assert b is not a
    np.testing.assert_array_equal(b.numpy(), bz.bernstein_matrix(60, 7))
    np.testing.assert_array_equal(
        bt.derivative_matrix(60, 7, 2, dtype=torch.float64).numpy(), bz.derivative_matrix(60, 7, 2)
    )


def test_gradients_flow_through_control_points_and_samples():
    P = torch.from_numpy(_case(1, 5)).requires_grad_(True)
    loss = bt.evaluate(P, 30).square().sum() + bt.derivative_seconds(P, 30, 1.5).square().sum()
    loss.backward()
    assert P.grad is not None and torch.isfinite(P.grad).all() and P.grad.abs().sum() > 0
    L = torch.randn(2, 30, 2, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda x: bt.fit(x, 4, pin_first=True), (L,))


def test_to_seconds_per_batch_horizon_and_errors():
    d = torch.ones(2, 5, 2)
    out = bt.to_seconds(d, torch.tensor([2.0, 4.0]))
    assert torch.allclose(out[0], torch.full((5, 2), 0.5))
    assert torch.allclose(out[1], torch.full((5, 2), 0.25))
    with pytest.raises(ValueError, match="at least 8 points"):
        bt.fit(torch.zeros(5, 2), 7)
