"""Every inference path computes what eager fp32 computes; the compiled ones never recompile while serving."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch

from inference_server.engine import _TOLERANCE, Engine, _fast_int8
from tests.inference_server.serving_helpers import small_model

needs_compiler = pytest.mark.skipif(
    shutil.which("g++") is None and shutil.which("c++") is None, reason="inductor needs a C++ compiler"
)


def _windows(model, b: int, seed: int = 0) -> np.ndarray:
    md = model.metadata
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (b, md.context_length, md.image_height, md.image_width, 3), dtype=np.uint8)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / (np.abs(b).max() + 1e-3))


@pytest.fixture(scope="module")
def model_3d():
    return small_model("bezier")


@pytest.fixture(scope="module")
def eager_3d(model_3d):
    return Engine(model_3d, "cpu", "eager", 1)


@pytest.mark.parametrize(
    "accel",
    ["bf16", "onnx", *(pytest.param(a, marks=needs_compiler) for a in ("compile", "compile-int8"))],
)
def test_paths_agree_with_eager_fp32(model_3d, eager_3d, accel):
    w = _windows(model_3d, 3)
    engine = Engine(model_3d, "cpu", accel, 1)
    assert engine.accel == accel
    assert _rel(engine.predict_window(w), eager_3d.predict_window(w)) <= _TOLERANCE[accel]


@needs_compiler
@pytest.mark.parametrize(("accel", "threads"), [("halves", 1), ("halves-int8", 1), ("compile-int8", 0)])
def test_two_core_paths_agree_with_eager_serve_batches_and_never_recompile(model_3d, eager_3d, accel, threads):
    """``halves`` split one window by columns, and every two-core path (``compile`` at one thread when
    two cores are allowed) splits a batch between two threads: the same numbers either way."""
    from torch._dynamo.utils import counters

    if threads == 0 and (os.cpu_count() or 1) > 2:
        pytest.skip("threads 0 means one thread per core only on a host of 2 cores or fewer")
    engine = Engine(model_3d, "cpu", accel, threads)
    assert engine.accel == accel and engine.threads == 1
    compiled = sum(counters["stats"].values())
    w = _windows(model_3d, 3, seed=1)
    batch = engine.predict_window(w)
    alone = np.concatenate([engine.predict_window(w[i : i + 1]) for i in range(3)])
    assert _rel(batch, eager_3d.predict_window(w)) <= _TOLERANCE[accel]
    np.testing.assert_allclose(batch, alone, rtol=1e-2, atol=1e-3)
    # the streaming path: one new frame encoded, the head on the cached window
    x = engine.preprocess(w[0])
    feats = engine.encode(x).view(1, x.shape[0], -1)
    np.testing.assert_allclose(engine.head(feats, x.unsqueeze(0)), alone[:1], rtol=1e-2, atol=1e-3)
    assert sum(counters["stats"].values()) == compiled, "a compiled graph was rebuilt while serving"


def test_one_thread_means_one_core_and_the_two_core_halves_are_left_out():
    model = small_model("bezier")
    one_core = set(Engine(model, "cpu", "eager", 1)._candidates("auto"))
    assert "compile-int8" in one_core and not {"halves", "halves-int8"} & one_core
    assert ("compile" in one_core) == (not _fast_int8())  # with int8 dot products, the bf16 twin only as a fallback
    if (os.cpu_count() or 1) >= 2:
        assert "halves-int8" in Engine(model, "cpu", "eager", 0)._candidates("auto")


@needs_compiler
def test_a_rejected_int8_path_falls_back_to_its_bf16_twin(monkeypatch):
    import inference_server.engine as engine_module

    monkeypatch.setitem(engine_module._TOLERANCE, "compile-int8", -1.0)  # nothing passes
    engine = Engine(small_model("bezier"), "cpu", "auto", 1)
    assert "compile-int8" in engine.rejected and "compile" in engine.describe()["candidates_ms"]


def test_a_path_that_cannot_serve_this_model_is_refused_with_its_reason():
    from protocol.errors import UsageError

    with pytest.raises(UsageError, match="3D-conv model"):
        Engine(small_model("bezier_no3d"), "cpu", "halves", 1)
    auto = Engine(small_model("bezier_no3d"), "cpu", "auto", 1)
    assert not {"compile", "halves", "compile-int8", "halves-int8"} & set(auto.describe()["candidates_ms"])


def test_building_the_paths_leaves_the_served_model_untouched():
    """The ONNX exporter used to put the served model in training mode: batch statistics, drifting stats."""
    model = small_model("bezier_no3d")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    engine = Engine(model, "cpu", "auto", 1)
    assert "onnx" in engine.describe()["candidates_ms"]
    assert not any(m.training for m in model.modules())
    engine.predict_window(_windows(model, 2))
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
