"""The six model configurations: shapes, the reference implementation's faults fixed, checkpoints."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from inference_server.models.base import save_checkpoint
from inference_server.models.layers import SpatialMaxPool
from inference_server.models.registry import (
    CONFIGURATION_NAMES,
    PAPER_CONFIGURATION_NAMES,
    build_model,
    configuration_name,
    default_metadata,
    load_checkpoint,
)
from training.export import save_half

EXPECTED = {
    "pilotnet": (2,),
    "cnn_lstm": (2,),
    "waypoint": (20, 2),
    "waypoint_no3d": (20, 2),
    "bezier": (8, 2),
    "bezier_no3d": (8, 2),
    "bezier_stream3d": (8, 2),  # ours, beside the paper's six
}


def _window(md, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, md.context_length, 3, md.image_height, md.image_width, generator=g)


def test_six_configurations_named():
    assert set(CONFIGURATION_NAMES) == set(EXPECTED)
    assert PAPER_CONFIGURATION_NAMES == ("pilotnet", "cnn_lstm", "waypoint", "waypoint_no3d", "bezier", "bezier_no3d")


@pytest.mark.parametrize("name", CONFIGURATION_NAMES)
def test_output_shapes_float32_and_split(name):
    md = default_metadata(name)
    model = build_model(md).eval()
    assert configuration_name(md) == name
    assert all(p.dtype == torch.float32 for p in model.parameters())
    x = _window(md)
    with torch.no_grad():
        y = model(x)
        # encode_frames + head (the server's cached path) gives the same answer as forward
        feats = model.encode_frames(x.flatten(0, 1)).view(2, md.context_length, -1)
        y2 = model.head(feats, x)
    assert y.shape == (2, *EXPECTED[name])
    assert y.dtype == torch.float32
    torch.testing.assert_close(y, y2)
    assert md.context_length == (1 if name == "pilotnet" else 5)


def test_feature_counts_derived_from_shapes():
    # the reference only ran with 25 extra calls at hidden 200; any sizes work here
    for hidden, calls, order in ((64, 10, 3), (200, 25, 7), (32, 7, 5)):
        md = default_metadata("bezier_no3d", hidden_size=hidden, bezier_order=order, extra={"extra_calls": calls})
        m = build_model(md).eval()
        with torch.no_grad():
            assert m(_window(md, 1)).shape == (1, order + 1, 2)
    md = default_metadata("bezier", hidden_size=48, extra={"extra_calls": 12, "conv3d_width": 0.25})
    with torch.no_grad():
        assert build_model(md).eval()(_window(md, 1)).shape == (1, 8, 2)


def test_image_encoder_is_nonlinear():
    m = build_model(default_metadata("pilotnet")).eval()
    a, b = torch.randn(2, 3, 66, 200).unbind(0)
    with torch.no_grad():
        enc = m.encode_frames
        lhs = enc(a[None] + b[None])
        rhs = enc(a[None]) + enc(b[None]) - enc(torch.zeros(1, 3, 66, 200))
    # a stack of affine layers (the reference's encoder) would make these equal
    assert (lhs - rhs).abs().max() > 1e-2


def test_3d_branch_sees_time_in_order():
    """The window is permuted (B,C,3,H,W)→(B,3,C,H,W): colour channels stay channels, frames stay time."""
    md = default_metadata("bezier")
    m = build_model(md).eval()
    video = m.video
    x = _window(md, 1)
    with torch.no_grad():
        ref = video.convs(x.permute(0, 2, 1, 3, 4))
        # swapping two colour channels of every frame must act like permuting conv1's input channels
        w = video.convs[0][0].weight
        swapped = x[:, :, [1, 0, 2]]
        video.convs[0][0].weight.copy_(w[:, [1, 0, 2]])
        same = video.convs(swapped.permute(0, 2, 1, 3, 4))
    torch.testing.assert_close(ref, same)
    with torch.no_grad():
        rev = m(x.flip(1))
        fwd = m(x)
    assert (rev - fwd).abs().max() > 1e-4  # frame order matters


def test_no_clamp_on_outputs():
    m = build_model(default_metadata("pilotnet")).eval()
    with torch.no_grad():
        m.fc[-1].bias.fill_(5.0)
        y = m(_window(m.metadata, 1))
    assert (y > 1.0).all()


@pytest.mark.parametrize("name", ["pilotnet", "waypoint_no3d", "bezier_no3d", "bezier"])
def test_checkpoint_round_trip_predicts_identically(tmp_path, name):
    md = default_metadata(name, horizon_s=1.2, model_id=f"t-{name}")
    model = build_model(md)
    model.train()
    x = _window(md, 3)
    for _ in range(2):  # move the batch-norm statistics away from their initial values
        model(x)
    model.eval()
    with torch.no_grad():
        ref = model(x)
    path = tmp_path / f"{name}.pt"
    save_checkpoint(path, model)
    loaded = load_checkpoint(path)
    assert not loaded.training
    assert loaded.metadata == model.metadata
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), ref, rtol=0, atol=0)
    half = load_checkpoint(save_half(model, tmp_path / "half.pt"))
    assert (tmp_path / "half.pt").stat().st_size < path.stat().st_size * 0.6
    with torch.no_grad():
        torch.testing.assert_close(half(x), ref, rtol=0.05, atol=0.05)


def test_load_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"weights": 1}, bad)
    with pytest.raises(ValueError, match="not a DeepRacing checkpoint"):
        load_checkpoint(bad)


def test_unknown_configuration():
    with pytest.raises(ValueError, match="unknown model configuration"):
        default_metadata("resnet")


def _expert_windows(
    md, speed_scale: float, line_margin_m: float = 0.0, starts: int = 8, seconds: float = 2.5, every: int = 15
):
    """Freshly rendered expert driving on the built-in circuit: windows of C frames at the model's
    frame rate and size, each with the true future path over the horizon in the ego frame at the
    window's last frame, taken straight from the simulator's poses (x forward, y left = −right), and
    the car's speed then. Starts spread evenly around the lap (corners and straights alike), each at
    the expert's own pace there."""
    import numpy as np

    from simulator.expert import ExpertConfig, ExpertDriver
    from simulator.world import SimConfig, Simulator

    rate = float(md.extra["frame_rate_hz"])
    k_steps = round(md.horizon_s * rate)
    c = md.context_length
    n = round(seconds * rate)
    frames, paths, speeds = [], [], []
    for start in np.arange(starts) / starts:
        sim = Simulator(SimConfig(track="builtin", frame_rate=rate), seed=3)
        expert = ExpertDriver(
            sim.track, sim.config.vehicle, ExpertConfig(speed_scale=speed_scale, line_margin_m=line_margin_m)
        )
        st = sim.reset(progress=start * sim.track.length)
        st = sim.reset(progress=start * sim.track.length, speed=expert.target_speed(st))
        ends = set(range(2 * c, n - k_steps, every))
        poses, shots = [], {}
        for i in range(n):
            st = sim.step(*expert.control(st))
            poses.append((st.position.copy(), st.forward.copy(), -st.right, st.speed))
            if any(0 <= e - i < c for e in ends):
                shots[i] = sim.render(md.image_width, md.image_height)
        for e in sorted(ends):
            p0, fwd, left, v = poses[e]
            ahead = np.array([poses[e + k][0] - p0 for k in range(k_steps + 1)])
            paths.append(np.stack([ahead @ fwd, ahead @ left], axis=1))
            frames.append(np.stack([shots[j] for j in range(e - c + 1, e + 1)]))
            speeds.append(v)
    return np.stack(frames), np.stack(paths), np.array(speeds)


