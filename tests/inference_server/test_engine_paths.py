"""Every inference path computes what eager fp32 computes; the compiled ones never recompile while serving."""

from __future__ import annotations

import copy
import os

import numpy as np
import pytest
import torch

from inference_server.cpu_support import cpu_support
from inference_server.engine import Engine
from protocol.errors import UsageError
from tests.inference_server.serving_helpers import small_model

# relative error allowed against eager fp32, set here and not read from the engine: bf16 keeps 8
# mantissa bits; the int8 convolutions add their rounding; fp32 graphs only reorder sums
TOLERANCE = {
    "onnx": 1e-3,
    "compile-fp32": 1e-3,
    "bf16": 5e-2,
    "compile": 5e-2,
    "halves": 5e-2,
    "compile-int8": 5e-2,
    "halves-int8": 5e-2,
}


def offered(accel: str):
    """Run where this CPU offers ``accel``; elsewhere skip with the CPU's own reason."""
    reason = cpu_support().refusal(accel)
    return pytest.param(accel, marks=pytest.mark.skipif(reason is not None, reason=reason or ""))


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


@pytest.fixture(scope="module")
def auto_3d(model_3d):
    """``auto`` as a 2-core server box runs it (one intra-op thread per core, the two-core layouts)."""
    return Engine(copy.deepcopy(model_3d), "cpu", "auto", 0)


@pytest.mark.parametrize("accel", [offered(a) for a in ("bf16", "onnx", "compile", "compile-int8", "compile-fp32")])
def test_paths_agree_with_eager_fp32(model_3d, eager_3d, accel):
    w = _windows(model_3d, 3)
    engine = Engine(model_3d, "cpu", accel, 1)
    assert engine.accel == accel
    assert _rel(engine.predict_window(w), eager_3d.predict_window(w)) <= TOLERANCE[accel]


@pytest.mark.parametrize("accel", ["bf16", "compile", "halves", "compile-int8", "halves-int8", "compile-fp32"])
def test_a_path_this_cpu_does_not_offer_is_refused_with_its_reason(model_3d, auto_3d, accel):
    reason = cpu_support().refusal(accel)
    if reason is None:
        pytest.skip(f"this CPU offers {accel} ({cpu_support().describe()})")
    with pytest.raises(UsageError, match="not offered on this CPU") as err:
        Engine(model_3d, "cpu", accel, 1)
    assert reason in str(err.value) and "\n" not in str(err.value)
    assert auto_3d.accel != accel and auto_3d.rejected[accel] == reason


def test_bf16_is_refused_exactly_where_onednn_cannot_run_it(model_3d):
    """The decision is the library's, not a guess: forcing the bf16 LSTM where it is refused fails
    (AVX2 only: 'could not create a primitive descriptor'), and where it is offered it works."""
    engine = Engine(copy.deepcopy(model_3d), "cpu", "eager", 1)
    forced = engine._bf16()
    w = engine.preprocess(_windows(model_3d, 1)[0]).unsqueeze(0)
    features = torch.randn(1, w.shape[1], engine.feature_dim)  # fp32, as the engine's start-up check feeds it
    try:
        with torch.inference_mode():
            forced.head(features, w)
        ran = True
    except RuntimeError as exc:
        assert "primitive" in str(exc)
        ran = False
    assert ran == (cpu_support().refusal("bf16") is None)


@pytest.mark.parametrize("accel", [offered("halves"), offered("halves-int8"), offered("compile-int8")])
def test_two_core_paths_agree_with_eager_serve_batches_and_never_recompile(model_3d, eager_3d, accel):
    """``halves`` split one window by columns, and every two-core path (``compile`` at one thread when
    two cores are allowed) splits a batch between two threads: the same numbers either way."""
    from torch._dynamo.utils import counters

    threads = 0 if accel == "compile-int8" else 1
    if threads == 0 and (os.cpu_count() or 1) > 2:
        pytest.skip("threads 0 means one thread per core only on a host of 2 cores or fewer")
    engine = Engine(model_3d, "cpu", accel, threads)
    assert engine.accel == accel and engine.threads == 1
    compiled = sum(counters["stats"].values())
    w = _windows(model_3d, 3, seed=1)
    batch = engine.predict_window(w)
    alone = np.concatenate([engine.predict_window(w[i : i + 1]) for i in range(3)])
    assert _rel(batch, eager_3d.predict_window(w)) <= TOLERANCE[accel]
    np.testing.assert_allclose(batch, alone, rtol=1e-2, atol=1e-3)
    # the streaming path: one new frame encoded, the head on the cached window
    x = engine.preprocess(w[0])
    feats = engine.encode(x).view(1, x.shape[0], -1)
    np.testing.assert_allclose(engine.head(feats, x.unsqueeze(0)), alone[:1], rtol=1e-2, atol=1e-3)
    assert sum(counters["stats"].values()) == compiled, "a compiled graph was rebuilt while serving"


def test_auto_builds_only_what_this_cpu_offers_and_one_thread_means_one_core():
    support = cpu_support()
    engine = Engine(small_model("bezier"), "cpu", "eager", 1)
    one_core = set(engine._candidates("auto"))
    assert not {"halves", "halves-int8"} & one_core
    assert all(support.refusal(n) is None for n in one_core)
    # one compiled layout for one core: int8 where the CPU has int8 dot products, else bf16; none in
    # fp32 (onnxruntime beats it on AVX2 and it costs a minute of start-up: only when asked for)
    compiled = {"compile-int8", "compile", "compile-fp32"} & one_core
    first = next((n for n in ("compile-int8", "compile") if support.refusal(n) is None), None)
    assert compiled == ({first} if first else set())
    for name, reason in engine.rejected.items():
        assert reason == support.refusal(name) and "\n" not in reason
    if (os.cpu_count() or 1) >= 2:
        two_cores = set(Engine(small_model("bezier"), "cpu", "eager", 0)._candidates("auto"))
        halves = {"halves-int8" if support.refusal("halves-int8") is None else "halves"}
        assert halves & two_cores == {h for h in halves if support.refusal(h) is None}


@pytest.mark.skipif(
    cpu_support().refusal("compile-int8") is not None, reason=cpu_support().refusal("compile-int8") or ""
)
def test_a_rejected_int8_path_falls_back_to_its_bf16_twin(monkeypatch):
    import inference_server.engine as engine_module

    monkeypatch.setitem(engine_module.TOLERANCE, "compile-int8", -1.0)  # nothing passes
    engine = Engine(small_model("bezier"), "cpu", "auto", 1)
    assert "compile-int8" in engine.rejected and "compile" in engine.describe()["candidates_ms"]


def test_a_path_that_cannot_serve_this_model_is_refused_with_its_reason():
    with pytest.raises(UsageError, match="3D-conv model"):
        Engine(small_model("bezier_no3d"), "cpu", "compile-fp32", 1)
    auto = Engine(small_model("bezier_no3d"), "cpu", "auto", 1)
    assert not {"compile", "halves", "compile-int8", "halves-int8", "compile-fp32"} & set(
        auto.describe()["candidates_ms"]
    )


def test_building_the_paths_leaves_the_served_model_untouched():
    """The ONNX exporter used to put the served model in training mode: batch statistics, drifting stats."""
    model = small_model("bezier_no3d")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    engine = Engine(model, "cpu", "auto", 1)
    assert "onnx" in engine.describe()["candidates_ms"]
    assert not any(m.training for m in model.modules())
    engine.predict_window(_windows(model, 2))
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
