"""Our streaming 3D configuration (bezier_stream3d): one time slice per frame, cached stems, warm start, serving."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from inference_server.engine import Engine
from inference_server.metrics import ServerMetrics
from inference_server.models.base import save_checkpoint
from inference_server.models.registry import build_model, configuration_name, default_metadata, load_checkpoint
from inference_server.pipeline import Arrival, Pipeline
from protocol.errors import UsageError
from tests.inference_server.serving_helpers import frame_bytes, settings
from training.dataset import synthetic_dataset
from training.train import TrainConfig, train


def _stream_model(seed: int = 0, hidden: int = 32):
    """A small streaming model whose motion term is switched on (``expand`` starts at zero otherwise)."""
    torch.manual_seed(seed)
    model = build_model(default_metadata("bezier_stream3d", hidden_size=hidden, extra={"extra_calls": 4})).eval()
    with torch.no_grad():
        torch.nn.init.normal_(model.motion.expand.weight, std=0.5)
        torch.nn.init.normal_(model.motion.expand.bias, std=0.5)
    return model


def _window(b: int = 2, c: int = 5, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, c, 3, 66, 200, generator=torch.Generator().manual_seed(seed))


def test_the_configuration_is_ours_beside_the_papers_six():
    md = default_metadata("bezier_stream3d")
    assert configuration_name(md) == "bezier_stream3d"
    assert md.use_3d and md.temporal == "streaming"
    # a checkpoint written before the field existed reads as the paper's window branch
    assert configuration_name(default_metadata("bezier")) == "bezier"
    from inference_server.models.registry import CONFIGURATION_NAMES
    from training.cli import MODELS  # the CLI's choices are written out (its --help must not import torch)

    assert MODELS == CONFIGURATION_NAMES


def test_the_temporal_convolution_is_one_slice_over_the_cached_stems():
    model = _stream_model()
    x = _window()
    with torch.no_grad():
        feats = model.encode_frames(x.flatten(0, 1)).view(2, 5, -1)
        # the stems the server caches are the encoder's map after three convolutions, computed here directly
        stems = model.encoder.convs[:3](x.flatten(0, 1)).view(2, 5, *model.motion.stem_shape)
        torch.testing.assert_close(feats[..., model.encoder.features :].reshape(stems.shape), stems)
        # another method: a causal temporal convolution of kernel C is the sum over the C frames of one
        # 2D convolution each with that frame's kernel slice; its output is a single time step
        conv = model.motion.temporal[0]
        by_frame = sum(F.conv2d(stems[:, t], conv.weight[:, :, t], padding=1) for t in range(5))
        direct = conv(stems.permute(0, 2, 1, 3, 4))
        assert direct.shape[2] == 1
        torch.testing.assert_close(direct[:, :, 0], by_frame, rtol=1e-4, atol=1e-4)


def test_the_prediction_reads_motion_from_the_past_frames_in_order():
    model = _stream_model()
    x = _window(1)
    with torch.no_grad():
        y = model(x)
        older_changed = x.clone()
        older_changed[:, 0] += 1.0  # the oldest frame of the window matters (past, through the temporal conv)
        reversed_time = x.flip(1)
        assert (model(older_changed) - y).abs().max() > 1e-3
        assert (model(reversed_time) - y).abs().max() > 1e-3
        # with the motion term off, the model is its no-3D twin: constants into the LSTM's extra calls
        torch.nn.init.zeros_(model.motion.expand.weight)
        torch.nn.init.zeros_(model.motion.expand.bias)
        twin = build_model(default_metadata("bezier_no3d", hidden_size=32, extra={"extra_calls": 4})).eval()
        state = {k: v for k, v in model.state_dict().items() if not k.startswith("motion.")}
        twin.load_state_dict(state)
        torch.testing.assert_close(model(x), twin(x))


def test_cached_stems_give_the_same_prediction_as_a_full_forward():
    engine = Engine(_stream_model(), "cpu", "eager", 1)
    pipe = Pipeline(engine, settings(), ServerMetrics())
    frames = [frame_bytes("car1", i) for i in range(8)]
    got = []
    for payload, _ in frames:
        pipe.step([Arrival("car1", payload, 0)], lambda car, p: got.append(p))
    assert [p.frame_id for p in got] == [4, 5, 6, 7]
    window = np.stack([img for _, img in frames[-5:]])
    full = engine.predict_window(window[None])[0]
    np.testing.assert_allclose(np.asarray(got[-1].control_points), full, rtol=1e-4, atol=1e-4)


def test_onnx_serves_it_as_eager_does():
    pytest.importorskip("onnxruntime")
    model = _stream_model()
    eager = Engine(model, "cpu", "eager", 1)
    onnx = Engine(_stream_model(), "cpu", "onnx", 1)
    assert onnx.accel == "onnx"
    window = np.random.default_rng(3).integers(0, 256, (2, 5, 66, 200, 3), dtype=np.uint8)
    a, b = eager.predict_window(window), onnx.predict_window(window)
    assert np.abs(a - b).max() <= 1e-3 * (np.abs(a).max() + 1e-3)
    # the compiled paths compile the paper's window branch; this model has none to compile
    assert "compile" not in Engine(_stream_model(), "cpu", "auto", 1)._candidates("auto")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("ds") / "tiny", num_recordings=2, frames_per_recording=24)


def _no3d_checkpoint(tiny, tmp_path):
    s = train(
        TrainConfig(model="bezier_no3d", data=tiny, out=tmp_path / "no3d", epochs=1, max_steps=2, batch_size=4,
                    train_limit=8, val_limit=8, progress=False, hidden_size=32, extra_calls=4)
    )  # fmt: skip
    return s["best"]


def test_warm_start_from_the_no3d_twin_starts_at_its_output(tiny, tmp_path):
    init = _no3d_checkpoint(tiny, tmp_path)
    s = train(
        TrainConfig(model="bezier_stream3d", data=tiny, out=tmp_path / "stream", epochs=1, max_steps=3,
                    batch_size=4, train_limit=8, val_limit=8, progress=False, init=init, lr=1e-3)
    )  # fmt: skip
    warm = load_checkpoint(s["last"])
    assert configuration_name(warm.metadata) == "bezier_stream3d"
    assert warm.metadata.hidden_size == 32  # the init's architecture, not the defaults
    assert any(v.abs().max() > 0 for k, v in warm.state_dict().items() if k.startswith("motion.expand"))
    # before any step: every tensor of the twin, the motion term at zero → exactly the twin's output
    src = load_checkpoint(init)
    start = build_model(warm.metadata).eval()
    missing, unexpected = start.load_state_dict(src.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("motion.") for k in missing)
    x = _window(1)
    with torch.no_grad():
        torch.testing.assert_close(start(x), src(x))


def test_warm_start_from_another_configuration_is_refused(tiny, tmp_path):
    init = _no3d_checkpoint(tiny, tmp_path)
    with pytest.raises(UsageError, match=r"holds a bezier_no3d model.*not waypoint"):
        train(TrainConfig(model="waypoint", data=tiny, out=tmp_path / "w", init=init, progress=False))


def test_a_stream_checkpoint_round_trips(tmp_path):
    model = _stream_model()
    save_checkpoint(tmp_path / "s.pt", model)
    back = load_checkpoint(tmp_path / "s.pt")
    x = _window(1)
    with torch.no_grad():
        torch.testing.assert_close(back(x), model(x))