def _to_polyline(points, line):
    """Distance of each point (P, 2) to the polyline ``line`` (Q, 2), segment by segment."""
    import numpy as np

    a, d = line[:-1], np.diff(line, axis=0)
    t = np.clip(((points[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * d), axis=-1).min(axis=1)


def test_shipped_checkpoint_predicts_the_experts_path_far_better_than_trivial_predictors():
    """Open loop on freshly rendered expert frames: the shipped model's curve, sampled here with a
    hand-written Bernstein basis at the simulator's step times, against the path the expert really
    drove (simulator poses, not the labeller), and against two predictors that see no image:
    straight ahead at the car's true speed, and the mean of the true paths themselves.

    Three errors: ADE (point at the same time), lateral (its y part) and the path's shape (each
    predicted point's distance to the driven path, whatever the time along it). The expert drives as
    the shipped v4 was taught (docs/models.md, "Inset-line labels"): at its own full pace, on the
    racing line kept 1 m further inside the limits. (v3 was judged at 0.8 of the expert's pace on the
    racing line itself, the pace it drove; v4 there overshoots the slower path: ADE 9.3 m, shape 2.9 m.)"""
    import math
    from pathlib import Path

    import numpy as np

    shipped = sorted((Path(__file__).resolve().parents[2] / "inference_server" / "checkpoints").glob("*.pt"))
    if not shipped:
        pytest.skip("no shipped checkpoint in inference_server/checkpoints")
    for path in shipped:
        assert path.stat().st_size < 8 * 1024 * 1024, f"{path.name} is not small"
        model = load_checkpoint(path)
        md = model.metadata
        assert md.output == "bezier" and md.bezier_order is not None
        assert all(p.dtype == torch.float32 for p in model.parameters())
        frames, truth, speed = _expert_windows(md, speed_scale=1.0, line_margin_m=1.0)
        with torch.no_grad():
            cp = model(model.normalise(torch.from_numpy(frames))).numpy().astype(np.float64)
        n, k_steps = md.bezier_order, truth.shape[1] - 1
        assert cp.shape == (len(frames), n + 1, 2)
        s = np.arange(k_steps + 1) / k_steps  # the simulator's steps over the horizon
        basis = np.array([[math.comb(n, j) * t**j * (1 - t) ** (n - j) for j in range(n + 1)] for t in s])
        pred = np.einsum("kj,bjd->bkd", basis, cp)
        straight = np.stack([speed[:, None] * s * md.horizon_s, np.zeros((len(speed), len(s)))], axis=-1)
        mean = np.broadcast_to(truth.mean(axis=0), truth.shape)
        err = {}
        for name, p in (("model", pred), ("straight", straight), ("mean", mean)):
            err[name] = {
                "ade": float(np.linalg.norm(p - truth, axis=-1).mean()),
                "lateral": float(np.abs(p[..., 1] - truth[..., 1]).mean()),
                "shape": float(np.mean([_to_polyline(p[b], truth[b]).mean() for b in range(len(truth))])),
            }
        print(f"{path.name} on {len(frames)} expert windows (m): {err}")
        model_err, trivial = err["model"], {k: min(err["straight"][k], err["mean"][k]) for k in err["model"]}
        # here (v4): model ADE 2.8, lateral 1.3, shape 1.3; the better trivial one 6.4, 4.2, 5.9. The
        # ADE is judged against the mean path only: straight ahead is handed the true speed, which the
        # model has to read from five frames
        assert model_err["shape"] < 1.5 and model_err["shape"] < 0.3 * trivial["shape"], err
        assert model_err["lateral"] < 2.5 and model_err["lateral"] < 0.6 * trivial["lateral"], err
        assert model_err["ade"] < 7.0 and model_err["ade"] < 0.85 * err["mean"]["ade"], err


@settings(max_examples=40, deadline=None)
@given(
    k=st.integers(1, 4),
    shape=st.tuples(st.integers(1, 2), st.integers(1, 3), st.integers(1, 3), st.integers(4, 9), st.integers(4, 9)),
    dtype=st.sampled_from([torch.float32, torch.bfloat16]),
    seed=st.integers(0, 2**16),
)
def test_spatial_max_pool_equals_maxpool3d(k, shape, dtype, seed):
    """The 3D branch's separable pooling gives exactly nn.MaxPool3d((1, k, k), stride 1)."""
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(seed)).to(dtype)
    ref = nn.MaxPool3d((1, k, k), stride=1)(x.float()).to(dtype)
    assert torch.equal(SpatialMaxPool(k)(x), ref)
